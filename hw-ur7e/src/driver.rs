//! The 500 Hz driver: one cycle per RTDE state package. Each cycle it parses the state, runs the
//! fast monitors (robot safety mode, program status, force reflex, stale state, tracking error,
//! joint limits), interpolates from the last verified pose target toward the newest one, solves
//! inverse kinematics nearest the last command, and writes joint targets, a fresh heartbeat and
//! the mode to our control program's input registers.
//!
//! The only motion API is [`Driver::command`] with a [`safety_qp::VerifiedCommand`]. The driver
//! moves the arm on its own in two ways only, both safe without the verifier:
//!
//! - **stopping** (after [`Driver::stop`], any fault, or the command deadline): mode HOLD, in which
//!   the control program decelerates the arm with `stopj` at
//!   [`contract::STOP_DECEL_RAD_S2`](crate::contract::STOP_DECEL_RAD_S2). A stop only removes
//!   kinetic energy, never adds a new direction of motion;
//! - **the back-off**: along the probe axis away from the patient at
//!   [`DriverConfig::back_off_speed_m_s`], in steps of [`DriverConfig::back_off_m`], step after
//!   step while the contact force at a step's end is still over
//!   [`DriverConfig::back_off_release_n`], at most [`BACK_OFF_MAX_M`] in all. The force reflex
//!   starts it, and so does [`Driver::withdraw`] (a stop that lifts the probe off the patient).
//!   It moves away from the only thing the probe presses on and lowers the contact force; a
//!   patient who keeps pushing into the probe keeps it going. [`Driver::stop`] does not cut it
//!   short. The joint-limit, joint-step and tracking monitors still apply to it.
//!
//! **Command deadline.** While tracking, the supervisor must send a new command within
//! [`DriverConfig::command_deadline_s`] of the previous one (monotonic time against a real-time
//! robot, robot time with `lock_step`). Past the deadline the driver latches
//! [`Fault::CommandDeadline`] and stops, so that a stalled supervisor never leaves the arm
//! servoing unwatched. A supervisor that means to stand still calls [`Driver::stop`].
//!
//! **Receipt time.** Every [`RobotState`] carries [`RobotState::received_mono_ns`], the
//! monotonic time the cycle thread read it; [`Driver::measurement_age_s`] is a state's age now.
//!
//! Every fault latches: motion resumes only after a deliberate [`Driver::rearm`], never on its
//! own.

use std::net::{SocketAddr, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Vector3};
use serde::{Deserialize, Serialize};

use crate::contract::{self, INPUT_NAMES, Mode, Status};
use crate::dashboard::{DashboardClient, DashboardError, upload_program};
use crate::kinematics::{Joints, KinematicsError, ProbeTool, Ur7e, interpolate_pose, pose_from_ur};
use crate::modes::{runtime_state, safety_mode};
use crate::rtde::protocol::{MessageLevel, RtdeError};
use crate::rtde::{ClientOptions, Recipe, RtdeClient, Value};

/// Variables the driver reads each cycle, in recipe order.
pub const OUTPUT_NAMES: [&str; 18] = [
    "timestamp",
    "actual_q",
    "actual_qd",
    "target_q",
    "actual_TCP_pose",
    "actual_TCP_speed",
    "actual_TCP_force",
    "robot_mode",
    "safety_mode",
    "safety_status",
    "runtime_state",
    "robot_status_bits",
    "safety_status_bits",
    "speed_scaling",
    "target_speed_fraction",
    "output_int_register_24",
    "output_int_register_25",
    "output_int_register_26",
];

/// Largest force-reflex back-off accepted in [`DriverConfig::back_off_m`], m.
pub const BACK_OFF_MAX_M: f64 = 0.05;

/// Nanoseconds on this process's monotonic clock: since a fixed instant taken once per process
/// (the first call, or the first [`Driver::connect`]). Comparable across threads and drivers of
/// one process, meaningless across processes or runs.
pub fn monotonic_ns() -> u64 {
    mono_ns_at(Instant::now())
}

fn mono_epoch() -> Instant {
    static EPOCH: OnceLock<Instant> = OnceLock::new();
    *EPOCH.get_or_init(Instant::now)
}

fn mono_ns_at(t: Instant) -> u64 {
    u64::try_from(t.saturating_duration_since(mono_epoch()).as_nanos()).unwrap_or(u64::MAX)
}

fn ns_to_s(ns: u64) -> f64 {
    // Exact to the nanosecond below 2^53 ns (104 days).
    ns as f64 * 1e-9
}

/// Driver configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DriverConfig {
    /// Robot host name or address.
    pub host: String,
    /// RTDE port.
    pub rtde_port: u16,
    /// Secondary interface port (program upload).
    pub secondary_port: u16,
    /// Dashboard port.
    pub dashboard_port: u16,
    /// The probe tool (must match the TCP configured on the robot).
    pub tool: ProbeTool,
    /// Driver force reflex on the TCP force magnitude, N.
    pub reflex_force_n: f64,
    /// The control program's own reflex threshold, N (written to its register).
    pub program_reflex_force_n: f64,
    /// Largest gap between consecutive state packages in robot time, s.
    pub stale_robot_s: f64,
    /// Longest socket silence before the state is stale, s (wall clock).
    pub stale_wall_s: f64,
    /// Largest difference between commanded and actual joints, rad.
    pub tracking_error_rad: f64,
    /// Margin kept from the joint position limits, rad.
    pub joint_margin_rad: f64,
    /// Time to reach each new target (one 15 Hz tick), s.
    pub target_period_s: f64,
    /// One step of the back-off, m (0 to [`BACK_OFF_MAX_M`]; 0: no back-off).
    pub back_off_m: f64,
    /// Back-off speed, m/s. Default 0.04 m/s: under the filter's free-space speed limit
    /// (DESIGN.md, 0.05 m/s), so that the back-off is never faster than a verified motion,
    /// with 0.01 m/s left for the servo's blend when it starts while the arm still moves
    /// (a verified motion in contact is at most 0.015 m/s, and sqrt(0.04² + 0.015²) = 0.043).
    pub back_off_speed_m_s: f64,
    /// The back-off goes on, step after step, while the contact force at a step's end is over
    /// this, N (below [`Self::reflex_force_n`]). Default 2 N: light contact, under the 5 N
    /// lower end of the scanning force (DESIGN.md).
    pub back_off_release_n: f64,
    /// Longest silence between commands while tracking, s: past it the driver stops the arm
    /// and latches [`Fault::CommandDeadline`]. Measured on the monotonic clock from the
    /// command's arrival to a state's receipt; with `lock_step` on the robot clock from the
    /// state the command was taken at (a lock-step clock stands still while the supervisor
    /// computes, so wall time there says nothing). Must be positive, finite and longer than
    /// `target_period_s`. Default 0.2 s: three ticks at 15 Hz, so two late or lost ticks are
    /// tolerated and a third is not.
    pub command_deadline_s: f64,
    /// Largest joint speed the driver commands, rad/s.
    pub max_joint_speed_rad_s: f64,
    /// Time allowed for connecting, uploading and arming, s.
    pub startup_timeout_s: f64,
    /// Lock-step twins only (absent: a real-time robot, and never set against a real robot):
    /// the driver's hooks into a robot clock that waits for it.
    pub lock_step: Option<LockStep>,
}

/// The driver's hooks into a lock-step twin's clock, all in one place so that none can be set
/// without the others' premise (a clock that waits for the driver).
///
/// While tracking, the driver holds the robot clock at each tick boundary (every
/// [`DriverConfig::target_period_s`] of robot time) until the next command arrives, so that a
/// run is reproducible however slow the supervisor is; the command deadline and the
/// measurement age are taken on the robot clock.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LockStep {
    /// Longest wall-clock wait for a command at a tick boundary before cycling on, s.
    pub tick_timeout_s: f64,
    /// The robot clock starts held at 0 and runs only as far as [`Driver::gate_clock`] lets
    /// it, so that a run is reproducible however long its supervisor's checks take on the
    /// wall clock.
    pub clock_gate: bool,
}

impl Default for LockStep {
    fn default() -> Self {
        Self {
            tick_timeout_s: 1.0,
            clock_gate: false,
        }
    }
}

impl Default for DriverConfig {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            rtde_port: 30004,
            secondary_port: 30002,
            dashboard_port: 29999,
            tool: ProbeTool::default(),
            reflex_force_n: 25.0,
            program_reflex_force_n: 30.0,
            stale_robot_s: 0.010,
            stale_wall_s: 0.010,
            tracking_error_rad: 0.05,
            joint_margin_rad: 0.02,
            target_period_s: 1.0 / 15.0,
            back_off_m: 0.005,
            back_off_speed_m_s: 0.04,
            back_off_release_n: 2.0,
            command_deadline_s: 3.0 / 15.0,
            max_joint_speed_rad_s: 1.0,
            startup_timeout_s: 5.0,
            lock_step: None,
        }
    }
}

impl DriverConfig {
    /// Whether the robot clock is gated ([`LockStep::clock_gate`]).
    fn clock_gated(&self) -> bool {
        self.lock_step.as_ref().is_some_and(|l| l.clock_gate)
    }

    /// The default config for the controller at `address` with `tool` as its TCP.
    pub fn for_controller(address: &crate::ControllerAddress, tool: ProbeTool) -> Self {
        Self {
            host: address.host.clone(),
            rtde_port: address.rtde_port,
            secondary_port: address.secondary_port,
            dashboard_port: address.dashboard_port,
            tool,
            ..Self::default()
        }
    }

    fn addr(&self, port: u16) -> Result<SocketAddr, DriverError> {
        (self.host.as_str(), port)
            .to_socket_addrs()
            .map_err(|e| DriverError::Config(format!("host `{}`: {e}", self.host)))?
            .next()
            .ok_or_else(|| DriverError::Config(format!("host `{}` resolves to nothing", self.host)))
    }

    pub(crate) fn validate(&self) -> Result<(), DriverError> {
        let checks = [
            ("reflex_force_n", self.reflex_force_n),
            ("program_reflex_force_n", self.program_reflex_force_n),
            ("stale_robot_s", self.stale_robot_s),
            ("stale_wall_s", self.stale_wall_s),
            ("tracking_error_rad", self.tracking_error_rad),
            ("target_period_s", self.target_period_s),
            ("back_off_speed_m_s", self.back_off_speed_m_s),
            ("back_off_release_n", self.back_off_release_n),
            ("max_joint_speed_rad_s", self.max_joint_speed_rad_s),
            ("startup_timeout_s", self.startup_timeout_s),
            ("command_deadline_s", self.command_deadline_s),
        ];
        for (name, v) in checks {
            if !(v.is_finite() && v > 0.0) {
                return Err(DriverError::Config(format!(
                    "{name} must be positive, got {v}"
                )));
            }
        }
        if let Some(lock_step) = &self.lock_step
            && !(lock_step.tick_timeout_s.is_finite() && lock_step.tick_timeout_s > 0.0)
        {
            return Err(DriverError::Config(format!(
                "lock_step.tick_timeout_s must be positive, got {}",
                lock_step.tick_timeout_s
            )));
        }
        if self.command_deadline_s <= self.target_period_s {
            return Err(DriverError::Config(format!(
                "command_deadline_s ({} s) must be longer than target_period_s ({} s)",
                self.command_deadline_s, self.target_period_s
            )));
        }
        if self.back_off_release_n >= self.reflex_force_n {
            return Err(DriverError::Config(format!(
                "back_off_release_n ({} N) must be below reflex_force_n ({} N)",
                self.back_off_release_n, self.reflex_force_n
            )));
        }
        if !((0.0..=BACK_OFF_MAX_M).contains(&self.back_off_m) && self.joint_margin_rad >= 0.0) {
            return Err(DriverError::Config(format!(
                "back_off_m must lie in [0, {BACK_OFF_MAX_M}] m and joint_margin_rad be >= 0"
            )));
        }
        Ok(())
    }
}

/// A latched fault.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub enum Fault {
    /// The robot's safety system stopped the arm (protective stop or worse).
    SafetyStop {
        /// RTDE safety mode.
        safety_mode: i32,
    },
    /// Our program is not running.
    ProgramNotRunning,
    /// Our program stopped the arm (watchdog, reflex, rejected target).
    ProgramStop(Status),
    /// The driver's force reflex tripped (the driver backs off along the probe axis).
    ForceReflex {
        /// Force magnitude, N.
        force_n: f64,
    },
    /// State packages stopped or skipped.
    StaleState {
        /// Gap, s.
        gap_s: f64,
    },
    /// The arm did not follow the command.
    Tracking {
        /// Largest joint error, rad.
        error_rad: f64,
    },
    /// A joint came within the margin of its limit.
    JointLimit {
        /// Joint index.
        joint: usize,
    },
    /// A target the driver could not follow safely (unreachable, joint jump, limits).
    InvalidTarget(String),
    /// No command arrived within [`DriverConfig::command_deadline_s`] while tracking (the
    /// driver stops the arm).
    CommandDeadline {
        /// Time since the last command, s (monotonic, or robot time with `lock_step`).
        silent_s: f64,
    },
    /// The RTDE connection failed.
    Connection(String),
}

/// Driver errors.
#[derive(Debug, thiserror::Error)]
pub enum DriverError {
    /// Bad configuration.
    #[error("driver config: {0}")]
    Config(String),
    /// RTDE failure.
    #[error(transparent)]
    Rtde(#[from] RtdeError),
    /// Dashboard failure.
    #[error(transparent)]
    Dashboard(#[from] DashboardError),
    /// Socket failure (program upload).
    #[error("driver I/O: {0}")]
    Io(#[from] std::io::Error),
    /// A fault is latched; motion needs a deliberate re-arm.
    #[error("driver faulted ({0:?}): re-arm required")]
    Faulted(Fault),
    /// The robot or the program is not ready.
    #[error("robot not ready: {0}")]
    NotReady(String),
    /// Timed out.
    #[error("timed out: {0}")]
    Timeout(String),
    /// A command older than one already accepted.
    #[error("command for tick {tick} is not newer than tick {last}")]
    StaleCommand {
        /// The command's tick.
        tick: u64,
        /// The newest accepted tick.
        last: u64,
    },
    /// Kinematics failure.
    #[error(transparent)]
    Kinematics(#[from] KinematicsError),
}

/// The robot state of one cycle.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RobotState {
    /// Robot time, s.
    pub timestamp_s: f64,
    /// Actual joints, rad.
    pub q: Joints,
    /// Actual joint speeds, rad/s.
    pub qd: Joints,
    /// The controller's joint targets, rad.
    pub target_q: Joints,
    /// TCP pose reported by the robot, base frame.
    pub tcp_pose: Isometry3<f64>,
    /// TCP speed (m/s, rad/s), base frame.
    pub tcp_speed: [f64; 6],
    /// TCP wrench (N, N·m), base frame.
    pub tcp_force: [f64; 6],
    /// Robot mode.
    pub robot_mode: i32,
    /// Safety mode.
    pub safety_mode: i32,
    /// Safety status.
    pub safety_status: i32,
    /// Runtime state.
    pub runtime_state: u32,
    /// Robot status bits.
    pub robot_status_bits: u32,
    /// Safety status bits.
    pub safety_status_bits: u32,
    /// Speed scaling.
    pub speed_scaling: f64,
    /// Target speed fraction.
    pub target_speed_fraction: f64,
    /// Our program's status.
    pub program_status: Status,
    /// Heartbeat echoed by the program.
    pub heartbeat_echo: i32,
    /// Contract version reported by the program.
    pub contract_version: i32,
    /// When the driver's cycle thread read this package off the socket, ns on this process's
    /// monotonic clock ([`monotonic_ns`]). Not reproducible across runs: keep it out of records
    /// that a replay compares. See [`Driver::measurement_age_s`].
    pub received_mono_ns: u64,
}

impl RobotState {
    /// Force magnitude at the TCP, N.
    pub fn force_n(&self) -> f64 {
        Vector3::new(self.tcp_force[0], self.tcp_force[1], self.tcp_force[2]).norm()
    }

    fn parse(values: &[Value]) -> Result<Self, RtdeError> {
        let bad = |i: usize| {
            RtdeError::Unexpected(format!(
                "state field {} has the wrong type",
                OUTPUT_NAMES[i]
            ))
        };
        let d = |i: usize| match values.get(i) {
            Some(Value::Double(v)) => Ok(*v),
            _ => Err(bad(i)),
        };
        let v6 = |i: usize| match values.get(i) {
            Some(Value::Vector6d(v)) => Ok(*v),
            _ => Err(bad(i)),
        };
        let i32_ = |i: usize| match values.get(i) {
            Some(Value::Int32(v)) => Ok(*v),
            _ => Err(bad(i)),
        };
        let u32_ = |i: usize| match values.get(i) {
            Some(Value::Uint32(v)) => Ok(*v),
            _ => Err(bad(i)),
        };
        let s = Self {
            timestamp_s: d(0)?,
            q: v6(1)?,
            qd: v6(2)?,
            target_q: v6(3)?,
            tcp_pose: pose_from_ur(&v6(4)?),
            tcp_speed: v6(5)?,
            tcp_force: v6(6)?,
            robot_mode: i32_(7)?,
            safety_mode: i32_(8)?,
            safety_status: i32_(9)?,
            runtime_state: u32_(10)?,
            robot_status_bits: u32_(11)?,
            safety_status_bits: u32_(12)?,
            speed_scaling: d(13)?,
            target_speed_fraction: d(14)?,
            program_status: Status::from_code(i32_(15)?),
            heartbeat_echo: i32_(16)?,
            contract_version: i32_(17)?,
            received_mono_ns: 0,
        };
        let finite = s.timestamp_s.is_finite()
            && s.q
                .iter()
                .chain(&s.qd)
                .chain(&s.tcp_force)
                .all(|v| v.is_finite());
        if !finite {
            return Err(RtdeError::Unexpected("non-finite robot state".into()));
        }
        Ok(s)
    }
}

/// Something the driver did or saw, stamped with robot time.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DriverEvent {
    /// Robot time, s (0 before the first state).
    pub time_s: f64,
    /// What happened.
    pub what: String,
}

/// Straight-line pose interpolation in robot time.
#[derive(Clone, Copy, Debug)]
struct Segment {
    from: Isometry3<f64>,
    to: Isometry3<f64>,
    t0_s: f64,
    duration_s: f64,
}

impl Segment {
    fn at(&self, t_s: f64) -> Isometry3<f64> {
        interpolate_pose(&self.from, &self.to, (t_s - self.t0_s) / self.duration_s)
    }
    fn done(&self, t_s: f64) -> bool {
        t_s >= self.t0_s + self.duration_s
    }
}

#[derive(Clone, Copy, Debug)]
enum Plan {
    /// Mode HOLD.
    Hold,
    /// Servo along a segment toward a verified target.
    Track(Segment),
    /// Servo along a step of the back-off; `total_m` is the back-off's distance so far,
    /// this step's included.
    Retract { seg: Segment, total_m: f64 },
    /// Mode ZERO_FT until the program reports FT_ZEROED.
    ZeroFt,
}

struct Core {
    plan: Plan,
    fault: Option<Fault>,
    /// Program armed (READY seen after upload or re-arm).
    armed: bool,
    state: Option<RobotState>,
    last_cmd_q: Option<Joints>,
    last_tick: Option<u64>,
    heartbeat: i32,
    events: Vec<DriverEvent>,
    subscribers: Vec<SyncSender<RobotState>>,
    lossless_subscribers: Vec<SyncSender<RobotState>>,
    latencies_ns: Vec<u32>,
    latency_next: usize,
    cycles: u64,
    /// Segment start whose tick-sync wait timed out (do not wait on it again).
    next_tick_s: Option<f64>,
    /// With `lock_step`: the robot time the clock may run to (see [`Driver::gate_clock`]);
    /// `None` once a gate wait timed out.
    clock_gate_s: Option<f64>,
    /// Robot time the current protective stop began.
    protective_since_s: Option<f64>,
    /// Monotonic time the last command was taken, ns.
    commanded_at_ns: u64,
    #[cfg(test)]
    stall: Option<Duration>,
}

const LATENCY_SAMPLES: usize = 1 << 16;

struct Inner {
    cfg: DriverConfig,
    kin: Ur7e,
    core: Mutex<Core>,
    changed: Condvar,
    stop: AtomicBool,
    /// A cycle thread is running on a live connection (false once it has ended).
    cycling: AtomicBool,
}

impl Inner {
    fn core(&self) -> MutexGuard<'_, Core> {
        self.core.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// A connected driver. Dropping it stops the cycle thread (the program's watchdog then stops the
/// arm within 50 ms).
pub struct Driver {
    inner: Arc<Inner>,
    /// The cycle thread; it hands its RTDE client back when it ends, for a reconnect.
    thread: Mutex<Option<JoinHandle<RtdeClient>>>,
    secondary: SocketAddr,
    dashboard: SocketAddr,
}

impl Core {
    fn event(&mut self, what: String) {
        let time_s = self.state.as_ref().map_or(0.0, |s| s.timestamp_s);
        tracing::info!(time_s, %what, "driver");
        self.events.push(DriverEvent { time_s, what });
    }

    fn trip(&mut self, fault: Fault) {
        if self.fault.is_none() {
            self.event(format!("fault: {fault:?}"));
            self.fault = Some(fault);
        }
    }
}

impl Driver {
    /// Connect to the robot (RTDE v2 with v1 fallback, 500 Hz recipe, input registers), start
    /// the cycle thread, upload the control program and wait until it reports READY.
    pub fn connect(cfg: DriverConfig) -> Result<Driver, DriverError> {
        cfg.validate()?;
        mono_epoch();
        let rtde = cfg.addr(cfg.rtde_port)?;
        let secondary = cfg.addr(cfg.secondary_port)?;
        let dashboard = cfg.addr(cfg.dashboard_port)?;
        let startup = Duration::from_secs_f64(cfg.startup_timeout_s);
        let opts = ClientOptions {
            connect_timeout: startup,
            read_timeout: startup.min(Duration::from_secs(2)),
        };
        let mut client = RtdeClient::connect_negotiated(rtde, opts)?;
        let version = client.controller_version()?;
        if version.major < 5 {
            return Err(DriverError::NotReady(format!(
                "controller version {version:?} is not an e-Series controller"
            )));
        }
        let outputs = client.setup_outputs(&OUTPUT_NAMES, 500.0)?;
        let inputs = client.setup_inputs(&INPUT_NAMES)?;
        client.start()?;
        client.set_read_timeout(Duration::from_secs_f64(cfg.stale_wall_s))?;
        let kin = Ur7e::with_probe(&cfg.tool);
        let inner = Arc::new(Inner {
            kin,
            core: Mutex::new(Core {
                plan: Plan::Hold,
                fault: None,
                armed: false,
                state: None,
                last_cmd_q: None,
                last_tick: None,
                heartbeat: 0,
                events: Vec::new(),
                subscribers: Vec::new(),
                lossless_subscribers: Vec::new(),
                latencies_ns: Vec::with_capacity(LATENCY_SAMPLES),
                latency_next: 0,
                cycles: 0,
                next_tick_s: None,
                clock_gate_s: cfg.clock_gated().then_some(0.0),
                protective_since_s: None,
                commanded_at_ns: 0,
                #[cfg(test)]
                stall: None,
            }),
            changed: Condvar::new(),
            stop: AtomicBool::new(false),
            cycling: AtomicBool::new(false),
            cfg,
        });
        let thread = spawn_cycle(&inner, client, outputs, inputs)?;
        let driver = Driver {
            inner,
            thread: Mutex::new(Some(thread)),
            secondary,
            dashboard,
        };
        driver.wait_for(startup, "first state package", |c| c.state.is_some())?;
        driver.upload_and_arm(startup)?;
        Ok(driver)
    }

    fn wait_for(
        &self,
        timeout: Duration,
        what: &str,
        f: impl Fn(&Core) -> bool,
    ) -> Result<(), DriverError> {
        let deadline = Instant::now() + timeout;
        let mut core = self.inner.core();
        loop {
            if f(&core) {
                return Ok(());
            }
            // A gated lock-step clock runs one state at a time while we wait, so that it
            // stops on the very state that satisfies us (see `gate_clock`).
            let latest = core.state.as_ref().map_or(0.0, |s| s.timestamp_s);
            if let Some(gate) = core.clock_gate_s.as_mut() {
                *gate = gate.max(latest + 1e-6);
                self.inner.changed.notify_all();
            }
            if let Some(Fault::Connection(why)) = &core.fault
                && !self.inner.cycling.load(Ordering::SeqCst)
            {
                return Err(DriverError::NotReady(format!(
                    "waiting for {what}: connection failed: {why}"
                )));
            }
            let now = Instant::now();
            if now >= deadline {
                let last = core
                    .events
                    .last()
                    .map(|e| e.what.clone())
                    .unwrap_or_default();
                return Err(DriverError::Timeout(format!(
                    "waiting for {what} (last event: {last})"
                )));
            }
            core = self
                .inner
                .changed
                .wait_timeout(core, deadline - now)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    fn upload_and_arm(&self, timeout: Duration) -> Result<(), DriverError> {
        {
            let mut core = self.inner.core();
            core.armed = false;
            core.plan = Plan::Hold;
            core.event("uploading control program".into());
        }
        upload_program(self.secondary, contract::PROGRAM, timeout)?;
        self.wait_for(timeout, "control program READY", |c| {
            c.state.as_ref().is_some_and(|s| {
                s.program_status == Status::Ready
                    && s.runtime_state == runtime_state::PLAYING
                    && s.contract_version == contract::CONTRACT_VERSION
            })
        })?;
        let mut core = self.inner.core();
        core.armed = true;
        core.last_cmd_q = core.state.as_ref().map(|s| s.q);
        core.event("control program armed".into());
        Ok(())
    }

    /// The kinematic model in use.
    pub fn kinematics(&self) -> &Ur7e {
        &self.inner.kin
    }

    /// The newest robot state.
    pub fn state(&self) -> Option<RobotState> {
        self.inner.core().state.clone()
    }

    /// A stream of every cycle's state. A subscriber that falls 1024 states behind loses the
    /// newest ones until it catches up (the control loop never waits for it).
    pub fn subscribe(&self) -> Receiver<RobotState> {
        let (tx, rx) = std::sync::mpsc::sync_channel(1024);
        self.inner.core().subscribers.push(tx);
        rx
    }

    /// A stream of every cycle's state that never loses one: when the subscriber falls 1024
    /// states behind, the cycle thread waits for it. Only for lock-step twins (with
    /// `lock_step`), where the robot clock waits too; against a real robot a slow subscriber
    /// would stall the servo loop, so this refuses unless `lock_step` is set.
    pub fn subscribe_lossless(&self) -> Result<Receiver<RobotState>, DriverError> {
        if self.inner.cfg.lock_step.is_none() {
            return Err(DriverError::Config(
                "a lossless state stream needs a lock-step twin (lock_step)".into(),
            ));
        }
        let (tx, rx) = std::sync::mpsc::sync_channel(1024);
        self.inner.core().lossless_subscribers.push(tx);
        Ok(rx)
    }

    /// With [`LockStep::clock_gate`] (otherwise ignored): the robot clock runs up to the first state at or
    /// after robot time `until_s` and waits there until this is called again with a later
    /// time. A driver call that waits on the robot (connecting, zeroing, re-arm) moves the gate
    /// one state at a time until it is satisfied. The clock starts held at 0, so a lock-step
    /// run spends exactly the robot time its supervisor asks for.
    pub fn gate_clock(&self, until_s: f64) {
        if !self.inner.cfg.clock_gated() {
            return;
        }
        let mut core = self.inner.core();
        if let Some(gate) = core.clock_gate_s.as_mut() {
            *gate = gate.max(until_s);
        }
        self.inner.changed.notify_all();
    }

    /// The age of `state` now, s: what a safety check built on it must assume about how old
    /// its measurements are.
    ///
    /// Against a real-time robot: monotonic now minus the state's receipt
    /// ([`RobotState::received_mono_ns`]), so it counts every delay after the package was read
    /// (queues, the supervisor's own computation). With `lock_step` (a lock-step twin): the
    /// newest robot time this driver has seen minus the state's `timestamp_s`. The lock-step
    /// robot does not move while the supervisor computes (its clock waits at the tick
    /// boundary and the clock gate), so the wall time spent meanwhile does not age the
    /// measurement: what ages it is robot time passing, in which the arm and the patient move.
    /// Never negative; a state this driver did not receive reads as old as the process.
    pub fn measurement_age_s(&self, state: &RobotState) -> f64 {
        if self.inner.cfg.lock_step.is_some() {
            let newest_s = self
                .inner
                .core()
                .state
                .as_ref()
                .map_or(state.timestamp_s, |s| s.timestamp_s);
            (newest_s - state.timestamp_s).max(0.0)
        } else {
            ns_to_s(monotonic_ns().saturating_sub(state.received_mono_ns))
        }
    }

    /// The latched fault, if any.
    pub fn fault(&self) -> Option<Fault> {
        self.inner.core().fault.clone()
    }

    /// Events so far.
    pub fn events(&self) -> Vec<DriverEvent> {
        self.inner.core().events.clone()
    }

    /// Cycles run.
    pub fn cycles(&self) -> u64 {
        self.inner.core().cycles
    }

    /// Latencies from state received to command sent of the last cycles (up to 65536).
    pub fn cycle_latencies(&self) -> Vec<Duration> {
        self.inner
            .core()
            .latencies_ns
            .iter()
            .map(|ns| Duration::from_nanos(u64::from(*ns)))
            .collect()
    }

    /// The only motion API: move toward a target the safety verifier minted. The arm reaches
    /// its target one target period (robot time) after the command is taken, along a straight
    /// line from where it is commanded now, and holds it until the next command. The next
    /// command must follow within [`DriverConfig::command_deadline_s`], or the driver stops the
    /// arm and latches [`Fault::CommandDeadline`]; to stand still, call [`Driver::stop`].
    /// Refused while a fault is latched, before the program is armed, for a tick not newer
    /// than the last, or for an unreachable target.
    pub fn command(&self, command: safety_qp::VerifiedCommand) -> Result<(), DriverError> {
        let pose = command.target_pose();
        let r = self.command_pose(command.tick(), pose);
        if r.is_ok() {
            tracing::trace!(
                tick = command.tick(),
                limits = command.limits_hash(),
                "verified command taken"
            );
        }
        r
    }

    /// The motion core behind [`Driver::command`] (tests drive it directly with poses).
    pub(crate) fn command_pose(
        &self,
        tick: u64,
        target: Isometry3<f64>,
    ) -> Result<(), DriverError> {
        let mut core = self.inner.core();
        if let Some(f) = &core.fault {
            return Err(DriverError::Faulted(f.clone()));
        }
        if !core.armed {
            return Err(DriverError::NotReady("control program not armed".into()));
        }
        if let Some(last) = core.last_tick
            && tick <= last
        {
            return Err(DriverError::StaleCommand { tick, last });
        }
        let (Some(state), Some(q)) = (core.state.clone(), core.last_cmd_q) else {
            return Err(DriverError::NotReady("no robot state yet".into()));
        };
        // Reachability is checked now, so that a bad target is refused rather than faulting.
        self.inner.kin.ik(&target, &q)?;
        let from = match core.plan {
            Plan::Track(seg) => seg.at(state.timestamp_s),
            _ => self.inner.kin.fk(&q),
        };
        core.plan = Plan::Track(Segment {
            from,
            to: target,
            t0_s: state.timestamp_s,
            duration_s: self.inner.cfg.target_period_s,
        });
        core.last_tick = Some(tick);
        core.commanded_at_ns = monotonic_ns();
        drop(core);
        self.inner.changed.notify_all();
        Ok(())
    }

    /// Stop: hold where the arm is (the program decelerates it with `stopj`). No command is
    /// then due: the command deadline applies only while tracking. A back-off in progress goes
    /// on to its end (it moves away from the patient).
    pub fn stop(&self) {
        let mut core = self.inner.core();
        if matches!(core.plan, Plan::Retract { .. }) {
            core.event("stop requested: the back-off goes on".into());
        } else {
            core.plan = Plan::Hold;
            core.event("stop requested".into());
        }
    }

    /// Stop and lift the probe off the patient: where the contact force is over
    /// [`DriverConfig::back_off_release_n`] and the arm may move (armed, and no fault latched
    /// but a force reflex), back off along the probe axis (see the module doc) and then hold;
    /// otherwise the same as [`Driver::stop`]. A stopped arm in contact would otherwise hold
    /// the probe where breathing or a moving patient can press into it.
    pub fn withdraw(&self) {
        let mut core = self.inner.core();
        let cfg = &self.inner.cfg;
        let force_n = core.state.as_ref().map_or(0.0, RobotState::force_n);
        let may_move = core.armed
            && matches!(core.fault, None | Some(Fault::ForceReflex { .. }))
            && cfg.back_off_m > 0.0;
        if matches!(core.plan, Plan::Retract { .. }) {
            core.event("withdraw requested: the back-off goes on".into());
        } else if force_n > cfg.back_off_release_n
            && may_move
            && let Some(seg) = back_off_segment(&self.inner, &core, cfg.back_off_m)
        {
            core.plan = Plan::Retract {
                seg,
                total_m: cfg.back_off_m,
            };
            core.event(format!(
                "withdraw requested: backing off from {force_n:.1} N"
            ));
        } else {
            core.plan = Plan::Hold;
            core.event("withdraw requested: stopped".into());
        }
    }

    /// Zero the force/torque sensor (the arm must be holding still).
    pub fn zero_ft(&self, timeout: Duration) -> Result<(), DriverError> {
        {
            let mut core = self.inner.core();
            if let Some(f) = &core.fault {
                return Err(DriverError::Faulted(f.clone()));
            }
            if !matches!(core.plan, Plan::Hold) {
                return Err(DriverError::NotReady(
                    "zeroing the F/T sensor needs the arm holding".into(),
                ));
            }
            core.plan = Plan::ZeroFt;
        }
        let r = self.wait_for(timeout, "F/T zeroed", |c| {
            c.state
                .as_ref()
                .is_some_and(|s| s.program_status == Status::FtZeroed)
        });
        self.inner.core().plan = Plan::Hold;
        r?;
        self.wait_for(timeout, "READY after zeroing", |c| {
            c.state
                .as_ref()
                .is_some_and(|s| s.program_status == Status::Ready)
        })
    }

    /// Deliberate re-arm after a fault: after a lost connection, reconnect (the only way the
    /// driver ever reconnects: on the operator's acknowledgement, never by itself); unlock a
    /// protective stop through the dashboard (the robot refuses within 5 s of the stop),
    /// re-upload the program if it is not running, and wait for READY. Motion then needs a new
    /// command.
    pub fn rearm(&self, timeout: Duration) -> Result<(), DriverError> {
        let fault = {
            let mut core = self.inner.core();
            core.plan = Plan::Hold;
            core.fault.clone()
        };
        let Some(fault) = fault else { return Ok(()) };
        self.inner
            .core()
            .event(format!("re-arm requested after {fault:?}"));
        // The cycle thread ends only when the connection failed (whichever fault came first:
        // a silent link is often a stale state before it is a socket error).
        let link_lost = self
            .thread
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
            .is_none_or(JoinHandle::is_finished);
        if link_lost || matches!(fault, Fault::Connection(_)) {
            self.reconnect(timeout).map_err(|e| {
                DriverError::NotReady(format!(
                    "connection lost ({fault:?}): reconnecting failed: {e}"
                ))
            })?;
        }
        let state = self
            .inner
            .core()
            .state
            .clone()
            .ok_or_else(|| DriverError::NotReady("no robot state".into()))?;
        if state.safety_mode == safety_mode::PROTECTIVE_STOP {
            self.wait_for(timeout, "the protective stop's unlock delay", |c| {
                match (c.protective_since_s, &c.state) {
                    (Some(since), Some(s)) => {
                        s.timestamp_s + 1e-9 >= since + safety_mode::PROTECTIVE_UNLOCK_DELAY_S
                    }
                    _ => true,
                }
            })?;
            let mut dash = DashboardClient::connect(self.dashboard, timeout)?;
            dash.unlock_protective_stop()?;
            self.wait_for(timeout, "normal safety mode", |c| {
                c.state
                    .as_ref()
                    .is_some_and(|s| s.safety_mode == safety_mode::NORMAL)
            })?;
        } else if state.safety_mode != safety_mode::NORMAL {
            return Err(DriverError::NotReady(format!(
                "safety mode {} needs the operator at the robot",
                state.safety_mode
            )));
        }
        let running = self.state().is_some_and(|s| {
            s.runtime_state == runtime_state::PLAYING && s.program_status != Status::NotRunning
        });
        if running {
            self.wait_for(timeout, "program READY", |c| {
                c.state
                    .as_ref()
                    .is_some_and(|s| s.program_status == Status::Ready)
            })?;
        }
        {
            let mut core = self.inner.core();
            if !running {
                // Disarm before clearing, so the monitors do not see a stopped program as armed.
                core.armed = false;
            }
            core.fault = None;
            core.last_tick = None;
            core.last_cmd_q = core.state.as_ref().map(|s| s.q);
        }
        if running {
            let mut core = self.inner.core();
            core.armed = true;
            core.event("re-armed".into());
            Ok(())
        } else {
            self.upload_and_arm(timeout)
        }
    }

    /// After a lost connection: takes the RTDE client back from the ended cycle thread, opens a
    /// fresh connection with the same recipes, starts a new cycle thread and waits for a state
    /// package of the new connection. The fault stays set (nothing moves) until the rest of
    /// [`Driver::rearm`] clears it.
    fn reconnect(&self, timeout: Duration) -> Result<(), DriverError> {
        let mut slot = self.thread.lock().unwrap_or_else(|p| p.into_inner());
        let old = slot
            .take()
            .ok_or_else(|| DriverError::NotReady("no cycle thread".into()))?;
        let mut client = old
            .join()
            .map_err(|_| DriverError::NotReady("the cycle thread panicked".into()))?;
        client.reconnect()?;
        client.set_read_timeout(Duration::from_secs_f64(self.inner.cfg.stale_wall_s))?;
        let outputs = client.output_recipes().last().cloned();
        let inputs = client.input_recipes().last().cloned();
        let (Some(outputs), Some(inputs)) = (outputs, inputs) else {
            return Err(DriverError::NotReady(
                "recipes lost in the reconnect".into(),
            ));
        };
        let since_ns = mono_ns_at(Instant::now());
        *slot = Some(spawn_cycle(&self.inner, client, outputs, inputs)?);
        drop(slot);
        // The old connection's fault stays set; `wait_for` gives up only if this link fails too.
        self.wait_for(timeout, "a state package on the new connection", |c| {
            c.state
                .as_ref()
                .is_some_and(|s| s.received_mono_ns >= since_ns)
        })?;
        self.inner.core().event("reconnected".into());
        Ok(())
    }

    /// Stop the cycle thread and close the connection.
    pub fn close(mut self) {
        self.halt();
    }

    fn halt(&mut self) {
        self.inner.stop.store(true, Ordering::Relaxed);
        // Wake a cycle thread held at the clock gate or a tick boundary (taking the lock
        // first, so that the wake-up cannot fall between its check and its wait).
        drop(self.inner.core());
        self.inner.changed.notify_all();
        let thread = self.thread.lock().unwrap_or_else(|p| p.into_inner()).take();
        if let Some(t) = thread {
            let _ = t.join();
        }
    }

    #[cfg(test)]
    pub(crate) fn inject_stall(&self, d: Duration) {
        self.inner.core().stall = Some(d);
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        self.halt();
    }
}

/// The first step of a back-off, from where the arm is commanded now.
fn back_off_segment(inner: &Inner, core: &Core, distance_m: f64) -> Option<Segment> {
    let state = core.state.as_ref()?;
    let q = core.last_cmd_q.unwrap_or(state.q);
    let from = match core.plan {
        Plan::Track(seg) | Plan::Retract { seg, .. } => seg.at(state.timestamp_s),
        _ => inner.kin.fk(&q),
    };
    Some(back_off_step(
        &inner.cfg,
        from,
        state.timestamp_s,
        distance_m,
    ))
}

/// A straight step of `distance_m` along the probe axis away from the patient, from `from` at
/// robot time `t0_s`, at the back-off speed.
fn back_off_step(cfg: &DriverConfig, from: Isometry3<f64>, t0_s: f64, distance_m: f64) -> Segment {
    // The TCP z axis points along the beam into the patient: back off along -z.
    let to = from * Isometry3::translation(0.0, 0.0, -distance_m);
    Segment {
        from,
        to,
        t0_s,
        duration_s: distance_m / cfg.back_off_speed_m_s,
    }
}

/// The plan after a back-off step has ended at `end` with `force_n` measured: another step
/// while the force is over the release threshold and the whole back-off stays within
/// [`BACK_OFF_MAX_M`], otherwise hold.
fn after_back_off_step(
    cfg: &DriverConfig,
    end: Isometry3<f64>,
    t_s: f64,
    force_n: f64,
    total_m: f64,
) -> Plan {
    // The sum of steps carries rounding: 1 nm of slack keeps the tenth 5 mm step in 50 mm.
    let next_total_m = total_m + cfg.back_off_m;
    if force_n > cfg.back_off_release_n && next_total_m <= BACK_OFF_MAX_M + 1e-9 {
        Plan::Retract {
            seg: back_off_step(cfg, end, t_s, cfg.back_off_m),
            total_m: next_total_m,
        }
    } else {
        Plan::Hold
    }
}

/// Run the fast monitors on a new state; trip a fault where one fails.
fn monitors(inner: &Inner, core: &mut Core, s: &RobotState, prev_t: Option<f64>) {
    let cfg = &inner.cfg;
    if let Some(p) = prev_t {
        let gap = s.timestamp_s - p;
        if !(gap > 0.0 && gap <= cfg.stale_robot_s) {
            core.trip(Fault::StaleState { gap_s: gap });
        }
    }
    if s.safety_mode == safety_mode::PROTECTIVE_STOP {
        core.protective_since_s.get_or_insert(s.timestamp_s);
    } else {
        core.protective_since_s = None;
    }
    if s.safety_mode != safety_mode::NORMAL {
        core.trip(Fault::SafetyStop {
            safety_mode: s.safety_mode,
        });
    }
    if core.armed {
        if s.runtime_state != runtime_state::PLAYING || s.program_status == Status::NotRunning {
            core.trip(Fault::ProgramNotRunning);
        } else if s.program_status.is_latched_stop() {
            core.trip(Fault::ProgramStop(s.program_status));
        }
    }
    let force_n = s.force_n();
    if force_n > cfg.reflex_force_n && !matches!(core.fault, Some(Fault::ForceReflex { .. })) {
        let was_clear = core.fault.is_none();
        core.trip(Fault::ForceReflex { force_n });
        if was_clear
            && core.armed
            && cfg.back_off_m > 0.0
            && let Some(seg) = back_off_segment(inner, core, cfg.back_off_m)
        {
            core.plan = Plan::Retract {
                seg,
                total_m: cfg.back_off_m,
            };
        }
    }
    if matches!(core.plan, Plan::Track(_) | Plan::Retract { .. })
        && let Some(cmd) = core.last_cmd_q
    {
        let error_rad = cmd
            .iter()
            .zip(&s.q)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        if error_rad > cfg.tracking_error_rad {
            core.trip(Fault::Tracking { error_rad });
        }
    }
    if let Plan::Track(seg) = core.plan
        && core.fault.is_none()
    {
        // The segment ends one target period after its command and the deadline is longer,
        // so at the deadline the commanded path is already at rest: the stop (mode HOLD)
        // only ends the servo's settling.
        let silent_s = if cfg.lock_step.is_some() {
            s.timestamp_s - seg.t0_s
        } else {
            ns_to_s(s.received_mono_ns.saturating_sub(core.commanded_at_ns))
        };
        if silent_s > cfg.command_deadline_s {
            core.trip(Fault::CommandDeadline { silent_s });
            core.event(format!(
                "command deadline: no command for {silent_s:.3} s (deadline {} s): stopping",
                cfg.command_deadline_s
            ));
        }
    }
    if !inner.kin.within_limits(&s.q, cfg.joint_margin_rad) {
        let joint = (0..6)
            .find(|&i| {
                let l = inner.kin.limits()[i];
                s.q[i] < l.lower_rad + cfg.joint_margin_rad
                    || s.q[i] > l.upper_rad - cfg.joint_margin_rad
            })
            .unwrap_or(0);
        core.trip(Fault::JointLimit { joint });
    }
}

/// Decide this cycle's mode and joint targets.
fn plan_cycle(inner: &Inner, core: &mut Core, s: &RobotState, dt: f64) -> (Mode, Joints) {
    let cfg = &inner.cfg;
    // Any fault but a force reflex with its back-off in progress means hold.
    let backing_off = matches!(core.fault, Some(Fault::ForceReflex { .. }))
        && matches!(core.plan, Plan::Retract { .. });
    let may_move = (core.fault.is_none() || backing_off) && core.armed;
    if !may_move && (!matches!(core.plan, Plan::ZeroFt) || core.fault.is_some()) {
        core.plan = Plan::Hold;
    }
    // While the program holds a latched stop (its own reflex retreating along the tool axis, its
    // watchdog, a refused target) it ignores servo targets, and only HOLD lets it re-arm once
    // its own motion has ended: hold, and let a back-off in progress start its step again from
    // where the arm is once the program servos again.
    if s.program_status.is_latched_stop() {
        if let Plan::Retract { total_m, .. } = core.plan {
            core.plan = Plan::Retract {
                seg: back_off_step(cfg, inner.kin.fk(&s.q), s.timestamp_s, cfg.back_off_m),
                total_m,
            };
        }
        core.last_cmd_q = Some(s.q);
        return (Mode::Hold, s.q);
    }
    let seg = match core.plan {
        Plan::Hold => {
            core.last_cmd_q = Some(s.q);
            return (Mode::Hold, s.q);
        }
        Plan::ZeroFt => {
            core.last_cmd_q = Some(s.q);
            return (Mode::ZeroFt, s.q);
        }
        Plan::Track(seg) | Plan::Retract { seg, .. } => seg,
    };
    let last = core.last_cmd_q.unwrap_or(s.q);
    let pose = seg.at(s.timestamp_s);
    match inner.kin.ik(&pose, &last) {
        Ok(q) => {
            let step = q
                .iter()
                .zip(&last)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            let max_step = (cfg.max_joint_speed_rad_s * dt).min(contract::MAX_STEP_RAD);
            if step > max_step {
                core.trip(Fault::InvalidTarget(format!(
                    "joint step {step:.4} rad in one cycle"
                )));
                core.plan = Plan::Hold;
                core.last_cmd_q = Some(s.q);
                return (Mode::Hold, s.q);
            }
            if !inner.kin.within_limits(&q, cfg.joint_margin_rad) {
                core.trip(Fault::InvalidTarget(
                    "target within the joint limit margin".into(),
                ));
                core.plan = Plan::Hold;
                core.last_cmd_q = Some(s.q);
                return (Mode::Hold, s.q);
            }
            if let Plan::Retract { total_m, .. } = core.plan
                && seg.done(s.timestamp_s)
            {
                core.plan = after_back_off_step(cfg, pose, s.timestamp_s, s.force_n(), total_m);
            }
            core.last_cmd_q = Some(q);
            (Mode::Servo, q)
        }
        Err(e) => {
            core.trip(Fault::InvalidTarget(e.to_string()));
            core.plan = Plan::Hold;
            core.last_cmd_q = Some(s.q);
            (Mode::Hold, s.q)
        }
    }
}

/// Longest wall-clock wait at the clock gate, s: a supervisor's checks between two robot-time
/// waits (a policy's first inference on a CPU, a surface fit) can take seconds.
const CLOCK_GATE_TIMEOUT_S: f64 = 60.0;

/// With `lock_step`: at the clock gate ([`Driver::gate_clock`]), wait until the gate moves on
/// (a later `gate_clock`, or a driver call waiting on the robot). A wait past
/// [`CLOCK_GATE_TIMEOUT_S`] opens the gate for good (logged): the run goes on, free-running,
/// rather than hang.
fn clock_gate<'a>(
    inner: &'a Inner,
    mut core: MutexGuard<'a, Core>,
    s: &RobotState,
) -> MutexGuard<'a, Core> {
    let deadline = Instant::now() + Duration::from_secs_f64(CLOCK_GATE_TIMEOUT_S);
    loop {
        let gated = core.clock_gate_s.is_some_and(|g| s.timestamp_s >= g)
            && !inner.stop.load(Ordering::Relaxed);
        if !gated {
            return core;
        }
        inner.changed.notify_all();
        let now = Instant::now();
        if now >= deadline {
            core.event("clock gate: not moved on within the timeout; running free".into());
            core.clock_gate_s = None;
            return core;
        }
        core = inner
            .changed
            .wait_timeout(core, deadline - now)
            .unwrap_or_else(|p| p.into_inner())
            .0;
    }
}

/// With `lock_step`: at a tick boundary while tracking (one target period after the current
/// segment began), wait for the next command. A command that arrives before the check already
/// started a new segment at this state, so the check passes at once.
fn tick_boundary<'a>(
    inner: &'a Inner,
    lock_step: &LockStep,
    mut core: MutexGuard<'a, Core>,
    s: &RobotState,
) -> MutexGuard<'a, Core> {
    let period = inner.cfg.target_period_s;
    let deadline = Instant::now() + Duration::from_secs_f64(lock_step.tick_timeout_s);
    loop {
        let due_t0 = match core.plan {
            Plan::Track(seg)
                if core.armed
                    && core.fault.is_none()
                    && s.timestamp_s + 1e-9 >= seg.t0_s + period =>
            {
                Some(seg.t0_s)
            }
            _ => None,
        };
        let Some(t0) = due_t0 else { return core };
        if core.next_tick_s == Some(t0) || inner.stop.load(Ordering::Relaxed) {
            // Already gave up waiting on this segment.
            return core;
        }
        let now = Instant::now();
        if now >= deadline {
            core.event("tick sync: no command within the timeout".into());
            core.next_tick_s = Some(t0);
            return core;
        }
        inner.changed.notify_all();
        core = inner
            .changed
            .wait_timeout(core, deadline - now)
            .unwrap_or_else(|p| p.into_inner())
            .0;
    }
}

/// Starts the cycle thread on `client`.
fn spawn_cycle(
    inner: &Arc<Inner>,
    client: RtdeClient,
    outputs: Recipe,
    inputs: Recipe,
) -> std::io::Result<JoinHandle<RtdeClient>> {
    let i = inner.clone();
    inner.cycling.store(true, Ordering::SeqCst);
    std::thread::Builder::new()
        .name("ur7e-driver".into())
        .spawn(move || {
            let client = cycle_loop(&i, client, &outputs, &inputs);
            i.cycling.store(false, Ordering::SeqCst);
            client
        })
}

/// The 500 Hz cycle until the driver stops or the connection fails; returns the client (shut
/// down) so that a re-arm can reconnect it.
fn cycle_loop(
    inner: &Inner,
    mut client: RtdeClient,
    outputs: &Recipe,
    inputs: &Recipe,
) -> RtdeClient {
    let mut prev_t: Option<f64> = None;
    let mut values = Vec::with_capacity(INPUT_NAMES.len());
    while !inner.stop.load(Ordering::Relaxed) {
        #[cfg(test)]
        {
            let stall = inner.core().stall.take();
            if let Some(d) = stall {
                std::thread::sleep(d);
            }
        }
        let received = client.receive_data();
        let t_recv = Instant::now();
        let texts = client.take_texts();
        let (recipe_id, raw) = match received {
            Ok(r) => r,
            Err(RtdeError::Timeout(d)) => {
                let mut core = inner.core();
                core.trip(Fault::StaleState {
                    gap_s: d.as_secs_f64(),
                });
                inner.changed.notify_all();
                continue;
            }
            Err(e) => {
                let mut core = inner.core();
                core.trip(Fault::Connection(e.to_string()));
                inner.changed.notify_all();
                drop(core);
                client.shutdown();
                return client;
            }
        };
        let parsed = if recipe_id == outputs.id {
            RobotState::parse(&raw)
        } else {
            continue;
        };
        let state = match parsed {
            Ok(s) => RobotState {
                received_mono_ns: mono_ns_at(t_recv),
                ..s
            },
            Err(e) => {
                let mut core = inner.core();
                core.trip(Fault::Connection(e.to_string()));
                inner.changed.notify_all();
                drop(core);
                client.shutdown();
                return client;
            }
        };
        let (mode, q, heartbeat) = {
            let mut core = inner.core();
            for t in texts {
                let level = if matches!(t.level, MessageLevel::Error | MessageLevel::Exception) {
                    "error"
                } else {
                    "info"
                };
                core.event(format!("robot {level}: {}", t.message));
            }
            core.state = Some(state.clone());
            monitors(inner, &mut core, &state, prev_t);
            core.subscribers.retain(|tx| {
                !matches!(
                    tx.try_send(state.clone()),
                    Err(TrySendError::Disconnected(_))
                )
            });
            if !core.lossless_subscribers.is_empty() {
                // Blocking sends happen outside the lock, so that the subscriber can call the
                // driver meanwhile; the tick boundary is checked after them.
                let lossless = std::mem::take(&mut core.lossless_subscribers);
                drop(core);
                let kept: Vec<_> = lossless
                    .into_iter()
                    .filter(|tx| tx.send(state.clone()).is_ok())
                    .collect();
                core = inner.core();
                core.lossless_subscribers.extend(kept);
            }
            if let Some(lock_step) = &inner.cfg.lock_step {
                core = tick_boundary(inner, lock_step, core, &state);
                core = clock_gate(inner, core, &state);
            }
            let dt = prev_t
                .map(|p| state.timestamp_s - p)
                .filter(|g| *g > 0.0)
                .unwrap_or(0.002);
            let (mode, q) = plan_cycle(inner, &mut core, &state, dt);
            core.heartbeat = core.heartbeat.wrapping_add(1);
            (mode, q, core.heartbeat)
        };
        prev_t = Some(state.timestamp_s);
        values.clear();
        values.extend(q.iter().map(|v| Value::Double(*v)));
        values.push(Value::Int32(heartbeat));
        values.push(Value::Int32(mode.code()));
        values.push(Value::Double(inner.cfg.program_reflex_force_n));
        let sent = client.send_inputs(inputs, &values);
        let latency_ns = u32::try_from(t_recv.elapsed().as_nanos()).unwrap_or(u32::MAX);
        let mut core = inner.core();
        if let Err(e) = sent {
            core.trip(Fault::Connection(e.to_string()));
            inner.changed.notify_all();
            drop(core);
            client.shutdown();
            return client;
        }
        core.cycles += 1;
        if core.latencies_ns.len() < LATENCY_SAMPLES {
            core.latencies_ns.push(latency_ns);
        } else {
            let i = core.latency_next;
            core.latencies_ns[i] = latency_ns;
        }
        core.latency_next = (core.latency_next + 1) % LATENCY_SAMPLES;
        drop(core);
        inner.changed.notify_all();
    }
    client.shutdown();
    client
}
