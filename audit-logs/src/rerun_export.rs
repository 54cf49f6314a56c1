//! A session as a Rerun recording (cargo feature `rerun`): written to an `.rrd` file from a
//! session log ([`export_rrd`]), or streamed live to a Rerun viewer from the control loop
//! ([`RerunSink::connect`] and [`RerunSink::log_entry`] with the same [`Entry`] values that go
//! to the [`crate::SessionWriter`]).
//!
//! What is shown, driven by record type (not by topic), so any session works:
//! - 3D (`world/...`, base frame, z up): the TCP pose and a probe body at it, the measured TCP
//!   path and the commanded path (trails in segments of [`TRAIL_SEGMENT_NS`]), the measured force
//!   as an arrow at the TCP, each chunk's nominal and filtered trajectories, the registered body
//!   surface from the filter's input, logged poses and transforms with axes;
//! - images (`camera/...` from their topics), raw (`mono8`, `mono16`, `rgb8`, `rgba8`, `bgr8`,
//!   `bgra8`) and compressed (`png`, `jpeg`, `webp`);
//! - time series: force and torque, joint positions, the tick's force, tilt and surface
//!   distance, the number of interventions, every constraint margin of the tick QP, the verifier
//!   and the chunk QP (`margins/...`);
//! - state lanes: supervisor state, tick outcome, interventions, chunk verdicts;
//! - text logs (`log/...`): log lines, faults, operator actions, state transitions, audit records;
//!   text attachments and the session identity as documents.
//!
//! Timelines: `robot_time` (robot clock, ns) on every record, `tick` on tick and chunk records.
//! This module only reads records; it never changes a session file.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rerun::{RecordingStream, RecordingStreamBuilder, TimeCell};
use serde::{Deserialize, Serialize};

use crate::AuditError;
use crate::decode::{self, StoredRecord};
use crate::reader::{self, ReadEnd};
use crate::records::*;
use crate::writer::Entry;

/// The Rerun SDK this crate was built with, for callers that build their own stream.
pub use ::rerun as sdk;

/// Application id of every recording this module makes.
pub const APPLICATION_ID: &str = "usvla";
/// Robot-time length of one trail segment entity (`world/tcp_path/NNNNN`), ns.
pub const TRAIL_SEGMENT_NS: u64 = 5_000_000_000;
/// Trail points closer than this to the previous one are skipped, m.
pub const TRAIL_MIN_STEP_M: f64 = 0.0005;
/// A trail segment is re-logged at most this often in robot time while it grows, ns.
pub const TRAIL_RELOG_NS: u64 = 100_000_000;
/// Force arrow length per newton, m/N.
pub const FORCE_ARROW_M_PER_N: f64 = 0.005;
/// Largest body surface shown (vertices); larger ones are noted in the text log instead.
pub const MAX_SURFACE_VERTICES: usize = 2_000_000;
/// Largest attachment shown as a text document, bytes.
pub const MAX_TEXT_ATTACHMENT_BYTES: usize = 1 << 20;

const TRAIL_MAX_POINTS: usize = 4096;
const PROBE_LENGTH_M: f32 = 0.12;
const PROBE_RADIUS_M: f32 = 0.02;

fn rerun_err(e: impl std::fmt::Display) -> AuditError {
    AuditError::Rerun(e.to_string())
}

/// Quaternion `[x, y, z, w]` of a rotation vector (axis times angle, rad).
pub fn quaternion_of_rotation_vector(r: [f64; 3]) -> [f64; 4] {
    let angle = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    if angle < 1e-12 {
        return [0.0, 0.0, 0.0, 1.0];
    }
    let s = (angle / 2.0).sin() / angle;
    [r[0] * s, r[1] * s, r[2] * s, (angle / 2.0).cos()]
}

fn finite3(p: [f64; 3]) -> Option<[f32; 3]> {
    p.iter()
        .all(|v| v.is_finite())
        .then(|| [p[0] as f32, p[1] as f32, p[2] as f32])
}

fn quat_f32(q: [f64; 4]) -> Option<rerun::Quaternion> {
    q.iter()
        .all(|v| v.is_finite())
        .then(|| rerun::Quaternion::from_xyzw([q[0] as f32, q[1] as f32, q[2] as f32, q[3] as f32]))
}

/// Entity path of a topic under `prefix` (not repeated when the topic starts with it): slashes
/// at either end dropped, empty parts skipped.
fn entity_of_topic(prefix: &str, topic: &str) -> String {
    let parts: Vec<String> = topic
        .split('/')
        .filter(|p| !p.is_empty())
        .map(part)
        .collect();
    if parts.is_empty() {
        prefix.to_string()
    } else if prefix.is_empty() || prefix.split('/').next() == parts.first().map(String::as_str) {
        parts.join("/")
    } else {
        format!("{prefix}/{}", parts.join("/"))
    }
}

/// A name as one entity path part (the characters Rerun treats specially replaced).
fn part(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_alphanumeric() || c == '_' || c == '-' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() { "_".into() } else { s }
}

// ---- Lenient views of the filter's JSON (any extra or missing field is tolerated) ----------

#[derive(Deserialize)]
struct PoseJ {
    position_m: [Option<f64>; 3],
}

impl PoseJ {
    fn position(&self) -> Option<[f32; 3]> {
        finite3(self.position_m.map(|v| v.unwrap_or(f64::NAN)))
    }
}

#[derive(Deserialize)]
struct ConstraintJ {
    kind: String,
    margin: Option<f64>,
}

#[derive(Deserialize)]
struct LimitMarginJ {
    limit: String,
    margin: Option<f64>,
}

#[derive(Deserialize, Default)]
struct VerificationJ {
    #[serde(default)]
    margins: Vec<LimitMarginJ>,
}

#[derive(Deserialize)]
struct TickDecisionJ {
    #[serde(default)]
    constraints: Vec<ConstraintJ>,
    #[serde(default)]
    verification: Option<VerificationJ>,
}

#[derive(Deserialize)]
struct StepMarginsJ {
    #[serde(default)]
    constraints: Vec<ConstraintJ>,
}

#[derive(Deserialize)]
struct ChunkDecisionJ {
    #[serde(default)]
    filtered: Option<Vec<PoseJ>>,
    #[serde(default)]
    margins: Vec<StepMarginsJ>,
}

#[derive(Deserialize)]
#[serde(rename_all = "snake_case")]
enum NominalJ {
    Step(serde::de::IgnoredAny),
    Chunk(Vec<PoseJ>),
}

/// A decision as logged, bare or wrapped in `{"tick": ...}` / `{"chunk": ...}`.
fn unwrap_decision<'a>(v: &'a serde_json::Value, tag: &str) -> &'a serde_json::Value {
    match v {
        serde_json::Value::Object(m) if m.len() == 1 && m.contains_key(tag) => &m[tag],
        other => other,
    }
}

/// Rows logged per entity path.
type Rows = BTreeMap<String, u64>;

// ---- Trails -------------------------------------------------------------------------------

/// A path drawn as a series of line-strip entities, one per [`TRAIL_SEGMENT_NS`] of robot time
/// (each keeps its last value, so the whole path so far stays visible at any time).
struct Trail {
    entity: &'static str,
    color: rerun::Color,
    segment: u64,
    bucket: Option<u64>,
    points: Vec<[f32; 3]>,
    last_logged_ns: Option<u64>,
    dirty: bool,
}

impl Trail {
    fn new(entity: &'static str, color: rerun::Color) -> Self {
        Trail {
            entity,
            color,
            segment: 0,
            bucket: None,
            points: Vec::new(),
            last_logged_ns: None,
            dirty: false,
        }
    }

    fn log_segment(&mut self, rec: &RecordingStream, rows: &mut Rows) -> Result<(), AuditError> {
        if self.points.len() >= 2 {
            let entity = format!("{}/{:05}", self.entity, self.segment);
            rec.log(
                entity.as_str(),
                &rerun::LineStrips3D::new([self.points.clone()])
                    .with_colors([self.color])
                    .with_radii([0.0008f32]),
            )
            .map_err(rerun_err)?;
            *rows.entry(entity).or_default() += 1;
        }
        self.dirty = false;
        Ok(())
    }

    fn push(
        &mut self,
        rec: &RecordingStream,
        rows: &mut Rows,
        t_ns: u64,
        p: [f32; 3],
    ) -> Result<(), AuditError> {
        if let Some(last) = self.points.last() {
            let d2: f64 = (0..3).map(|i| f64::from(p[i] - last[i]).powi(2)).sum();
            if d2 < TRAIL_MIN_STEP_M * TRAIL_MIN_STEP_M {
                return Ok(());
            }
        }
        let bucket = t_ns / TRAIL_SEGMENT_NS;
        if self.bucket != Some(bucket) || self.points.len() >= TRAIL_MAX_POINTS {
            if self.dirty {
                self.log_segment(rec, rows)?;
            }
            if self.bucket.is_some() {
                self.segment += 1;
            }
            self.bucket = Some(bucket);
            // Each segment starts where the previous one ended, so the path has no gaps.
            let carry = self.points.last().copied();
            self.points.clear();
            self.points.extend(carry);
        }
        self.points.push(p);
        self.dirty = true;
        if self
            .last_logged_ns
            .is_none_or(|l| t_ns.saturating_sub(l) >= TRAIL_RELOG_NS)
        {
            self.log_segment(rec, rows)?;
            self.last_logged_ns = Some(t_ns);
        }
        Ok(())
    }

    fn flush(&mut self, rec: &RecordingStream, rows: &mut Rows) -> Result<(), AuditError> {
        if self.dirty {
            self.log_segment(rec, rows)?;
        }
        Ok(())
    }
}

// ---- The sink -----------------------------------------------------------------------------

/// Writes session records into a Rerun recording stream (a file, a live viewer, memory).
///
/// Each `log_*` call sets the recording's time on the calling thread (`robot_time`, and `tick`
/// where the record has one) and logs a few rows; it serialises into Arrow on the calling
/// thread (microseconds for small records; an image is copied once) and never waits on the
/// network or the disk: the stream's own threads do that. Errors are per record and never
/// affect the audit log.
pub struct RerunSink {
    rec: RecordingStream,
    tcp_trail: Trail,
    command_trail: Trail,
    surface: Option<serde_json::Value>,
    supervisor_state: Option<String>,
    robot_modes: Option<(i32, i32)>,
    rows: Rows,
    static_logged: bool,
}

impl RerunSink {
    /// Wraps a recording stream the caller built (any sink: file, gRPC, memory).
    pub fn new(rec: RecordingStream) -> Self {
        rec.set_log_time_enabled(false);
        rec.set_log_tick_enabled(false);
        RerunSink {
            rec,
            tcp_trail: Trail::new("world/tcp_path", rerun::Color::from_rgb(80, 160, 255)),
            command_trail: Trail::new("world/command_path", rerun::Color::from_rgb(255, 255, 255)),
            surface: None,
            supervisor_state: None,
            robot_modes: None,
            rows: BTreeMap::new(),
            static_logged: false,
        }
    }

    /// A sink writing an `.rrd` file at `path` (created or truncated).
    pub fn save(path: &Path) -> Result<Self, AuditError> {
        let rec = RecordingStreamBuilder::new(APPLICATION_ID)
            .save(path)
            .map_err(|e| AuditError::Rerun(format!("{}: {e}", path.display())))?;
        Ok(Self::new(rec))
    }

    /// A sink streaming live to a Rerun viewer or server. `address` is `HOST:PORT` (the viewer's
    /// gRPC port, 9876 by default) or a full `rerun+http://HOST:PORT/proxy` URL. Connecting
    /// happens in the background: a viewer that is not there yet gets the data when it comes.
    pub fn connect(address: &str) -> Result<Self, AuditError> {
        let url = if address.contains("://") {
            address.to_string()
        } else {
            format!("rerun+http://{address}/proxy")
        };
        let rec = RecordingStreamBuilder::new(APPLICATION_ID)
            .connect_grpc_opts(url.clone())
            .map_err(|e| AuditError::Rerun(format!("{url}: {e}")))?;
        Ok(Self::new(rec))
    }

    /// The underlying stream (to log more, or flush).
    pub fn stream(&self) -> &RecordingStream {
        &self.rec
    }

    /// Rows logged so far per entity path (what this sink sent).
    pub fn rows_per_entity(&self) -> &BTreeMap<String, u64> {
        &self.rows
    }

    fn log(
        &mut self,
        entity: impl Into<String>,
        what: &impl rerun::AsComponents,
    ) -> Result<(), AuditError> {
        let entity = entity.into();
        self.rec.log(entity.as_str(), what).map_err(rerun_err)?;
        *self.rows.entry(entity).or_default() += 1;
        Ok(())
    }

    fn log_static(
        &mut self,
        entity: impl Into<String>,
        what: &impl rerun::AsComponents,
    ) -> Result<(), AuditError> {
        let entity = entity.into();
        self.rec
            .log_static(entity.as_str(), what)
            .map_err(rerun_err)?;
        *self.rows.entry(entity).or_default() += 1;
        Ok(())
    }

    fn at(&mut self, robot_time_ns: u64, tick: Option<u64>) -> Result<(), AuditError> {
        if !self.static_logged {
            self.static_logged = true;
            self.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())?;
            // The probe body behind its face (the TCP, z along the beam).
            self.log_static(
                "world/tcp/probe",
                &rerun::Cylinders3D::from_lengths_and_radii([PROBE_LENGTH_M], [PROBE_RADIUS_M])
                    .with_centers([[0.0, 0.0, -PROBE_LENGTH_M / 2.0]])
                    .with_colors([rerun::Color::from_rgb(200, 200, 210)]),
            )?;
            self.log_static("world/tcp/axes", &rerun::TransformAxes3D::new(0.05f32))?;
            for (entity, names) in [
                ("robot/force_n", vec!["fx", "fy", "fz"]),
                ("robot/torque_n_m", vec!["tx", "ty", "tz"]),
                ("robot/q_rad", vec!["q1", "q2", "q3", "q4", "q5", "q6"]),
            ] {
                self.log_static(entity, &rerun::SeriesLines::new().with_names(names))?;
            }
        }
        self.rec.reset_time();
        let ns = i64::try_from(robot_time_ns).unwrap_or(i64::MAX);
        self.rec
            .set_time("robot_time", TimeCell::from_duration_nanos(ns));
        if let Some(tick) = tick {
            self.rec
                .set_time_sequence("tick", i64::try_from(tick).unwrap_or(i64::MAX));
        }
        Ok(())
    }

    fn scalar(&mut self, entity: impl Into<String>, value: f64) -> Result<(), AuditError> {
        if value.is_finite() {
            self.log(entity, &rerun::Scalars::single(value))?;
        }
        Ok(())
    }

    fn text(&mut self, entity: &str, level: &str, text: String) -> Result<(), AuditError> {
        self.log(entity, &rerun::TextLog::new(text).with_level(level))
    }

    /// Logs any entry the supervisor gives the session writer.
    pub fn log_entry(&mut self, entry: &Entry) -> Result<(), AuditError> {
        match entry {
            Entry::Tick(r) => self.log_tick(r),
            Entry::Chunk(r) => self.log_chunk(r),
            Entry::State(r) => self.log_state_transition(r),
            Entry::Operator(r) => self.log_operator(r),
            Entry::Fault(r) => self.log_fault(r),
            Entry::Robot(r) => self.log_robot_state(r),
            Entry::Image { topic, image } => self.log_raw_image(topic, image),
            Entry::CompressedImage { topic, image } => self.log_compressed_image(topic, image),
            Entry::Pose { topic, pose } => self.log_pose(topic, pose),
            Entry::Transform { topic, transform } => self.log_transform(topic, transform),
            Entry::Log(l) => self.log_line(l),
        }
    }

    /// A tick: supervisor state, outcome and interventions as state lanes; measured force,
    /// tilt and surface distance, and every QP and verifier margin as time series; the commanded
    /// target on the commanded path; the body surface whenever the filter's input changes it.
    pub fn log_tick(&mut self, r: &TickRecord) -> Result<(), AuditError> {
        self.at(r.robot_time_ns, Some(r.tick))?;
        if self.supervisor_state.as_deref() != Some(r.supervisor_state.as_str()) {
            self.supervisor_state = Some(r.supervisor_state.clone());
            self.log(
                "supervisor/state",
                &rerun::StateChange::single(r.supervisor_state.as_str()),
            )?;
        }
        let outcome = match &r.outcome {
            TickOutcome::Command { .. } => "command".to_string(),
            TickOutcome::Fallback {
                fallback, reason, ..
            } => format!("{fallback}: {reason}"),
        };
        self.log("supervisor/outcome", &rerun::StateChange::single(outcome))?;
        self.log(
            "supervisor/interventions",
            &rerun::StateChange::single(r.interventions.join(", ")),
        )?;
        if !r.verifier.passed {
            self.text(
                "log/verifier",
                rerun::TextLogLevel::WARN,
                format!(
                    "tick {}: verifier rejected ({})",
                    r.tick,
                    r.verifier.violations.join(", ")
                ),
            )?;
        }
        self.scalar("tick/force_n", r.measured.force_n)?;
        self.scalar("tick/tilt_deg", r.measured.tilt_rad.to_degrees())?;
        if let Some(d) = r.measured.surface_distance_m {
            self.scalar("tick/surface_distance_m", d)?;
        }
        self.scalar("tick/interventions", r.interventions.len() as f64)?;
        let target = match &r.outcome {
            TickOutcome::Command { target_pose } => Some(*target_pose),
            TickOutcome::Fallback { target_pose, .. } => *target_pose,
        };
        if let Some(p) = target.and_then(|t| finite3([t[0], t[1], t[2]])) {
            self.log(
                "world/command",
                &rerun::Points3D::new([p])
                    .with_radii([0.003f32])
                    .with_colors([rerun::Color::from_rgb(255, 255, 255)]),
            )?;
            self.command_trail
                .push(&self.rec, &mut self.rows, r.robot_time_ns, p)?;
        }
        let decision = unwrap_decision(&r.decision, "tick");
        if let Ok(d) = TickDecisionJ::deserialize(decision) {
            for c in &d.constraints {
                self.scalar(
                    format!("margins/qp/{}", part(&c.kind)),
                    c.margin.unwrap_or(f64::NAN),
                )?;
            }
            for m in d.verification.unwrap_or_default().margins {
                self.scalar(
                    format!("margins/verifier/{}", part(&m.limit)),
                    m.margin.unwrap_or(f64::NAN),
                )?;
            }
        }
        if let Some(surface) = r.request.get("state").and_then(|s| s.get("surface"))
            && !surface.is_null()
            && self.surface.as_ref() != Some(surface)
        {
            self.surface = Some(surface.clone());
            self.log_surface(surface)?;
        }
        Ok(())
    }

    fn log_surface(&mut self, surface: &serde_json::Value) -> Result<(), AuditError> {
        let spec: safety_qp::SurfaceSpec = match serde_json::from_value(surface.clone()) {
            Ok(s) => s,
            Err(e) => {
                return self.text(
                    "log/export",
                    rerun::TextLogLevel::WARN,
                    format!("body surface not shown: {e}"),
                );
            }
        };
        let (vertices, triangles): (Vec<[f32; 3]>, Vec<[u32; 3]>) = match spec {
            safety_qp::SurfaceSpec::HeightMap {
                origin_m,
                spacing_m,
                nx,
                ny,
                heights_m,
            } => {
                if nx < 2
                    || ny < 2
                    || nx.checked_mul(ny) != Some(heights_m.len())
                    || heights_m.len() > MAX_SURFACE_VERTICES
                {
                    return self.text(
                        "log/export",
                        rerun::TextLogLevel::WARN,
                        format!(
                            "body surface not shown: height map {nx}x{ny} with {} heights",
                            heights_m.len()
                        ),
                    );
                }
                let mut v = Vec::with_capacity(nx * ny);
                for j in 0..ny {
                    for i in 0..nx {
                        v.push([
                            (origin_m[0] + i as f64 * spacing_m) as f32,
                            (origin_m[1] + j as f64 * spacing_m) as f32,
                            heights_m[j * nx + i] as f32,
                        ]);
                    }
                }
                let mut t = Vec::with_capacity(2 * (nx - 1) * (ny - 1));
                let id = |i: usize, j: usize| (j * nx + i) as u32;
                for j in 0..ny - 1 {
                    for i in 0..nx - 1 {
                        t.push([id(i, j), id(i + 1, j), id(i + 1, j + 1)]);
                        t.push([id(i, j), id(i + 1, j + 1), id(i, j + 1)]);
                    }
                }
                (v, t)
            }
            safety_qp::SurfaceSpec::Mesh {
                vertices_m,
                triangles,
            } => {
                let n = vertices_m.len();
                if n > MAX_SURFACE_VERTICES || triangles.iter().flatten().any(|&i| i as usize >= n)
                {
                    return self.text(
                        "log/export",
                        rerun::TextLogLevel::WARN,
                        format!(
                            "body surface not shown: mesh of {n} vertices and {} triangles",
                            triangles.len()
                        ),
                    );
                }
                (
                    vertices_m
                        .iter()
                        .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
                        .collect(),
                    triangles,
                )
            }
        };
        self.log(
            "world/body_surface",
            &rerun::Mesh3D::new(vertices)
                .with_triangle_indices(triangles)
                .with_albedo_factor(rerun::Rgba32::from_unmultiplied_rgba(230, 180, 160, 160)),
        )
    }

    /// A chunk: its nominal trajectory (the chunk QP's input poses, else the first three raw
    /// action columns) and its filtered trajectory, the verdict as a state lane, and the
    /// smallest margin over the chunk of each constraint as a time series.
    pub fn log_chunk(&mut self, r: &ChunkRecord) -> Result<(), AuditError> {
        self.at(r.robot_time_ns, Some(r.obs_tick))?;
        let nominal: Vec<[f32; 3]> = match r.request.get("nominal").map(NominalJ::deserialize) {
            Some(Ok(NominalJ::Chunk(poses))) => poses.iter().filter_map(PoseJ::position).collect(),
            _ => r
                .raw_actions
                .iter()
                .filter(|row| row.len() >= 3)
                .filter_map(|row| finite3([row[0], row[1], row[2]]))
                .collect(),
        };
        let (nominal_color, verdict) = if r.accepted {
            (rerun::Color::from_rgb(255, 160, 40), "accepted".to_string())
        } else {
            (
                rerun::Color::from_rgb(230, 40, 40),
                format!(
                    "rejected: {}",
                    r.rejection.as_deref().unwrap_or("no reason given")
                ),
            )
        };
        self.log(
            "supervisor/chunk",
            &rerun::StateChange::single(verdict.as_str()),
        )?;
        if !r.accepted {
            self.text(
                "log/chunks",
                rerun::TextLogLevel::WARN,
                format!(
                    "chunk {} (obs tick {}) {verdict}",
                    r.chunk_index, r.obs_tick
                ),
            )?;
        }
        self.log(
            "world/chunk/nominal",
            &rerun::LineStrips3D::new([nominal.clone()])
                .with_colors([nominal_color])
                .with_radii([0.0012f32]),
        )?;
        self.log(
            "world/chunk/nominal_points",
            &rerun::Points3D::new(nominal)
                .with_colors([nominal_color])
                .with_radii([0.0018f32]),
        )?;
        let decision = unwrap_decision(&r.decision, "chunk");
        let parsed = ChunkDecisionJ::deserialize(decision).ok();
        let filtered: Vec<[f32; 3]> = parsed
            .as_ref()
            .and_then(|d| d.filtered.as_ref())
            .map(|poses| poses.iter().filter_map(PoseJ::position).collect())
            .unwrap_or_default();
        // An empty strip clears the previous chunk's filtered trajectory.
        self.log(
            "world/chunk/filtered",
            &rerun::LineStrips3D::new([filtered])
                .with_colors([rerun::Color::from_rgb(60, 220, 90)])
                .with_radii([0.0012f32]),
        )?;
        if let Some(d) = parsed {
            let mut least: BTreeMap<String, f64> = BTreeMap::new();
            for step in &d.margins {
                for c in &step.constraints {
                    let m = c.margin.unwrap_or(f64::NAN);
                    let e = least.entry(c.kind.clone()).or_insert(f64::INFINITY);
                    if m < *e || m.is_nan() {
                        *e = m;
                    }
                }
            }
            for (kind, m) in least {
                self.scalar(format!("margins/chunk/{}", part(&kind)), m)?;
            }
        }
        Ok(())
    }

    /// A state transition: the state lane and a log line with the reason.
    pub fn log_state_transition(&mut self, r: &StateTransition) -> Result<(), AuditError> {
        self.at(r.robot_time_ns, None)?;
        self.supervisor_state = Some(r.to.clone());
        self.log(
            "supervisor/state",
            &rerun::StateChange::single(r.to.as_str()),
        )?;
        self.text(
            "log/supervisor",
            rerun::TextLogLevel::INFO,
            format!("{} -> {}: {}", r.from, r.to, r.reason),
        )
    }

    /// An operator action, as a log line.
    pub fn log_operator(&mut self, r: &OperatorAction) -> Result<(), AuditError> {
        self.at(r.robot_time_ns, None)?;
        let detail = if r.detail.is_empty() {
            String::new()
        } else {
            format!(": {}", r.detail)
        };
        self.text(
            "log/operator",
            rerun::TextLogLevel::INFO,
            format!("{} {}{detail}", r.operator, r.action),
        )
    }

    /// A fault, as an error log line.
    pub fn log_fault(&mut self, r: &FaultRecord) -> Result<(), AuditError> {
        self.at(r.robot_time_ns, None)?;
        self.text(
            "log/faults",
            rerun::TextLogLevel::ERROR,
            format!("{} {}: {}", r.source, r.code, r.message),
        )
    }

    /// A robot state: the TCP transform (the probe moves with it), the measured path, the force
    /// arrow, force, torque and joint positions as time series, robot and safety mode lanes.
    pub fn log_robot_state(&mut self, r: &RobotStateRecord) -> Result<(), AuditError> {
        self.at(r.robot_time_ns, None)?;
        let p = r.tcp_pose;
        if let (Some(pos), Some(q)) = (
            finite3([p[0], p[1], p[2]]),
            quat_f32(quaternion_of_rotation_vector([p[3], p[4], p[5]])),
        ) {
            self.log(
                "world/tcp",
                &rerun::Transform3D::from_translation_rotation(pos, q),
            )?;
            self.tcp_trail
                .push(&self.rec, &mut self.rows, r.robot_time_ns, pos)?;
            let w = r.tcp_wrench;
            if let Some(f) = finite3([w[0], w[1], w[2]]) {
                let k = FORCE_ARROW_M_PER_N as f32;
                self.log(
                    "world/tcp_force",
                    &rerun::Arrows3D::from_vectors([[f[0] * k, f[1] * k, f[2] * k]])
                        .with_origins([pos])
                        .with_colors([rerun::Color::from_rgb(255, 60, 200)]),
                )?;
            }
        }
        let w = r.tcp_wrench;
        if w.iter().all(|v| v.is_finite()) {
            self.log("robot/force_n", &rerun::Scalars::new([w[0], w[1], w[2]]))?;
            self.log("robot/torque_n_m", &rerun::Scalars::new([w[3], w[4], w[5]]))?;
        }
        if r.q_rad.iter().all(|v| v.is_finite()) {
            self.log("robot/q_rad", &rerun::Scalars::new(r.q_rad))?;
        }
        if self.robot_modes != Some((r.robot_mode, r.safety_mode)) {
            self.robot_modes = Some((r.robot_mode, r.safety_mode));
            self.log(
                "robot/modes",
                &rerun::StateChange::new().with_state([
                    format!("robot mode {}", r.robot_mode),
                    format!("safety mode {}", r.safety_mode),
                ]),
            )?;
        }
        Ok(())
    }

    /// An uncompressed image at `camera/<topic>`. Unsupported encodings get a log line.
    pub fn log_raw_image(&mut self, topic: &str, image: &RawImage) -> Result<(), AuditError> {
        use rerun::{ChannelDatatype as D, ColorModel as M};
        self.at(image.timestamp.to_ns(), None)?;
        let entity = entity_of_topic("camera", topic);
        let (model, datatype, channels, bytes_per_channel, swap) = match image.encoding.as_str() {
            "mono8" | "8UC1" => (M::L, D::U8, 1, 1, false),
            "mono16" | "16UC1" => (M::L, D::U16, 1, 2, false),
            "rgb8" | "8UC3" => (M::RGB, D::U8, 3, 1, false),
            "bgr8" => (M::RGB, D::U8, 3, 1, true),
            "rgba8" | "8UC4" => (M::RGBA, D::U8, 4, 1, false),
            "bgra8" => (M::RGBA, D::U8, 4, 1, true),
            other => {
                return self.text(
                    "log/export",
                    rerun::TextLogLevel::WARN,
                    format!("{topic}: image encoding {other:?} not shown"),
                );
            }
        };
        let row = image.width as usize * channels * bytes_per_channel;
        let step = image.step as usize;
        let h = image.height as usize;
        if row == 0 || h == 0 || step < row || image.data.len() < step * (h - 1) + row {
            return self.text(
                "log/export",
                rerun::TextLogLevel::WARN,
                format!(
                    "{topic}: {}x{} {} image with step {} and {} bytes is inconsistent",
                    image.width,
                    image.height,
                    image.encoding,
                    image.step,
                    image.data.len()
                ),
            );
        }
        let mut data = Vec::with_capacity(row * h);
        for y in 0..h {
            data.extend_from_slice(&image.data[y * step..y * step + row]);
        }
        if swap {
            for px in data.chunks_exact_mut(channels) {
                px.swap(0, 2);
            }
        }
        self.log(
            entity,
            &rerun::Image::from_color_model_and_bytes(
                data,
                [image.width, image.height],
                model,
                datatype,
            ),
        )
    }

    /// A compressed image at `camera/<topic>`.
    pub fn log_compressed_image(
        &mut self,
        topic: &str,
        image: &CompressedImage,
    ) -> Result<(), AuditError> {
        self.at(image.timestamp.to_ns(), None)?;
        let media = match image.format.to_ascii_lowercase().as_str() {
            "png" => rerun::MediaType::png(),
            "jpeg" | "jpg" => rerun::MediaType::jpeg(),
            "webp" => rerun::MediaType::from("image/webp"),
            other => {
                return self.text(
                    "log/export",
                    rerun::TextLogLevel::WARN,
                    format!("{topic}: compressed image format {other:?} not shown"),
                );
            }
        };
        self.log(
            entity_of_topic("camera", topic),
            &rerun::EncodedImage::new(image.data.clone()).with_media_type(media),
        )
    }

    /// A pose in its frame, at `world/<frame>/<topic>` with axes.
    pub fn log_pose(&mut self, topic: &str, pose: &PoseInFrame) -> Result<(), AuditError> {
        self.at(pose.timestamp.to_ns(), None)?;
        let p = pose.pose.position;
        let o = pose.pose.orientation;
        let (Some(pos), Some(q)) = (finite3([p.x, p.y, p.z]), quat_f32([o.x, o.y, o.z, o.w]))
        else {
            return Ok(());
        };
        let entity = entity_of_topic(&format!("world/frames/{}", part(&pose.frame_id)), topic);
        self.log(
            entity.clone(),
            &rerun::Transform3D::from_translation_rotation(pos, q),
        )?;
        self.log(entity, &rerun::TransformAxes3D::new(0.03f32))
    }

    /// A frame transform, at `world/tf/<parent>/<child>` with axes.
    pub fn log_transform(&mut self, _topic: &str, t: &FrameTransform) -> Result<(), AuditError> {
        self.at(t.timestamp.to_ns(), None)?;
        let p = t.translation;
        let o = t.rotation;
        let (Some(pos), Some(q)) = (finite3([p.x, p.y, p.z]), quat_f32([o.x, o.y, o.z, o.w]))
        else {
            return Ok(());
        };
        let entity = format!(
            "world/tf/{}/{}",
            part(&t.parent_frame_id),
            part(&t.child_frame_id)
        );
        self.log(
            entity.clone(),
            &rerun::Transform3D::from_translation_rotation(pos, q),
        )?;
        self.log(entity, &rerun::TransformAxes3D::new(0.03f32))
    }

    /// A text log line at `log/<name>` (plugin output included), with its level.
    pub fn log_line(&mut self, l: &LogLine) -> Result<(), AuditError> {
        self.at(l.timestamp.to_ns(), None)?;
        let level = match l.level {
            log_level::DEBUG => rerun::TextLogLevel::DEBUG,
            log_level::INFO => rerun::TextLogLevel::INFO,
            log_level::WARNING => rerun::TextLogLevel::WARN,
            log_level::ERROR => rerun::TextLogLevel::ERROR,
            log_level::FATAL => rerun::TextLogLevel::CRITICAL,
            _ => rerun::TextLogLevel::TRACE,
        };
        let name = if l.name.is_empty() {
            "text".to_string()
        } else {
            l.name.split('/').map(part).collect::<Vec<_>>().join("/")
        };
        let source = if l.file.is_empty() {
            String::new()
        } else {
            format!(" ({}:{})", l.file, l.line)
        };
        self.text(
            &format!("log/{name}"),
            level,
            format!("{}{source}", l.message),
        )
    }

    /// The session identity as a document and the recording's name.
    pub fn log_session_start(&mut self, s: &SessionStart) -> Result<(), AuditError> {
        self.at(s.robot_time_start_ns, None)?;
        self.rec
            .send_recording_name(format!("{} ({})", s.session_id, s.subject_pseudonym))
            .map_err(rerun_err)?;
        let policy = s.policy.as_ref().map_or("unknown".to_string(), |p| {
            format!(
                "{} {} (weights {})",
                p.name,
                p.version,
                p.weights_sha256.as_deref().unwrap_or("not given")
            )
        });
        let text = format!(
            "# Session {}\n\n| | |\n|---|---|\n| subject pseudonym | {} |\n| UTC start | {} |\n\
             | software | {} ({}) |\n| host | {} |\n| policy | {policy} |\n| limits SHA-256 | {} |\n\
             | public key | `{}` |\n| format | {} |\n",
            s.session_id,
            s.subject_pseudonym,
            s.utc_start,
            s.software_version,
            s.build,
            s.host,
            s.limits_sha256.as_deref().unwrap_or("not given"),
            s.public_key,
            s.format
        );
        self.log_static(
            "session",
            &rerun::TextDocument::new(text).with_media_type(rerun::MediaType::markdown()),
        )
    }

    /// Any decoded record of a session file: entries as [`Self::log_entry`], the session start
    /// as [`Self::log_session_start`], checkpoints, gaps and the session end as log lines.
    pub fn log_record(&mut self, r: &StoredRecord) -> Result<(), AuditError> {
        match r {
            StoredRecord::SessionStart(s) => self.log_session_start(s),
            StoredRecord::Checkpoint(c) => {
                self.at(c.robot_time_ns, None)?;
                self.text(
                    "log/audit",
                    rerun::TextLogLevel::DEBUG,
                    format!("signed checkpoint {}", c.index),
                )
            }
            StoredRecord::Gap(g) => {
                self.at(g.robot_time_ns, None)?;
                self.text(
                    "log/audit",
                    rerun::TextLogLevel::ERROR,
                    format!(
                        "{} records refused by the audit writer ({} in the session)",
                        g.rejected, g.rejected_total
                    ),
                )
            }
            StoredRecord::SessionEnd(e) => {
                self.at(e.robot_time_ns, None)?;
                self.text(
                    "log/audit",
                    rerun::TextLogLevel::INFO,
                    format!("signed session end: {}", e.reason),
                )
            }
            StoredRecord::Entry(e) => self.log_entry(e),
            StoredRecord::Channel(_) | StoredRecord::Attachment(_) => Ok(()),
        }
    }

    /// A text attachment (config, limits, manifest, URDF, control program) as a static
    /// document at `attachments/<name>`; binary or large ones are skipped (returns false).
    pub fn log_attachment(
        &mut self,
        name: &str,
        media_type: &str,
        data: &[u8],
    ) -> Result<bool, AuditError> {
        let Ok(text) = std::str::from_utf8(data) else {
            return Ok(false);
        };
        if data.len() > MAX_TEXT_ATTACHMENT_BYTES {
            return Ok(false);
        }
        let body = if media_type == "text/markdown" {
            text.to_string()
        } else {
            format!("```\n{text}\n```")
        };
        self.log_static(
            format!("attachments/{}", part(name)),
            &rerun::TextDocument::new(format!("# {name}\n\n{body}"))
                .with_media_type(rerun::MediaType::markdown()),
        )?;
        Ok(true)
    }

    /// Logs what is still pending (the open trail segments) and waits until the sink has it.
    pub fn flush(&mut self) -> Result<(), AuditError> {
        self.flush_within(Duration::MAX)
    }

    /// [`Self::flush`], waiting at most `timeout` for the sink (a live viewer that went away
    /// must not hold up the end of a session).
    pub fn flush_within(&mut self, timeout: Duration) -> Result<(), AuditError> {
        self.tcp_trail.flush(&self.rec, &mut self.rows)?;
        self.command_trail.flush(&self.rec, &mut self.rows)?;
        self.rec.flush_with_timeout(timeout).map_err(rerun_err)
    }

    /// Flushes and closes the stream (an `.rrd` file gets its footer).
    pub fn finish(mut self) -> Result<(), AuditError> {
        self.flush()?;
        self.rec.finalize_deferred_sinks();
        Ok(())
    }
}

/// What [`export_rrd`] did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RrdExport {
    /// The session file.
    pub file: String,
    /// The recording written.
    pub out: String,
    /// Messages read from the session.
    pub records_read: u64,
    /// Messages shown in the recording.
    pub records_exported: u64,
    /// Messages that could not be decoded, by reason.
    pub records_undecodable: BTreeMap<String, u64>,
    /// Attachments shown as documents.
    pub attachments_exported: u64,
    /// Rows logged per entity path.
    pub rows_per_entity: BTreeMap<String, u64>,
    /// Size of the `.rrd` file, bytes.
    pub rrd_bytes: u64,
    /// Wall-clock time of the export, s.
    pub elapsed_s: f64,
    /// Whether the session file was readable to its end.
    pub complete_file: bool,
    /// Why not, if not.
    pub read_problem: Option<String>,
}

/// What [`export_into`] read and logged.
#[derive(Debug, Clone, PartialEq)]
pub struct Exported {
    /// Messages read from the session.
    pub read: u64,
    /// Messages shown in the recording.
    pub exported: u64,
    /// Messages that could not be decoded, by reason.
    pub undecodable: BTreeMap<String, u64>,
    /// Attachments shown as documents.
    pub attachments: u64,
    /// How reading ended.
    pub end: ReadEnd,
}

/// Reads a session and logs every record into `sink` (which it does not finish).
pub fn export_into(path: &Path, sink: &mut RerunSink) -> Result<Exported, AuditError> {
    let mut read = 0u64;
    let mut exported = 0u64;
    let mut attachments = 0u64;
    let mut undecodable: BTreeMap<String, u64> = BTreeMap::new();
    let failure: std::cell::RefCell<Option<AuditError>> = std::cell::RefCell::new(None);
    // Two visitors share the sink; a cell lets each borrow it in turn.
    let sink_cell = std::cell::RefCell::new(sink);
    let end = decode::read_records(
        path,
        reader::DEFAULT_RECORD_LIMIT,
        |v| {
            read += 1;
            match v.record {
                Ok(record) => match sink_cell.borrow_mut().log_record(&record) {
                    Ok(()) => {
                        if !matches!(
                            record,
                            StoredRecord::Channel(_) | StoredRecord::Attachment(_)
                        ) {
                            exported += 1;
                        }
                    }
                    Err(e) => {
                        *failure.borrow_mut() = Some(e);
                        return ControlFlow::Break(());
                    }
                },
                Err(e) => *undecodable.entry(e.to_string()).or_default() += 1,
            }
            ControlFlow::Continue(())
        },
        |a| {
            match sink_cell
                .borrow_mut()
                .log_attachment(a.name, a.media_type, a.data)
            {
                Ok(shown) => attachments += u64::from(shown),
                Err(e) => {
                    *failure.borrow_mut() = Some(e);
                    return ControlFlow::Break(());
                }
            }
            ControlFlow::Continue(())
        },
    )?;
    if let Some(e) = failure.into_inner() {
        return Err(e);
    }
    Ok(Exported {
        read,
        exported,
        undecodable,
        attachments,
        end,
    })
}

/// Exports the session at `path` to a new `.rrd` file `out` (which must not exist).
pub fn export_rrd(path: &Path, out: &Path) -> Result<RrdExport, AuditError> {
    let started = Instant::now();
    if !path.is_file() {
        return Err(AuditError::Invalid(format!(
            "{}: no such session file",
            path.display()
        )));
    }
    if out.exists() {
        return Err(AuditError::Invalid(format!(
            "{}: already exists (refusing to overwrite)",
            out.display()
        )));
    }
    let mut sink = RerunSink::save(out)?;
    let Exported {
        read,
        exported,
        undecodable,
        attachments,
        end,
    } = export_into(path, &mut sink)?;
    let rows = sink.rows_per_entity().clone();
    sink.finish()?;
    let rrd_bytes = std::fs::metadata(out)
        .map_err(|e| AuditError::io(out, e))?
        .len();
    let (complete_file, read_problem) = match end {
        ReadEnd::Complete | ReadEnd::Stopped => (true, None),
        ReadEnd::Truncated { file_bytes } => {
            (false, Some(format!("truncated after {file_bytes} bytes")))
        }
        ReadEnd::Corrupt { at_byte, reason } => (
            false,
            Some(format!("corrupt near byte {at_byte}: {reason}")),
        ),
    };
    Ok(RrdExport {
        file: path.display().to_string(),
        out: PathBuf::from(out).display().to_string(),
        records_read: read,
        records_exported: exported,
        records_undecodable: undecodable,
        attachments_exported: attachments,
        rows_per_entity: rows,
        rrd_bytes,
        elapsed_s: started.elapsed().as_secs_f64(),
        complete_file,
        read_problem,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_vector_quaternions() {
        assert_eq!(
            quaternion_of_rotation_vector([0.0; 3]),
            [0.0, 0.0, 0.0, 1.0]
        );
        let q = quaternion_of_rotation_vector([std::f64::consts::PI, 0.0, 0.0]);
        assert!((q[0] - 1.0).abs() < 1e-12 && q[3].abs() < 1e-12, "{q:?}");
        let q = quaternion_of_rotation_vector([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        let h = std::f64::consts::FRAC_PI_4;
        assert!((q[2] - h.sin()).abs() < 1e-12 && (q[3] - h.cos()).abs() < 1e-12);
    }

    #[test]
    fn topics_become_entity_paths() {
        assert_eq!(
            entity_of_topic("camera", "/camera/ultrasound"),
            "camera/ultrasound"
        );
        assert_eq!(entity_of_topic("camera", "/us"), "camera/us");
        assert_eq!(entity_of_topic("camera", "//"), "camera");
        assert_eq!(entity_of_topic("", "/a/b/"), "a/b");
        assert_eq!(part("a b/c"), "a_b_c");
        assert_eq!(
            entity_of_topic("camera", "/cam:1/raw image"),
            "camera/cam_1/raw_image"
        );
        assert_eq!(part(""), "_");
    }
}
