//! Driver against the twin over loopback, and against misbehaving servers.

use std::io::Write;
use std::net::TcpListener;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Translation3, Vector3};

use crate::contract::Status;
use crate::driver::{Driver, DriverConfig, DriverError, Fault, LockStep, OUTPUT_NAMES};
use crate::rtde::protocol::{
    ClientMessage, FieldType, PacketReader, ServerMessage, SetupEntry, frame,
};
use ur7e_twin::robot::Robot;
use ur7e_twin::{Clock, FreeSpace, Twin, TwinConfig};
use ur7e_twin::{ContactSample, Environment, SpringPlane};

pub(crate) fn config(twin: &Twin) -> DriverConfig {
    // Generous wall-clock staleness: the test machine is shared and loaded.
    DriverConfig {
        stale_wall_s: 0.5,
        ..DriverConfig::for_controller(&twin.controller_address(), twin.config().tool)
    }
}

pub(crate) fn wait_robot(
    driver: &Driver,
    what: &str,
    f: impl Fn(&crate::driver::RobotState) -> bool,
) -> crate::driver::RobotState {
    let deadline = Instant::now() + Duration::from_secs(20);
    while Instant::now() < deadline {
        if let Some(s) = driver.state()
            && f(&s)
        {
            return s;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    panic!(
        "timed out waiting for {what}; fault {:?}; events {:?}",
        driver.fault(),
        driver.events()
    );
}

/// Follow a pose path with 15 Hz commands on robot time until `until_s`, or until `stop` says so.
fn follow(
    driver: &Driver,
    start_tick: u64,
    until_s: f64,
    path: impl Fn(f64) -> Isometry3<f64>,
    mut stop: impl FnMut(&crate::driver::RobotState) -> bool,
) -> (u64, Vec<(f64, Isometry3<f64>)>) {
    let period = 1.0 / 15.0;
    let mut tick = start_tick;
    let rx = driver.subscribe();
    let mut next_s = driver.state().unwrap().timestamp_s;
    let mut sent = Vec::new();
    while let Ok(s) = rx.recv_timeout(Duration::from_secs(5)) {
        if s.timestamp_s >= until_s || stop(&s) {
            break;
        }
        if s.timestamp_s + 1e-9 >= next_s {
            let target = path(s.timestamp_s + period);
            tick += 1;
            if driver.command_pose(tick, target).is_err() {
                break;
            }
            sent.push((s.timestamp_s + period, target));
            next_s = s.timestamp_s + period;
        }
    }
    (tick, sent)
}

#[test]
fn tracks_10_s_of_targets_in_lock_step() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::LockStep), Box::new(FreeSpace)).unwrap();
    let driver = Driver::connect(DriverConfig {
        lock_step: Some(LockStep::default()),
        ..config(&twin)
    })
    .unwrap();
    let start = driver.state().unwrap();
    let t0 = start.timestamp_s;
    let home = driver.kinematics().fk(&start.q);
    // A 4 cm circle in the horizontal plane at about 25 mm/s, with a slow roll of the probe.
    let path = |t: f64| {
        let a = 0.6 * (t - t0);
        let offset = Vector3::new(0.04 * (a.cos() - 1.0), 0.04 * a.sin(), 0.0);
        let roll =
            nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.2 * (t - t0).sin());
        Isometry3::from_parts(
            Translation3::from(home.translation.vector + offset),
            roll * home.rotation,
        )
    };
    let before = driver.cycles();
    let (_, sent) = follow(&driver, 0, t0 + 10.0, path, |_| false);
    assert!(
        driver.fault().is_none(),
        "{:?} {:?}",
        driver.fault(),
        driver.events()
    );
    assert!(sent.len() >= 140, "15 Hz for 10 s: {}", sent.len());
    assert!(
        driver.cycles() - before >= 4990,
        "500 Hz cycles: {}",
        driver.cycles() - before
    );
    // The arm ends where the path does.
    let end = wait_robot(&driver, "settle", |s| s.qd.iter().all(|v| v.abs() < 1e-4));
    let last = sent.last().unwrap().1;
    let err_m = (twin.snapshot().tcp_pose.translation.vector - last.translation.vector).norm();
    assert!(err_m < 1e-3, "final tracking error {err_m} m");
    // The robot-reported TCP matches the driver's kinematics.
    let fk = driver.kinematics().fk(&end.q);
    assert!((fk.translation.vector - end.tcp_pose.translation.vector).norm() < 1e-9);
    let lat = driver.cycle_latencies();
    assert!(!lat.is_empty());
    driver.close();
}

#[test]
fn watchdog_stops_the_arm_when_the_driver_stalls() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    // The 300 ms stall would also pass the command deadline: this test is about the program's
    // watchdog, which must act first on its own.
    let driver = Driver::connect(DriverConfig {
        command_deadline_s: 1.0,
        ..config(&twin)
    })
    .unwrap();
    let s = driver.state().unwrap();
    let home = driver.kinematics().fk(&s.q);
    let t0 = s.timestamp_s;
    // Move slowly in y for half a second, then stall the driver for 300 ms.
    let path = |t: f64| home * Isometry3::translation(0.0, 0.02 * (t - t0), 0.0);
    let (mut tick, _) = follow(&driver, 0, t0 + 0.5, path, |_| false);
    if driver.fault().is_some() {
        // A loaded test machine can starve the driver for 50 ms on its own: that is the
        // watchdog working; re-arm and start the stall from a clean state.
        driver.rearm(Duration::from_secs(5)).unwrap();
        tick = 0;
    }
    let here = driver.kinematics().fk(&driver.state().unwrap().q);
    tick += 1;
    driver
        .command_pose(tick, here * Isometry3::translation(0.0, 0.001, 0.0))
        .unwrap();
    // Every state, not the newest: the driver's HOLD clears the program's latched WATCHDOG
    // status within a few cycles, which a poll on a loaded machine can miss.
    let rx = driver.subscribe();
    driver.inject_stall(Duration::from_millis(300));
    let s = loop {
        let s = rx
            .recv_timeout(Duration::from_secs(20))
            .unwrap_or_else(|_| panic!("no watchdog state; events {:?}", driver.events()));
        if s.program_status == Status::Watchdog {
            break s;
        }
    };
    assert_eq!(driver.fault(), Some(Fault::ProgramStop(Status::Watchdog)));
    let events = twin.events();
    let e = events
        .iter()
        .find(|e| e.what.contains("watchdog"))
        .expect("twin saw the watchdog");
    assert!(e.what.contains("after 25 quiet cycles"), "{}", e.what);
    // 25 cycles of 2 ms: the stop comes no later than 50 ms of robot time after the last beat.
    assert!(s.timestamp_s >= e.time_s);
    let snap = twin.snapshot();
    assert!(
        snap.qd.iter().all(|v| *v == 0.0),
        "arm at rest: {:?}",
        snap.qd
    );
    // No motion until a deliberate re-arm.
    assert!(matches!(
        driver.command_pose(tick + 1, home),
        Err(DriverError::Faulted(_))
    ));
    driver.rearm(Duration::from_secs(5)).unwrap();
    assert!(driver.fault().is_none());
    assert!(
        driver
            .command_pose(1, driver.kinematics().fk(&driver.state().unwrap().q))
            .is_ok()
    );
}

/// The probe's pose at the twin's initial joints, and a skin of 2 N/mm 5 mm below it.
fn home_above_skin(cfg: &TwinConfig) -> (Isometry3<f64>, SpringPlane) {
    let home = crate::kinematics::Ur7e::with_probe(&cfg.tool).fk(&cfg.initial_q_rad);
    let skin = SpringPlane {
        surface_z_m: home.translation.z - 0.005,
        stiffness_n_m: 2000.0,
        damping_n_s_m: 0.0,
    };
    (home, skin)
}

#[test]
fn force_reflex_trips_backs_off_and_latches() {
    let cfg = TwinConfig::ephemeral(Clock::LockStep);
    let (home, plane) = home_above_skin(&cfg);
    let twin = Twin::start(cfg, Box::new(plane)).unwrap();
    let driver = Driver::connect(config(&twin)).unwrap();
    let t0 = driver.state().unwrap().timestamp_s;
    // Press down at 15 mm/s, toward 4 cm below the surface (80 N) if nothing stopped it.
    let path = |t: f64| Isometry3::translation(0.0, 0.0, -(0.015 * (t - t0)).min(0.045)) * home;
    let (tick, _) = follow(&driver, 0, t0 + 4.0, path, |s| s.force_n() > 25.0);
    let tripped = wait_robot(&driver, "reflex", |_| {
        matches!(driver.fault(), Some(Fault::ForceReflex { .. }))
    });
    assert!(
        tripped.force_n() <= 26.0,
        "reflex at {} N",
        tripped.force_n()
    );
    // At 2 N/mm it trips about 12.5 mm in. It backs off in 5 mm steps while the force at a
    // step's end is over 2 N: after one step 15 N, after two 5 N, after three out of the skin,
    // where it holds. So the TCP rises three steps, and then some: the servo's feedforward
    // tracks a steady path without lag, and the hold at the end brakes from 40 mm/s with
    // `stopj` (10 rad/s² on joints turning at about 0.08 rad/s, 8 ms) and takes one cycle to
    // start: 0.16 + 0.08 mm further, 0.5 mm allowed.
    let settled = wait_robot(&driver, "back-off", |s| {
        s.force_n() <= 2.0 && s.qd.iter().all(|v| v.abs() < 1e-5)
    });
    let rise_m = settled.tcp_pose.translation.z - tripped.tcp_pose.translation.z;
    assert!(
        (0.015..=0.0155).contains(&rise_m),
        "backed off {rise_m} m; events {:?}",
        driver.events()
    );
    let lateral_m = (settled.tcp_pose.translation.vector.xy()
        - tripped.tcp_pose.translation.vector.xy())
    .norm();
    assert!(lateral_m < 1e-4, "strayed {lateral_m} m sideways");
    assert!(matches!(
        driver.command_pose(tick + 1, home),
        Err(DriverError::Faulted(Fault::ForceReflex { .. }))
    ));
    // The program's own reflex never had to act.
    assert!(!twin.events().iter().any(|e| e.what.contains("reflex")));
    driver.rearm(Duration::from_secs(5)).unwrap();
    assert!(driver.fault().is_none());
}

#[test]
fn withdraw_lifts_a_probe_in_contact_and_a_stop_does_not_cut_the_back_off_short() {
    let cfg = TwinConfig::ephemeral(Clock::LockStep);
    let (home, plane) = home_above_skin(&cfg);
    let twin = Twin::start(cfg, Box::new(plane)).unwrap();
    let driver = Driver::connect(config(&twin)).unwrap();
    let t0 = driver.state().unwrap().timestamp_s;
    // Press 8 mm into the skin (16 N at 2 N/mm) and hold there.
    let path = |t: f64| Isometry3::translation(0.0, 0.0, -(0.015 * (t - t0)).min(0.013)) * home;
    follow(&driver, 0, t0 + 1.5, path, |_| false);
    let pressing = wait_robot(&driver, "contact", |s| {
        s.force_n() > 15.0 && s.qd.iter().all(|v| v.abs() < 1e-4)
    });
    driver.withdraw();
    // Half-way through the first step the supervisor stops the arm: the back-off goes on.
    wait_robot(&driver, "backing off", |s| {
        s.tcp_pose.translation.z > pressing.tcp_pose.translation.z + 0.002
    });
    driver.stop();
    // Two 5 mm steps: 6 N after the first, out of the skin after the second; then the
    // overshoot of the hold's braking (0.5 mm at most, as for the reflex above).
    let settled = wait_robot(&driver, "lifted", |s| {
        s.force_n() <= 2.0 && s.qd.iter().all(|v| v.abs() < 1e-5)
    });
    let rise_m = settled.tcp_pose.translation.z - pressing.tcp_pose.translation.z;
    assert!(
        (0.01..=0.0105).contains(&rise_m),
        "lifted {rise_m} m; events {:?}",
        driver.events()
    );
    // A withdrawal latches nothing: a new verified command moves the arm again.
    assert_eq!(driver.fault(), None);
    // Out of contact, a withdrawal is a stop: nothing moves.
    driver.withdraw();
    std::thread::sleep(Duration::from_millis(200));
    let still = driver.state().unwrap();
    assert!(
        (still.tcp_pose.translation.vector - settled.tcp_pose.translation.vector).norm() < 1e-6
    );
    assert!(
        driver
            .events()
            .iter()
            .any(|e| e.what == "withdraw requested: stopped"),
        "{:?}",
        driver.events()
    );
}

#[test]
fn program_reflex_is_independent_of_the_driver() {
    let cfg = TwinConfig::ephemeral(Clock::LockStep);
    let (home, plane) = home_above_skin(&cfg);
    let twin = Twin::start(cfg, Box::new(plane)).unwrap();
    let driver = Driver::connect(DriverConfig {
        reflex_force_n: 1000.0,
        ..config(&twin)
    })
    .unwrap();
    let t0 = driver.state().unwrap().timestamp_s;
    let path = |t: f64| Isometry3::translation(0.0, 0.0, -(0.015 * (t - t0)).min(0.045)) * home;
    follow(&driver, 0, t0 + 4.0, path, |s| {
        s.program_status == Status::Reflex
    });
    let tripped = wait_robot(&driver, "program reflex", |s| {
        s.program_status == Status::Reflex
    });
    assert_eq!(driver.fault(), Some(Fault::ProgramStop(Status::Reflex)));
    // The program retreats along the tool axis until the force is under its 30 N, stops, and
    // re-arms on the driver's HOLD once still. Its `stopj` from the retreat's 40 mm/s carries
    // the probe about 0.25 mm (0.5 N at 2 N/mm) further out.
    let settled = wait_robot(&driver, "the retreat's end", |s| {
        s.program_status == Status::Ready && s.qd.iter().all(|v| v.abs() < 1e-5)
    });
    assert!(
        (28.5..=30.0).contains(&settled.force_n()),
        "stopped at {} N",
        settled.force_n()
    );
    let rise = settled.tcp_pose.translation.vector - tripped.tcp_pose.translation.vector;
    assert!(rise.z > 0.0 && rise.xy().norm() < 1e-4, "moved {rise:?}");
    assert_eq!(driver.fault(), Some(Fault::ProgramStop(Status::Reflex)));
}

/// A skin that rises toward the probe at `speed_m_s` from robot time `from_s` for `rise_m`.
struct RisingPlane {
    plane: SpringPlane,
    from_s: f64,
    speed_m_s: f64,
    rise_m: f64,
}

impl Environment for RisingPlane {
    fn contact(&mut self, pose: &Isometry3<f64>, v: &Vector3<f64>, t: f64) -> ContactSample {
        let risen_m = (self.speed_m_s * (t - self.from_s)).clamp(0.0, self.rise_m);
        let mut plane = self.plane;
        plane.surface_z_m += risen_m;
        plane.contact(pose, v, t)
    }
}

/// The largest force a held probe meets while the skin under it rises 25 mm at 20 mm/s (60 N
/// at 2 N/mm if nothing yielded), with the driver's and the program's reflexes at `driver_n`
/// and `program_n`.
fn held_probe_under_a_rising_skin(driver_n: f64, program_n: f64) -> f64 {
    let cfg = TwinConfig::ephemeral(Clock::LockStep);
    let (home, plane) = home_above_skin(&cfg);
    let skin = RisingPlane {
        plane,
        from_s: 1.5,
        speed_m_s: 0.02,
        rise_m: 0.025,
    };
    let twin = Twin::start(cfg, Box::new(skin)).unwrap();
    let driver = Driver::connect(DriverConfig {
        reflex_force_n: driver_n,
        program_reflex_force_n: program_n,
        ..config(&twin)
    })
    .unwrap();
    let t0 = driver.state().unwrap().timestamp_s;
    // 2.5 mm into the skin (5 N), held there, before the skin starts to rise.
    let path = |t: f64| Isometry3::translation(0.0, 0.0, -(0.015 * (t - t0)).min(0.0075)) * home;
    follow(&driver, 0, 1.4, path, |_| false);
    driver.stop();
    let rx = driver.subscribe();
    let mut largest_n = 0.0f64;
    while let Ok(s) = rx.recv_timeout(Duration::from_secs(20)) {
        largest_n = largest_n.max(s.force_n());
        if s.timestamp_s > 1.5 + 0.025 / 0.02 + 1.0 {
            break;
        }
    }
    largest_n
}

#[test]
fn a_skin_rising_into_a_held_probe_is_yielded_to_by_either_reflex() {
    // The skin gains on the probe only until the yield reaches the skin's 20 mm/s: with the
    // driver's back-off a step to 40 mm/s within a cycle and the servo's lag (the feedforward
    // keeps it small), with the program's `speedl` at 1 m/s² within 20 ms, 0.2 mm (0.4 N); and
    // one cycle of detection, 0.04 mm. So either reflex holds the force within 0.5 N of its
    // threshold, where a stopped arm would meet 60 N.
    let driver_only = held_probe_under_a_rising_skin(25.0, 1000.0);
    assert!(
        driver_only <= 25.5,
        "the driver's reflex let {driver_only} N through"
    );
    let program_only = held_probe_under_a_rising_skin(1000.0, 30.0);
    assert!(
        program_only <= 30.5,
        "the program's reflex let {program_only} N through"
    );
}

/// A plane whose height the test can move (the patient moves away).
#[derive(Clone)]
struct MovablePlane(Arc<Mutex<SpringPlane>>);

impl Environment for MovablePlane {
    fn contact(&mut self, pose: &Isometry3<f64>, v: &Vector3<f64>, t: f64) -> ContactSample {
        let mut p = *self.0.lock().unwrap();
        p.contact(pose, v, t)
    }
}

#[test]
fn protective_stop_needs_a_deliberate_rearm() {
    let cfg = TwinConfig {
        protective_force_n: 40.0,
        ..TwinConfig::ephemeral(Clock::LockStep)
    };
    let (home, plane) = home_above_skin(&cfg);
    let plane = Arc::new(Mutex::new(plane));
    let twin = Twin::start(cfg, Box::new(MovablePlane(plane.clone()))).unwrap();
    let driver = Driver::connect(DriverConfig {
        reflex_force_n: 1000.0,
        program_reflex_force_n: 1000.0,
        ..config(&twin)
    })
    .unwrap();
    let t0 = driver.state().unwrap().timestamp_s;
    let path = |t: f64| Isometry3::translation(0.0, 0.0, -(0.015 * (t - t0)).min(0.045)) * home;
    let (tick, _) = follow(&driver, 0, t0 + 5.0, path, |s| s.safety_mode != 1);
    let stopped = wait_robot(&driver, "protective stop", |s| s.safety_mode == 3);
    assert!(matches!(
        driver.fault(),
        Some(Fault::SafetyStop { safety_mode: 3 })
    ));
    assert!(matches!(
        driver.command_pose(tick + 1, home),
        Err(DriverError::Faulted(_))
    ));
    // Robot time goes on (the driver keeps cycling); nothing resumes by itself.
    let later = wait_robot(&driver, "6 s later", |s| {
        s.timestamp_s > stopped.timestamp_s + 6.0
    });
    assert_eq!(later.safety_mode, 3);
    assert!(matches!(driver.fault(), Some(Fault::SafetyStop { .. })));
    assert!(!twin.snapshot().program_running);
    // The patient is moved clear, then the operator re-arms: unlock, upload, READY.
    plane.lock().unwrap().surface_z_m -= 0.1;
    driver.rearm(Duration::from_secs(5)).unwrap();
    assert!(driver.fault().is_none());
    assert!(twin.snapshot().program_running);
    let q = driver.state().unwrap().q;
    assert!(driver.command_pose(1, driver.kinematics().fk(&q)).is_ok());
}

#[test]
fn a_lost_connection_is_reconnected_only_by_a_deliberate_rearm() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    let driver = Driver::connect(config(&twin)).unwrap();
    let before = driver.cycles();
    twin.cut_rtde_connections();
    let deadline = Instant::now() + Duration::from_secs(10);
    while driver.fault().is_none() {
        assert!(Instant::now() < deadline, "no fault after the cut");
        std::thread::sleep(Duration::from_millis(1));
    }
    // Nothing reconnects by itself: the cycle count stays, commands are refused.
    std::thread::sleep(Duration::from_millis(300));
    let stalled = driver.cycles();
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(
        driver.cycles(),
        stalled,
        "cycles went on without a connection"
    );
    assert!(stalled >= before);
    let q = driver.state().unwrap().q;
    assert!(matches!(
        driver.command_pose(1, driver.kinematics().fk(&q)),
        Err(DriverError::Faulted(_))
    ));
    // The program's watchdog stopped the arm meanwhile (no heartbeat for 50 ms).
    let snap = twin.snapshot();
    assert!(snap.qd.iter().all(|v| *v == 0.0), "{:?}", snap.qd);
    // The operator's re-arm reconnects, re-uploads or re-arms the program, and motion works.
    driver.rearm(Duration::from_secs(5)).unwrap();
    assert!(driver.fault().is_none(), "{:?}", driver.fault());
    assert!(
        driver.events().iter().any(|e| e.what == "reconnected"),
        "{:?}",
        driver.events()
    );
    let resumed = driver.cycles();
    wait_robot(&driver, "cycles on the new connection", |_| {
        driver.cycles() > resumed + 50
    });
    let s = driver.state().unwrap();
    assert_eq!(s.program_status, Status::Ready);
    assert!(driver.command_pose(1, driver.kinematics().fk(&s.q)).is_ok());
}

#[test]
fn protective_stop_cannot_be_unlocked_within_5_s() {
    let cfg = TwinConfig {
        protective_force_n: 40.0,
        ..TwinConfig::ephemeral(Clock::LockStep)
    };
    let kin = crate::kinematics::Ur7e::with_probe(&cfg.tool);
    let home = kin.fk(&cfg.initial_q_rad);
    let plane = SpringPlane {
        surface_z_m: home.translation.z + 0.05,
        stiffness_n_m: 2000.0,
        damping_n_s_m: 0.0,
    };
    let mut robot = Robot::new(cfg, Box::new(plane));
    robot.step();
    assert_eq!(robot.safety_mode, 3, "100 N at the start: protective stop");
    assert!(robot.unlock_protective_stop().is_err());
    for _ in 0..2600 {
        robot.step();
    }
    assert!(robot.unlock_protective_stop().is_ok());
}

#[test]
fn zero_ft_removes_the_sensor_bias() {
    let cfg = TwinConfig {
        ft_bias: [1.0, -2.0, 3.0, 0.0, 0.0, 0.0],
        ..TwinConfig::ephemeral(Clock::LockStep)
    };
    let twin = Twin::start(cfg, Box::new(FreeSpace)).unwrap();
    let driver = Driver::connect(config(&twin)).unwrap();
    let before = driver.state().unwrap();
    assert!((before.tcp_force[2] - 3.0).abs() < 1e-12);
    driver.zero_ft(Duration::from_secs(5)).unwrap();
    let after = wait_robot(&driver, "zeroed", |s| s.force_n() < 1e-12);
    assert_eq!(after.program_status, Status::Ready);
}

/// A fake robot: runs `script` on each accepted connection.
fn fake_server(script: impl Fn(std::net::TcpStream) + Send + 'static) -> std::net::SocketAddr {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    std::thread::spawn(move || {
        if let Ok((s, _)) = l.accept() {
            script(s);
        }
    });
    addr
}

fn driver_against(addr: std::net::SocketAddr) -> Result<Driver, DriverError> {
    Driver::connect(DriverConfig {
        host: "127.0.0.1".into(),
        rtde_port: addr.port(),
        secondary_port: addr.port(),
        dashboard_port: addr.port(),
        startup_timeout_s: 1.0,
        stale_wall_s: 0.2,
        ..DriverConfig::default()
    })
}

/// Answer negotiation like a robot, then hand over to `then`.
fn negotiate(
    mut s: std::net::TcpStream,
    outputs: Option<Vec<SetupEntry>>,
    then: impl Fn(&mut std::net::TcpStream),
) {
    let mut r = PacketReader::new(s.try_clone().unwrap());
    while let Ok((k, p)) = r.read_packet(Duration::from_secs(2)) {
        let Ok(m) = ClientMessage::decode(k, &p, 2) else {
            return;
        };
        let reply = match m {
            ClientMessage::RequestProtocolVersion(_) => {
                ServerMessage::ProtocolVersionAccepted(true)
            }
            ClientMessage::GetControllerVersion => ServerMessage::ControllerVersion {
                major: 5,
                minor: 21,
                bugfix: 0,
                build: 0,
            },
            ClientMessage::SetupOutputs { names, .. } => ServerMessage::OutputsSetup {
                recipe_id: Some(1),
                entries: outputs.clone().unwrap_or_else(|| {
                    names
                        .iter()
                        .map(|n| SetupEntry::Type(Robot::output_type(n).unwrap()))
                        .collect()
                }),
            },
            ClientMessage::SetupInputs(names) => ServerMessage::InputsSetup {
                recipe_id: 2,
                entries: names
                    .iter()
                    .map(|n| SetupEntry::Type(Robot::input_type(n).unwrap()))
                    .collect(),
            },
            ClientMessage::Start => {
                let (k, p) = ServerMessage::StartAccepted(true).encode(2);
                s.write_all(&frame(k, &p).unwrap()).unwrap();
                then(&mut s);
                return;
            }
            _ => continue,
        };
        let (k, p) = reply.encode(2);
        if s.write_all(&frame(k, &p).unwrap()).is_err() {
            return;
        }
    }
}

#[test]
fn misbehaving_servers_give_errors_not_panics_or_hangs() {
    let started = Instant::now();
    // Garbage from the first byte.
    let addr = fake_server(|mut s| {
        let _ = s.write_all(&[0xff; 64]);
        std::thread::sleep(Duration::from_millis(500));
    });
    assert!(driver_against(addr).is_err());
    // A header announcing a size smaller than itself.
    let addr = fake_server(|mut s| {
        let _ = s.write_all(&[0, 2, b'V']);
        std::thread::sleep(Duration::from_millis(500));
    });
    assert!(matches!(
        driver_against(addr),
        Err(DriverError::Rtde(crate::rtde::RtdeError::BadSize(2)))
    ));
    // Silence.
    let addr = fake_server(|_s| std::thread::sleep(Duration::from_millis(3000)));
    assert!(matches!(
        driver_against(addr),
        Err(DriverError::Rtde(crate::rtde::RtdeError::Timeout(_)))
    ));
    // Unknown variables.
    let addr = fake_server(|s| {
        negotiate(
            s,
            Some(vec![SetupEntry::NotFound; OUTPUT_NAMES.len()]),
            |_| {},
        )
    });
    assert!(matches!(
        driver_against(addr),
        Err(DriverError::Rtde(crate::rtde::RtdeError::NotFound(_)))
    ));
    // Type list of the wrong length.
    let addr =
        fake_server(|s| negotiate(s, Some(vec![SetupEntry::Type(FieldType::Double)]), |_| {}));
    assert!(driver_against(addr).is_err());
    // Data packages of the wrong size once streaming.
    let addr = fake_server(|s| {
        negotiate(s, None, |s| {
            let _ = s.write_all(&frame(b'U', &[1, 0, 0, 0]).unwrap());
            std::thread::sleep(Duration::from_millis(500));
        })
    });
    match driver_against(addr) {
        Err(DriverError::NotReady(why)) => assert!(why.contains("recipe needs"), "{why}"),
        other => panic!("{:?}", other.err()),
    }
    // Streaming stalls after negotiation.
    let addr =
        fake_server(|s| negotiate(s, None, |_| std::thread::sleep(Duration::from_millis(3000))));
    assert!(driver_against(addr).is_err());
    assert!(started.elapsed() < Duration::from_secs(30));
}
