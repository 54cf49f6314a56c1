//! The contract between the supervisor and any policy (DESIGN.md section 5).
//!
//! A policy sees an [`Observation`] and proposes an [`ActionChunk`]. Everything a policy
//! returns is untrusted: [`ActionChunk::validate`] is the first gate it passes (shape,
//! finiteness, bounded magnitude) before the safety filter ever sees it.
//!
//! The crate also holds the plugin [`manifest`], the [`rotation`] conventions and their
//! conversions, and the full output check with angle unwrapping ([`validate`]).
//!
//! This crate must never depend on the robot, the safety filter or the supervisor: policies
//! are plugins and the supervisor maps their conventions onto its own types.

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub mod manifest;
pub mod rotation;
pub mod tls;
pub mod validate;

pub use manifest::{ManifestError, ObservationKeys, PluginKind, PluginManifest};
pub use tls::{CertificatePin, TlsManifest};
pub use validate::OutputCheck;

/// How the rotational part of a pose action is encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RotationConvention {
    /// Three angles, roll-pitch-yaw (extrinsic x-y-z), radians.
    RollPitchYaw,
    /// Axis times angle, radians.
    RotationVector,
    /// Unit quaternion `[x, y, z, w]`.
    Quaternion,
}

impl RotationConvention {
    /// Number of values the rotation occupies in one action row.
    pub fn width(self) -> usize {
        match self {
            Self::RollPitchYaw | Self::RotationVector => 3,
            Self::Quaternion => 4,
        }
    }
}

/// What an action row means.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionSpace {
    /// Absolute TCP pose targets in the robot base frame (what US-VLA emits).
    AbsoluteTcpPose,
    /// TCP pose increments from the previous action, base frame.
    DeltaTcpPose,
}

/// The action layout a policy declares: space, rotation convention and row width.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionConvention {
    /// Absolute or incremental poses.
    pub space: ActionSpace,
    /// Encoding of the rotational part.
    pub rotation: RotationConvention,
}

impl ActionConvention {
    /// Values per action row: three for translation plus the rotation's width.
    pub fn row_width(self) -> usize {
        3 + self.rotation.width()
    }
}

/// An image as it travels to a policy: row-major, interleaved channels, 8 bits per channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Image {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Channels per pixel (1 grey, 3 RGB).
    pub channels: usize,
    /// `height * width * channels` bytes.
    pub data: Vec<u8>,
}

impl Image {
    /// Builds an image, checking that the buffer length matches the shape.
    pub fn new(
        height: usize,
        width: usize,
        channels: usize,
        data: Vec<u8>,
    ) -> Result<Self, PolicyError> {
        let expected = height
            .checked_mul(width)
            .and_then(|n| n.checked_mul(channels))
            .ok_or(PolicyError::Shape("image dimensions overflow".into()))?;
        if data.len() != expected {
            return Err(PolicyError::Shape(format!(
                "image {height}x{width}x{channels} needs {expected} bytes, got {}",
                data.len()
            )));
        }
        Ok(Self {
            height,
            width,
            channels,
            data,
        })
    }
}

/// Everything a policy is shown at one supervisor tick.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Supervisor tick (15 Hz, robot clock) the observation was taken at.
    pub tick: u64,
    /// Robot-clock time of the observation, seconds.
    pub robot_time_s: f64,
    /// Clinical instruction, e.g. "Acquire the left kidney long-axis view".
    pub prompt: String,
    /// Probe state in the policy's convention (US-VLA: x, y, z in m and roll-pitch-yaw in rad).
    pub state: Vec<f64>,
    /// Side RGB camera.
    pub side_camera: Option<Image>,
    /// Wrist RGB camera.
    pub wrist_camera: Option<Image>,
    /// Live ultrasound frame at its native size.
    pub ultrasound: Option<Image>,
    /// Measured wrench at the TCP, base frame: force in N then torque in N·m.
    pub wrench: [f64; 6],
}

/// A chunk of proposed actions, `T` rows of `D` values, stamped with the observation tick.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActionChunk {
    /// Tick of the observation this chunk answers.
    pub observation_tick: u64,
    /// What each row means.
    pub convention: ActionConvention,
    /// Row-major `T x D` values as the policy returned them (untrusted).
    pub actions: Vec<Vec<f64>>,
}

/// Bounds a chunk must respect before it is handed to the safety filter.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChunkBounds {
    /// Required number of rows.
    pub length: usize,
    /// Largest magnitude allowed for any translation value, metres.
    pub max_abs_translation_m: f64,
    /// Largest magnitude allowed for any rotation value (angles or quaternion parts).
    pub max_abs_rotation: f64,
}

impl ActionChunk {
    /// Checks shape, finiteness and magnitudes; the first problem found is the error.
    pub fn validate(&self, bounds: &ChunkBounds) -> Result<(), PolicyError> {
        if self.actions.len() != bounds.length {
            return Err(PolicyError::Shape(format!(
                "chunk has {} rows, expected {}",
                self.actions.len(),
                bounds.length
            )));
        }
        let width = self.convention.row_width();
        for (row_index, row) in self.actions.iter().enumerate() {
            if row.len() != width {
                return Err(PolicyError::Shape(format!(
                    "row {row_index} has {} values, expected {width}",
                    row.len()
                )));
            }
            for (col, value) in row.iter().enumerate() {
                if !value.is_finite() {
                    return Err(PolicyError::NonFinite {
                        row: row_index,
                        col,
                    });
                }
                let bound = if col < 3 {
                    bounds.max_abs_translation_m
                } else {
                    bounds.max_abs_rotation
                };
                if value.abs() > bound {
                    return Err(PolicyError::Magnitude {
                        row: row_index,
                        col,
                        value: *value,
                        bound,
                    });
                }
            }
        }
        Ok(())
    }
}

/// Who a policy is, for the audit log and the operator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyInfo {
    /// Human-readable name, e.g. "us-vla" or "hold".
    pub name: String,
    /// Version or build of the policy.
    pub version: String,
    /// Action layout the policy emits.
    pub convention: ActionConvention,
    /// Rows per chunk.
    pub chunk_length: usize,
    /// SHA-256 of the weights, hex, where the policy has weights.
    pub weights_sha256: Option<String>,
}

/// Why a policy call or its output was refused.
#[derive(Debug, Error, PartialEq)]
pub enum PolicyError {
    /// Wrong number of rows, columns or bytes.
    #[error("wrong shape: {0}")]
    Shape(String),
    /// A NaN or infinity in the output.
    #[error("non-finite action value at row {row}, column {col}")]
    NonFinite {
        /// Row index.
        row: usize,
        /// Column index.
        col: usize,
    },
    /// A value outside the declared magnitude bound.
    #[error("action value {value} at row {row}, column {col} exceeds bound {bound}")]
    Magnitude {
        /// Row index.
        row: usize,
        /// Column index.
        col: usize,
        /// Offending value.
        value: f64,
        /// Bound it broke.
        bound: f64,
    },
    /// The output is not in the declared convention (space, rotation encoding, unit norm).
    #[error("wrong convention: {0}")]
    Convention(String),
    /// No answer arrived within the per-request deadline.
    #[error("no reply within the {deadline_ms} ms deadline")]
    Deadline {
        /// The deadline that passed, milliseconds.
        deadline_ms: u64,
    },
    /// The policy failed to produce an answer (crash, transport).
    #[error("policy failed: {0}")]
    Failed(String),
}

/// Which output pipe of a plugin process a line came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputStream {
    /// Standard output.
    Stdout,
    /// Standard error.
    Stderr,
}

impl OutputStream {
    /// `stdout` or `stderr`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Stdout => "stdout",
            Self::Stderr => "stderr",
        }
    }
}

/// One line a plugin printed (for the audit log). Lines are numbered in capture order across
/// both pipes; lines a full buffer had to drop are counted, never lost silently.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PluginOutputLine {
    /// Number of this line among every line the plugin printed, from 0.
    pub seq: u64,
    /// Lines dropped (buffer full) right before this one: sequence numbers
    /// `seq - dropped_before .. seq` are missing.
    pub dropped_before: u64,
    /// Its pipe.
    pub stream: OutputStream,
    /// Seconds since the plugin was started (wall clock).
    pub elapsed_s: f64,
    /// The text (lossy UTF-8, no line ending; an over-long line arrives in pieces).
    pub text: String,
}

/// A policy plugin. Implementations may be in-process or proxies for remote servers.
pub trait Policy: Send {
    /// Identity and action layout.
    fn info(&self) -> PolicyInfo;
    /// Forget any episode state before a new session or trial.
    fn reset(&mut self) -> Result<(), PolicyError>;
    /// Propose a chunk of actions for one observation.
    fn infer(&mut self, observation: &Observation) -> Result<ActionChunk, PolicyError>;
    /// Output the plugin printed since the last call, oldest first (process plugins; others
    /// print nothing). Cheap and non-blocking: call it every tick and log what it returns.
    fn drain_output(&mut self) -> Vec<PluginOutputLine> {
        Vec::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn convention() -> ActionConvention {
        ActionConvention {
            space: ActionSpace::AbsoluteTcpPose,
            rotation: RotationConvention::RollPitchYaw,
        }
    }

    fn bounds() -> ChunkBounds {
        ChunkBounds {
            length: 2,
            max_abs_translation_m: 2.0,
            max_abs_rotation: 7.0,
        }
    }

    #[test]
    fn a_well_formed_chunk_passes() {
        let chunk = ActionChunk {
            observation_tick: 3,
            convention: convention(),
            actions: vec![vec![0.1; 6]; 2],
        };
        assert_eq!(chunk.validate(&bounds()), Ok(()));
    }

    #[test]
    fn bad_chunks_are_refused_with_the_reason() {
        let mut chunk = ActionChunk {
            observation_tick: 3,
            convention: convention(),
            actions: vec![vec![0.1; 6]; 3],
        };
        assert!(matches!(
            chunk.validate(&bounds()),
            Err(PolicyError::Shape(_))
        ));
        chunk.actions = vec![vec![0.1; 5], vec![0.1; 6]];
        assert!(matches!(
            chunk.validate(&bounds()),
            Err(PolicyError::Shape(_))
        ));
        chunk.actions = vec![vec![0.1; 6], vec![0.1, f64::NAN, 0.1, 0.1, 0.1, 0.1]];
        assert_eq!(
            chunk.validate(&bounds()),
            Err(PolicyError::NonFinite { row: 1, col: 1 })
        );
        chunk.actions = vec![vec![0.1; 6], vec![0.1, 0.1, 0.1, 9.0, 0.1, 0.1]];
        assert!(matches!(
            chunk.validate(&bounds()),
            Err(PolicyError::Magnitude { row: 1, col: 3, .. })
        ));
    }

    #[test]
    fn image_shape_must_match_its_buffer() {
        assert!(Image::new(2, 2, 3, vec![0; 12]).is_ok());
        assert!(Image::new(2, 2, 3, vec![0; 11]).is_err());
        assert!(Image::new(usize::MAX, 2, 3, vec![]).is_err());
    }
}
