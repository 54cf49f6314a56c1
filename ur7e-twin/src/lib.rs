//! The UR7e twin: an in-process robot controller that speaks the robot's protocols over real
//! sockets: RTDE (30004), the secondary interface (30002: our control program only, and the robot
//! state at 10 Hz) and a dashboard subset (29999).
//!
//! Clock: in real-time mode a thread steps the robot every 2 ms of wall time; in lock-step mode
//! the robot steps once per input data package received (and sends every started client its
//! packages after each step), so a run can go faster than real time and is reproducible.
//!
//! The twin never runs a program other than `urscript/usvla_servo.script`: it emulates that
//! program's contract cycle by cycle (see `robot.rs`). The RTDE variables it serves are one
//! table (`robot/variables.rs`); joint torques and currents come from `dynamics.rs`. What the
//! probe touches is an [`Environment`] (a [`SpringPlane`] in tests, the virtual patient in `sim`).
//!
//! This crate must never be linked into the path that drives a real arm: the supervisor starts a
//! twin only for a simulated session, and the driver (`hw-ur7e`) knows nothing of it (it meets
//! the twin as it meets a robot, at a [`ur7e_model::ControllerAddress`]).

mod dashboard;
mod dynamics;
mod environment;
pub mod robot;
mod rtde_server;
mod secondary;
#[cfg(test)]
pub(crate) mod tests;

use std::net::{IpAddr, Ipv4Addr, SocketAddr, TcpListener};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

pub use environment::{ContactSample, Environment, SpringPlane};
pub use robot::{Robot, TwinEvent};
use ur7e_model::ControllerAddress;
use ur7e_model::contract::Status;
use ur7e_model::kinematics::{Joints, ProbeTool};

/// Errors starting the twin.
#[derive(Debug, thiserror::Error)]
pub enum TwinError {
    /// A socket could not be bound.
    #[error("twin: cannot bind {what} on {addr}: {source}")]
    Bind {
        /// Which server.
        what: &'static str,
        /// Address.
        addr: SocketAddr,
        /// Cause.
        source: std::io::Error,
    },
    /// The configuration is invalid.
    #[error("twin config: {0}")]
    Config(String),
}

/// How the twin's clock advances.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Clock {
    /// 500 Hz on the wall clock.
    RealTime,
    /// One cycle per input data package received.
    LockStep,
}

/// The environment the probe touches, when configured from a file.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EnvironmentConfig {
    /// Free space.
    #[default]
    None,
    /// A horizontal spring-damper plane.
    SpringPlane {
        /// Height of the surface, m.
        surface_z_m: f64,
        /// Stiffness, N/m.
        stiffness_n_m: f64,
        /// Damping, N·s/m.
        damping_n_s_m: f64,
    },
}

/// Free space: no contact anywhere.
#[derive(Clone, Copy, Debug, Default)]
pub struct FreeSpace;

impl Environment for FreeSpace {
    fn contact(&mut self, _: &Isometry3<f64>, _: &nalgebra::Vector3<f64>, _: f64) -> ContactSample {
        ContactSample::free()
    }
}

impl EnvironmentConfig {
    /// Build the environment.
    pub fn build(&self) -> Box<dyn Environment> {
        match *self {
            EnvironmentConfig::None => Box::new(FreeSpace),
            EnvironmentConfig::SpringPlane {
                surface_z_m,
                stiffness_n_m,
                damping_n_s_m,
            } => Box::new(SpringPlane {
                surface_z_m,
                stiffness_n_m,
                damping_n_s_m,
            }),
        }
    }
}

/// Twin configuration (TOML; every field has a default).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TwinConfig {
    /// Address to bind.
    pub bind: IpAddr,
    /// RTDE port (0: any free port).
    pub rtde_port: u16,
    /// Secondary interface port (0: any free port).
    pub secondary_port: u16,
    /// Dashboard port (0: any free port).
    pub dashboard_port: u16,
    /// Clock mode.
    pub clock: Clock,
    /// Controller frequency, Hz (e-Series: 500).
    pub frequency_hz: f64,
    /// Initial joints, rad.
    pub initial_q_rad: Joints,
    /// The probe tool (sets the TCP).
    pub tool: ProbeTool,
    /// Mass of the tool (holder and probe) on the flange, kg; its centre of gravity is half-way
    /// from the flange to the TCP (RTDE `payload`, `payload_cog`; loads the joint torques).
    pub payload_kg: f64,
    /// Start powered on with brakes released.
    pub powered_on: bool,
    /// The robot's own safety limit on the TCP force magnitude, N (protective stop above it).
    pub protective_force_n: f64,
    /// Joint deceleration of a protective stop, rad/s^2.
    pub protective_decel_rad_s2: f64,
    /// Joint acceleration limit of the servo, rad/s^2.
    pub joint_acceleration_rad_s2: f64,
    /// `servoj` lookahead time, s.
    pub servo_lookahead_s: f64,
    /// Bias of the force/torque sensor before zeroing (N, N·m).
    pub ft_bias: [f64; 6],
    /// Highest RTDE protocol version accepted (1 to test the v1 fallback).
    pub max_protocol_version: u16,
    /// Reported controller version (major, minor, bugfix, build).
    pub controller_version: [u32; 4],
    /// Environment when started from a file.
    pub environment: EnvironmentConfig,
}

impl Default for TwinConfig {
    fn default() -> Self {
        let h = std::f64::consts::FRAC_PI_2;
        Self {
            bind: IpAddr::V4(Ipv4Addr::LOCALHOST),
            rtde_port: 30004,
            secondary_port: 30002,
            dashboard_port: 29999,
            clock: Clock::RealTime,
            frequency_hz: 500.0,
            initial_q_rad: [0.0, -h, h, -h, -h, 0.0],
            tool: ProbeTool::default(),
            payload_kg: 0.4,
            powered_on: true,
            protective_force_n: 150.0,
            protective_decel_rad_s2: 20.0,
            joint_acceleration_rad_s2: 10.0,
            servo_lookahead_s: 0.1,
            ft_bias: [0.0; 6],
            max_protocol_version: 2,
            controller_version: [5, 21, 0, 0],
            environment: EnvironmentConfig::None,
        }
    }
}

impl TwinConfig {
    /// Defaults on free loopback ports.
    pub fn ephemeral(clock: Clock) -> Self {
        Self {
            rtde_port: 0,
            secondary_port: 0,
            dashboard_port: 0,
            clock,
            ..Self::default()
        }
    }

    /// Parse TOML.
    pub fn from_toml(text: &str) -> Result<Self, TwinError> {
        let c: Self =
            toml::from_str(text).map_err(|e| TwinError::Config(e.message().to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// Length of one cycle, s.
    pub fn cycle_s(&self) -> f64 {
        1.0 / self.frequency_hz
    }

    /// Check ranges.
    pub fn validate(&self) -> Result<(), TwinError> {
        let pos = |v: f64, what: &str| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(TwinError::Config(format!(
                    "{what} must be positive, got {v}"
                )))
            }
        };
        pos(self.frequency_hz, "frequency_hz")?;
        if self.frequency_hz > 1000.0 {
            return Err(TwinError::Config("frequency_hz above 1000".into()));
        }
        pos(self.protective_force_n, "protective_force_n")?;
        pos(self.protective_decel_rad_s2, "protective_decel_rad_s2")?;
        pos(self.joint_acceleration_rad_s2, "joint_acceleration_rad_s2")?;
        pos(self.servo_lookahead_s, "servo_lookahead_s")?;
        pos(self.tool.probe_length_m, "tool.probe_length_m")?;
        if !(0.0..=7.5).contains(&self.payload_kg) {
            return Err(TwinError::Config(format!(
                "payload_kg must be within the UR7e's 0 to 7.5 kg, got {}",
                self.payload_kg
            )));
        }
        if !(1..=2).contains(&self.max_protocol_version) {
            return Err(TwinError::Config(
                "max_protocol_version must be 1 or 2".into(),
            ));
        }
        let kin = ur7e_model::kinematics::Ur7e::with_probe(&self.tool);
        if !kin.within_limits(&self.initial_q_rad, 0.0) {
            return Err(TwinError::Config(
                "initial_q_rad outside the joint limits".into(),
            ));
        }
        Ok(())
    }
}

/// A consistent view of the twin's state.
#[derive(Clone, Debug, PartialEq)]
pub struct TwinSnapshot {
    /// Robot time, s.
    pub time_s: f64,
    /// Cycles done.
    pub cycle: u64,
    /// Actual joints, rad.
    pub q: Joints,
    /// Actual joint speeds, rad/s.
    pub qd: Joints,
    /// TCP pose, base frame.
    pub tcp_pose: Isometry3<f64>,
    /// Raw contact wrench at the TCP (N, N·m), base frame.
    pub raw_wrench: [f64; 6],
    /// Robot mode.
    pub robot_mode: i32,
    /// Safety mode.
    pub safety_mode: i32,
    /// Whether our program runs.
    pub program_running: bool,
    /// The program's status register.
    pub program_status: Status,
}

pub(crate) struct Shared {
    pub(crate) cfg: TwinConfig,
    pub(crate) robot: Mutex<Robot>,
    pub(crate) clients: Mutex<rtde_server::Clients>,
    pub(crate) stop: AtomicBool,
    /// Until when the real-time loop publishes nothing (fault injection).
    pub(crate) silent_until: Mutex<Option<Instant>>,
}

impl Shared {
    pub(crate) fn robot(&self) -> std::sync::MutexGuard<'_, Robot> {
        self.robot.lock().unwrap_or_else(|p| p.into_inner())
    }
    pub(crate) fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

/// A running twin. Dropping it stops every thread and closes the sockets.
pub struct Twin {
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    rtde: SocketAddr,
    secondary: SocketAddr,
    dashboard: SocketAddr,
}

fn bind(what: &'static str, ip: IpAddr, port: u16) -> Result<(TcpListener, SocketAddr), TwinError> {
    let addr = SocketAddr::new(ip, port);
    let l = TcpListener::bind(addr).map_err(|source| TwinError::Bind { what, addr, source })?;
    l.set_nonblocking(true)
        .map_err(|source| TwinError::Bind { what, addr, source })?;
    let local = l
        .local_addr()
        .map_err(|source| TwinError::Bind { what, addr, source })?;
    Ok((l, local))
}

/// Accept loop shared by the three servers (non-blocking listener, polled).
pub(crate) fn accept_loop(
    shared: Arc<Shared>,
    listener: TcpListener,
    handle: fn(Arc<Shared>, std::net::TcpStream),
) {
    while !shared.stopping() {
        match listener.accept() {
            Ok((stream, _)) => {
                let _ = stream.set_nonblocking(false);
                let _ = stream.set_nodelay(true);
                let s = shared.clone();
                std::thread::spawn(move || handle(s, stream));
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(5))
            }
            Err(e) => {
                tracing::warn!(error = %e, "twin accept failed");
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

impl Twin {
    /// Start a twin with `env` as the world the probe touches (the config's `environment` is
    /// ignored; see [`Twin::start_configured`]).
    pub fn start(cfg: TwinConfig, env: Box<dyn Environment>) -> Result<Twin, TwinError> {
        cfg.validate()?;
        let (rtde_l, rtde) = bind("RTDE", cfg.bind, cfg.rtde_port)?;
        let (sec_l, secondary) = bind("secondary interface", cfg.bind, cfg.secondary_port)?;
        let (dash_l, dashboard) = bind("dashboard", cfg.bind, cfg.dashboard_port)?;
        let shared = Arc::new(Shared {
            robot: Mutex::new(Robot::new(cfg.clone(), env)),
            clients: Mutex::new(rtde_server::Clients::default()),
            stop: AtomicBool::new(false),
            silent_until: Mutex::new(None),
            cfg,
        });
        let mut threads = Vec::new();
        let s = shared.clone();
        threads.push(std::thread::spawn(move || {
            accept_loop(s, rtde_l, rtde_server::serve)
        }));
        let s = shared.clone();
        threads.push(std::thread::spawn(move || {
            accept_loop(s, sec_l, secondary::serve)
        }));
        let s = shared.clone();
        threads.push(std::thread::spawn(move || {
            accept_loop(s, dash_l, dashboard::serve)
        }));
        if shared.cfg.clock == Clock::RealTime {
            let s = shared.clone();
            threads.push(std::thread::spawn(move || real_time_loop(s)));
        }
        tracing::info!(%rtde, %secondary, %dashboard, clock = ?shared.cfg.clock, "UR7e twin started");
        Ok(Twin {
            shared,
            threads,
            rtde,
            secondary,
            dashboard,
        })
    }

    /// Start a twin with the environment named in its config.
    pub fn start_configured(cfg: TwinConfig) -> Result<Twin, TwinError> {
        let env = cfg.environment.build();
        Self::start(cfg, env)
    }

    /// RTDE address.
    pub fn rtde_addr(&self) -> SocketAddr {
        self.rtde
    }

    /// Secondary interface address.
    pub fn secondary_addr(&self) -> SocketAddr {
        self.secondary
    }

    /// Dashboard address.
    pub fn dashboard_addr(&self) -> SocketAddr {
        self.dashboard
    }

    /// Where a driver finds this twin: its loopback host and the three ports.
    pub fn controller_address(&self) -> ControllerAddress {
        ControllerAddress {
            host: self.rtde.ip().to_string(),
            rtde_port: self.rtde.port(),
            secondary_port: self.secondary.port(),
            dashboard_port: self.dashboard.port(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &TwinConfig {
        &self.shared.cfg
    }

    /// A snapshot of the robot.
    pub fn snapshot(&self) -> TwinSnapshot {
        let r = self.shared.robot();
        let w = r.raw_wrench();
        TwinSnapshot {
            time_s: r.time_s,
            cycle: r.cycle,
            q: r.q(),
            qd: r.qd(),
            tcp_pose: r.tcp_pose(),
            raw_wrench: [w[0], w[1], w[2], w[3], w[4], w[5]],
            robot_mode: r.robot_mode,
            safety_mode: r.safety_mode,
            program_running: r.program_running(),
            program_status: r.program_status(),
        }
    }

    /// Cuts every RTDE connection, as a pulled network cable would; the twin runs on and
    /// accepts new connections. For fault campaigns.
    pub fn cut_rtde_connections(&self) {
        self.shared
            .clients
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .close_all();
    }

    /// Publishes no state package for `duration` from now while the controller runs on and
    /// every connection stays open, as a congested network or a stalled switch would; the
    /// packages of that time are lost. Real time only (in lock-step the twin steps only when
    /// the driver sends). For fault campaigns.
    pub fn silence_rtde_output(&self, duration: Duration) {
        *self
            .shared
            .silent_until
            .lock()
            .unwrap_or_else(|p| p.into_inner()) = Some(Instant::now() + duration);
    }

    /// Sets the F/T sensor's bias (N, N·m, as [`TwinConfig::ft_bias`]) from now on: a drift or a
    /// spike the sensor reports that the contact does not have. For fault campaigns.
    pub fn set_ft_bias(&self, bias: [f64; 6]) {
        self.shared.robot().set_ft_bias(bias);
    }

    /// Events so far (program start and stops, protective stops, re-arms), robot time.
    pub fn events(&self) -> Vec<TwinEvent> {
        self.shared.robot().events().to_vec()
    }

    /// Block until `shutdown` is requested from another thread or the process ends: for
    /// `usvla twin serve`.
    pub fn wait(&self) {
        while !self.shared.stopping() {
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Stop all threads and close the listeners.
    pub fn shutdown(mut self) {
        self.stop_threads();
    }

    fn stop_threads(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        self.shared
            .clients
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .close_all();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for Twin {
    fn drop(&mut self) {
        self.stop_threads();
    }
}

fn real_time_loop(shared: Arc<Shared>) {
    let period = Duration::from_secs_f64(shared.cfg.cycle_s());
    let mut next = Instant::now() + period;
    while !shared.stopping() {
        {
            let mut robot = shared.robot();
            robot.step();
            let silent = shared
                .silent_until
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .is_some_and(|until| Instant::now() < until);
            if !silent {
                rtde_server::publish(&shared, &mut robot);
            }
        }
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            // Late (the machine is loaded): never burst cycles to catch up, because a burst
            // gives the driver no chance to answer between them, which no real controller
            // does. Robot time then runs slightly slower than wall time.
            next = now;
        }
        next += period;
    }
}
