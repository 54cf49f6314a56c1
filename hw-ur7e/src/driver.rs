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

mod config;
mod cycle;
mod state;

pub use config::{BACK_OFF_MAX_M, DriverConfig, LockStep};
use cycle::{back_off_segment, spawn_cycle};
pub use state::{OUTPUT_NAMES, RobotState};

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
