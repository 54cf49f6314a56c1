//! Payloads of the session log: the supervisor's decision records, the audit records of the
//! chain itself, and the Foxglove well-known message types in their JSON form.
//!
//! Every message on every channel is a JSON object whose first member is `"audit"` (a
//! [`ChainLink`]); the rest of the object is one of the payloads below. The JSON schema of each
//! channel (schema encoding `jsonschema`) is derived from [`Envelope`] of the payload type.

use std::collections::BTreeMap;

use base64::Engine as _;
use schemars::JsonSchema;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// Topics written by the session writer.
pub mod topics {
    /// Session start ([`super::SessionStart`]), always record 0.
    pub const SESSION: &str = "/audit/session";
    /// Channel descriptions ([`super::ChannelInfo`]).
    pub const CHANNEL: &str = "/audit/channel";
    /// Attachment descriptions ([`super::AttachmentInfo`]).
    pub const ATTACHMENT: &str = "/audit/attachment";
    /// Signed checkpoints ([`super::Checkpoint`]).
    pub const CHECKPOINT: &str = "/audit/checkpoint";
    /// Records the writer had to refuse ([`super::Gap`]).
    pub const GAP: &str = "/audit/gap";
    /// Signed session end ([`super::SessionEnd`]).
    pub const END: &str = "/audit/end";
    /// One record per supervisor tick ([`super::TickRecord`]).
    pub const TICK: &str = "/supervisor/tick";
    /// One record per policy chunk ([`super::ChunkRecord`]).
    pub const CHUNK: &str = "/supervisor/chunk";
    /// Supervisor state transitions ([`super::StateTransition`]).
    pub const STATE: &str = "/supervisor/state";
    /// Operator actions ([`super::OperatorAction`]).
    pub const OPERATOR: &str = "/supervisor/operator";
    /// Faults ([`super::FaultRecord`]).
    pub const FAULT: &str = "/supervisor/fault";
    /// Robot state at the robot's rate ([`super::RobotStateRecord`]).
    pub const ROBOT_STATE: &str = "/robot/state";
    /// Text log lines ([`super::LogLine`], `foxglove.Log`).
    pub const LOG: &str = "/log";
    /// Live ultrasound frames ([`super::RawImage`], `mono8`).
    pub const ULTRASOUND: &str = "/camera/ultrasound";
    /// Side camera frames ([`super::RawImage`], `rgb8`).
    pub const SIDE_CAMERA: &str = "/camera/side";
    /// Wrist camera frames ([`super::RawImage`], `rgb8`).
    pub const WRIST_CAMERA: &str = "/camera/wrist";
}

/// JSON has no NaN or infinity: serde_json writes a non-finite `f64` as `null`. These read
/// `null` back as NaN, so that a record holding a non-finite value (a policy that returned NaN,
/// a failed sensor) still round-trips and verifies. Infinities come back as NaN.
pub mod lenient_f64 {
    use serde::{Deserialize, Deserializer};

    /// One `f64`, `null` as NaN.
    pub fn one<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }

    /// Six `f64`s, `null` as NaN.
    pub fn six<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 6], D::Error> {
        Ok(<[Option<f64>; 6]>::deserialize(d)?.map(|v| v.unwrap_or(f64::NAN)))
    }

    /// Optional six `f64`s, `null` entries as NaN.
    pub fn opt_six<'de, D: Deserializer<'de>>(d: D) -> Result<Option<[f64; 6]>, D::Error> {
        Ok(Option::<[Option<f64>; 6]>::deserialize(d)?.map(|a| a.map(|v| v.unwrap_or(f64::NAN))))
    }

    /// Rows of `f64`s, `null` entries as NaN.
    pub fn rows<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Vec<f64>>, D::Error> {
        Ok(Vec::<Vec<Option<f64>>>::deserialize(d)?
            .into_iter()
            .map(|r| r.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect())
            .collect())
    }
}

/// Schema name of each audit/supervisor payload, and the name Foxglove recognises for the
/// well-known types.
pub trait Payload: Serialize + for<'de> Deserialize<'de> + JsonSchema {
    /// Schema name written into the MCAP schema record.
    const SCHEMA_NAME: &'static str;
}

/// The link every record carries: its position in the chain and the SHA-256 (hex) of the
/// previous record's stored bytes (all zeros for record 0).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct ChainLink {
    /// Position in the chain, equal to the MCAP message sequence number.
    pub seq: u64,
    /// Lower-case hex SHA-256 of the previous record (see [`crate::chain::record_digest`]).
    pub prev: String,
}

/// A payload together with its chain link, as stored. Used for schemas and for reading.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
pub struct Envelope<T> {
    /// The chain link.
    pub audit: ChainLink,
    /// The payload's own fields.
    #[serde(flatten)]
    pub body: T,
}

/// Identity of the policy that drove the session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PolicyIdentity {
    /// Plugin name (`expert`, `usvla`, `openpi://host:port`, ...).
    pub name: String,
    /// Version string reported by the policy.
    pub version: String,
    /// SHA-256 of the weights, where the manifest gives one.
    pub weights_sha256: Option<String>,
}

/// Record 0: who, what and when. Never contains a patient's name: only a pseudonym.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SessionStart {
    /// Log format identifier, [`crate::FORMAT`].
    pub format: String,
    /// Session identifier.
    pub session_id: String,
    /// Pseudonym of the subject (never a name).
    pub subject_pseudonym: String,
    /// Software version of the supervisor.
    pub software_version: String,
    /// Build identifier (commit, profile).
    pub build: String,
    /// Host name of the machine that ran the session.
    pub host: String,
    /// Wall-clock start, RFC 3339 UTC.
    pub utc_start: String,
    /// Robot clock at the start, ns.
    pub robot_time_start_ns: u64,
    /// Hex ed25519 public key that signs this session's checkpoints.
    pub public_key: String,
    /// The policy, where known.
    pub policy: Option<PolicyIdentity>,
    /// SHA-256 of the limits in force (hex), where known.
    pub limits_sha256: Option<String>,
    /// Longest robot-time span between signed checkpoints, ns.
    pub checkpoint_interval_ns: u64,
}

impl Payload for SessionStart {
    const SCHEMA_NAME: &'static str = "usvla.audit.SessionStart";
}

/// Describes one channel, so that topics, encodings and schemas are covered by the chain.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct ChannelInfo {
    /// MCAP channel id.
    pub channel_id: u16,
    /// Topic.
    pub topic: String,
    /// Message encoding (`json`).
    pub message_encoding: String,
    /// Schema name.
    pub schema_name: String,
    /// Schema encoding (`jsonschema`).
    pub schema_encoding: String,
    /// Hex SHA-256 of the schema data.
    pub schema_sha256: String,
}

impl Payload for ChannelInfo {
    const SCHEMA_NAME: &'static str = "usvla.audit.ChannelInfo";
}

/// Describes one MCAP attachment, so that its content is covered by the chain.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct AttachmentInfo {
    /// Attachment name (`config.toml`, `limits.toml`, `ur7e.urdf`, ...).
    pub name: String,
    /// Media type.
    pub media_type: String,
    /// Length in bytes.
    pub size_bytes: u64,
    /// Hex SHA-256 of the content.
    pub sha256: String,
}

impl Payload for AttachmentInfo {
    const SCHEMA_NAME: &'static str = "usvla.audit.AttachmentInfo";
}

/// A signed checkpoint over the chain so far.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct Checkpoint {
    /// Checkpoint number, from 0.
    pub index: u64,
    /// Robot time of the checkpoint, ns.
    pub robot_time_ns: u64,
    /// Hex ed25519 signature of [`crate::chain::checkpoint_message`].
    pub signature: String,
}

impl Payload for Checkpoint {
    const SCHEMA_NAME: &'static str = "usvla.audit.Checkpoint";
}

/// Written when the queue refused records: they are not in the log, and this says how many.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct Gap {
    /// Robot time at which the gap was noticed, ns.
    pub robot_time_ns: u64,
    /// Records refused since the previous gap record.
    pub rejected: u64,
    /// Records refused since the session start.
    pub rejected_total: u64,
}

impl Payload for Gap {
    const SCHEMA_NAME: &'static str = "usvla.audit.Gap";
}

/// The signed last record of a session.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct SessionEnd {
    /// Robot time at the end, ns.
    pub robot_time_ns: u64,
    /// Why the session ended.
    pub reason: String,
    /// Checkpoints written before this record.
    pub checkpoints: u64,
    /// Records refused by a full queue during the session.
    pub rejected_total: u64,
    /// Hex ed25519 signature of [`crate::chain::end_message`].
    pub signature: String,
}

impl Payload for SessionEnd {
    const SCHEMA_NAME: &'static str = "usvla.audit.SessionEnd";
}

/// The independent verifier's verdict on the final command.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct VerifierVerdict {
    /// Whether every limit held.
    pub passed: bool,
    /// Limits that failed, by name.
    pub violations: Vec<String>,
}

/// What left the supervisor on this tick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TickOutcome {
    /// A verified command went to the driver.
    Command {
        /// TCP pose target: x, y, z (m), rotation vector (rad), base frame.
        #[serde(deserialize_with = "lenient_f64::six")]
        #[schemars(with = "[Option<f64>; 6]")]
        target_pose: [f64; 6],
    },
    /// A fallback went to the driver instead.
    Fallback {
        /// `hold` or `retract`.
        fallback: String,
        /// Why (infeasible, solver failure, timeout, verifier rejection, ...).
        reason: String,
        /// TCP pose target of the fallback, where it moves.
        #[serde(default, deserialize_with = "lenient_f64::opt_six")]
        #[schemars(with = "Option<[Option<f64>; 6]>")]
        target_pose: Option<[f64; 6]>,
    },
}

/// Measurements the summary reads, taken when the tick was decided.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct TickMeasurements {
    /// Contact force along the probe axis, N.
    #[serde(deserialize_with = "lenient_f64::one")]
    #[schemars(with = "Option<f64>")]
    pub force_n: f64,
    /// Distance from the probe face to the registered body surface, m (negative: indentation).
    pub surface_distance_m: Option<f64>,
    /// Tilt of the probe axis from its reference axis, rad.
    #[serde(deserialize_with = "lenient_f64::one")]
    #[schemars(with = "Option<f64>")]
    pub tilt_rad: f64,
}

/// Every decision of one 15 Hz tick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct TickRecord {
    /// Tick number (contiguous from the first tick of the session).
    pub tick: u64,
    /// Robot time of the tick, ns.
    pub robot_time_ns: u64,
    /// Supervisor state during the tick.
    pub supervisor_state: String,
    /// The safety filter's input (`safety_wire::FilterRequest` as JSON).
    pub request: serde_json::Value,
    /// The safety filter's decision as JSON (null if the filter did not run).
    pub decision: serde_json::Value,
    /// The independent verifier's verdict.
    pub verifier: VerifierVerdict,
    /// Constraints that changed the nominal step (empty: it passed unchanged).
    pub interventions: Vec<String>,
    /// Command sent or fallback.
    pub outcome: TickOutcome,
    /// The policy's target for this tick from the plan, before any recording perturbation
    /// and before the safety filter: `[x, y, z, rx, ry, rz]` (m, rad; scan ticks with a
    /// target only).
    #[serde(default, deserialize_with = "lenient_f64::opt_six")]
    #[schemars(with = "Option<[Option<f64>; 6]>")]
    pub plan_target: Option<[f64; 6]>,
    /// Measurements at decision time.
    pub measured: TickMeasurements,
}

impl Payload for TickRecord {
    const SCHEMA_NAME: &'static str = "usvla.supervisor.Tick";
}

/// One policy chunk and what the chunk QP made of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ChunkRecord {
    /// Chunk number within the session.
    pub chunk_index: u64,
    /// Tick of the observation the chunk came from.
    pub obs_tick: u64,
    /// Robot time at arrival, ns.
    pub robot_time_ns: u64,
    /// SHA-256 (hex) of each observation input, by name (`side_camera`, `state`, ...).
    pub observation_digests: BTreeMap<String, String>,
    /// The policy's raw actions, one row per step.
    #[serde(deserialize_with = "lenient_f64::rows")]
    #[schemars(with = "Vec<Vec<Option<f64>>>")]
    pub raw_actions: Vec<Vec<f64>>,
    /// The chunk QP's input as JSON.
    pub request: serde_json::Value,
    /// The chunk QP's decision as JSON (null if the chunk was rejected before the QP).
    pub decision: serde_json::Value,
    /// Whether the chunk was accepted for execution.
    pub accepted: bool,
    /// Why it was rejected, where it was.
    pub rejection: Option<String>,
}

impl Payload for ChunkRecord {
    const SCHEMA_NAME: &'static str = "usvla.supervisor.Chunk";
}

/// A supervisor state transition.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct StateTransition {
    /// Robot time, ns.
    pub robot_time_ns: u64,
    /// State left.
    pub from: String,
    /// State entered.
    pub to: String,
    /// Why.
    pub reason: String,
}

impl Payload for StateTransition {
    const SCHEMA_NAME: &'static str = "usvla.supervisor.StateTransition";
}

/// An operator action on the console.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct OperatorAction {
    /// Robot time, ns.
    pub robot_time_ns: u64,
    /// Operator role or pseudonym.
    pub operator: String,
    /// Action (`start`, `pause`, `stop`, `rearm`, ...).
    pub action: String,
    /// Free-form detail.
    pub detail: String,
}

impl Payload for OperatorAction {
    const SCHEMA_NAME: &'static str = "usvla.supervisor.OperatorAction";
}

/// A fault seen anywhere in the system.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct FaultRecord {
    /// Robot time, ns.
    pub robot_time_ns: u64,
    /// Component (`driver`, `policy`, `qp`, `audit`, ...).
    pub source: String,
    /// Short machine-readable code.
    pub code: String,
    /// Human-readable message.
    pub message: String,
}

impl Payload for FaultRecord {
    const SCHEMA_NAME: &'static str = "usvla.supervisor.Fault";
}

/// One robot state package (500 Hz).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RobotStateRecord {
    /// Robot time, ns.
    pub robot_time_ns: u64,
    /// Joint positions, rad.
    #[serde(deserialize_with = "lenient_f64::six")]
    #[schemars(with = "[Option<f64>; 6]")]
    pub q_rad: [f64; 6],
    /// Joint velocities, rad/s.
    #[serde(deserialize_with = "lenient_f64::six")]
    #[schemars(with = "[Option<f64>; 6]")]
    pub qd_rad_s: [f64; 6],
    /// TCP pose: x, y, z (m), rotation vector (rad), base frame.
    #[serde(deserialize_with = "lenient_f64::six")]
    #[schemars(with = "[Option<f64>; 6]")]
    pub tcp_pose: [f64; 6],
    /// TCP force (N) and torque (N·m), base frame.
    #[serde(deserialize_with = "lenient_f64::six")]
    #[schemars(with = "[Option<f64>; 6]")]
    pub tcp_wrench: [f64; 6],
    /// UR robot mode.
    pub robot_mode: i32,
    /// UR safety mode.
    pub safety_mode: i32,
}

impl Payload for RobotStateRecord {
    const SCHEMA_NAME: &'static str = "usvla.robot.State";
}

// ---- Foxglove well-known schemas, JSON encoding -------------------------------------------

/// `foxglove` timestamp: seconds and nanoseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct Time {
    /// Seconds.
    pub sec: u32,
    /// Nanoseconds.
    pub nsec: u32,
}

impl Time {
    /// From nanoseconds (saturating at `u32::MAX` seconds).
    pub fn from_ns(ns: u64) -> Self {
        Time {
            sec: u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX),
            nsec: (ns % 1_000_000_000) as u32,
        }
    }

    /// To nanoseconds.
    pub fn to_ns(self) -> u64 {
        u64::from(self.sec) * 1_000_000_000 + u64::from(self.nsec)
    }
}

/// `foxglove.Vector3`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Vector3 {
    /// x.
    #[serde(deserialize_with = "lenient_f64::one")]
    #[schemars(with = "Option<f64>")]
    pub x: f64,
    /// y.
    #[serde(deserialize_with = "lenient_f64::one")]
    #[schemars(with = "Option<f64>")]
    pub y: f64,
    /// z.
    #[serde(deserialize_with = "lenient_f64::one")]
    #[schemars(with = "Option<f64>")]
    pub z: f64,
}

/// `foxglove.Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Quaternion {
    /// x.
    #[serde(deserialize_with = "lenient_f64::one")]
    #[schemars(with = "Option<f64>")]
    pub x: f64,
    /// y.
    #[serde(deserialize_with = "lenient_f64::one")]
    #[schemars(with = "Option<f64>")]
    pub y: f64,
    /// z.
    #[serde(deserialize_with = "lenient_f64::one")]
    #[schemars(with = "Option<f64>")]
    pub z: f64,
    /// w.
    #[serde(deserialize_with = "lenient_f64::one")]
    #[schemars(with = "Option<f64>")]
    pub w: f64,
}

/// `foxglove.Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Pose {
    /// Position, m.
    pub position: Vector3,
    /// Orientation.
    pub orientation: Quaternion,
}

/// `foxglove.PoseInFrame`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PoseInFrame {
    /// Robot time.
    pub timestamp: Time,
    /// Frame of the pose (`base`, `patient`).
    pub frame_id: String,
    /// The pose.
    pub pose: Pose,
}

impl Payload for PoseInFrame {
    const SCHEMA_NAME: &'static str = "foxglove.PoseInFrame";
}

/// `foxglove.FrameTransform`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FrameTransform {
    /// Robot time.
    pub timestamp: Time,
    /// Parent frame.
    pub parent_frame_id: String,
    /// Child frame.
    pub child_frame_id: String,
    /// Translation of the child in the parent, m.
    pub translation: Vector3,
    /// Rotation of the child in the parent.
    pub rotation: Quaternion,
}

impl Payload for FrameTransform {
    const SCHEMA_NAME: &'static str = "foxglove.FrameTransform";
}

/// Serde helpers: bytes as standard base64 (Foxglove's JSON form of `bytes`).
mod b64 {
    use super::*;

    pub fn serialize<S: Serializer>(bytes: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&base64::engine::general_purpose::STANDARD.encode(bytes))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        let text: std::borrow::Cow<'de, str> = Deserialize::deserialize(d)?;
        base64::engine::general_purpose::STANDARD
            .decode(text.as_bytes())
            .map_err(serde::de::Error::custom)
    }
}

/// `foxglove.RawImage`: an uncompressed image (ultrasound, side and wrist cameras).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct RawImage {
    /// Robot time of acquisition.
    pub timestamp: Time,
    /// Camera frame.
    pub frame_id: String,
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Pixel encoding (`mono8`, `rgb8`, ...).
    pub encoding: String,
    /// Bytes per row.
    pub step: u32,
    /// Pixel data, base64 in JSON.
    #[serde(with = "b64")]
    #[schemars(with = "String", extend("contentEncoding" = "base64"))]
    pub data: Vec<u8>,
}

impl Payload for RawImage {
    const SCHEMA_NAME: &'static str = "foxglove.RawImage";
}

/// `foxglove.CompressedImage` (PNG or JPEG bytes).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct CompressedImage {
    /// Robot time of acquisition.
    pub timestamp: Time,
    /// Camera frame.
    pub frame_id: String,
    /// Image bytes, base64 in JSON.
    #[serde(with = "b64")]
    #[schemars(with = "String", extend("contentEncoding" = "base64"))]
    pub data: Vec<u8>,
    /// `png`, `jpeg` or `webp`.
    pub format: String,
}

impl Payload for CompressedImage {
    const SCHEMA_NAME: &'static str = "foxglove.CompressedImage";
}

/// `foxglove.Log` severity levels.
pub mod log_level {
    /// Unknown.
    pub const UNKNOWN: u8 = 0;
    /// Debug.
    pub const DEBUG: u8 = 1;
    /// Info.
    pub const INFO: u8 = 2;
    /// Warning.
    pub const WARNING: u8 = 3;
    /// Error.
    pub const ERROR: u8 = 4;
    /// Fatal.
    pub const FATAL: u8 = 5;
}

/// `foxglove.Log`: one text log line.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct LogLine {
    /// Robot time.
    pub timestamp: Time,
    /// Level, see [`log_level`].
    pub level: u8,
    /// The message.
    pub message: String,
    /// Logger name.
    pub name: String,
    /// Source file.
    pub file: String,
    /// Source line.
    pub line: u32,
}

impl Payload for LogLine {
    const SCHEMA_NAME: &'static str = "foxglove.Log";
}

impl LogLine {
    /// One line a policy plugin printed, as a `foxglove.Log` line: logger name
    /// `policy/<plugin>`, file `<stdout>` or `<stderr>`, line number the plugin's output
    /// sequence number (saturating at `u32::MAX`; the message keeps the exact number when it
    /// does); stderr lines are warnings. `stream` is `stdout` or `stderr`.
    pub fn plugin_output(
        robot_time_ns: u64,
        plugin: &str,
        stream: &str,
        seq: u64,
        text: &str,
    ) -> LogLine {
        let line = u32::try_from(seq).unwrap_or(u32::MAX);
        LogLine {
            timestamp: Time::from_ns(robot_time_ns),
            level: if stream == "stderr" {
                log_level::WARNING
            } else {
                log_level::INFO
            },
            message: if u64::from(line) == seq {
                text.to_string()
            } else {
                format!("[{seq}] {text}")
            },
            name: format!("policy/{plugin}"),
            file: format!("<{stream}>"),
            line,
        }
    }

    /// The error line that says `count` lines of a plugin's output were lost (its capture
    /// buffer was full) right before line `before_seq`, so a gap is never silent.
    pub fn plugin_output_dropped(
        robot_time_ns: u64,
        plugin: &str,
        count: u64,
        before_seq: u64,
    ) -> LogLine {
        LogLine {
            timestamp: Time::from_ns(robot_time_ns),
            level: log_level::ERROR,
            message: format!(
                "{count} lines of plugin output lost (capture buffer full): lines {} to {}",
                before_seq.saturating_sub(count),
                before_seq.saturating_sub(1)
            ),
            name: format!("policy/{plugin}"),
            file: "<capture>".to_string(),
            line: u32::try_from(before_seq).unwrap_or(u32::MAX),
        }
    }
}

/// JSON schema of the stored form of payload `T`.
pub fn schema_json<T: Payload>() -> Vec<u8> {
    let schema = schemars::schema_for!(Envelope<T>);
    // A derived schema is plain JSON; serialising it cannot fail.
    serde_json::to_vec(&schema).unwrap_or_default()
}
