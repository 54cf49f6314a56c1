//! Robot, safety and runtime modes as RTDE reports them (`robot_mode`, `safety_mode` /
//! `safety_status`, `runtime_state`): the values the driver and the twin use.

/// Robot modes (RTDE `robot_mode`).
pub mod robot_mode {
    /// Power off.
    pub const POWER_OFF: i32 = 3;
    /// Powered, brakes engaged.
    pub const IDLE: i32 = 5;
    /// Powered, brakes released.
    pub const RUNNING: i32 = 7;
}

/// Safety modes (RTDE `safety_mode` and `safety_status`).
pub mod safety_mode {
    /// Normal.
    pub const NORMAL: i32 = 1;
    /// Protective stop.
    pub const PROTECTIVE_STOP: i32 = 3;
    /// A protective stop cannot be unlocked sooner than this after it happened, s (robot time).
    pub const PROTECTIVE_UNLOCK_DELAY_S: f64 = 5.0;
}

/// Runtime states (RTDE `runtime_state`).
pub mod runtime_state {
    /// No program running.
    pub const STOPPED: u32 = 1;
    /// Program running.
    pub const PLAYING: u32 = 2;
}
