//! The register contract of our URScript control program (`urscript/usvla_servo.script`,
//! documented in `urscript/CONTRACT.md`). The driver writes it and the twin emulates it.

/// The control program text, exactly as uploaded.
pub const PROGRAM: &str = include_str!("../urscript/usvla_servo.script");

/// Registers the driver writes each cycle, in recipe order (the contract's input registers).
pub const INPUT_NAMES: [&str; 9] = [
    "input_double_register_24",
    "input_double_register_25",
    "input_double_register_26",
    "input_double_register_27",
    "input_double_register_28",
    "input_double_register_29",
    "input_int_register_24",
    "input_int_register_25",
    "input_double_register_30",
];

/// Contract version reported in `output_int_register_26`.
pub const CONTRACT_VERSION: i32 = 1;

/// First input double register of the joint targets (24..=29).
pub const IN_Q_TARGET_FIRST: usize = 24;
/// Input int register of the heartbeat.
pub const IN_HEARTBEAT: usize = 24;
/// Input int register of the mode.
pub const IN_MODE: usize = 25;
/// Input double register of the reflex threshold, N.
pub const IN_REFLEX_FORCE_N: usize = 30;
/// Output int register of the status.
pub const OUT_STATUS: usize = 24;
/// Output int register of the heartbeat echo.
pub const OUT_HEARTBEAT_ECHO: usize = 25;
/// Output int register of the contract version.
pub const OUT_CONTRACT: usize = 26;

/// Cycles without a heartbeat change before the watchdog stops the arm (50 ms at 500 Hz).
pub const WATCHDOG_CYCLES: u32 = 25;
/// Largest joint target step per cycle the program accepts, rad.
pub const MAX_STEP_RAD: f64 = 0.01;
/// Deceleration of the program's `stopj`, rad/s^2.
pub const STOP_DECEL_RAD_S2: f64 = 10.0;
/// Speed of the program reflex's retreat along the tool axis, m/s: the driver's default
/// back-off speed, under the 50 mm/s free-space speed limit.
pub const REFLEX_RETREAT_SPEED_M_S: f64 = 0.04;
/// Acceleration of the retreat's `speedl`, m/s^2 (rad/s^2 for the rotation it brings to rest):
/// the retreat reaches its speed within 40 ms.
pub const REFLEX_RETREAT_ACCEL_M_S2: f64 = 1.0;
/// Longest retreat the program makes on its own between two servo cycles, m (commanded).
pub const REFLEX_RETREAT_MAX_M: f64 = 0.05;

/// Modes the driver writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// 0: hold still; clears latched stops.
    Hold,
    /// 1: servo to the targets.
    Servo,
    /// 2: zero the force/torque sensor.
    ZeroFt,
}

impl Mode {
    /// Register value.
    pub fn code(self) -> i32 {
        match self {
            Mode::Hold => 0,
            Mode::Servo => 1,
            Mode::ZeroFt => 2,
        }
    }
    /// From a register value (unknown values act as HOLD).
    pub fn from_code(code: i32) -> Mode {
        match code {
            1 => Mode::Servo,
            2 => Mode::ZeroFt,
            _ => Mode::Hold,
        }
    }
}

/// Status codes the program reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum Status {
    /// 0: not running.
    NotRunning,
    /// 1: ready, holding.
    Ready,
    /// 2: servoing.
    Servoing,
    /// 3: heartbeat watchdog stop (latched).
    Watchdog,
    /// 4: force reflex stop (latched).
    Reflex,
    /// 5: rejected target (latched).
    BadTarget,
    /// 6: F/T sensor zeroed.
    FtZeroed,
    /// Any other value: not our program.
    Unknown(i32),
}

impl Status {
    /// Register value.
    pub fn code(self) -> i32 {
        match self {
            Status::NotRunning => 0,
            Status::Ready => 1,
            Status::Servoing => 2,
            Status::Watchdog => 3,
            Status::Reflex => 4,
            Status::BadTarget => 5,
            Status::FtZeroed => 6,
            Status::Unknown(c) => c,
        }
    }
    /// From a register value.
    pub fn from_code(code: i32) -> Status {
        match code {
            0 => Status::NotRunning,
            1 => Status::Ready,
            2 => Status::Servoing,
            3 => Status::Watchdog,
            4 => Status::Reflex,
            5 => Status::BadTarget,
            6 => Status::FtZeroed,
            c => Status::Unknown(c),
        }
    }
    /// Whether this is a latched stop.
    pub fn is_latched_stop(self) -> bool {
        matches!(self, Status::Watchdog | Status::Reflex | Status::BadTarget)
    }
}

/// Normalise a program text for comparison: line endings and trailing whitespace.
pub fn normalise_program(text: &str) -> String {
    text.replace("\r\n", "\n")
        .lines()
        .map(str::trim_end)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join("\n")
}

/// Whether `text` is our control program.
pub fn is_our_program(text: &str) -> bool {
    normalise_program(text) == normalise_program(PROGRAM)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn program_and_constants_agree() {
        assert!(PROGRAM.starts_with("def usvla_servo():"));
        assert!(PROGRAM.contains(&format!("WATCHDOG_CYCLES = {WATCHDOG_CYCLES}")));
        assert!(PROGRAM.contains(&format!("MAX_STEP_RAD = {MAX_STEP_RAD}")));
        assert!(PROGRAM.contains(&format!("STOP_DECEL_RAD_S2 = {STOP_DECEL_RAD_S2:.1}")));
        assert!(PROGRAM.contains(&format!(
            "REFLEX_RETREAT_SPEED_M_S = {REFLEX_RETREAT_SPEED_M_S}"
        )));
        assert!(PROGRAM.contains(&format!(
            "REFLEX_RETREAT_ACCEL_M_S2 = {REFLEX_RETREAT_ACCEL_M_S2:.1}"
        )));
        assert!(PROGRAM.contains(&format!("REFLEX_RETREAT_MAX_M = {REFLEX_RETREAT_MAX_M}")));
        assert!(PROGRAM.contains(&format!(
            "write_output_integer_register({OUT_CONTRACT}, {CONTRACT_VERSION})"
        )));
        assert!(PROGRAM.contains(&format!("read_input_integer_register({IN_HEARTBEAT})")));
        assert!(PROGRAM.contains(&format!("read_input_integer_register({IN_MODE})")));
        assert!(PROGRAM.contains(&format!("read_input_float_register({IN_REFLEX_FORCE_N})")));
        for s in [
            Status::Ready,
            Status::Servoing,
            Status::Watchdog,
            Status::Reflex,
            Status::BadTarget,
            Status::FtZeroed,
        ] {
            assert_eq!(Status::from_code(s.code()), s);
        }
        assert!(is_our_program(&PROGRAM.replace('\n', "\r\n")));
        assert!(!is_our_program(
            &PROGRAM.replace("WATCHDOG_CYCLES = 25", "WATCHDOG_CYCLES = 2500")
        ));
    }
}
