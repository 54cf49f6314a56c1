//! Loopback tests of the twin's servers with our RTDE client.

use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::time::Duration;

use super::*;
use crate::contract::{self, PROGRAM};
use crate::rtde::{ClientOptions, Incoming, RtdeClient, RtdeError, Value};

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
    let expect = crate::kinematics::pose_to_ur(&snap.tcp_pose);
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
    inputs: crate::rtde::Recipe,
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
