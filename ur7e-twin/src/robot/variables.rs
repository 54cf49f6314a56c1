//! The RTDE variables the twin serves, as tables: every output and input of UR's RTDE guide for
//! a 5.21 controller, with its wire type and how the twin computes or stores it.
//!
//! What the twin models comes from its state (joints, servo targets, the lumped-mass dynamics of
//! `dynamics.rs`, the contact wrench, the modes, the registers, the IO a client has set); what it
//! does not model is a documented constant beside its entry. `actual_current_as_torque` (added
//! in 5.23, after the version the twin reports) and names outside the guide are `NOT_FOUND`.

use super::Robot;
use ur7e_model::kinematics::pose_to_ur;
use ur7e_model::rtde::protocol::{FieldType, Value};

/// Nominal 48 V supply of the control box and the arm, V.
pub(super) const SUPPLY_V: f64 = 48.0;
/// Joint and tool temperature the twin reports (no thermal model), °C.
const TEMPERATURE_C: f64 = 35.0;
/// Controller real-time thread execution time the twin reports, ms.
const EXECUTION_TIME_MS: f64 = 0.5;
/// Joint deviation from the target at which the twin's `joint_position_deviation_ratio` is 1, rad
/// (the twin has no such stop; the ratio shows how far the servo lags its target).
const DEVIATION_THRESHOLD_RAD: f64 = 0.1;
/// Tool digital output mode the twin reports: 1, sinking (NPN), the controller default.
const TOOL_DIGITAL_OUTPUT_MODE: u8 = 1;

/// One output variable: name, wire type, and its value from the robot.
type Output = (&'static str, FieldType, fn(&Robot) -> Value);

fn v6(v: &nalgebra::Vector6<f64>) -> Value {
    Value::Vector6d([v[0], v[1], v[2], v[3], v[4], v[5]])
}

fn v3(v: &nalgebra::Vector3<f64>) -> Value {
    Value::Vector3d([v.x, v.y, v.z])
}

/// Every output variable that is not a numbered register. Constants are documented in place.
const OUTPUTS: &[Output] = {
    use FieldType::*;
    &[
        ("timestamp", Double, |r| Value::Double(r.time_s)),
        ("target_q", Vector6d, |r| Value::Vector6d(r.target_q)),
        ("target_qd", Vector6d, |r| Value::Vector6d(r.target_qd)),
        ("target_qdd", Vector6d, |r| {
            Value::Vector6d(r.derived.target_qdd)
        }),
        ("target_current", Vector6d, |r| {
            Value::Vector6d(r.currents(&r.derived.target_torque))
        }),
        ("target_moment", Vector6d, |r| {
            Value::Vector6d(r.derived.target_torque)
        }),
        ("actual_q", Vector6d, |r| Value::Vector6d(r.q)),
        ("actual_qd", Vector6d, |r| Value::Vector6d(r.qd)),
        ("actual_current", Vector6d, |r| {
            Value::Vector6d(r.currents(&r.derived.torque))
        }),
        // The joint controllers' output: the current they drive, which is the actual current.
        ("joint_control_output", Vector6d, |r| {
            Value::Vector6d(r.currents(&r.derived.torque))
        }),
        ("actual_TCP_pose", Vector6d, |r| {
            Value::Vector6d(pose_to_ur(&r.tcp_pose))
        }),
        ("actual_TCP_speed", Vector6d, |r| v6(&r.tcp_speed)),
        (
            "actual_TCP_force",
            Vector6d,
            |r| v6(&r.tcp_force_reported()),
        ),
        ("target_TCP_pose", Vector6d, |r| {
            Value::Vector6d(pose_to_ur(&r.kin.fk(&r.target_q)))
        }),
        ("target_TCP_speed", Vector6d, |r| {
            v6(&(r.kin.jacobian(&r.target_q) * nalgebra::Vector6::from_row_slice(&r.target_qd)))
        }),
        // Nothing is wired to the digital inputs.
        ("actual_digital_input_bits", Uint64, |_| Value::Uint64(0)),
        ("joint_temperatures", Vector6d, |_| {
            Value::Vector6d([TEMPERATURE_C; 6])
        }),
        ("actual_execution_time", Double, |_| {
            Value::Double(EXECUTION_TIME_MS)
        }),
        ("robot_mode", Int32, |r| Value::Int32(r.robot_mode)),
        ("joint_mode", Vector6Int32, |r| {
            Value::Vector6Int32([r.joint_mode(); 6])
        }),
        ("safety_mode", Int32, |r| Value::Int32(r.safety_mode)),
        ("safety_status", Int32, |r| Value::Int32(r.safety_mode)),
        ("actual_tool_accelerometer", Vector3d, |r| {
            v3(&r.tool_accelerometer())
        }),
        ("speed_scaling", Double, |r| {
            Value::Double(r.speed_scaling())
        }),
        ("target_speed_fraction", Double, |r| {
            Value::Double(r.speed_slider)
        }),
        ("actual_momentum", Double, |r| {
            Value::Double(r.derived.momentum)
        }),
        ("actual_main_voltage", Double, |_| Value::Double(SUPPLY_V)),
        ("actual_robot_voltage", Double, |r| {
            Value::Double(r.arm_voltage())
        }),
        ("actual_robot_current", Double, |r| {
            Value::Double(r.derived.robot_current_a)
        }),
        ("actual_joint_voltage", Vector6d, |r| {
            Value::Vector6d([r.arm_voltage(); 6])
        }),
        ("actual_digital_output_bits", Uint64, |r| {
            Value::Uint64(r.io.output_bits())
        }),
        ("runtime_state", Uint32, |r| {
            Value::Uint32(r.runtime_state())
        }),
        ("elbow_position", Vector3d, |r| {
            v3(&r.derived.elbow_position)
        }),
        ("elbow_velocity", Vector3d, |r| {
            v3(&r.derived.elbow_velocity)
        }),
        ("robot_status_bits", Uint32, |r| {
            Value::Uint32(r.robot_status_bits())
        }),
        ("safety_status_bits", Uint32, |r| {
            Value::Uint32(r.safety_status_bits())
        }),
        // Bits 0-1 the analog inputs (current, 0), bits 2-3 the outputs' domains.
        ("analog_io_types", Uint32, |r| {
            Value::Uint32(u32::from(r.io.analog_voltage) << 2)
        }),
        // Nothing is wired to the analog inputs: 0 A.
        ("standard_analog_input0", Double, |_| Value::Double(0.0)),
        ("standard_analog_input1", Double, |_| Value::Double(0.0)),
        ("standard_analog_output0", Double, |r| {
            Value::Double(r.io.analog_output(0))
        }),
        ("standard_analog_output1", Double, |r| {
            Value::Double(r.io.analog_output(1))
        }),
        // No load on the control box's IO supply, A.
        ("io_current", Double, |_| Value::Double(0.0)),
        ("output_bit_registers0_to_31", Uint32, |r| {
            Value::Uint32(r.out_bits as u32)
        }),
        ("output_bit_registers32_to_63", Uint32, |r| {
            Value::Uint32((r.out_bits >> 32) as u32)
        }),
        ("input_bit_registers0_to_31", Uint32, |r| {
            Value::Uint32(r.in_bits as u32)
        }),
        ("input_bit_registers32_to_63", Uint32, |r| {
            Value::Uint32((r.in_bits >> 32) as u32)
        }),
        // No Euromap67 interface is installed: no bits, no 24 V.
        ("euromap67_input_bits", Uint32, |_| Value::Uint32(0)),
        ("euromap67_output_bits", Uint32, |_| Value::Uint32(0)),
        ("euromap67_24V_voltage", Double, |_| Value::Double(0.0)),
        ("euromap67_24V_current", Double, |_| Value::Double(0.0)),
        (
            "tool_mode",
            Uint32,
            |r| Value::Uint32(r.joint_mode() as u32),
        ),
        // The probe uses no tool analog input: both current inputs (0), reading 0 A.
        ("tool_analog_input_types", Uint32, |_| Value::Uint32(0)),
        ("tool_analog_input0", Double, |_| Value::Double(0.0)),
        ("tool_analog_input1", Double, |_| Value::Double(0.0)),
        // The ultrasound probe is powered by its own cable: tool output at 0 V, 0 A.
        ("tool_output_voltage", Int32, |_| Value::Int32(0)),
        ("tool_output_current", Double, |_| Value::Double(0.0)),
        ("tool_temperature", Double, |_| Value::Double(TEMPERATURE_C)),
        ("tcp_force_scalar", Double, |r| {
            Value::Double(r.tcp_force_reported().fixed_rows::<3>(0).norm())
        }),
        // Tool digital outputs in their own (not dual-pin power) mode.
        ("tool_output_mode", Uint8, |_| Value::Uint8(0)),
        ("tool_digital_output0_mode", Uint8, |_| {
            Value::Uint8(TOOL_DIGITAL_OUTPUT_MODE)
        }),
        ("tool_digital_output1_mode", Uint8, |_| {
            Value::Uint8(TOOL_DIGITAL_OUTPUT_MODE)
        }),
        ("payload", Double, |r| Value::Double(r.payload.mass_kg)),
        ("payload_cog", Vector3d, |r| v3(&r.payload.cog_m)),
        ("payload_inertia", Vector6d, |r| {
            Value::Vector6d(r.payload_inertia())
        }),
        // The twin emulates our program rather than interpreting it: no script line.
        ("script_control_line", Uint32, |_| Value::Uint32(0)),
        ("ft_raw_wrench", Vector6d, |r| {
            v6(&(r.raw_wrench + nalgebra::Vector6::from_row_slice(&r.cfg.ft_bias)))
        }),
        ("joint_position_deviation_ratio", Double, |r| {
            let dev = r.q.iter().zip(&r.target_q).map(|(a, b)| (a - b).abs());
            Value::Double(dev.fold(0.0, f64::max) / DEVIATION_THRESHOLD_RAD)
        }),
        // The twin's protective stop is its contact force limit.
        ("collision_detection_ratio", Double, |r| {
            Value::Double(r.raw_wrench.fixed_rows::<3>(0).norm() / r.cfg.protective_force_n)
        }),
        // Nothing but the speed slider scales time, and it is reported apart.
        ("time_scale_source", Int32, |_| Value::Int32(0)),
        ("actual_robot_energy_consumed", Double, |r| {
            Value::Double(r.derived.energy_j)
        }),
        ("actual_robot_braking_energy_dissipated", Double, |r| {
            Value::Double(r.derived.braking_j)
        }),
        // No encoder is wired to the tool or control box.
        ("encoder0_raw", Int32, |_| Value::Int32(0)),
        ("encoder1_raw", Int32, |_| Value::Int32(0)),
        // The currents model the contact exactly, without the F/T sensor's bias.
        ("wrench_calc_from_currents", Vector6d, |r| v6(&r.raw_wrench)),
    ]
};

/// Input variables that are not numbered registers.
const INPUTS: &[(&str, FieldType)] = {
    use FieldType::*;
    &[
        ("speed_slider_mask", Uint32),
        ("speed_slider_fraction", Double),
        ("standard_digital_output_mask", Uint8),
        ("standard_digital_output", Uint8),
        ("configurable_digital_output_mask", Uint8),
        ("configurable_digital_output", Uint8),
        // Not in the guide but accepted by controllers and used by ur_rtde's IO interface.
        ("tool_digital_output_mask", Uint8),
        ("tool_digital_output", Uint8),
        ("standard_analog_output_mask", Uint8),
        ("standard_analog_output_type", Uint8),
        ("standard_analog_output_0", Double),
        ("standard_analog_output_1", Double),
        ("input_bit_registers0_to_31", Uint32),
        ("input_bit_registers32_to_63", Uint32),
        // Accepted and ignored: only `ft_rtde_input_enable` reads it, which our program never runs.
        ("external_force_torque", Vector6d),
    ]
};

/// A family of numbered registers: `prefix` followed by an index in `first..=last`.
struct Registers {
    prefix: &'static str,
    first: usize,
    last: usize,
    ty: FieldType,
    read: fn(&Robot, usize) -> Value,
    /// How an input package sets one; `None` for output registers.
    write: Option<fn(&mut Robot, usize, Value)>,
}

fn bit(bits: u128, i: usize) -> Value {
    Value::Bool(bits >> i & 1 == 1)
}

const REGISTERS: [Registers; 6] = {
    use FieldType::*;
    [
        Registers {
            prefix: "input_int_register_",
            first: 0,
            last: 47,
            ty: Int32,
            read: |r, i| Value::Int32(r.in_int[i]),
            write: Some(|r, i, v| {
                if let Value::Int32(v) = v {
                    r.in_int[i] = v;
                }
            }),
        },
        Registers {
            prefix: "input_double_register_",
            first: 0,
            last: 47,
            ty: Double,
            read: |r, i| Value::Double(r.in_double[i]),
            write: Some(|r, i, v| {
                if let Value::Double(v) = v {
                    r.in_double[i] = v;
                }
            }),
        },
        Registers {
            prefix: "input_bit_register_",
            first: 64,
            last: 127,
            ty: Bool,
            read: |r, i| bit(r.in_bits, i),
            write: Some(|r, i, v| {
                if let Value::Bool(b) = v {
                    r.in_bits = (r.in_bits & !(1u128 << i)) | (u128::from(b) << i);
                }
            }),
        },
        Registers {
            prefix: "output_int_register_",
            first: 0,
            last: 47,
            ty: Int32,
            read: |r, i| Value::Int32(r.out_int[i]),
            write: None,
        },
        Registers {
            prefix: "output_double_register_",
            first: 0,
            last: 47,
            ty: Double,
            read: |r, i| Value::Double(r.out_double[i]),
            write: None,
        },
        Registers {
            prefix: "output_bit_register_",
            first: 64,
            last: 127,
            ty: Bool,
            read: |r, i| bit(r.out_bits, i),
            write: None,
        },
    ]
};

impl Registers {
    /// The index `name` names in this family: canonical decimal (no sign, no leading zero).
    fn index(&self, name: &str) -> Option<usize> {
        let digits = name.strip_prefix(self.prefix)?;
        let canonical = !digits.is_empty()
            && digits.bytes().all(|b| b.is_ascii_digit())
            && (digits == "0" || !digits.starts_with('0'));
        let i: usize = digits.parse().ok().filter(|_| canonical)?;
        (self.first..=self.last).contains(&i).then_some(i)
    }
}

/// The register family and index `name` names.
fn register(name: &str) -> Option<(&'static Registers, usize)> {
    REGISTERS.iter().find_map(|f| f.index(name).map(|i| (f, i)))
}

/// Digital and analog outputs a client has set, echoed back in the outputs.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Io {
    standard: u8,
    configurable: u8,
    /// Tool outputs, bits 0-1.
    tool: u8,
    /// Domain of the analog outputs, bit n for output n: 0 current, 1 voltage.
    analog_voltage: u8,
    /// Analog output set points, ratio 0..1.
    analog_ratio: [f64; 2],
}

impl Io {
    /// `actual_digital_output_bits`: bits 0-7 standard, 8-15 configurable, 16-17 tool.
    fn output_bits(&self) -> u64 {
        u64::from(self.standard)
            | u64::from(self.configurable) << 8
            | u64::from(self.tool & 3) << 16
    }

    /// Analog output `n` in its domain: 4-20 mA (in A) or 0-10 V.
    fn analog_output(&self, n: usize) -> f64 {
        let ratio = self.analog_ratio[n];
        if self.analog_voltage >> n & 1 == 1 {
            10.0 * ratio
        } else {
            0.004 + 0.016 * ratio
        }
    }
}

/// `bits` with the bits of `mask` replaced by those of `value`.
fn masked(bits: u8, mask: u8, value: u8) -> u8 {
    (bits & !mask) | (value & mask)
}

impl Robot {
    /// Type of an RTDE input name, `None` when the twin has no such input.
    pub fn input_type(name: &str) -> Option<FieldType> {
        match register(name) {
            Some((f, _)) => f.write.map(|_| f.ty),
            None => INPUTS.iter().find(|(n, _)| *n == name).map(|(_, t)| *t),
        }
    }

    /// Type of an RTDE output name, `None` when the twin does not serve it.
    pub fn output_type(name: &str) -> Option<FieldType> {
        match register(name) {
            Some((f, _)) => Some(f.ty),
            None => OUTPUTS
                .iter()
                .find(|(n, ..)| *n == name)
                .map(|(_, t, _)| *t),
        }
    }

    /// Current value of an output name (one [`Self::output_type`] accepts; anything else, which
    /// the server never asks for, reads as a NaN double).
    pub fn output_value(&self, name: &str) -> Value {
        if let Some((f, i)) = register(name) {
            return (f.read)(self, i);
        }
        OUTPUTS
            .iter()
            .find(|(n, ..)| *n == name)
            .map_or(Value::Double(f64::NAN), |(_, _, read)| read(self))
    }

    /// Apply one input data package (names and values of its recipe, whose types the server has
    /// checked). A value with a mask (`*_mask`) changes only the bits its mask in the same
    /// package selects; without the mask in the package it changes nothing.
    pub fn set_inputs(&mut self, names: &[String], values: &[Value]) {
        let get = |wanted: &str| {
            names
                .iter()
                .position(|n| n == wanted)
                .and_then(|i| values.get(i).copied())
        };
        let mask8 = |wanted: &str| match get(wanted) {
            Some(Value::Uint8(m)) => m,
            _ => 0,
        };
        for (name, value) in names.iter().zip(values) {
            if let Some((f, i)) = register(name) {
                if let Some(write) = f.write {
                    write(self, i, *value);
                }
                continue;
            }
            match (name.as_str(), *value) {
                ("input_bit_registers0_to_31", Value::Uint32(v)) => {
                    self.in_bits = (self.in_bits & !0xffff_ffff) | u128::from(v);
                }
                ("input_bit_registers32_to_63", Value::Uint32(v)) => {
                    self.in_bits = (self.in_bits & !(0xffff_ffff << 32)) | u128::from(v) << 32;
                }
                ("speed_slider_fraction", Value::Double(v))
                    if v.is_finite()
                        && matches!(get("speed_slider_mask"), Some(Value::Uint32(m)) if m & 1 == 1) =>
                {
                    self.speed_slider = v.clamp(0.0, 1.0);
                }
                ("standard_digital_output", Value::Uint8(v)) => {
                    self.io.standard =
                        masked(self.io.standard, mask8("standard_digital_output_mask"), v);
                }
                ("configurable_digital_output", Value::Uint8(v)) => {
                    let m = mask8("configurable_digital_output_mask");
                    self.io.configurable = masked(self.io.configurable, m, v);
                }
                ("tool_digital_output", Value::Uint8(v)) => {
                    self.io.tool = masked(self.io.tool, mask8("tool_digital_output_mask") & 3, v);
                }
                ("standard_analog_output_type", Value::Uint8(v)) => {
                    let m = mask8("standard_analog_output_mask") & 3;
                    self.io.analog_voltage = masked(self.io.analog_voltage, m, v);
                }
                ("standard_analog_output_0" | "standard_analog_output_1", Value::Double(v))
                    if v.is_finite() =>
                {
                    let n = usize::from(name.ends_with('1'));
                    if mask8("standard_analog_output_mask") >> n & 1 == 1 {
                        self.io.analog_ratio[n] = v.clamp(0.0, 1.0);
                    }
                }
                _ => {}
            }
        }
    }

    /// Names of every output the twin serves (registers included), for tests.
    #[cfg(test)]
    pub(crate) fn output_names() -> Vec<String> {
        let registers = REGISTERS
            .iter()
            .flat_map(|f| (f.first..=f.last).map(move |i| format!("{}{i}", f.prefix)));
        OUTPUTS
            .iter()
            .map(|(n, ..)| n.to_string())
            .chain(registers)
            .collect()
    }

    /// Names of every input the twin accepts (registers included), for tests.
    #[cfg(test)]
    pub(crate) fn input_names() -> Vec<String> {
        let registers = REGISTERS
            .iter()
            .filter(|f| f.write.is_some())
            .flat_map(|f| (f.first..=f.last).map(move |i| format!("{}{i}", f.prefix)));
        INPUTS
            .iter()
            .map(|(n, _)| n.to_string())
            .chain(registers)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{FreeSpace, TwinConfig};
    use ur7e_model::contract::{self, Mode};

    fn names(n: &[&str]) -> Vec<String> {
        n.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn every_input_has_a_type_and_register_names_are_canonical() {
        for n in Robot::input_names() {
            assert!(Robot::input_type(&n).is_some(), "{n}");
        }
        assert_eq!(
            Robot::input_type("input_bit_register_64"),
            Some(FieldType::Bool)
        );
        assert_eq!(Robot::input_type("input_bit_register_63"), None);
        assert_eq!(Robot::input_type("input_double_register_00"), None);
        assert_eq!(
            Robot::output_type("output_int_register_7"),
            Some(FieldType::Int32)
        );
    }

    #[test]
    fn the_servoed_motion_shows_in_accelerations_momentum_elbow_and_energy() {
        let mut r = Robot::new(TwinConfig::default(), Box::new(FreeSpace));
        r.start_program().unwrap();
        // The driver's own input recipe.
        let regs = names(&ur7e_model::contract::INPUT_NAMES);
        let q0 = r.q();
        let dt = r.cfg.cycle_s();
        // The base joint's target accelerates at 0.5 rad/s² from rest.
        let accel = 0.5;
        let mut elbow_before = r.derived.elbow_position;
        let mut energy_before = r.derived.energy_j;
        for k in 1..=200 {
            let t = k as f64 * dt;
            let mut values: Vec<Value> = q0.iter().map(|q| Value::Double(*q)).collect();
            values[0] = Value::Double(q0[0] + 0.5 * accel * t * t);
            values.extend([
                Value::Int32(k),
                Value::Int32(Mode::Servo.code()),
                Value::Double(100.0),
            ]);
            r.set_inputs(&regs, &values);
            r.step();
            assert!(r.derived.energy_j > energy_before);
            energy_before = r.derived.energy_j;
            if k > 2 {
                assert!(
                    (r.derived.target_qdd[0] - accel).abs() < 1e-6,
                    "{:?}",
                    r.derived.target_qdd
                );
                // The elbow's velocity is the rate of change of its position.
                let rate = (r.derived.elbow_position - elbow_before) / dt;
                assert!(
                    (rate - r.derived.elbow_velocity).norm() < 1e-3,
                    "{rate} {}",
                    r.derived.elbow_velocity
                );
            }
            elbow_before = r.derived.elbow_position;
        }
        assert_eq!(r.program_status(), contract::Status::Servoing);
        assert!(r.qd()[0] > 0.05, "{:?}", r.qd());
        assert!(r.derived.momentum > 0.05, "{}", r.derived.momentum);
        // Accelerating the base costs base torque; gravity still loads the shoulder.
        let target = r.currents(&r.derived.target_torque);
        assert!(target[0] > 0.0 && target[1].abs() > 0.5, "{target:?}");
        let tcp_speed = r.output_value("actual_TCP_speed");
        assert!(matches!(tcp_speed, Value::Vector6d(v) if v[0].hypot(v[1]) > 0.01));
    }

    #[test]
    fn unpowered_joints_carry_no_current() {
        let cfg = TwinConfig {
            powered_on: false,
            ..TwinConfig::default()
        };
        let mut r = Robot::new(cfg, Box::new(FreeSpace));
        r.step();
        assert_eq!(r.output_value("actual_current"), Value::Vector6d([0.0; 6]));
        assert_eq!(r.output_value("actual_robot_voltage"), Value::Double(0.0));
        assert_eq!(r.output_value("actual_robot_current"), Value::Double(0.0));
        assert_eq!(r.output_value("actual_main_voltage"), Value::Double(48.0));
    }

    #[test]
    fn payload_inertia_is_a_rod_along_the_tool() {
        let r = Robot::new(TwinConfig::default(), Box::new(FreeSpace));
        let [ixx, iyy, izz, ixy, ixz, iyz] = r.payload_inertia();
        let rod = 0.4 * 0.16 * 0.16 / 12.0;
        assert!((ixx - rod).abs() < 1e-12 && (iyy - rod).abs() < 1e-12);
        assert!(izz.abs() < 1e-12 && ixy.abs() < 1e-12 && ixz.abs() < 1e-12 && iyz.abs() < 1e-12);
    }
}
