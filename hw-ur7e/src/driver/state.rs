//! The robot state the driver reads each cycle: the RTDE output recipe and its parse.

use super::*;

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

    pub(super) fn parse(values: &[Value]) -> Result<Self, RtdeError> {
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
