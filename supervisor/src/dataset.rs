//! Sessions as LeRobot v3.0 dataset episodes: the features of the US-VLA demonstrations and
//! the export of one audit log into a [`DatasetWriter`].
//!
//! One frame per scan tick that sent the arm a target: `observation.state` is the TCP pose
//! measured when the tick was decided (the filter's input), `action` the demonstrator's
//! absolute TCP pose target for the tick (the plan's target before any recording perturbation
//! and the safety filter; in logs without one, the target sent), the three images the newest
//! logged before the tick's decision, and the task string the session's instruction
//! (from the `session.toml` the log carries). Poses are `[x, y, z, rx, ry, rz]` (m, rotation
//! vector in rad, base frame), DESIGN.md's convention.
//!
//! The log is read once, front to back, and each frame goes to the writer as it is read, so an
//! export's memory does not grow with the session. A log that does not verify is refused
//! unless the caller allows it; an episode that fails half way is discarded from the dataset.

use crate::config::SessionConfig;
use audit_logs::decode::{StoredRecord, read_records};
use audit_logs::reader::DEFAULT_RECORD_LIMIT;
use audit_logs::{Entry, RawImage, TickOutcome, TickRecord, VerifyOptions, VerifyStatus, topics};
use lerobot_dataset::{
    DatasetError, DatasetSpec, DatasetWriter, FeatureKind, FeatureSpec, RgbImage, Value,
};
use sha2::{Digest, Sha256};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

/// Frames per second of the dataset: the supervisor's tick rate.
pub const FPS: u32 = 15;
/// Side and wrist camera size, px (square).
pub const CAMERA_PX: u32 = sim::CAMERA_SIZE as u32;
/// Ultrasound frame size, px: height, width.
pub const ULTRASOUND_PX: (u32, u32) = (480, 640);

/// Why a log could not become an episode.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The log could not be opened or read.
    #[error("{path}: {reason}")]
    Unreadable {
        /// The log.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The log does not verify and the caller did not allow that.
    #[error("{path}: the log is {status} ({message}); pass --allow-unverified to export it anyway")]
    NotVerified {
        /// The log.
        path: PathBuf,
        /// `incomplete` or `failed`.
        status: String,
        /// The verifier's line.
        message: String,
    },
    /// A record the export needs is missing or malformed.
    #[error("{path}: {reason}")]
    BadRecord {
        /// The log.
        path: PathBuf,
        /// What is wrong, with the tick where there is one.
        reason: String,
    },
    /// The session never reached a scan tick with images.
    #[error(
        "{path}: the session has no scan tick with images (record with `[audit] frames_every_tick = true`)"
    )]
    NoScan {
        /// The log.
        path: PathBuf,
    },
    /// The dataset refused a frame or a file could not be written.
    #[error("{path}: {source}")]
    Dataset {
        /// The log being exported.
        path: PathBuf,
        /// The writer's error.
        source: DatasetError,
    },
}

/// How to export.
#[derive(Clone, Copy, Debug, Default)]
pub struct ExportOptions {
    /// Export a log whose chain does not verify (incomplete or failed).
    pub allow_unverified: bool,
}

/// One exported episode, for the dataset card.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ExportedEpisode {
    /// Episode index in the dataset.
    pub episode_index: u64,
    /// Frames written.
    pub frames: u64,
    /// The source log.
    pub log: PathBuf,
    /// SHA-256 (hex) of the source log file.
    pub log_sha256: String,
    /// The verifier's verdict on the log.
    pub verify_status: String,
    /// Session id.
    pub session_id: String,
    /// The task string.
    pub task: String,
    /// Scan ticks left out: no images logged yet, or no target sent (a safe stop).
    pub ticks_skipped: u64,
}

/// The dataset's features: the LeRobot standard keys, then facts that training and analysis
/// need.
pub fn spec() -> DatasetSpec {
    let pose_names = ["x", "y", "z", "rx", "ry", "rz"].map(String::from).to_vec();
    let scalar = |name: &str, description: &str| FeatureSpec {
        name: name.into(),
        kind: FeatureKind::Vector {
            names: vec!["value".into()],
        },
        description: description.into(),
    };
    let camera = |name: &str, description: &str| FeatureSpec {
        name: name.into(),
        kind: FeatureKind::Image {
            height: CAMERA_PX,
            width: CAMERA_PX,
        },
        description: description.into(),
    };
    DatasetSpec {
        fps: FPS,
        robot_type: "ur7e".into(),
        features: vec![
            FeatureSpec {
                name: "observation.state".into(),
                kind: FeatureKind::Vector {
                    names: pose_names.clone(),
                },
                description: "measured TCP pose when the tick was decided: position (m) and \
                              rotation vector (rad), base frame"
                    .into(),
            },
            FeatureSpec {
                name: "action".into(),
                kind: FeatureKind::Vector { names: pose_names },
                description: "the demonstrator's absolute TCP pose target for this tick (before \
                              any recording perturbation and the safety filter; see \
                              filter.intervened): position (m) and rotation vector (rad), base \
                              frame"
                    .into(),
            },
            camera(
                "observation.images.side",
                "fixed side RGB camera, 224x224, newest frame before the decision",
            ),
            camera(
                "observation.images.wrist",
                "RGB camera on the probe holder, 224x224, newest frame before the decision",
            ),
            FeatureSpec {
                name: "observation.images.ultrasound".into(),
                kind: FeatureKind::Image {
                    height: ULTRASOUND_PX.0,
                    width: ULTRASOUND_PX.1,
                },
                description: "live B-mode ultrasound, 480x640 grey copied into three channels"
                    .into(),
            },
            scalar(
                "observation.contact_force_n",
                "measured contact force along the probe axis, N",
            ),
            scalar(
                "observation.image_age_s",
                "robot time from the images' capture to the tick's decision, s (0 when the \
                 images were captured at this tick)",
            ),
            scalar(
                "filter.intervened",
                "1 where the safety filter changed the step or replaced it by a fallback, else 0",
            ),
        ],
    }
}

/// The newest images of a log, converted to the dataset's RGB frames.
#[derive(Default)]
struct LatestImages {
    side: Option<RgbImage>,
    wrist: Option<RgbImage>,
    ultrasound: Option<RgbImage>,
    /// Robot time of the oldest of the three, ns.
    oldest_ns: u64,
    stamps_ns: [u64; 3],
}

impl LatestImages {
    fn update(&mut self, topic: &str, image: &RawImage) -> Result<(), String> {
        let (slot, index, size) = match topic {
            topics::SIDE_CAMERA => (&mut self.side, 0, (CAMERA_PX, CAMERA_PX)),
            topics::WRIST_CAMERA => (&mut self.wrist, 1, (CAMERA_PX, CAMERA_PX)),
            topics::ULTRASOUND => (&mut self.ultrasound, 2, ULTRASOUND_PX),
            _ => return Ok(()),
        };
        *slot = Some(to_rgb(topic, image, size)?);
        self.stamps_ns[index] = image.timestamp.to_ns();
        self.oldest_ns = self.stamps_ns.iter().copied().min().unwrap_or(0);
        Ok(())
    }

    fn all(&self) -> Option<(&RgbImage, &RgbImage, &RgbImage)> {
        Some((
            self.side.as_ref()?,
            self.wrist.as_ref()?,
            self.ultrasound.as_ref()?,
        ))
    }
}

/// A logged image as RGB8 of the expected `(height, width)`: `rgb8` as it is, `mono8` copied
/// into three channels.
fn to_rgb(topic: &str, image: &RawImage, (height, width): (u32, u32)) -> Result<RgbImage, String> {
    if (image.height, image.width) != (height, width) {
        return Err(format!(
            "{topic}: image is {}x{}, the dataset wants {height}x{width}",
            image.height, image.width
        ));
    }
    let channels = match image.encoding.as_str() {
        "rgb8" => 3,
        "mono8" => 1,
        other => return Err(format!("{topic}: unsupported image encoding {other:?}")),
    };
    let row = width as usize * channels;
    if image.step as usize != row || image.data.len() != row * height as usize {
        return Err(format!(
            "{topic}: {} bytes with step {} do not make a {height}x{width} {} image",
            image.data.len(),
            image.step,
            image.encoding
        ));
    }
    let data = if channels == 3 {
        image.data.clone()
    } else {
        image.data.iter().flat_map(|&v| [v, v, v]).collect()
    };
    Ok(RgbImage {
        width,
        height,
        data,
    })
}

/// SHA-256 (hex) of a file, read in blocks.
pub fn file_sha256(path: &Path) -> std::io::Result<String> {
    use std::io::Read;
    let mut file = std::fs::File::open(path)?;
    let mut hasher = Sha256::new();
    let mut block = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut block)?;
        if n == 0 {
            break;
        }
        hasher.update(&block[..n]);
    }
    Ok(format!("{:x}", hasher.finalize()))
}

/// The measured TCP pose of a tick's filter request, `[x, y, z, rx, ry, rz]`.
fn measured_pose(tick: &TickRecord) -> Option<[f64; 6]> {
    let pose: safety_qp::Pose =
        serde_json::from_value(tick.request.get("state")?.get("measured_pose")?.clone()).ok()?;
    let [x, y, z] = pose.position_m;
    let [rx, ry, rz] = pose.rotation_vector_rad;
    Some([x, y, z, rx, ry, rz])
}

/// Six `f64`s as `f32`, refusing non-finite values.
fn finite_f32(values: &[f64; 6]) -> Option<[f32; 6]> {
    values
        .iter()
        .all(|v| v.is_finite())
        .then(|| values.map(|v| v as f32))
}

/// Exports the log at `log` as the writer's next episode. On error nothing of the episode
/// stays in the dataset.
pub fn export_log(
    writer: &mut DatasetWriter,
    log: &Path,
    options: &ExportOptions,
) -> Result<ExportedEpisode, ExportError> {
    let unreadable = |reason: String| ExportError::Unreadable {
        path: log.to_path_buf(),
        reason,
    };
    let report = audit_logs::verify(log, &VerifyOptions::default())
        .map_err(|e| unreadable(e.to_string()))?;
    if report.status != VerifyStatus::Verified && !options.allow_unverified {
        return Err(ExportError::NotVerified {
            path: log.to_path_buf(),
            status: format!("{:?}", report.status).to_lowercase(),
            message: report.message,
        });
    }
    let task = task_of(log)?;
    let log_sha256 = file_sha256(log).map_err(|e| unreadable(e.to_string()))?;
    writer.begin_episode(&task).map_err(dataset_error(log))?;
    match write_frames(writer, log) {
        Ok((frames, ticks_skipped)) => {
            let summary = writer.end_episode().map_err(dataset_error(log))?;
            Ok(ExportedEpisode {
                episode_index: summary.episode_index,
                frames,
                log: log.to_path_buf(),
                log_sha256,
                verify_status: format!("{:?}", report.status).to_lowercase(),
                session_id: report.session_id.unwrap_or_default(),
                task,
                ticks_skipped,
            })
        }
        Err(e) => {
            writer.discard_episode();
            Err(e)
        }
    }
}

/// The instruction of the session that wrote `log`, from its `session.toml` attachment.
fn task_of(log: &Path) -> Result<String, ExportError> {
    let bad = |reason: String| ExportError::BadRecord {
        path: log.to_path_buf(),
        reason,
    };
    let mut config_text: Option<String> = None;
    read_records(
        log,
        DEFAULT_RECORD_LIMIT,
        |_| ControlFlow::Continue(()),
        |attachment| {
            if attachment.name == "session.toml" {
                config_text = Some(String::from_utf8_lossy(attachment.data).into_owned());
                return ControlFlow::Break(());
            }
            ControlFlow::Continue(())
        },
    )
    .map_err(|e| bad(e.to_string()))?;
    let text = config_text.ok_or_else(|| bad("no session.toml attachment".into()))?;
    let config = SessionConfig::from_toml(&text, Path::new("."))
        .map_err(|e| bad(format!("session.toml: {e}")))?;
    let task = config.instruction();
    if task.trim().is_empty() {
        return Err(bad("the session's instruction is empty".into()));
    }
    Ok(task)
}

/// Streams the scan ticks of `log` into the open episode; returns frames written and scan
/// ticks skipped.
fn write_frames(writer: &mut DatasetWriter, log: &Path) -> Result<(u64, u64), ExportError> {
    let mut images = LatestImages::default();
    let (mut frames, mut skipped) = (0u64, 0u64);
    let bad = |reason: String| ExportError::BadRecord {
        path: log.to_path_buf(),
        reason,
    };
    // One scan tick: a frame where it sent a target and every image has been logged.
    let mut take = |record: StoredRecord| -> Result<(), ExportError> {
        match record {
            StoredRecord::Entry(Entry::Image { topic, image }) => {
                images.update(&topic, &image).map_err(bad)
            }
            StoredRecord::Entry(Entry::Tick(tick)) if tick.supervisor_state == "scan" => {
                let facts = frame_of(&tick, &images).map_err(bad)?;
                match facts.as_ref().and_then(|f| f.values(&images)) {
                    Some(values) => {
                        writer.push_frame(&values).map_err(dataset_error(log))?;
                        frames += 1;
                    }
                    None => skipped += 1,
                }
                Ok(())
            }
            _ => Ok(()),
        }
    };
    let mut failure: Option<ExportError> = None;
    read_records(
        log,
        DEFAULT_RECORD_LIMIT,
        |visit| match visit.record.map(&mut take) {
            Ok(Err(e)) => {
                failure = Some(e);
                ControlFlow::Break(())
            }
            _ => ControlFlow::Continue(()),
        },
        |_| ControlFlow::Continue(()),
    )
    .map_err(|e| bad(e.to_string()))?;
    if let Some(e) = failure {
        return Err(e);
    }
    if frames == 0 {
        return Err(ExportError::NoScan {
            path: log.to_path_buf(),
        });
    }
    Ok((frames, skipped))
}

/// Wraps the writer's error with the log being exported.
fn dataset_error(log: &Path) -> impl Fn(DatasetError) -> ExportError + '_ {
    move |source| ExportError::Dataset {
        path: log.to_path_buf(),
        source,
    }
}

/// The non-image values of one frame.
struct FrameFacts {
    state: [f32; 6],
    action: [f32; 6],
    force: [f32; 1],
    image_age: [f32; 1],
    intervened: [f32; 1],
}

impl FrameFacts {
    /// The frame's values in [`spec`]'s order, where every image has been logged.
    fn values<'a>(&'a self, images: &'a LatestImages) -> Option<Vec<Value<'a>>> {
        let (side, wrist, ultrasound) = images.all()?;
        Some(vec![
            Value::Vector(&self.state),
            Value::Vector(&self.action),
            Value::Image(side),
            Value::Image(wrist),
            Value::Image(ultrasound),
            Value::Vector(&self.force),
            Value::Vector(&self.image_age),
            Value::Vector(&self.intervened),
        ])
    }
}

/// The frame of one scan tick; `None` where the tick sent no target (a safe stop).
fn frame_of(tick: &TickRecord, images: &LatestImages) -> Result<Option<FrameFacts>, String> {
    let (sent, replaced) = match &tick.outcome {
        TickOutcome::Command { target_pose } => (*target_pose, false),
        TickOutcome::Fallback {
            target_pose: Some(target_pose),
            ..
        } => (*target_pose, true),
        TickOutcome::Fallback {
            target_pose: None, ..
        } => return Ok(None),
    };
    let target = tick.plan_target.unwrap_or(sent);
    let at = |what: &str| format!("tick {}: {what}", tick.tick);
    let state = measured_pose(tick)
        .and_then(|p| finite_f32(&p))
        .ok_or_else(|| at("no finite measured pose in the filter request"))?;
    let action = finite_f32(&target).ok_or_else(|| at("the target pose is not finite"))?;
    if !tick.measured.force_n.is_finite() {
        return Err(at("the measured force is not finite"));
    }
    let age_ns = tick.robot_time_ns.saturating_sub(images.oldest_ns);
    Ok(Some(FrameFacts {
        state,
        action,
        force: [tick.measured.force_n as f32],
        image_age: [(age_ns as f64 * 1e-9) as f32],
        intervened: [f32::from(u8::from(
            replaced || !tick.interventions.is_empty(),
        ))],
    }))
}

/// The Markdown the dataset card gets after its features table: where the episodes came from,
/// one row per source log with its hash.
pub fn card_sources(title: &str, intro: &str, episodes: &[ExportedEpisode]) -> String {
    let mut out = format!("\n## {title}\n\n{intro}\n\n");
    out.push_str("| episode | frames | task | session | verified | source log | SHA-256 |\n");
    out.push_str("|---|---|---|---|---|---|---|\n");
    for e in episodes {
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | `{}` |\n",
            e.episode_index,
            e.frames,
            e.task,
            e.session_id,
            e.verify_status,
            e.log.file_name().map_or_else(
                || e.log.display().to_string(),
                |n| n.to_string_lossy().into()
            ),
            e.log_sha256
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tick_with_pose(tick: u64) -> TickRecord {
        let mut record = audit_logs::synthetic::tick_record(tick);
        record.supervisor_state = "scan".into();
        record.request = serde_json::json!({"state": {"measured_pose": {
            "position_m": [0.4, -0.1, 0.25], "rotation_vector_rad": [3.1, 0.05, 0.0]}}});
        record.outcome = TickOutcome::Command {
            target_pose: [0.41, -0.1, 0.25, 3.1, 0.05, 0.0],
        };
        record.interventions.clear();
        record.plan_target = None;
        record
    }

    #[test]
    fn the_action_is_the_plan_target_where_the_log_has_one_else_the_target_sent() {
        let images = LatestImages::default();
        let mut tick = tick_with_pose(3);
        tick.plan_target = Some([0.42, -0.1, 0.25, 3.1, 0.05, 0.0]);
        let frame = frame_of(&tick, &images).unwrap().unwrap();
        assert_eq!(frame.action[0], 0.42f32);
        assert_eq!(frame.state[0], 0.4f32);
        assert_eq!(frame.intervened, [0.0]);
        tick.plan_target = None;
        let frame = frame_of(&tick, &images).unwrap().unwrap();
        assert_eq!(frame.action[0], 0.41f32);
        // A fallback with a target is a frame flagged as an intervention; a safe stop is none.
        tick.outcome = TickOutcome::Fallback {
            fallback: "hold".into(),
            reason: "infeasible".into(),
            target_pose: Some([0.4, -0.1, 0.25, 3.1, 0.05, 0.0]),
        };
        assert_eq!(frame_of(&tick, &images).unwrap().unwrap().intervened, [1.0]);
        tick.outcome = TickOutcome::Fallback {
            fallback: "safe_stop".into(),
            reason: "x".into(),
            target_pose: None,
        };
        assert!(frame_of(&tick, &images).unwrap().is_none());
    }

    #[test]
    fn non_finite_poses_and_wrong_images_are_errors_naming_the_tick_or_topic() {
        let images = LatestImages::default();
        let mut tick = tick_with_pose(9);
        tick.plan_target = Some([f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let e = frame_of(&tick, &images).err().unwrap();
        assert!(e.contains("tick 9"), "{e}");
        tick.plan_target = None;
        tick.outcome = TickOutcome::Command {
            target_pose: [f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0],
        };
        assert!(frame_of(&tick, &images).is_err());
        let mut tick = tick_with_pose(9);
        tick.request = serde_json::json!({});
        assert!(frame_of(&tick, &images).is_err());
        let image = RawImage {
            timestamp: audit_logs::Time::from_ns(0),
            frame_id: "side_camera".into(),
            width: 10,
            height: 10,
            encoding: "rgb8".into(),
            step: 30,
            data: vec![0; 300],
        };
        let e = LatestImages::default()
            .update(topics::SIDE_CAMERA, &image)
            .unwrap_err();
        assert!(e.contains("/camera/side") && e.contains("224x224"), "{e}");
        let mut short = image.clone();
        short.width = CAMERA_PX;
        short.height = CAMERA_PX;
        short.step = CAMERA_PX * 3;
        let e = LatestImages::default()
            .update(topics::SIDE_CAMERA, &short)
            .unwrap_err();
        assert!(e.contains("bytes"), "{e}");
        // Grey ultrasound becomes three equal channels.
        let (height, width) = ULTRASOUND_PX;
        let grey = RawImage {
            width,
            height,
            encoding: "mono8".into(),
            step: width,
            data: (0..width * height).map(|i| (i % 251) as u8).collect(),
            ..image
        };
        let mut latest = LatestImages::default();
        latest.update(topics::ULTRASOUND, &grey).unwrap();
        let rgb = latest.ultrasound.unwrap();
        assert_eq!(rgb.data.len(), (width * height * 3) as usize);
        assert_eq!(&rgb.data[3 * 7..3 * 8], &[7, 7, 7]);
    }
}
