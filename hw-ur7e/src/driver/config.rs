//! The driver's configuration: the robot's address and tool, the monitors' thresholds, the
//! back-off, the command deadline and the lock-step hooks, validated before a connection.

use super::*;

/// Largest force-reflex back-off accepted in [`DriverConfig::back_off_m`], m.
pub const BACK_OFF_MAX_M: f64 = 0.05;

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
    pub(super) fn clock_gated(&self) -> bool {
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

    pub(super) fn addr(&self, port: u16) -> Result<SocketAddr, DriverError> {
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
