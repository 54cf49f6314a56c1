//! Output validation: the checks every chunk passes before the safety filter sees it.
//!
//! [`OutputCheck::check`] refuses a chunk with the wrong convention, shape, non-finite values,
//! values beyond the magnitude bounds, non-unit quaternions, or poses implausibly far from the
//! current pose, and returns the chunk with its angles unwrapped against the current pose (so
//! that a flip between +pi and -pi never looks like a full turn to the filter).

use serde::{Deserialize, Serialize};

use crate::rotation::{
    self, to_quaternion, unwrap_angle, unwrap_quaternion, unwrap_rotvec, wrap_angle,
};
use crate::{
    ActionChunk, ActionConvention, ActionSpace, ChunkBounds, PolicyError, RotationConvention,
};

/// What a chunk must satisfy, beyond [`ChunkBounds`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct OutputCheck {
    /// The convention the plugin declared; a chunk in another one is refused.
    pub convention: ActionConvention,
    /// Shape and magnitude bounds on the raw values.
    pub bounds: ChunkBounds,
    /// Largest distance of any target from the current position (absolute poses) or of the
    /// accumulated increments (delta poses), metres.
    pub max_distance_from_current_m: f64,
    /// Largest rotation of any target away from the current orientation, radians.
    pub max_rotation_from_current_rad: f64,
}

impl OutputCheck {
    /// Plausibility bounds for US-VLA-style chunks: 50 rows of absolute poses, within 2 m of the
    /// base on each axis, no target farther than 0.3 m or pi from where the probe is now.
    pub fn us_vla() -> Self {
        Self {
            convention: ActionConvention {
                space: ActionSpace::AbsoluteTcpPose,
                rotation: RotationConvention::RollPitchYaw,
            },
            bounds: ChunkBounds {
                length: 50,
                max_abs_translation_m: 2.0,
                max_abs_rotation: 4.0 * std::f64::consts::PI,
            },
            max_distance_from_current_m: 0.3,
            max_rotation_from_current_rad: std::f64::consts::PI,
        }
    }

    /// Validates `chunk` against the current pose `current` (one row in the same convention;
    /// for delta poses it only anchors nothing and may be any valid row) and returns it with its
    /// angles unwrapped.
    pub fn check(&self, chunk: &ActionChunk, current: &[f64]) -> Result<ActionChunk, PolicyError> {
        if chunk.convention != self.convention {
            return Err(PolicyError::Convention(format!(
                "chunk is {:?}/{:?}, plugin declared {:?}/{:?}",
                chunk.convention.space,
                chunk.convention.rotation,
                self.convention.space,
                self.convention.rotation
            )));
        }
        chunk.validate(&self.bounds)?;
        let width = self.convention.row_width();
        if current.len() != width || current.iter().any(|v| !v.is_finite()) {
            return Err(PolicyError::Shape(format!(
                "current pose needs {width} finite values, got {:?}",
                current
            )));
        }
        let rot = self.convention.rotation;
        let current_rotation = to_quaternion(rot, &current[3..])?;
        let mut out = chunk.clone();
        let mut previous: Vec<f64> = current[3..].to_vec();
        let mut accumulated = [0.0f64; 3];
        for (row_index, row) in out.actions.iter_mut().enumerate() {
            let q = to_quaternion(rot, &row[3..]).map_err(|e| at_row(e, row_index))?;
            match self.convention.space {
                ActionSpace::AbsoluteTcpPose => {
                    unwrap_row(rot, &mut row[3..], &previous);
                    previous.copy_from_slice(&row[3..]);
                    let distance = ((row[0] - current[0]).powi(2)
                        + (row[1] - current[1]).powi(2)
                        + (row[2] - current[2]).powi(2))
                    .sqrt();
                    if distance > self.max_distance_from_current_m {
                        return Err(PolicyError::Magnitude {
                            row: row_index,
                            col: 0,
                            value: distance,
                            bound: self.max_distance_from_current_m,
                        });
                    }
                    let angle = q.angle_to(&current_rotation);
                    if angle > self.max_rotation_from_current_rad {
                        return Err(PolicyError::Magnitude {
                            row: row_index,
                            col: 3,
                            value: angle,
                            bound: self.max_rotation_from_current_rad,
                        });
                    }
                }
                ActionSpace::DeltaTcpPose => {
                    wrap_delta(rot, &mut row[3..]);
                    for (a, v) in accumulated.iter_mut().zip(row.iter()) {
                        *a += v;
                    }
                    let distance = accumulated.iter().map(|a| a * a).sum::<f64>().sqrt();
                    if distance > self.max_distance_from_current_m {
                        return Err(PolicyError::Magnitude {
                            row: row_index,
                            col: 0,
                            value: distance,
                            bound: self.max_distance_from_current_m,
                        });
                    }
                    let angle = q.angle();
                    if angle > self.max_rotation_from_current_rad {
                        return Err(PolicyError::Magnitude {
                            row: row_index,
                            col: 3,
                            value: angle,
                            bound: self.max_rotation_from_current_rad,
                        });
                    }
                }
            }
        }
        Ok(out)
    }
}

fn at_row(error: PolicyError, row: usize) -> PolicyError {
    match error {
        PolicyError::NonFinite { col, .. } => PolicyError::NonFinite { row, col: col + 3 },
        PolicyError::Convention(m) => PolicyError::Convention(format!("row {row}: {m}")),
        other => other,
    }
}

/// Unwraps one row's rotation values in place against the previous row's.
fn unwrap_row(rot: RotationConvention, values: &mut [f64], previous: &[f64]) {
    match rot {
        RotationConvention::RollPitchYaw => {
            for (v, p) in values.iter_mut().zip(previous) {
                *v = unwrap_angle(*v, *p);
            }
        }
        RotationConvention::RotationVector => {
            let u = unwrap_rotvec(
                [values[0], values[1], values[2]],
                [previous[0], previous[1], previous[2]],
            );
            values.copy_from_slice(&u);
        }
        RotationConvention::Quaternion => {
            let u = unwrap_quaternion(
                [values[0], values[1], values[2], values[3]],
                [previous[0], previous[1], previous[2], previous[3]],
            );
            values.copy_from_slice(&u);
        }
    }
}

/// Brings an increment to its smallest equivalent: angles in `[-pi, pi]`, rotation vectors of
/// angle at most pi, quaternions with `w >= 0`.
fn wrap_delta(rot: RotationConvention, values: &mut [f64]) {
    match rot {
        RotationConvention::RollPitchYaw => values.iter_mut().for_each(|v| *v = wrap_angle(*v)),
        RotationConvention::RotationVector => {
            let q = rotation::rotvec_to_quaternion([values[0], values[1], values[2]]);
            values.copy_from_slice(&rotation::quaternion_to_rotvec(&q));
        }
        RotationConvention::Quaternion => {
            let u = unwrap_quaternion(
                [values[0], values[1], values[2], values[3]],
                [0.0, 0.0, 0.0, 1.0],
            );
            values.copy_from_slice(&u);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    fn chunk(rows: Vec<Vec<f64>>, convention: ActionConvention) -> ActionChunk {
        ActionChunk {
            observation_tick: 7,
            convention,
            actions: rows,
        }
    }

    fn check(length: usize) -> OutputCheck {
        let mut c = OutputCheck::us_vla();
        c.bounds.length = length;
        c
    }

    #[test]
    fn yaw_flips_are_unwrapped_against_the_current_pose() {
        let current = [0.4, 0.0, 0.2, 0.0, 0.0, 3.1];
        let rows = vec![
            vec![0.4, 0.0, 0.2, 0.0, 0.0, -3.1],
            vec![0.4, 0.0, 0.2, 0.0, 0.0, 3.13],
        ];
        let out = check(2)
            .check(&chunk(rows, check(2).convention), &current)
            .unwrap();
        assert!((out.actions[0][5] - (2.0 * PI - 3.1)).abs() < 1e-12);
        assert!((out.actions[1][5] - 3.13).abs() < 1e-12);
        assert_eq!(out.observation_tick, 7);
    }

    #[test]
    fn implausible_chunks_are_refused() {
        let current = [0.4, 0.0, 0.2, 0.0, 0.0, 0.0];
        let c = check(1);
        let far = chunk(vec![vec![0.4, 0.0, -0.2, 0.0, 0.0, 0.0]], c.convention);
        assert!(matches!(
            c.check(&far, &current),
            Err(PolicyError::Magnitude { row: 0, col: 0, .. })
        ));
        let nan = chunk(vec![vec![0.4, 0.0, 0.2, f64::NAN, 0.0, 0.0]], c.convention);
        assert_eq!(
            c.check(&nan, &current),
            Err(PolicyError::NonFinite { row: 0, col: 3 })
        );
        let wrong = chunk(
            vec![vec![0.4, 0.0, 0.2, 0.0, 0.0, 0.0]],
            ActionConvention {
                space: ActionSpace::DeltaTcpPose,
                rotation: RotationConvention::RollPitchYaw,
            },
        );
        assert!(matches!(
            c.check(&wrong, &current),
            Err(PolicyError::Convention(_))
        ));
        assert!(matches!(
            c.check(&far, &current[..5]),
            Err(PolicyError::Shape(_))
        ));
        let flipped = chunk(vec![vec![0.4, 0.0, 0.2, PI, 0.0, 0.0]], c.convention);
        let mut strict = c;
        strict.max_rotation_from_current_rad = 1.0;
        assert!(matches!(
            strict.check(&flipped, &current),
            Err(PolicyError::Magnitude { col: 3, .. })
        ));
    }

    #[test]
    fn quaternion_chunks_need_unit_norm_and_keep_their_hemisphere() {
        let convention = ActionConvention {
            space: ActionSpace::AbsoluteTcpPose,
            rotation: RotationConvention::Quaternion,
        };
        let mut c = check(2);
        c.convention = convention;
        let current = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let rows = vec![
            vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0],
            vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        ];
        let out = c.check(&chunk(rows, convention), &current).unwrap();
        assert_eq!(out.actions[0][6], 1.0);
        let rows = vec![
            vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5],
            vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
        ];
        assert!(matches!(
            c.check(&chunk(rows, convention), &current),
            Err(PolicyError::Convention(_))
        ));
    }

    #[test]
    fn delta_chunks_accumulate() {
        let convention = ActionConvention {
            space: ActionSpace::DeltaTcpPose,
            rotation: RotationConvention::RotationVector,
        };
        let mut c = check(4);
        c.convention = convention;
        c.max_distance_from_current_m = 0.25;
        let rows = vec![vec![0.1, 0.0, 0.0, 0.0, 0.0, 0.0]; 4];
        let current = [0.0; 6];
        assert!(matches!(
            c.check(&chunk(rows, convention), &current),
            Err(PolicyError::Magnitude { row: 2, col: 0, .. })
        ));
    }

    proptest! {
        #[test]
        fn unwrapped_chunks_are_continuous_and_rotate_the_same(
            yaws in proptest::collection::vec(-PI..PI, 1..50), start in -PI..PI,
        ) {
            let c = check(yaws.len());
            let current = [0.4, 0.0, 0.2, 0.0, 0.0, start];
            let rows: Vec<Vec<f64>> = yaws.iter().map(|y| vec![0.4, 0.0, 0.2, 0.0, 0.0, *y]).collect();
            let out = c.check(&chunk(rows.clone(), c.convention), &current).unwrap();
            let mut previous = start;
            for (raw, row) in rows.iter().zip(&out.actions) {
                prop_assert!((row[5] - previous).abs() <= PI + 1e-9);
                prop_assert!(wrap_angle(row[5] - raw[5]).abs() < 1e-9);
                previous = row[5];
            }
        }

        #[test]
        fn arbitrary_rows_never_panic(rows in proptest::collection::vec(proptest::collection::vec(proptest::num::f64::ANY, 0..8), 0..6)) {
            let c = check(rows.len());
            let _ = c.check(&chunk(rows, c.convention), &[0.0; 6]);
        }
    }
}
