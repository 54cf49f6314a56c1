//! Loopback tests of the twin's servers with our RTDE client.

use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::time::Duration;

use super::*;
use ur7e_model::contract::{self, PROGRAM};
use ur7e_model::rtde::{ClientOptions, FieldType, Incoming, RtdeClient, RtdeError, Value};

fn opts() -> ClientOptions {
    ClientOptions {
        connect_timeout: Duration::from_secs(2),
        read_timeout: Duration::from_secs(5),
    }
}

pub(crate) fn upload(addr: SocketAddr, script: &str) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.write_all(script.as_bytes()).unwrap();
    s.shutdown(std::net::Shutdown::Write).unwrap();
    // Wait for the twin to judge it (it closes after reading everything).
    let _ = s.set_read_timeout(Some(Duration::from_secs(2)));
    let mut sink = Vec::new();
    let _ = std::io::Read::read_to_end(&mut s, &mut sink);
}

fn wait_until(twin: &Twin, what: &str, f: impl Fn(&TwinSnapshot) -> bool) {
    for _ in 0..500 {
        if f(&twin.snapshot()) {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    panic!("timed out waiting for {what}");
}

const INPUTS: [&str; 9] = [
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

fn inputs(q: &Joints, heartbeat: i32, mode: contract::Mode, limit_n: f64) -> Vec<Value> {
    let mut v: Vec<Value> = q.iter().map(|x| Value::Double(*x)).collect();
    v.push(Value::Int32(heartbeat));
    v.push(Value::Int32(mode.code()));
    v.push(Value::Double(limit_n));
    v
}

#[test]
fn rtde_negotiation_recipes_and_streaming_in_real_time() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    let mut c = RtdeClient::connect_negotiated(twin.rtde_addr(), opts()).unwrap();
    assert_eq!(c.protocol_version(), 2);
    let v = c.controller_version().unwrap();
    assert_eq!((v.major, v.minor), (5, 21));
    // Unknown names are NOT_FOUND, named in the error.
    match c.setup_outputs(&["timestamp", "actual_qq", "bogus"], 500.0) {
        Err(RtdeError::NotFound(names)) => assert_eq!(names, "actual_qq,bogus"),
        other => panic!("{other:?}"),
    }
    let names = [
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
        "output_double_register_24",
        "input_int_register_24",
        "joint_mode",
    ];
    let recipe = c.setup_outputs(&names, 500.0).unwrap();
    assert_eq!(recipe.types.len(), names.len());
    let inputs = c.setup_inputs(&["input_int_register_24"]).unwrap();
    // A second client cannot take the same input register.
    let mut other = RtdeClient::connect_negotiated(twin.rtde_addr(), opts()).unwrap();
    assert!(
        matches!(other.setup_inputs(&["input_int_register_24"]), Err(RtdeError::InUse(n)) if n == "input_int_register_24")
    );
    assert!(matches!(
        other.setup_inputs(&["input_int_register_99"]),
        Err(RtdeError::NotFound(_))
    ));
    c.start().unwrap();
    c.send_inputs(&inputs, &[Value::Int32(42)]).unwrap();
    let mut last_t: Option<f64> = None;
    let mut saw_input = false;
    for _ in 0..200 {
        let (id, values) = c.receive_data().unwrap();
        assert_eq!(id, recipe.id);
        let Value::Double(t) = values[0] else {
            panic!()
        };
        if let Some(prev) = last_t {
            assert!(
                (t - prev - 0.002).abs() < 1e-9,
                "500 Hz stream: {prev} then {t}"
            );
        }
        last_t = Some(t);
        assert_eq!(values[7], Value::Int32(super::robot::robot_mode::RUNNING));
        assert_eq!(values[8], Value::Int32(super::robot::safety_mode::NORMAL));
        saw_input |= values[17] == Value::Int32(42);
    }
    assert!(saw_input, "input register echoed in the output stream");
    // The TCP pose matches the twin's kinematics.
    let (_, values) = c.receive_data().unwrap();
    let Value::Vector6d(pose) = values[4] else {
        panic!()
    };
    let snap = twin.snapshot();
    let expect = ur7e_model::kinematics::pose_to_ur(&snap.tcp_pose);
    for i in 0..3 {
        assert!((pose[i] - expect[i]).abs() < 1e-9);
    }
    c.pause().unwrap();
}

#[test]
fn protocol_v1_fallback() {
    let cfg = TwinConfig {
        max_protocol_version: 1,
        ..TwinConfig::ephemeral(Clock::RealTime)
    };
    let twin = Twin::start(cfg, Box::new(FreeSpace)).unwrap();
    let mut c = RtdeClient::connect_negotiated(twin.rtde_addr(), opts()).unwrap();
    assert_eq!(c.protocol_version(), 1);
    c.setup_outputs(&["timestamp", "actual_q"], 125.0).unwrap();
    c.start().unwrap();
    let (_, a) = c.receive_data().unwrap();
    let (_, b) = c.receive_data().unwrap();
    let (Value::Double(ta), Value::Double(tb)) = (a[0], b[0]) else {
        panic!()
    };
    // v1 streams at 125 Hz: 4 robot cycles apart.
    assert!((tb - ta - 0.008).abs() < 1e-9, "{ta} {tb}");
}

#[test]
fn secondary_accepts_only_our_program_and_dashboard_answers() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    let mut c = RtdeClient::connect_negotiated(twin.rtde_addr(), opts()).unwrap();
    c.setup_outputs(&["output_int_register_24", "runtime_state"], 100.0)
        .unwrap();
    c.start().unwrap();
    upload(
        twin.secondary_addr(),
        "def evil():\n  movej([0,0,0,0,0,0])\nend\n",
    );
    let text = loop {
        if let Incoming::Text(t) = c.receive().unwrap() {
            break t;
        }
    };
    assert!(text.message.contains("Program refused"), "{}", text.message);
    assert!(!twin.snapshot().program_running);
    upload(twin.secondary_addr(), PROGRAM);
    wait_until(&twin, "program start", |s| {
        s.program_running && s.program_status == contract::Status::Ready
    });

    let mut d = TcpStream::connect(twin.dashboard_addr()).unwrap();
    d.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let mut r = BufReader::new(d.try_clone().unwrap());
    let mut line = String::new();
    r.read_line(&mut line).unwrap();
    assert!(line.starts_with("Connected: Universal Robots Dashboard Server"));
    let mut ask = |cmd: &str| {
        d.write_all(format!("{cmd}\n").as_bytes()).unwrap();
        let mut line = String::new();
        r.read_line(&mut line).unwrap();
        line.trim_end().to_string()
    };
    assert_eq!(ask("robotmode"), "Robotmode: RUNNING");
    assert_eq!(ask("safetystatus"), "Safetystatus: NORMAL");
    assert_eq!(ask("running"), "Program running: true");
    assert_eq!(ask("stop"), "Stopped");
    assert_eq!(ask("programState"), "STOPPED usvla_servo");
    assert_eq!(ask("play"), "Starting program");
    assert_eq!(ask("running"), "Program running: true");
    assert_eq!(ask("power off"), "Powering off");
    assert_eq!(ask("robotmode"), "Robotmode: POWER_OFF");
    assert_eq!(ask("play"), "Failed to execute: Play");
    assert_eq!(ask("power on"), "Powering on");
    assert_eq!(ask("brake release"), "Brake releasing");
    assert_eq!(ask("robotmode"), "Robotmode: RUNNING");
    assert_eq!(ask("dance"), "Could not understand: 'dance'");
}

/// A lock-step client with our program's recipes.
struct Stepper {
    c: RtdeClient,
    inputs: ur7e_model::rtde::Recipe,
}

impl Stepper {
    fn new(twin: &Twin) -> Self {
        let mut c = RtdeClient::connect_negotiated(twin.rtde_addr(), opts()).unwrap();
        c.setup_outputs(
            &[
                "timestamp",
                "actual_q",
                "output_int_register_24",
                "target_q",
            ],
            500.0,
        )
        .unwrap();
        let inputs = c.setup_inputs(&INPUTS).unwrap();
        c.start().unwrap();
        Self { c, inputs }
    }

    /// Read the pending state, send inputs (one cycle), return the state read.
    fn cycle(
        &mut self,
        q: &Joints,
        hb: i32,
        mode: contract::Mode,
        limit_n: f64,
    ) -> (f64, Joints, contract::Status) {
        let (_, v) = self.c.receive_data().unwrap();
        self.c
            .send_inputs(&self.inputs, &inputs(q, hb, mode, limit_n))
            .unwrap();
        let (Value::Double(t), Value::Vector6d(q), Value::Int32(s)) = (v[0], v[1], v[2]) else {
            panic!()
        };
        (t, q, contract::Status::from_code(s))
    }
}

#[test]
fn lock_step_watchdog_stops_within_50_ms_and_latches() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::LockStep), Box::new(FreeSpace)).unwrap();
    upload(twin.secondary_addr(), PROGRAM);
    wait_until(&twin, "program", |s| s.program_running);
    let mut s = Stepper::new(&twin);
    let q0 = twin.config().initial_q_rad;
    let mut q = q0;
    let mut hb = 0;
    // Servo a slow ramp on the base joint for 0.5 s.
    let mut t_prev: Option<f64> = None;
    for k in 0..250 {
        q[0] = q0[0] + 0.001 * k as f64;
        hb += 1;
        let (t, _, _) = s.cycle(&q, hb, contract::Mode::Servo, 30.0);
        if let Some(p) = t_prev {
            assert!((t - p - 0.002).abs() < 1e-9, "one cycle per input package");
        }
        t_prev = Some(t);
    }
    let (t_last_beat, _, status) = s.cycle(&q, hb, contract::Mode::Servo, 30.0);
    assert_eq!(status, contract::Status::Servoing);
    // The driver stalls: the heartbeat stops changing (packages still flow in lock-step).
    let mut t_stop = None;
    for _ in 0..100 {
        let (t, _, status) = s.cycle(&q, hb, contract::Mode::Servo, 30.0);
        if status == contract::Status::Watchdog {
            t_stop = Some(t);
            break;
        }
    }
    let t_stop = t_stop.expect("watchdog tripped");
    assert!(
        t_stop - t_last_beat <= 0.050 + 1e-9,
        "watchdog after {} s",
        t_stop - t_last_beat
    );
    assert!(
        t_stop - t_last_beat >= 0.040,
        "watchdog too eager: {} s",
        t_stop - t_last_beat
    );
    // Latched: a live heartbeat in SERVO does not resume; HOLD re-arms.
    for _ in 0..50 {
        hb += 1;
        let (_, _, status) = s.cycle(&q, hb, contract::Mode::Servo, 30.0);
        assert_eq!(status, contract::Status::Watchdog);
    }
    let snap = twin.snapshot();
    assert!(
        snap.qd.iter().all(|v| *v == 0.0),
        "arm at rest after the watchdog stop"
    );
    hb += 1;
    s.cycle(&snap.q, hb, contract::Mode::Hold, 30.0);
    hb += 1;
    let (_, _, status) = s.cycle(&snap.q, hb, contract::Mode::Hold, 30.0);
    assert_eq!(status, contract::Status::Ready);
    // An oversized step is refused and latched.
    let mut far = snap.q;
    far[1] += 0.5;
    hb += 1;
    s.cycle(&far, hb, contract::Mode::Servo, 30.0);
    hb += 1;
    let (_, _, status) = s.cycle(&far, hb, contract::Mode::Servo, 30.0);
    assert_eq!(status, contract::Status::BadTarget);
    assert!(twin.events().iter().any(|e| e.what.contains("watchdog")));
}

#[test]
fn config_parses_and_rejects_nonsense() {
    let c = TwinConfig::from_toml(
        "clock = \"lock_step\"\nrtde_port = 0\n[environment]\nkind = \"spring_plane\"\nsurface_z_m = 0.1\nstiffness_n_m = 500.0\ndamping_n_s_m = 5.0\n",
    )
    .unwrap();
    assert_eq!(c.clock, Clock::LockStep);
    assert!(matches!(
        c.environment,
        EnvironmentConfig::SpringPlane { .. }
    ));
    assert!(TwinConfig::from_toml("frequency_hz = -3.0").is_err());
    assert!(TwinConfig::from_toml("wat = 1").is_err());
    assert!(TwinConfig::from_toml("initial_q_rad = [0.0, 0.0, 9.0, 0.0, 0.0, 0.0]").is_err());
}

#[test]
fn client_reconnects_with_the_same_recipes() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    let mut c = RtdeClient::connect_negotiated(twin.rtde_addr(), opts()).unwrap();
    c.setup_outputs(&["timestamp", "input_int_register_30"], 250.0)
        .unwrap();
    let inputs = c.setup_inputs(&["input_int_register_30"]).unwrap();
    c.start().unwrap();
    let (_, before) = c.receive_data().unwrap();
    c.reconnect().unwrap();
    let inputs_again = c.output_recipes().len();
    assert_eq!(inputs_again, 1);
    // The input register was released by the old connection and is ours again.
    c.send_inputs(&inputs, &[Value::Int32(7)]).unwrap();
    let mut seen = false;
    for _ in 0..100 {
        let (_, v) = c.receive_data().unwrap();
        assert!(v[0].as_f64().unwrap() > before[0].as_f64().unwrap());
        if v[1] == Value::Int32(7) {
            seen = true;
            break;
        }
    }
    assert!(seen, "inputs flow after the reconnect");
}

/// The output variables of UR's RTDE guide for a 5.21 controller and their types, written out
/// apart from the twin's own table. Registers: `X` stands for every index of the family.
const GUIDE_OUTPUTS: &str = "timestamp DOUBLE, target_q VECTOR6D, target_qd VECTOR6D,
    target_qdd VECTOR6D, target_current VECTOR6D, target_moment VECTOR6D, actual_q VECTOR6D,
    actual_qd VECTOR6D, actual_current VECTOR6D, joint_control_output VECTOR6D,
    actual_TCP_pose VECTOR6D, actual_TCP_speed VECTOR6D, actual_TCP_force VECTOR6D,
    target_TCP_pose VECTOR6D, target_TCP_speed VECTOR6D, actual_digital_input_bits UINT64,
    joint_temperatures VECTOR6D, actual_execution_time DOUBLE, robot_mode INT32,
    joint_mode VECTOR6INT32, safety_mode INT32, safety_status INT32,
    actual_tool_accelerometer VECTOR3D, speed_scaling DOUBLE, target_speed_fraction DOUBLE,
    actual_momentum DOUBLE, actual_main_voltage DOUBLE, actual_robot_voltage DOUBLE,
    actual_robot_current DOUBLE, actual_joint_voltage VECTOR6D,
    actual_digital_output_bits UINT64, runtime_state UINT32, elbow_position VECTOR3D,
    elbow_velocity VECTOR3D, robot_status_bits UINT32, safety_status_bits UINT32,
    analog_io_types UINT32, standard_analog_input0 DOUBLE, standard_analog_input1 DOUBLE,
    standard_analog_output0 DOUBLE, standard_analog_output1 DOUBLE, io_current DOUBLE,
    euromap67_input_bits UINT32, euromap67_output_bits UINT32, euromap67_24V_voltage DOUBLE,
    euromap67_24V_current DOUBLE, tool_mode UINT32, tool_analog_input_types UINT32,
    tool_analog_input0 DOUBLE, tool_analog_input1 DOUBLE, tool_output_voltage INT32,
    tool_output_current DOUBLE, tool_temperature DOUBLE, tcp_force_scalar DOUBLE,
    output_bit_registers0_to_31 UINT32, output_bit_registers32_to_63 UINT32,
    input_bit_registers0_to_31 UINT32, input_bit_registers32_to_63 UINT32,
    tool_output_mode UINT8, tool_digital_output0_mode UINT8, tool_digital_output1_mode UINT8,
    payload DOUBLE, payload_cog VECTOR3D, payload_inertia VECTOR6D, script_control_line UINT32,
    ft_raw_wrench VECTOR6D, joint_position_deviation_ratio DOUBLE,
    collision_detection_ratio DOUBLE, time_scale_source INT32,
    actual_robot_energy_consumed DOUBLE, actual_robot_braking_energy_dissipated DOUBLE,
    encoder0_raw INT32, encoder1_raw INT32, wrench_calc_from_currents VECTOR6D,
    output_bit_register_X BOOL, output_int_register_X INT32, output_double_register_X DOUBLE,
    input_bit_register_X BOOL, input_int_register_X INT32, input_double_register_X DOUBLE";

/// Every guide output with its type, registers expanded (bits 64-127, int and double 0-47).
fn guide_outputs() -> Vec<(String, FieldType)> {
    GUIDE_OUTPUTS
        .split(',')
        .flat_map(|entry| {
            let (name, ty) = entry.trim().split_once(' ').unwrap();
            let ty = FieldType::parse(ty).unwrap();
            let range = match name.strip_suffix('X') {
                None => return vec![(name.to_string(), ty)],
                Some(p) if p.contains("bit") => 64..=127,
                Some(_) => 0..=47,
            };
            let prefix = name.trim_end_matches('X');
            range.map(|i| (format!("{prefix}{i}"), ty)).collect()
        })
        .collect()
}

#[test]
fn every_guide_output_in_one_recipe_with_its_type_and_plausible_values() {
    let guide = guide_outputs();
    // The twin serves exactly the guide's outputs.
    let mut served = Robot::output_names();
    let mut expected: Vec<String> = guide.iter().map(|(n, _)| n.clone()).collect();
    served.sort();
    expected.sort();
    assert_eq!(served, expected);

    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    let mut c = RtdeClient::connect_negotiated(twin.rtde_addr(), opts()).unwrap();
    let names: Vec<&str> = guide.iter().map(|(n, _)| n.as_str()).collect();
    let recipe = c.setup_outputs(&names, 125.0).unwrap();
    let want: Vec<FieldType> = guide.iter().map(|(_, t)| *t).collect();
    assert_eq!(recipe.types, want);
    c.start().unwrap();
    // Strict parsing: the package has exactly the recipe's bytes, each value its type.
    let (_, values) = c.receive_data().unwrap();
    let value = |name: &str| values[names.iter().position(|n| *n == name).unwrap()];
    for (v, (name, t)) in values.iter().zip(&guide) {
        assert_eq!(v.field_type(), *t, "{name}");
    }
    let d = |name: &str| value(name).as_f64().unwrap();
    let v6 = |name: &str| match value(name) {
        Value::Vector6d(v) => v,
        v => panic!("{name}: {v:?}"),
    };
    let v3 = |name: &str| match value(name) {
        Value::Vector3d(v) => v,
        v => panic!("{name}: {v:?}"),
    };
    assert_eq!(d("actual_main_voltage"), 48.0);
    assert_eq!(d("actual_robot_voltage"), 48.0);
    assert_eq!(v6("joint_temperatures"), [35.0; 6]);
    assert_eq!(d("payload"), 0.4);
    // Half-way along the default tool (0.035 m holder + 0.125 m probe).
    assert!((v3("payload_cog")[2] - 0.08).abs() < 1e-12);
    // At rest in the home pose: upper arm straight up, so the elbow stands 0.1625 + 0.425 m high
    // above the base axis; gravity loads shoulder and elbow, not the base.
    let elbow = v3("elbow_position");
    assert!(
        (elbow[2] - 0.5875).abs() < 1e-6 && elbow[0].hypot(elbow[1]) < 0.2,
        "{elbow:?}"
    );
    assert_eq!(v3("elbow_velocity"), [0.0; 3]);
    let current = v6("actual_current");
    assert!(current[0].abs() < 1e-9 && current[1].abs() > 0.5 && current[2].abs() > 0.5);
    assert!(current.iter().all(|a| a.abs() < 10.0), "{current:?}");
    assert_eq!(v6("target_current"), current);
    assert_eq!(d("actual_momentum"), 0.0);
    assert_eq!(v6("target_qdd"), [0.0; 6]);
    // The accelerometer feels 1 g at rest.
    let acc = v3("actual_tool_accelerometer");
    assert!((acc.iter().map(|a| a * a).sum::<f64>().sqrt() - 9.81).abs() < 1e-6);
    assert_eq!(d("tcp_force_scalar"), 0.0);
    assert!(d("actual_robot_current") > 0.5);
    assert_eq!(value("actual_digital_output_bits"), Value::Uint64(0));
    assert_eq!(value("joint_mode"), Value::Vector6Int32([253; 6]));
}

#[test]
fn unknown_and_misplaced_names_are_not_found() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    let mut c = RtdeClient::connect_negotiated(twin.rtde_addr(), opts()).unwrap();
    for name in [
        "actual_current_as_torque",
        "input_int_register_48",
        "input_int_register_024",
        "input_int_register_+1",
        "output_bit_register_63",
        "standard_digital_output",
        "speed_slider_mask",
    ] {
        match c.setup_outputs(&["timestamp", name], 125.0) {
            Err(RtdeError::NotFound(n)) => assert_eq!(n, name),
            other => panic!("{name:?}: {other:?}"),
        }
    }
    for name in [
        "output_int_register_24",
        "actual_q",
        "actual_digital_output_bits",
    ] {
        assert!(
            matches!(c.setup_inputs(&[name]), Err(RtdeError::NotFound(_))),
            "{name}"
        );
    }
}

#[test]
fn io_outputs_are_set_under_their_masks_beside_the_control_program() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    // The control program's registers, as the driver holds them.
    let mut driver = RtdeClient::connect_negotiated(twin.rtde_addr(), opts()).unwrap();
    driver.setup_inputs(&INPUTS).unwrap();
    // An IO client (as ur_rtde's RTDEIOInterface) takes the IO and its own register 23 ...
    let mut io = RtdeClient::connect_negotiated(twin.rtde_addr(), opts()).unwrap();
    let io_names = [
        "input_int_register_23",
        "standard_digital_output_mask",
        "standard_digital_output",
        "configurable_digital_output_mask",
        "configurable_digital_output",
        "tool_digital_output_mask",
        "tool_digital_output",
        "standard_analog_output_mask",
        "standard_analog_output_type",
        "standard_analog_output_0",
        "standard_analog_output_1",
        "speed_slider_mask",
        "speed_slider_fraction",
    ];
    let io_recipe = io.setup_inputs(&io_names).unwrap();
    // ... but never the program's.
    assert!(matches!(
        io.setup_inputs(&["input_int_register_24"]),
        Err(RtdeError::InUse(_))
    ));
    let mut r = RtdeClient::connect_negotiated(twin.rtde_addr(), opts()).unwrap();
    let outs = [
        "actual_digital_output_bits",
        "standard_analog_output0",
        "standard_analog_output1",
        "analog_io_types",
        "target_speed_fraction",
    ];
    r.setup_outputs(&outs, 500.0).unwrap();
    r.start().unwrap();
    // `on`: the pattern below; off: every output cleared, analog ratios 1.
    let send = |io: &mut RtdeClient, masks: u8, on: bool, fraction: f64| {
        let u8v = |v: u8| Value::Uint8(if on { v } else { 0 });
        let ratio = |v: f64| Value::Double(if on { v } else { 1.0 });
        let values = [
            Value::Int32(0),
            Value::Uint8(masks),
            u8v(0b1010_0101),
            Value::Uint8(masks),
            u8v(0b0000_0011),
            Value::Uint8(masks),
            u8v(0b10),
            Value::Uint8(masks & 0b11),
            u8v(0b10),
            ratio(0.5),
            ratio(0.25),
            Value::Uint32(u32::from(masks & 1)),
            Value::Double(fraction),
        ];
        io.send_inputs(&io_recipe, &values).unwrap();
    };
    let settled = |r: &mut RtdeClient, want: &[Value]| {
        for _ in 0..500 {
            let (_, v) = r.receive_data().unwrap();
            if v == want {
                return;
            }
        }
        panic!("outputs never became {want:?}");
    };
    let initial = [
        Value::Uint64(0),
        Value::Double(0.004),
        Value::Double(0.004),
        Value::Uint32(0),
        Value::Double(1.0),
    ];
    settled(&mut r, &initial);
    // Every mask bit set: standard 0xa5, configurable 0x03 (bits 8-9), tool bit 1 (bit 17);
    // analog 0 a current (4 + 0.5·16 mA), analog 1 a voltage (0.25·10 V); slider 0.3.
    send(&mut io, 0xff, true, 0.3);
    let set = [
        Value::Uint64(0xa5 | 0x03 << 8 | 1 << 17),
        Value::Double(0.004 + 0.016 * 0.5),
        Value::Double(10.0 * 0.25),
        Value::Uint32(0b10 << 2),
        Value::Double(0.3),
    ];
    settled(&mut r, &set);
    // No mask bit: nothing changes.
    send(&mut io, 0, false, 0.9);
    for _ in 0..50 {
        assert_eq!(r.receive_data().unwrap().1, set);
    }
    // Mask bits 0-3 only: those bits of the standard and configurable outputs clear, analog
    // output 1 and the tool output stay (the slider's mask is bit 0, set: it follows).
    send(&mut io, 0b0000_1101, false, 0.9);
    settled(
        &mut r,
        &[
            Value::Uint64(0xa0 | 0x02 << 8 | 1 << 17),
            Value::Double(0.004 + 0.016),
            Value::Double(10.0 * 0.25),
            Value::Uint32(0b10 << 2),
            Value::Double(0.9),
        ],
    );
}

/// Read one primary-protocol message: its type and body after the 5-byte header.
fn primary_message(s: &mut TcpStream) -> (u8, Vec<u8>) {
    let mut head = [0u8; 5];
    std::io::Read::read_exact(s, &mut head).unwrap();
    let len = i32::from_be_bytes(head[..4].try_into().unwrap()) as usize;
    let mut body = vec![0u8; len - 5];
    std::io::Read::read_exact(s, &mut body).unwrap();
    (head[4], body)
}

#[test]
fn secondary_streams_robot_state_at_10_hz() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    let mut s = TcpStream::connect(twin.secondary_addr()).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let mut stamps = Vec::new();
    for _ in 0..4 {
        let (kind, body) = primary_message(&mut s);
        assert_eq!(kind, 16, "robot state message");
        // Sub-packages: robot mode data (0), joint data (1), cartesian info (4).
        let mut at = 0;
        let mut seen = Vec::new();
        while at < body.len() {
            let len = i32::from_be_bytes(body[at..at + 4].try_into().unwrap()) as usize;
            let (t, p) = (body[at + 4], &body[at + 5..at + len]);
            let f64_at = |o: usize| f64::from_be_bytes(p[o..o + 8].try_into().unwrap());
            match t {
                0 => {
                    assert_eq!(len, 47);
                    stamps.push(u64::from_be_bytes(p[..8].try_into().unwrap()));
                    // Powered, not protective-stopped, robot mode RUNNING, full speed.
                    assert_eq!((p[10], p[12], p[15]), (1, 0, 7));
                    assert_eq!((f64_at(17), f64_at(25)), (1.0, 1.0));
                }
                1 => {
                    assert_eq!(len, 5 + 6 * 41);
                    let q = twin.config().initial_q_rad;
                    for (i, q) in q.iter().enumerate() {
                        assert_eq!(f64_at(41 * i), *q);
                        assert_eq!(p[41 * i + 40], 253, "joint mode RUNNING");
                    }
                    let volts = f32::from_be_bytes(p[28..32].try_into().unwrap());
                    assert_eq!(volts, 48.0);
                }
                4 => {
                    assert_eq!(len, 5 + 96);
                    let pose = ur7e_model::kinematics::pose_to_ur(&twin.snapshot().tcp_pose);
                    assert!((0..6).all(|i| (f64_at(8 * i) - pose[i]).abs() < 1e-12));
                    // The TCP offset: 0.16 m along the flange z axis.
                    assert_eq!(f64_at(8 * 8), 0.16);
                }
                other => panic!("sub-package {other}"),
            }
            seen.push(t);
            at += len;
        }
        assert_eq!(seen, [0, 1, 4]);
    }
    // 10 Hz of robot time (µs stamps), within the scheduling of a loaded machine.
    for w in stamps.windows(2) {
        let dt = (w[1] - w[0]) as f64 * 1e-6;
        assert!((0.07..0.2).contains(&dt), "{stamps:?}");
    }
    // The program upload still works on a streaming socket.
    upload(twin.secondary_addr(), PROGRAM);
    wait_until(&twin, "program start", |s| s.program_running);
}
