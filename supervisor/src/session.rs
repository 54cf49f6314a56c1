//! One scanning session: the state machine and the 15 Hz tick loop on robot time.
//!
//! Each tick (DESIGN.md section 3; `session/tick.rs`): wait for the robot state at the tick's
//! robot time (every state package on the way goes to the audit log, `session/recorder.rs`);
//! take operator commands; move the chunk pipeline on (`session/pipeline.rs`: images captured,
//! observation sent, chunk validated, chunk QP, merge into the plan; the slow parts on their own
//! threads); pick the state's nominal step (scripted motion or the plan's target); run the tick
//! QP and the verifier; log the decision; send the verified command or stop the arm. A fault
//! anywhere stops the arm and waits for the operator. Preflight and the survey are in
//! `session/preflight.rs`, the report in `session/report.rs`.

use crate::TICK_S;
use crate::chunks::ChunkPlan;
use crate::config::SessionConfig;
use crate::inference::{InferenceError, InferenceWorker};
use crate::live_view::{self, LiveView, LiveViewReport};
use crate::motion::{self, StepLimits};
use crate::offload::Offload;
use crate::operator::{Operator, OperatorCommand, StatusView};
use crate::registration::{
    ARM_MASK_MARGIN_M, ArmMask, FIT_REGION_SCALE, PROBE_MASK_RADIUS_M, Region, skin_points,
};
use crate::robot_ns;
use crate::sensors::{DepthView, Frames, GroundTruth, SensorError, Sensors};
use crate::state::SupervisorState;
use crate::survey::{self, NormalErrorBudget, NormalEstimate, SkinModel};
use audit_logs::{
    ChunkRecord, Entry, FaultRecord, LogLine, OperatorAction, RawImage, RobotStateRecord,
    SessionWriter, StateTransition, TickMeasurements, TickOutcome, TickRecord, Time,
    VerifierVerdict, topics,
};
use hw_ur7e::kinematics::pose_to_ur;
use hw_ur7e::modes::{robot_mode, safety_mode};
use hw_ur7e::{Driver, RobotState, Ur7e};
use nalgebra::{Isometry3, Vector3};
use policy_api::{ActionChunk, ActionSpace, Observation, OutputCheck, rotation};
use safety_qp::{
    Decision, FilterSettings, FilterState, JointState, Limits, NormalBound, Outcome, Pose,
    SafetyFilter, Step, StiffnessConfig, StiffnessEstimator, Wrench, angle_between, probe_axis,
};
use safety_wire::{FilterRequest, Nominal};
use serde::Serialize;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

mod pipeline;
mod preflight;
mod recorder;
mod report;
mod tick;

use recorder::{record, spawn_recorder};
pub use report::{
    ClosestView, FaultSeen, LatencyReport, Percentiles, RegistrationReport, SessionReport,
};

/// Longest wall-clock wait for the next robot state before the session calls it lost, s.
const STATE_WAIT_S: f64 = 2.0;
/// Longest approach or contact descent, s (retract: half of it).
const SCRIPTED_STATE_LIMIT_S: f64 = 40.0;
/// Safe stops after which an acknowledgement ends the session instead of retracting (a retract
/// that faults again needs the operator's hands, not another automatic try).
const MAX_SAFE_STOPS: u64 = 2;
/// Consecutive refused chunks that make a fault.
const MAX_REFUSED_CHUNKS: u32 = 3;
/// Height-map spacing of the registered surface handed to the filter, m.
const SURFACE_SPACING_M: f64 = 0.01;
/// How far inside the tilt cone the survey's viewpoints lie, deg: room for the normal's bound,
/// which is not yet known where the survey has not looked.
const SURVEY_TILT_MARGIN_DEG: f64 = 15.0;
/// How far inside the tilt cone of the registered skin the approach target must lie, deg.
const SCAN_POSE_TILT_MARGIN_DEG: f64 = 3.0;
/// Largest angle from the registered skin normal at which the supervisor's own descent to the
/// scanning force starts (`task.descend_before_scan`), deg. The descent presses along the probe
/// axis; tilted, the pressure on a flat face gathers at its lower edge, and the edge-load limit
/// (centre of pressure inside the face) stops the descent before the scanning force: the
/// safety campaign found descents stalled at 1.5-4.8 N at 20-31 deg from the true normal. Near
/// the normal the centre of pressure stays central; the policy tilts once it has contact.
const CONTACT_TILT_DEG: f64 = 5.0;
/// How many times the filter's singularity margin (`joints.singularity_margin_rad`) the
/// approach target keeps its elbow and wrist 2 from singular: the rest is room for the
/// descent's few millimetres into the skin and the scan's motion about the target, which the
/// filter's rows then bound.
const SINGULAR_CLEARANCE_FACTOR: f64 = 2.0;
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
    /// Tick whose images were last logged.
    frames_logged_tick: Option<u64>,
    /// Recording perturbations of the scan's targets (`[perturbation]`).
    perturbation: Option<crate::perturbation::Perturbation>,
    /// This tick's target from the plan, before any perturbation (scan only).
    plan_target: Option<Isometry3<f64>>,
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
    let perturbation = parts
        .config
        .perturbation
        .as_ref()
        .map(|p| crate::perturbation::Perturbation::new(p, parts.config.policy.seed));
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
        frames_logged_tick: None,
        perturbation,
        plan_target: None,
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
            self.audit_refused(&e.to_string());
        }
    }

    /// The audit trail cannot take a record: stop the arm, raise the fault and log nothing
    /// more (the tick loop then ends the session).
    fn audit_refused(&mut self, why: &str) {
        self.audit_failed = true;
        self.driver.stop();
        self.note_fault("audit", "log_refused", why);
        self.operator
            .notify(&format!("audit log refused a record ({why}): arm stopped"));
    }

    /// `value` as JSON for a record. One that cannot be written as JSON is an audit failure
    /// ([`Self::audit_refused`]): the arm stops and no record holding it is logged (the null
    /// returned then is never written).
    fn audit_json(&mut self, value: &impl Serialize) -> serde_json::Value {
        serde_json::to_value(value).unwrap_or_else(|e| {
            self.audit_refused(&format!("a record is not serialisable as JSON: {e}"));
            serde_json::Value::Null
        })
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

    /// Records a fault and enters Fault then SafeStop: the arm stops where it is and, if the
    /// probe presses on the patient, the driver lifts it along its axis until it no longer does
    /// ([`Driver::withdraw`]), so that breathing or a moving patient cannot press into a held
    /// probe while the operator is awaited.
    fn fault(&mut self, source: &str, code: &str, message: String) {
        if matches!(
            self.state,
            SupervisorState::Fault | SupervisorState::SafeStop | SupervisorState::Done
        ) {
            return;
        }
        self.driver.withdraw();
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
