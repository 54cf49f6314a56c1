//! One scanning session: the state machine and the 15 Hz tick loop on robot time.
//!
//! Each tick (DESIGN.md section 3): wait for the robot state at the tick's robot time (every
//! state package on the way goes to the audit log); take operator commands; move the chunk
//! pipeline on (`pipeline.rs`: images captured, observation sent, chunk validated, chunk QP,
//! merge into the plan; the slow parts on their own threads); pick the state's nominal step
//! (scripted motion or the plan's target); run the tick QP and the verifier; log the decision;
//! send the verified command or stop the arm. A fault anywhere stops the arm and waits for the
//! operator.

use crate::TICK_S;
use crate::chunks::ChunkPlan;
use crate::config::SessionConfig;
use crate::inference::{InferenceError, InferenceWorker};
use crate::live_view::{self, LiveView, LiveViewReport};
use crate::motion::{self, StepLimits};
use crate::offload::Offload;
use crate::operator::{Operator, OperatorCommand, StatusView};
use crate::registration::{ArmMask, Region, skin_points};
use crate::robot_ns;
use crate::sensors::{DepthView, Frames, GroundTruth, SensorError, Sensors};
use crate::state::SupervisorState;
use crate::survey::{self, NormalErrorBudget, NormalEstimate, SkinModel};
use audit_logs::{
    ChunkRecord, Entry, FaultRecord, LogLine, OperatorAction, RawImage, RobotStateRecord,
    SessionWriter, StateTransition, TickMeasurements, TickOutcome, TickRecord, Time,
    VerifierVerdict,
};
use hw_ur7e::kinematics::pose_to_ur;
use hw_ur7e::modes::{robot_mode, safety_mode};
use hw_ur7e::{Driver, RobotState, Ur7e};
use nalgebra::{Isometry3, Vector3};
use policy_api::{ActionChunk, ActionSpace, Observation, OutputCheck, rotation};
use safety_qp::{
    Decision, FilterRequest, FilterSettings, FilterState, JointState, Limits, Nominal, NormalBound,
    Outcome, Pose, SafetyFilter, Step, StiffnessConfig, StiffnessEstimator, Wrench, angle_between,
    probe_axis,
};
use serde::Serialize;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

mod pipeline;
mod preflight;

/// Longest wall-clock wait for the next robot state before the session calls it lost, s.
const STATE_WAIT_S: f64 = 2.0;
/// Longest approach or contact descent, s (retract: half of it).
const SCRIPTED_STATE_LIMIT_S: f64 = 40.0;
/// Safe stops after which an acknowledgement ends the session instead of retracting (a retract
/// that faults again needs the operator's hands, not another automatic try).
const MAX_SAFE_STOPS: u64 = 2;
/// Consecutive refused chunks that make a fault.
const MAX_REFUSED_CHUNKS: u32 = 3;
/// Depth points closer than this to an arm link are the arm's, m.
const ARM_MASK_MARGIN_M: f64 = 0.03;
/// Radius of the probe body masked out of the depth image, m.
const PROBE_MASK_RADIUS_M: f64 = 0.04;
/// Depth points are gathered and fitted over the scan region scaled by this (so that a part
/// hidden by the arm is interpolated from its surroundings).
const FIT_REGION_SCALE: f64 = 2.0;
/// Height-map spacing of the registered surface handed to the filter, m.
const SURFACE_SPACING_M: f64 = 0.01;
/// How far inside the tilt cone the survey's viewpoints lie, deg: room for the normal's bound,
/// which is not yet known where the survey has not looked.
const SURVEY_TILT_MARGIN_DEG: f64 = 15.0;
/// How far inside the tilt cone of the registered skin the approach target must lie, deg.
const SCAN_POSE_TILT_MARGIN_DEG: f64 = 3.0;
/// Wall-clock limit of one QP solve in lock-step, s (see `run`).
const LOCK_STEP_SOLVE_LIMIT_S: f64 = 10.0;
/// Robot time a lock-step session starts at, s: after the driver's start-up.
const LOCK_STEP_START_S: f64 = 1.0;
/// Approach arrival tolerance: position m, angle rad.
const ARRIVAL: (f64, f64) = (0.001, 0.01);
/// F/T reading that cannot be contact while the registered surface is this far away: bias drift.
const FREE_SPACE_FORCE_N: f64 = 3.0;
/// Distance from the registered surface beyond which the probe cannot be in contact, m.
const FREE_SPACE_DISTANCE_M: f64 = 0.015;

/// Why a session could not run at all (before the tick loop, or the audit log itself failed).
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// The audit log refused a record before the arm moved.
    #[error("audit log: {0}")]
    Audit(String),
    /// The policy thread could not start.
    #[error("policy: {0}")]
    Policy(String),
    /// The filter refused the limits.
    #[error("limits: {0}")]
    Limits(String),
    /// A worker thread (chunk QP, image capture) could not start.
    #[error("worker thread: {0}")]
    Worker(String),
}

/// A fault with its source and machine-readable code.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FaultSeen {
    /// Robot time, s.
    pub robot_time_s: f64,
    /// Component: `driver`, `policy`, `sensor`, `audit`, `filter`, `preflight`.
    pub source: String,
    /// Code.
    pub code: String,
    /// Message.
    pub message: String,
}

/// Median and 99th percentile of one latency, ms.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Percentiles {
    /// Median, ms.
    pub median_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
}

impl Percentiles {
    /// Percentiles of durations in seconds.
    pub fn of(samples: &[f64]) -> Self {
        if samples.is_empty() {
            return Self::default();
        }
        let mut s = samples.to_vec();
        s.sort_by(f64::total_cmp);
        let at = |q: f64| s[((s.len() - 1) as f64 * q).round() as usize] * 1e3;
        Self {
            median_ms: at(0.5),
            p99_ms: at(0.99),
        }
    }
}

/// Where a tick's wall time went.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct LatencyReport {
    /// From the tick's robot state arriving to its images and observation (sensor reads).
    pub sensors: Percentiles,
    /// Tick QP and verifier (`SafetyFilter::tick`).
    pub filter: Percentiles,
    /// Handing the tick record to the audit writer.
    pub log: Percentiles,
    /// Handing the verified command to the driver.
    pub driver: Percentiles,
    /// The whole tick, from its robot state to the command.
    pub total: Percentiles,
    /// Chunk QP per chunk (wall time on the chunk-QP thread).
    pub chunk_filter: Percentiles,
    /// Image capture or rendering per observation (wall time on the frames thread).
    pub capture: Percentiles,
    /// Policy inference per chunk (wall time on the policy thread).
    pub inference: Percentiles,
}

/// The registration result (after the survey: every view fused).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RegistrationReport {
    /// Depth views fused (the side camera and the wrist camera's survey views).
    pub views: usize,
    /// Fraction of the fit region's cells with a bounded normal estimate.
    pub normal_coverage: f64,
    /// Fraction of the cells within `survey.required_radius_m` of the approach target's skin
    /// point with a bounded normal estimate (1 is required).
    pub target_coverage: f64,
    /// Median normal error bound over the cells with one, deg.
    pub normal_bound_median_deg: f64,
    /// Largest normal error bound over the cells with one, deg.
    pub normal_bound_max_deg: f64,
    /// Twin only: largest angle between a cell's normal estimate and the true normal at its
    /// centre over the scan region, deg.
    pub normal_error_max_deg: Option<f64>,
    /// Twin only: cells of the scan region whose true normal lies outside their bound.
    pub normal_bound_misses: Option<usize>,
    /// Depth points used.
    pub points_used: usize,
    /// Depth points rejected as not skin.
    pub points_rejected: usize,
    /// Fraction of the fit region with depth points.
    pub coverage: f64,
    /// RMS residual of the fit, mm.
    pub rms_residual_mm: f64,
    /// RMS error against the true surface (twin only), mm.
    pub rms_error_mm: Option<f64>,
    /// Largest error against the true surface (twin only), mm.
    pub max_error_mm: Option<f64>,
}

/// What happened in a session.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct SessionReport {
    /// State at the end.
    pub final_state: String,
    /// Why the session ended.
    pub end_reason: String,
    /// Ticks decided (tick records written).
    pub ticks: u64,
    /// Ticks of the scan.
    pub scan_ticks: u64,
    /// Chunks received.
    pub chunks: u64,
    /// Chunks refused (validation or chunk QP).
    pub chunks_refused: u64,
    /// Ticks where the filter changed or replaced the nominal step.
    pub interventions: u64,
    /// Interventions per constraint family.
    pub interventions_by_constraint: BTreeMap<String, u64>,
    /// Ticks that sent a fallback.
    pub fallbacks: u64,
    /// Safe stops.
    pub safe_stops: u64,
    /// Faults, in order.
    pub faults: Vec<FaultSeen>,
    /// Largest axial force the robot measured, N.
    pub max_measured_force_n: f64,
    /// Largest tilt from the reference axis, degrees.
    pub max_tilt_deg: f64,
    /// Ground truth: whether the view was reached (simulation only).
    pub success: Option<bool>,
    /// Ground truth: scan ticks to success (simulation only).
    pub success_tick: Option<u64>,
    /// Ground truth: largest true axial contact force at a tick, N (simulation only).
    pub max_true_force_n: Option<f64>,
    /// Body-surface registration.
    pub registration: Option<RegistrationReport>,
    /// What the live view streamed (`--rerun-connect`), if there was one.
    pub live_view: Option<LiveViewReport>,
    /// Robot time the session spanned, s.
    pub robot_time_s: f64,
    /// Wall time, s.
    pub wall_s: f64,
    /// Latency breakdown.
    pub latency: LatencyReport,
}

/// Everything a session needs, built by the caller.
pub struct SessionParts {
    /// The configuration (also attached to the log).
    pub config: SessionConfig,
    /// The limits in force.
    pub limits: Limits,
    /// The connected driver.
    pub driver: Driver,
    /// The audit writer (session start already written).
    pub writer: SessionWriter,
    /// The policy thread.
    pub inference: InferenceWorker,
    /// Image sources.
    pub sensors: Box<dyn Sensors>,
    /// Simulation ground truth, if simulated.
    pub ground_truth: Option<GroundTruth>,
    /// The operator.
    pub operator: Box<dyn Operator>,
    /// Where the approach goes.
    pub scan_pose: Isometry3<f64>,
    /// The region registered as body surface.
    pub region: Region,
    /// Lock-step twin: chunks are waited for at their due tick.
    pub lock_step: bool,
    /// Where the session's records are also streamed live (`--rerun-connect`).
    pub live_view: Option<LiveView>,
    /// Compute fault injection: the chunk QP takes at least this long (wall time).
    pub chunk_qp_delay: Option<Duration>,
}

/// Mutable state of the tick loop.
struct Run {
    config: SessionConfig,
    limits: Limits,
    settings: FilterSettings,
    filter: SafetyFilter,
    driver: Driver,
    kin: Ur7e,
    states: Receiver<RobotState>,
    writer: Arc<SessionWriter>,
    live_view: Option<Arc<LiveView>>,
    recorder: Option<std::thread::JoinHandle<()>>,
    recorder_failed: Arc<AtomicBool>,
    worker: InferenceWorker,
    /// The chunk QP's thread.
    chunk_qp: Offload<(FilterState, Vec<Pose>), safety_qp::ChunkDecision>,
    /// The chunk in the chunk QP.
    chunk_in_qp: Option<pipeline::ChunkInQp>,
    /// The image capture's thread; it shares the sensors with preflight's depth views.
    capture: Offload<RobotState, Result<Frames, SensorError>>,
    /// Tick and robot state of the images being captured.
    capturing: Option<(u64, RobotState)>,
    sensors: Arc<Mutex<Box<dyn Sensors>>>,
    truth: Option<GroundTruth>,
    operator: Box<dyn Operator>,
    scan_pose: Isometry3<f64>,
    region: Region,
    lock_step: bool,
    instruction: String,
    state: SupervisorState,
    state_since_s: f64,
    tick: u64,
    commanded: Option<(Isometry3<f64>, Step)>,
    plan: ChunkPlan,
    chunk_index: u64,
    chunk_arrived_s: Option<f64>,
    refused_in_a_row: u32,
    digests: BTreeMap<String, String>,
    estimator: StiffnessEstimator,
    skin: Option<SkinModel>,
    survey: Option<SurveyProgress>,
    fallbacks_in_a_row: u32,
    hand_over_after_retract: bool,
    retract_from: Option<Isometry3<f64>>,
    hold_until_s: Option<f64>,
    latest: Option<RobotState>,
    audit_failed: bool,
    next_status_s: f64,
    report: SessionReport,
    samples: Samples,
}

#[derive(Default)]
struct Samples {
    sensors: Vec<f64>,
    filter: Vec<f64>,
    log: Vec<f64>,
    driver: Vec<f64>,
    total: Vec<f64>,
    chunk_filter: Vec<f64>,
    capture: Vec<f64>,
    inference: Vec<f64>,
}

/// The survey under way: its viewpoints, the next one, and the skin points of every view so
/// far (the side camera's first).
struct SurveyProgress {
    waypoints: Vec<Isometry3<f64>>,
    next: usize,
    views: Vec<Vec<[f64; 3]>>,
}

/// What one tick saw of the robot.
struct Reading {
    robot: RobotState,
    tcp: Isometry3<f64>,
    axial_force_n: f64,
    surface_distance_m: Option<f64>,
    normal: Option<Vector3<f64>>,
}

/// Runs a session to its end and finishes the audit log.
pub fn run(parts: SessionParts) -> Result<SessionReport, SessionError> {
    let wall = Instant::now();
    let mut settings = FilterSettings::default();
    if parts.lock_step {
        // The robot clock waits for the filter, so a wall-clock limit on the solve would only
        // make the run depend on the machine's load; the iteration limit still bounds it.
        settings.tick_time_limit_s = LOCK_STEP_SOLVE_LIMIT_S;
        settings.chunk_time_limit_s = LOCK_STEP_SOLVE_LIMIT_S;
    }
    let filter = SafetyFilter::new(parts.limits.clone(), settings.clone())
        .map_err(|e| SessionError::Limits(e.to_string()))?;
    let mut chunk_filter = SafetyFilter::new(parts.limits.clone(), settings.clone())
        .map_err(|e| SessionError::Limits(e.to_string()))?;
    let delay = parts.chunk_qp_delay;
    let chunk_qp = Offload::spawn(
        "chunk-qp",
        move |(state, upcoming): (FilterState, Vec<Pose>)| {
            if let Some(delay) = delay {
                std::thread::sleep(delay);
            }
            chunk_filter.chunk(&state, &upcoming)
        },
    )
    .map_err(|e| SessionError::Worker(e.to_string()))?;
    let sensors = Arc::new(Mutex::new(parts.sensors));
    let capture_sensors = sensors.clone();
    let capture = Offload::spawn("capture", move |robot: RobotState| {
        capture_sensors
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .frames(&robot.tcp_pose, robot.timestamp_s)
    })
    .map_err(|e| SessionError::Worker(e.to_string()))?;
    let estimator = StiffnessEstimator::new(StiffnessConfig::default())
        .map_err(|e| SessionError::Limits(e.0))?;
    let writer = Arc::new(parts.writer);
    let live_view = parts.live_view.map(Arc::new);
    let recorder_failed = Arc::new(AtomicBool::new(false));
    let source = if parts.lock_step {
        parts
            .driver
            .subscribe_lossless()
            .map_err(|e| SessionError::Audit(e.to_string()))?
    } else {
        parts.driver.subscribe()
    };
    let (states, recorder) = spawn_recorder(
        source,
        writer.clone(),
        live_view.clone(),
        parts.config.audit.robot_state,
        parts.lock_step,
        recorder_failed.clone(),
    )
    .map_err(|e| SessionError::Audit(e.to_string()))?;
    let kin = parts.driver.kinematics().clone();
    let instruction = parts.config.instruction();
    let plan = ChunkPlan::new(
        parts.config.policy.blending,
        parts.config.policy.freeze_steps,
    );
    let mut run = Run {
        limits: parts.limits,
        settings,
        filter,
        kin,
        states,
        driver: parts.driver,
        writer,
        live_view,
        recorder: Some(recorder),
        recorder_failed,
        worker: parts.inference,
        chunk_qp,
        chunk_in_qp: None,
        capture,
        capturing: None,
        sensors,
        truth: parts.ground_truth,
        operator: parts.operator,
        scan_pose: parts.scan_pose,
        region: parts.region,
        lock_step: parts.lock_step,
        instruction,
        state: SupervisorState::Idle,
        state_since_s: 0.0,
        tick: 0,
        commanded: None,
        plan,
        chunk_index: 0,
        chunk_arrived_s: None,
        refused_in_a_row: 0,
        digests: BTreeMap::new(),
        estimator,
        skin: None,
        survey: None,
        fallbacks_in_a_row: 0,
        hand_over_after_retract: false,
        retract_from: None,
        hold_until_s: None,
        latest: None,
        audit_failed: false,
        next_status_s: 0.0,
        report: SessionReport::default(),
        samples: Samples::default(),
        config: parts.config,
    };
    run.session();
    run.finish(wall)
}

impl Run {
    fn now_s(&self) -> f64 {
        self.latest.as_ref().map_or(0.0, |s| s.timestamp_s)
    }

    fn now_ns(&self) -> u64 {
        robot_ns(self.now_s())
    }

    /// Logs a record; a refusal is an audit fault (the arm stops).
    fn log(&mut self, entry: impl Into<audit_logs::Entry>) {
        if self.audit_failed {
            return;
        }
        let logged = record(
            &self.writer,
            self.live_view.as_deref(),
            self.lock_step,
            entry.into(),
            true,
        );
        if let Err(e) = logged {
            self.audit_failed = true;
            self.driver.stop();
            self.note_fault("audit", "log_refused", &e.to_string());
            self.operator
                .notify(&format!("audit log refused a record ({e}): arm stopped"));
        }
    }

    /// Logs what the policy plugin printed, with a line for any output its buffer dropped.
    fn log_plugin_output(&mut self, mut lines: Vec<policy_api::PluginOutputLine>) {
        let mut all = self.worker.take_output();
        all.append(&mut lines);
        let plugin = self.worker.info().name.clone();
        let t = self.now_ns();
        for l in all {
            if l.dropped_before > 0 {
                self.log(LogLine::plugin_output_dropped(
                    t,
                    &plugin,
                    l.dropped_before,
                    l.seq,
                ));
            }
            self.log(LogLine::plugin_output(
                t,
                &plugin,
                l.stream.name(),
                l.seq,
                &l.text,
            ));
        }
    }

    fn log_text(&mut self, level: u8, message: String) {
        tracing::info!(%message, "session");
        let line = LogLine {
            timestamp: Time::from_ns(self.now_ns()),
            level,
            message,
            name: "supervisor".into(),
            file: String::new(),
            line: 0,
        };
        self.log(line);
    }

    fn note_fault(&mut self, source: &str, code: &str, message: &str) {
        self.report.faults.push(FaultSeen {
            robot_time_s: self.now_s(),
            source: source.into(),
            code: code.into(),
            message: message.into(),
        });
    }

    /// Records a fault and enters Fault then SafeStop: the arm is stopped where it is.
    fn fault(&mut self, source: &str, code: &str, message: String) {
        if matches!(
            self.state,
            SupervisorState::Fault | SupervisorState::SafeStop | SupervisorState::Done
        ) {
            return;
        }
        self.driver.stop();
        self.note_fault(source, code, &message);
        let record = FaultRecord {
            robot_time_ns: self.now_ns(),
            source: source.into(),
            code: code.into(),
            message: message.clone(),
        };
        self.log(record);
        self.operator
            .notify(&format!("FAULT ({source}/{code}): {message}"));
        self.transition(SupervisorState::Fault, &message);
        self.report.safe_stops += 1;
        self.transition(
            SupervisorState::SafeStop,
            "arm stopped; waiting for the operator",
        );
        self.plan.clear();
        self.commanded = None;
    }

    fn transition(&mut self, to: SupervisorState, reason: &str) {
        if !self.state.can_go(to) {
            tracing::warn!(
                from = self.state.name(),
                to = to.name(),
                "transition refused"
            );
            return;
        }
        let record = StateTransition {
            robot_time_ns: self.now_ns(),
            from: self.state.name().into(),
            to: to.name().into(),
            reason: reason.into(),
        };
        self.log(record);
        self.operator
            .notify(&format!("{} -> {}: {reason}", self.state.name(), to.name()));
        self.state = to;
        self.state_since_s = self.now_s();
        if to == SupervisorState::Retract {
            self.retract_from = None;
        }
    }

    /// Waits (wall clock, bounded) for a robot state at or after `time_s`. Against a real robot
    /// it returns the newest one queued (a backlog is skipped: the recorder logged it). In
    /// lock-step it returns the first one, where the gated clock stopped, so that every run of
    /// a config decides on the same states whatever the threads' timing.
    fn wait_state(&mut self, time_s: f64) -> Result<RobotState, String> {
        // A lock-step clock runs only as far as asked (elsewhere this does nothing).
        self.driver.gate_clock(time_s);
        let deadline = Instant::now() + Duration::from_secs_f64(STATE_WAIT_S);
        while !self
            .latest
            .as_ref()
            .is_some_and(|s| s.timestamp_s + 1e-9 >= time_s)
        {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.states.recv_timeout(left) {
                Ok(s) => self.latest = Some(s),
                Err(RecvTimeoutError::Timeout) => {
                    return Err(format!("no robot state for {STATE_WAIT_S} s"));
                }
                Err(RecvTimeoutError::Disconnected) => {
                    return Err("the driver's state stream closed".into());
                }
            }
        }
        if !self.lock_step {
            while let Ok(newer) = self.states.try_recv() {
                self.latest = Some(newer);
            }
        }
        self.latest.clone().ok_or_else(|| "no robot state".into())
    }

    /// The reading of the newest robot state queued since `r` (real time; in lock-step the
    /// gated clock has not moved, so it is `r`).
    fn newest_reading(&mut self, r: Reading) -> Reading {
        if self.lock_step {
            return r;
        }
        let mut newest = None;
        while let Ok(s) = self.states.try_recv() {
            newest = Some(s);
        }
        match newest {
            Some(s) => {
                self.latest = Some(s.clone());
                self.read(s)
            }
            None => r,
        }
    }

    fn status_view(&self, reading: Option<&Reading>) -> StatusView {
        StatusView {
            state: self.state,
            robot_time_s: self.now_s(),
            force_n: reading.map_or(0.0, |r| r.axial_force_n),
            tilt_deg: reading.map_or(0.0, |r| self.tilt(r).to_degrees()),
            chunk_age_s: self.chunk_arrived_s.map(|t| self.now_s() - t),
            interventions: self.report.interventions,
            ticks: self.report.ticks,
            fault: self.report.faults.last().map(|f| f.message.clone()),
        }
    }

    fn session(&mut self) {
        // Idle: wait for the operator's start.
        let start = self.driver.state();
        self.latest = start;
        if self.lock_step && !self.start_at_lock_step_epoch() {
            return;
        }
        loop {
            if let Err(e) = self.wait_state(self.now_s() + TICK_S) {
                self.end(&format!("robot lost while idle: {e}"));
                return;
            }
            let view = self.status_view(None);
            let commands = self.operator.poll(&view);
            let mut started = false;
            for c in commands {
                self.log_operator(&c);
                match c {
                    OperatorCommand::Start => started = true,
                    OperatorCommand::Abort => {
                        self.transition(SupervisorState::Done, "aborted before start");
                        self.end("aborted before start");
                        return;
                    }
                    other => self.refuse(&other),
                }
            }
            if started {
                break;
            }
        }
        self.transition(SupervisorState::Preflight, "operator start");
        if let Err(why) = self.preflight() {
            self.refuse_session(&why);
            return;
        }
        // Against a real robot the clock ran on while the checks took their time: decide,
        // and start the approach's clock, on the newest state.
        if let Err(e) = self.wait_state(self.now_s()) {
            self.end(&format!("robot lost after preflight: {e}"));
            return;
        }
        if self.survey.as_ref().is_some_and(|p| p.waypoints.is_empty()) {
            if let Err(why) = self.finish_survey() {
                self.refuse_session(&why);
                return;
            }
            self.transition(SupervisorState::Approach, "preflight passed");
        } else {
            self.transition(
                SupervisorState::Survey,
                "preflight passed: surveying the scan region",
            );
        }
        self.tick_loop();
    }

    /// A preflight check (the survey's included) failed: log it, stop the arm, end the session.
    fn refuse_session(&mut self, why: &str) {
        self.log(FaultRecord {
            robot_time_ns: self.now_ns(),
            source: "preflight".into(),
            code: "preflight_failed".into(),
            message: why.into(),
        });
        self.note_fault("preflight", "preflight_failed", why);
        self.end(&format!("preflight failed: {why}"));
    }

    /// Lock-step only: start on the state at [`LOCK_STEP_START_S`], so that every run of a
    /// config starts from the same robot time (the connection's start-up before it depends on
    /// the wall clock). False if the robot is lost meanwhile.
    fn start_at_lock_step_epoch(&mut self) -> bool {
        if let Err(e) = self.wait_state(LOCK_STEP_START_S) {
            self.end(&format!("robot lost while idle: {e}"));
            return false;
        }
        if self.now_s() > LOCK_STEP_START_S + 1e-9 {
            self.log_text(
                3,
                format!(
                    "lock-step session starts at {:.3} s of robot time, after {LOCK_STEP_START_S} s: \
                     this run is not reproducible",
                    self.now_s()
                ),
            );
        }
        true
    }

    fn refuse(&mut self, command: &OperatorCommand) {
        let message = format!(
            "`{}` is not available in state {}",
            command.name(),
            self.state.name()
        );
        self.operator.notify(&message);
    }

    fn log_operator(&mut self, command: &OperatorCommand) {
        let detail = match command {
            OperatorCommand::MarkFrame(note) => format!("tick {}: {note}", self.tick),
            _ => format!("in state {}", self.state.name()),
        };
        let record = OperatorAction {
            robot_time_ns: self.now_ns(),
            operator: self.config.operator.name.clone(),
            action: command.name().into(),
            detail: format!("{detail}; utc {}", utc_now()),
        };
        self.log(record);
    }

    fn output_check(&self) -> OutputCheck {
        let info = self.worker.info();
        let mut check = OutputCheck::us_vla();
        check.convention = info.convention;
        check.bounds.length = info.chunk_length;
        check
    }

    fn state_row(&self, tcp: &Isometry3<f64>) -> Vec<f64> {
        rotation::pose_to_row(self.worker.info().convention.rotation, tcp)
    }

    /// The policy's observation of robot state `s` at tick `tick`, with `frames` where images
    /// are wanted.
    fn observation(&self, tick: u64, s: &RobotState, frames: Option<&Frames>) -> Observation {
        Observation {
            tick,
            robot_time_s: s.timestamp_s,
            prompt: self.instruction.clone(),
            state: self.state_row(&s.tcp_pose),
            side_camera: frames.map(|f| f.side.clone()),
            wrist_camera: frames.map(|f| f.wrist.clone()),
            ultrasound: frames.map(|f| f.ultrasound.clone()),
            wrench: s.tcp_force,
        }
    }

    fn read(&self, robot: RobotState) -> Reading {
        let tcp = robot.tcp_pose;
        let axis = probe_axis(&tcp);
        let force = Vector3::new(robot.tcp_force[0], robot.tcp_force[1], robot.tcp_force[2]);
        let (surface_distance_m, normal) = match &self.skin {
            Some(skin) => {
                let p = tcp.translation.vector;
                let n = skin.normal_at(p.x, p.y);
                // Signed distance of the probe face above the registered skin, along its
                // normal; the skin normal is the one where the probe axis meets the skin.
                (
                    Some((p.z - skin.height_at(p.x, p.y)) * n.z),
                    Some(skin.estimate(&tcp).normal),
                )
            }
            None => (None, None),
        };
        Reading {
            axial_force_n: -force.dot(&axis),
            robot,
            tcp,
            surface_distance_m,
            normal,
        }
    }

    fn tilt(&self, r: &Reading) -> f64 {
        let reference = r.normal.map_or(Vector3::z(), |n| n);
        angle_between(&probe_axis(&r.tcp), &-reference)
    }

    fn filter_state(
        &self,
        r: &Reading,
        commanded: &Isometry3<f64>,
        previous: &Step,
    ) -> FilterState {
        let q = r.robot.q;
        let j = self.kin.jacobian(&q);
        let limits = self.kin.limits();
        let in_contact = r.axial_force_n > self.limits.force.contact_threshold_n;
        // The normal and its bound where the commanded probe axis meets the skin: the filter
        // tilts and moves from the commanded pose.
        let estimate = self.skin.as_ref().map(|skin| skin.estimate(commanded));
        FilterState {
            tick: self.tick,
            tick_period_s: TICK_S,
            commanded_pose: Pose::from_isometry(commanded),
            previous_step: *previous,
            measured_pose: Pose::from_isometry(&r.tcp),
            measured_wrench: Wrench {
                force_n: [
                    r.robot.tcp_force[0],
                    r.robot.tcp_force[1],
                    r.robot.tcp_force[2],
                ],
                torque_n_m: [
                    r.robot.tcp_force[3],
                    r.robot.tcp_force[4],
                    r.robot.tcp_force[5],
                ],
            },
            measurement_age_s: self.driver.measurement_age_s(&r.robot),
            joints: JointState {
                positions_rad: q,
                jacobian: std::array::from_fn(|row| std::array::from_fn(|col| j[(row, col)])),
                lower_rad: std::array::from_fn(|i| limits[i].lower_rad),
                upper_rad: std::array::from_fn(|i| limits[i].upper_rad),
            },
            contact_normal: estimate.map(|e| e.normal.into()),
            normal_bound: estimate.map_or(NormalBound::Unknown, |e| e.bound),
            stiffness: self.estimator.bounds(),
            surface: self.skin.as_ref().map(|skin| skin.spec.clone()),
            scanning: in_contact
                && matches!(self.state, SupervisorState::Scan | SupervisorState::Hold),
        }
    }

    fn step_limits(&self, speed_m_s: f64) -> StepLimits {
        StepLimits::new(
            speed_m_s,
            self.limits.speed.angular_rad_s,
            self.limits.acceleration.linear_m_s2,
            self.limits.acceleration.angular_rad_s2,
            TICK_S,
        )
    }

    fn tick_loop(&mut self) {
        let mut next_s = self.now_s();
        loop {
            let reading = match self.wait_state(next_s) {
                Ok(s) => self.read(s),
                Err(e) => {
                    self.fault("driver", "state_lost", e);
                    self.end("robot state lost");
                    return;
                }
            };
            let t0 = Instant::now();
            let now = reading.robot.timestamp_s;
            next_s = now + TICK_S;
            let view = self.status_view(Some(&reading));
            if now >= self.next_status_s {
                self.next_status_s = now + self.config.operator.status_every_s;
                self.operator.show(&view);
            }
            for command in self.operator.poll(&view) {
                self.log_operator(&command);
                self.on_operator(command, &reading);
            }
            if let Some(f) = self.driver.fault()
                && self.state.moves()
            {
                self.fault("driver", fault_code(&f), format!("{f:?}"));
            }
            if self.recorder_failed.load(Ordering::Relaxed) && !self.audit_failed {
                self.audit_failed = true;
                self.driver.stop();
                self.note_fault(
                    "audit",
                    "robot_state_refused",
                    "the audit log refused a robot state",
                );
            }
            if self.state.moves() && self.audit_failed {
                self.fault(
                    "audit",
                    "log_refused",
                    "the audit log refused a record".into(),
                );
            }
            self.check_free_space_force(&reading);
            match self.state {
                SupervisorState::SafeStop | SupervisorState::Fault => {
                    if self.audit_failed {
                        self.transition(SupervisorState::Done, "audit log failed: arm stopped");
                        self.end("audit log failed");
                        return;
                    }
                    continue;
                }
                SupervisorState::Done => {
                    if self.report.end_reason.is_empty() {
                        self.end("session complete");
                    }
                    return;
                }
                _ => {}
            }
            self.update_estimator(&reading);
            if self.state == SupervisorState::Scan {
                self.advance_pipeline(&reading);
            }
            let sensors_s = t0.elapsed().as_secs_f64();
            if !self.state.moves() {
                continue;
            }
            // Taking answers and logging images may have taken a while: decide on the newest
            // state.
            let reading = self.newest_reading(reading);
            let (commanded, previous) = self.commanded.unwrap_or((reading.tcp, Step::default()));
            let nominal = self.nominal(&reading, &commanded, &previous);
            let state = self.filter_state(&reading, &commanded, &previous);
            let t1 = Instant::now();
            let decision = self.filter.tick(&state, &nominal);
            let filter_s = t1.elapsed().as_secs_f64();
            let t2 = Instant::now();
            self.log_tick(&state, nominal, &decision, &reading);
            let log_s = t2.elapsed().as_secs_f64();
            if self.audit_failed {
                continue;
            }
            let t3 = Instant::now();
            match decision.outcome {
                Outcome::Command(command) => {
                    let target = command.target_pose();
                    let step = command.step();
                    if let Err(e) = self.driver.command(command) {
                        self.fault("driver", "command_refused", e.to_string());
                        continue;
                    }
                    self.commanded = Some((target, step));
                }
                Outcome::SafeStop { reason } => {
                    self.fault("filter", "safe_stop", reason);
                    continue;
                }
            }
            let driver_s = t3.elapsed().as_secs_f64();
            if self.fallback_streak(decision.fallback.is_some()) {
                continue;
            }
            self.samples.sensors.push(sensors_s);
            self.samples.filter.push(filter_s);
            self.samples.log.push(log_s);
            self.samples.driver.push(driver_s);
            self.samples.total.push(t0.elapsed().as_secs_f64());
            self.score(&reading);
            self.advance(&reading);
        }
    }

    /// Counts consecutive ticks on a fallback; at `policy.max_fallback_s` of them (a policy
    /// whose every step is refused would otherwise keep the arm in a hold indefinitely) it is
    /// a fault: the supervisor retracts and then hands over to the operator. True when it
    /// fired.
    fn fallback_streak(&mut self, fell_back: bool) -> bool {
        if !fell_back || self.state == SupervisorState::Retract {
            self.fallbacks_in_a_row = 0;
            return false;
        }
        self.fallbacks_in_a_row += 1;
        let limit = (self.config.policy.max_fallback_s / TICK_S)
            .round()
            .max(1.0) as u32;
        if self.fallbacks_in_a_row < limit {
            return false;
        }
        let message = format!(
            "{} consecutive ticks ({:.2} s) on a fallback: retracting, then the operator",
            self.fallbacks_in_a_row,
            f64::from(self.fallbacks_in_a_row) * TICK_S
        );
        self.fallbacks_in_a_row = 0;
        self.note_fault("filter", "fallback_streak", &message);
        self.log(FaultRecord {
            robot_time_ns: self.now_ns(),
            source: "filter".into(),
            code: "fallback_streak".into(),
            message: message.clone(),
        });
        self.operator
            .notify(&format!("FAULT (filter/fallback_streak): {message}"));
        self.plan.clear();
        self.hold_until_s = None;
        self.hand_over_after_retract = true;
        self.transition(SupervisorState::Retract, &message);
        true
    }

    /// A reading of several newtons while the registered surface is far away cannot be
    /// contact: the F/T sensor has drifted, and the filter's force limits would be wrong.
    fn check_free_space_force(&mut self, r: &Reading) {
        let force = Vector3::new(
            r.robot.tcp_force[0],
            r.robot.tcp_force[1],
            r.robot.tcp_force[2],
        );
        if self.state.moves()
            && r.surface_distance_m
                .is_some_and(|d| d > FREE_SPACE_DISTANCE_M)
            && force.norm() > FREE_SPACE_FORCE_N
        {
            self.fault(
                "sensor",
                "ft_bias",
                format!(
                    "F/T reads {:.1} N with the skin {:.0} mm away: bias drift",
                    force.norm(),
                    r.surface_distance_m.unwrap_or(0.0) * 1e3
                ),
            );
        }
    }

    fn update_estimator(&mut self, r: &Reading) {
        if let Some(d) = r.surface_distance_m
            && r.axial_force_n > self.limits.force.contact_threshold_n
            && d < 0.0
        {
            // A sample the estimator refuses (out of range) is simply not used.
            let _ = self.estimator.update(-d, r.axial_force_n);
        }
    }

    fn on_operator(&mut self, command: OperatorCommand, r: &Reading) {
        use SupervisorState::*;
        match (&command, self.state) {
            (OperatorCommand::Pause, Scan) => {
                self.plan.clear();
                self.hold_until_s = None;
                self.transition(Hold, "operator pause");
            }
            (OperatorCommand::Resume, Hold) if self.hold_until_s.is_none() => {
                self.transition(Scan, "operator resume")
            }
            (OperatorCommand::Finish, Scan | Hold) => {
                self.view_acquired(r.robot.timestamp_s, "view acquired (operator)");
            }
            (OperatorCommand::Abort, Survey | Approach | Contact | Scan | Hold) => {
                self.plan.clear();
                self.transition(Retract, "operator abort");
            }
            (OperatorCommand::Abort, SafeStop) | (OperatorCommand::Acknowledge, SafeStop) => {
                self.acknowledge(r);
            }
            (OperatorCommand::MarkFrame(_), _) => {}
            _ => self.refuse(&command),
        }
    }

    /// After an acknowledgement: re-arm the driver, then retract (or end if it cannot move).
    fn acknowledge(&mut self, r: &Reading) {
        if self.driver.fault().is_some()
            && let Err(e) = self.driver.rearm(Duration::from_secs(10))
        {
            let why = format!("re-arm failed: {e}");
            self.transition(SupervisorState::Done, &why);
            return;
        }
        self.commanded = None;
        if self.audit_failed {
            self.transition(SupervisorState::Done, "audit log failed");
            return;
        }
        if self.report.safe_stops > MAX_SAFE_STOPS {
            self.transition(
                SupervisorState::Done,
                "acknowledged after repeated safe stops: the operator takes over",
            );
            return;
        }
        let near = r
            .surface_distance_m
            .is_none_or(|d| d < self.config.task.retract_m);
        if near {
            self.transition(SupervisorState::Retract, "acknowledged: retracting");
        } else {
            self.transition(
                SupervisorState::Done,
                "acknowledged: already clear of the patient",
            );
        }
    }

    /// The nominal step of this tick.
    fn nominal(&mut self, r: &Reading, commanded: &Isometry3<f64>, previous: &Step) -> Vec<f64> {
        let near = r
            .surface_distance_m
            .is_none_or(|d| d < self.limits.speed.near_distance_m);
        let speed = if near {
            self.limits.speed.near_m_s
        } else {
            self.limits.speed.free_m_s
        };
        let step = match self.state {
            SupervisorState::Survey => {
                match self.survey.as_ref().and_then(|p| p.waypoints.get(p.next)) {
                    Some(waypoint) => {
                        motion::toward(commanded, waypoint, previous, &self.step_limits(speed))
                    }
                    None => Step::default(),
                }
            }
            SupervisorState::Approach => motion::toward(
                commanded,
                &self.scan_pose,
                previous,
                &self.step_limits(speed),
            ),
            SupervisorState::Contact => motion::along_axis(
                commanded,
                1.0,
                previous,
                &self.step_limits(self.limits.speed.into_tissue_m_s),
            ),
            SupervisorState::Scan => match self.plan.target(self.tick) {
                Some(target) => return Step::between(commanded, &target).to_array().to_vec(),
                None => Step::default(),
            },
            SupervisorState::Hold => Step::default(),
            SupervisorState::Retract => {
                let from = *self.retract_from.get_or_insert(*commanded);
                let done = (commanded.translation.vector - from.translation.vector).norm();
                let left = self.config.task.retract_m - done;
                motion::along_axis(
                    commanded,
                    -left.max(0.0),
                    previous,
                    &self.step_limits(self.limits.speed.near_m_s),
                )
            }
            _ => Step::default(),
        };
        step.to_array().to_vec()
    }

    /// State changes the tick's outcome implies.
    fn advance(&mut self, r: &Reading) {
        let now = r.robot.timestamp_s;
        let since = now - self.state_since_s;
        // A scripted motion that the filter keeps from finishing (its constraints bind the
        // whole way) must not run forever: it becomes a fault for the operator.
        if let Some(limit) = scripted_time_limit_s(self.state)
            && since > limit
        {
            let message = format!(
                "{} did not complete within {limit} s of robot time",
                self.state.name()
            );
            self.fault("supervisor", "state_timeout", message);
            return;
        }
        match self.state {
            SupervisorState::Survey => {
                let waypoint = self
                    .survey
                    .as_ref()
                    .and_then(|p| p.waypoints.get(p.next).copied());
                if let (Some((commanded, _)), Some(waypoint)) = (self.commanded, waypoint)
                    && motion::reached(&commanded, &waypoint, ARRIVAL.0, ARRIVAL.1)
                {
                    // Rendering or capturing the view and fusing the views take longer than the
                    // driver's command deadline: hold the arm at the viewpoint meanwhile (the
                    // next command starts from rest).
                    self.driver.stop();
                    self.commanded = Some((commanded, Step::default()));
                    match self.survey_viewpoint_reached(r) {
                        Err(why) => self.refuse_session(&why),
                        Ok(()) if self.survey.is_none() => {
                            self.transition(SupervisorState::Approach, "survey complete");
                        }
                        Ok(()) => {}
                    }
                }
            }
            SupervisorState::Approach => {
                if let Some((commanded, _)) = self.commanded
                    && motion::reached(&commanded, &self.scan_pose, ARRIVAL.0, ARRIVAL.1)
                {
                    if self.config.task.descend_before_scan {
                        self.transition(SupervisorState::Contact, "at the scan pose");
                    } else {
                        self.transition(
                            SupervisorState::Scan,
                            "at the scan pose: policy in the loop",
                        );
                    }
                }
            }
            SupervisorState::Contact => {
                let target =
                    0.5 * (self.limits.force.scan_min_n + self.limits.force.scan_max_n) - 1.0;
                if r.axial_force_n >= target {
                    self.transition(
                        SupervisorState::Scan,
                        "scanning force reached: policy in the loop",
                    );
                }
            }
            SupervisorState::Scan => {
                self.report.scan_ticks += 1;
                if since >= self.config.task.max_scan_s {
                    self.plan.clear();
                    self.transition(SupervisorState::Retract, "scan time limit reached");
                }
            }
            SupervisorState::Hold if self.hold_until_s.is_some_and(|t| now + 1e-9 >= t) => {
                self.transition(SupervisorState::Retract, "view held: retracting");
            }
            SupervisorState::Retract => {
                if let (Some((commanded, _)), Some(from)) = (self.commanded, self.retract_from) {
                    let done = (commanded.translation.vector - from.translation.vector).norm();
                    if done >= self.config.task.retract_m - 1e-4 {
                        if self.hand_over_after_retract {
                            self.end("retracted after repeated fallbacks: the operator takes over");
                        } else {
                            self.transition(SupervisorState::Done, "retracted");
                        }
                    }
                }
            }
            _ => {}
        }
    }

    /// Simulation only: the ground-truth success test; reaching the view is the sonographer's
    /// "view acquired" (logged as such).
    fn score(&mut self, r: &Reading) {
        if self.state != SupervisorState::Scan {
            return;
        }
        let Some(truth) = self.truth.as_mut() else {
            return;
        };
        let velocity = Vector3::new(
            r.robot.tcp_speed[0],
            r.robot.tcp_speed[1],
            r.robot.tcp_speed[2],
        );
        let score = truth.score(
            self.report.scan_ticks,
            &r.tcp,
            &velocity,
            r.robot.timestamp_s,
        );
        let max = self.report.max_true_force_n.get_or_insert(0.0);
        *max = max.max(score.axial_force_n);
        if score.succeeded && self.report.success != Some(true) {
            self.report.success = Some(true);
            self.report.success_tick = truth.succeeded_at();
            self.plan.clear();
            let detail = format!(
                "view reached: {:.1} mm and {:.1} deg from the target plane at {:.1} N",
                score.plane_distance_m * 1e3,
                score.plane_angle_rad.to_degrees(),
                score.axial_force_n
            );
            let action = OperatorAction {
                robot_time_ns: self.now_ns(),
                operator: "sim-scorer".into(),
                action: "finish".into(),
                detail: format!("{detail}; utc {}", utc_now()),
            };
            self.log(action);
            self.view_acquired(r.robot.timestamp_s, &detail);
        }
    }

    /// The view is acquired: hold it for `task.hold_s`, then retract.
    fn view_acquired(&mut self, now_s: f64, reason: &str) {
        self.plan.clear();
        self.hold_until_s = Some(now_s + self.config.task.hold_s);
        if self.state != SupervisorState::Hold {
            self.transition(SupervisorState::Hold, reason);
        }
    }

    fn log_tick(
        &mut self,
        state: &FilterState,
        nominal: Vec<f64>,
        decision: &Decision,
        r: &Reading,
    ) {
        let interventions: Vec<String> = if decision.intervened() {
            let mut names: Vec<String> = decision
                .constraints
                .iter()
                .filter(|c| c.active)
                .map(|c| json_name(&c.kind))
                .collect();
            if decision.fallback.is_some() {
                names.push("fallback".into());
            }
            if names.is_empty() {
                names.push(json_name(&decision.solver.status));
            }
            names
        } else {
            Vec::new()
        };
        self.report.ticks += 1;
        if !interventions.is_empty() {
            self.report.interventions += 1;
            for name in &interventions {
                *self
                    .report
                    .interventions_by_constraint
                    .entry(name.clone())
                    .or_default() += 1;
            }
        }
        let outcome = match (&decision.outcome, &decision.fallback) {
            (Outcome::Command(c), None) => TickOutcome::Command {
                target_pose: pose_to_ur(&c.target_pose()),
            },
            (Outcome::Command(c), Some(f)) => {
                self.report.fallbacks += 1;
                TickOutcome::Fallback {
                    fallback: f.used.map_or("none".into(), |k| json_name(&k)),
                    reason: f.reason.clone(),
                    target_pose: Some(pose_to_ur(&c.target_pose())),
                }
            }
            (Outcome::SafeStop { reason }, _) => TickOutcome::Fallback {
                fallback: "safe_stop".into(),
                reason: reason.clone(),
                target_pose: None,
            },
        };
        let tilt = self.tilt(r);
        self.report.max_measured_force_n = self.report.max_measured_force_n.max(r.axial_force_n);
        self.report.max_tilt_deg = self.report.max_tilt_deg.max(tilt.to_degrees());
        let request = FilterRequest {
            state: state.clone(),
            limits: self.limits.clone(),
            settings: self.settings.clone(),
            nominal: Nominal::Step(nominal),
        };
        let record = TickRecord {
            tick: self.tick,
            robot_time_ns: robot_ns(r.robot.timestamp_s),
            supervisor_state: self.state.name().into(),
            request: serde_json::to_value(&request).unwrap_or_default(),
            decision: serde_json::to_value(decision).unwrap_or_default(),
            verifier: VerifierVerdict {
                passed: decision.verification.passed,
                violations: decision
                    .verification
                    .failures()
                    .iter()
                    .map(json_name)
                    .collect(),
            },
            interventions,
            outcome,
            measured: TickMeasurements {
                force_n: r.axial_force_n,
                surface_distance_m: r.surface_distance_m,
                tilt_rad: tilt,
            },
        };
        self.log(record);
        self.tick += 1;
    }

    /// Takes a chunk that has arrived (or, in lock-step, waits for one that is due).
    fn end(&mut self, reason: &str) {
        if self.state != SupervisorState::Done && self.state.can_go(SupervisorState::Done) {
            self.transition(SupervisorState::Done, reason);
        }
        self.driver.stop();
        self.report.end_reason = reason.into();
    }

    fn finish(mut self, wall: Instant) -> Result<SessionReport, SessionError> {
        let s = &self.samples;
        self.report.latency = LatencyReport {
            sensors: Percentiles::of(&s.sensors),
            filter: Percentiles::of(&s.filter),
            log: Percentiles::of(&s.log),
            driver: Percentiles::of(&s.driver),
            total: Percentiles::of(&s.total),
            chunk_filter: Percentiles::of(&s.chunk_filter),
            capture: Percentiles::of(&s.capture),
            inference: Percentiles::of(&s.inference),
        };
        if self.truth.is_some() && self.report.success.is_none() {
            self.report.success = Some(false);
        }
        self.report.final_state = self.state.name().into();
        self.report.wall_s = wall.elapsed().as_secs_f64();
        let end_ns = self.now_ns();
        self.report.robot_time_s = self.now_s();
        let reason = self.report.end_reason.clone();
        // Closing the driver ends the state stream and with it the recorder thread.
        self.driver.close();
        if let Some(recorder) = self.recorder.take() {
            let _ = recorder.join();
        }
        if let Some(view) = self.live_view.take() {
            // The recorder has ended, so the tick loop holds the only reference.
            self.report.live_view = Arc::try_unwrap(view).ok().map(LiveView::finish);
        }
        let writer = Arc::try_unwrap(self.writer)
            .map_err(|_| SessionError::Audit("the audit writer is still shared".into()))?;
        // A writer that failed during the session (disk full) cannot write its end; the
        // report says so and the file stays verifiable up to its last checkpoint.
        if let Err(e) = writer.finish(&reason, end_ns) {
            self.report.faults.push(FaultSeen {
                robot_time_s: self.report.robot_time_s,
                source: "audit".into(),
                code: "finish_failed".into(),
                message: e.to_string(),
            });
            self.report.end_reason = format!("{reason}; audit log not finished: {e}");
        }
        Ok(self.report)
    }
}

/// Hands `entry` to the audit writer and, when `shown`, offers a copy to the live view. In
/// lock-step the robot clock waits for us, so waiting for room in the writer's queue costs
/// nothing; in real time a full queue is refused (an audit fault: the arm stops), never a stall.
fn record(
    writer: &SessionWriter,
    live_view: Option<&LiveView>,
    lock_step: bool,
    entry: Entry,
    shown: bool,
) -> Result<(), audit_logs::LogError> {
    if shown {
        live_view::offer(live_view, &entry);
    }
    if lock_step {
        writer.log_wait(entry)
    } else {
        writer.log(entry)
    }
}

/// The live view shows every this-many-th robot state (50 Hz of the robot's 500 Hz: a smooth
/// plot without crowding the tick records out of its queue).
const LIVE_VIEW_ROBOT_STATE_EVERY: u64 = 10;

/// The robot state recorder: logs every state package (blocking for room in lock-step, where
/// the robot clock waits; refusing when full in real time, which then stops the arm), offers
/// some to the live view, and passes each on to the tick loop.
fn spawn_recorder(
    source: Receiver<RobotState>,
    writer: Arc<SessionWriter>,
    live_view: Option<Arc<LiveView>>,
    log_states: bool,
    lock_step: bool,
    failed: Arc<AtomicBool>,
) -> std::io::Result<(Receiver<RobotState>, std::thread::JoinHandle<()>)> {
    let (tx, rx) = std::sync::mpsc::channel();
    let handle = std::thread::Builder::new()
        .name("robot-state-recorder".into())
        .spawn(move || {
            let mut received = 0u64;
            while let Ok(s) = source.recv() {
                received += 1;
                if log_states && !failed.load(Ordering::Relaxed) {
                    let state = Entry::from(RobotStateRecord {
                        robot_time_ns: robot_ns(s.timestamp_s),
                        q_rad: s.q,
                        qd_rad_s: s.qd,
                        tcp_pose: pose_to_ur(&s.tcp_pose),
                        tcp_wrench: s.tcp_force,
                        robot_mode: s.robot_mode,
                        safety_mode: s.safety_mode,
                    });
                    let shown = received.is_multiple_of(LIVE_VIEW_ROBOT_STATE_EVERY);
                    let logged = record(&writer, live_view.as_deref(), lock_step, state, shown);
                    if logged.is_err() {
                        failed.store(true, Ordering::Relaxed);
                    }
                }
                if tx.send(s).is_err() {
                    break;
                }
            }
        })?;
    Ok((rx, handle))
}

/// Longest robot time a scripted state may take, s (none for the scan and hold, which have
/// their own limits).
fn scripted_time_limit_s(state: SupervisorState) -> Option<f64> {
    match state {
        SupervisorState::Survey | SupervisorState::Approach | SupervisorState::Contact => {
            Some(SCRIPTED_STATE_LIMIT_S)
        }
        SupervisorState::Retract => Some(SCRIPTED_STATE_LIMIT_S / 2.0),
        _ => None,
    }
}

fn fault_code(f: &hw_ur7e::Fault) -> &'static str {
    use hw_ur7e::Fault::*;
    match f {
        SafetyStop { .. } => "protective_stop",
        ProgramNotRunning => "program_not_running",
        ProgramStop(_) => "program_stop",
        ForceReflex { .. } => "force_reflex",
        StaleState { .. } => "stale_state",
        Tracking { .. } => "tracking",
        CommandDeadline { .. } => "command_deadline",
        JointLimit { .. } => "joint_limit",
        InvalidTarget(_) => "invalid_target",
        Connection(_) => "connection",
    }
}

/// The serde name of a unit enum value.
fn json_name(value: &impl Serialize) -> String {
    match serde_json::to_value(value) {
        Ok(serde_json::Value::String(s)) => s,
        Ok(other) => other.to_string(),
        Err(_) => "unknown".into(),
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// SHA-256 of each observation input, by name.
fn digests(o: &Observation) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    let mut put = |name: &str, bytes: &[u8]| {
        out.insert(name.to_string(), hex(&Sha256::digest(bytes)));
    };
    put("prompt", o.prompt.as_bytes());
    let state: Vec<u8> = o.state.iter().flat_map(|v| v.to_le_bytes()).collect();
    put("state", &state);
    let wrench: Vec<u8> = o.wrench.iter().flat_map(|v| v.to_le_bytes()).collect();
    put("wrench", &wrench);
    for (name, image) in [
        ("side_camera", &o.side_camera),
        ("wrist_camera", &o.wrist_camera),
        ("ultrasound", &o.ultrasound),
    ] {
        if let Some(i) = image {
            put(name, &i.data);
        }
    }
    out
}

/// The current UTC time, RFC 3339.
pub fn utc_now() -> String {
    let ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    audit_logs::writer::rfc3339_utc(ns)
}
