//! Driver timing guards against the twin over loopback: commands minted through the safety
//! filter from measured states, the freshness of a state when it is filtered, the measurement
//! age on either clock, and the command deadline.

use std::time::{Duration, Instant};

use nalgebra::Isometry3;

use crate::contract::Status;
use crate::driver::{Driver, DriverConfig, DriverError, Fault, LockStep, RobotState};
use crate::driver_tests::{config, wait_robot};
use ur7e_twin::{Clock, FreeSpace, Twin, TwinConfig};

/// Mints verified commands through the safety filter from measured states, as the supervisor
/// does (free space, exact normal, the driver's measurement age).
struct Minter {
    filter: safety_qp::SafetyFilter,
    kin: crate::kinematics::Ur7e,
    commanded: Option<safety_qp::Pose>,
    previous: safety_qp::Step,
    tick: u64,
    refused_in_a_row: u32,
}

impl Minter {
    fn new(driver: &Driver) -> Self {
        use safety_qp::{FilterSettings, Limits, SafetyFilter};
        Minter {
            filter: SafetyFilter::new(Limits::default(), FilterSettings::default()).unwrap(),
            kin: driver.kinematics().clone(),
            commanded: None,
            previous: safety_qp::Step::default(),
            tick: 0,
            refused_in_a_row: 0,
        }
    }

    /// [`Minter::mint`], failing the test when the filter refuses 100 states in a row (a
    /// loaded machine makes one or two late; every one late means a broken measurement age).
    fn mint_or_retry(
        &mut self,
        driver: &Driver,
        s: &RobotState,
        nominal: [f64; 6],
    ) -> Option<safety_qp::VerifiedCommand> {
        let command = self.mint(driver, s, nominal);
        if command.is_some() {
            self.refused_in_a_row = 0;
        } else {
            self.refused_in_a_row += 1;
            assert!(
                self.refused_in_a_row < 100,
                "the filter refused 100 states in a row (age {} s)",
                driver.measurement_age_s(s)
            );
        }
        command
    }

    /// A verified command for `nominal` from `s`, or `None` where the filter refuses (a state
    /// older than the filter's 10 ms freshness limit on a loaded machine: try the next one).
    fn mint(
        &mut self,
        driver: &Driver,
        s: &RobotState,
        nominal: [f64; 6],
    ) -> Option<safety_qp::VerifiedCommand> {
        let state = self.filter_state(driver, s);
        let command = self.filter.tick(&state, &nominal).command()?.clone();
        self.previous = command.step();
        self.commanded = Some(command.target());
        Some(command)
    }

    /// The filter's view of state `s` for the next tick, its age measured by the driver now.
    fn filter_state(&mut self, driver: &Driver, s: &RobotState) -> safety_qp::FilterState {
        use safety_qp::{FilterState, JointState, Pose, StiffnessBounds, Wrench};
        let j = self.kin.jacobian(&s.q);
        let limits = self.kin.limits();
        self.tick += 1;
        FilterState {
            tick: self.tick,
            tick_period_s: 1.0 / 15.0,
            commanded_pose: self
                .commanded
                .unwrap_or_else(|| Pose::from_isometry(&self.kin.fk(&s.q))),
            previous_step: self.previous,
            measured_pose: Pose::from_isometry(&s.tcp_pose),
            measured_wrench: Wrench {
                force_n: [s.tcp_force[0], s.tcp_force[1], s.tcp_force[2]],
                torque_n_m: [0.0; 3],
            },
            measurement_age_s: driver.measurement_age_s(s),
            joints: JointState {
                positions_rad: s.q,
                jacobian: std::array::from_fn(|r| std::array::from_fn(|c| j[(r, c)])),
                lower_rad: std::array::from_fn(|i| limits[i].lower_rad),
                upper_rad: std::array::from_fn(|i| limits[i].upper_rad),
            },
            contact_normal: None,
            normal_bound: safety_qp::NormalBound::Exact,
            stiffness: StiffnessBounds {
                lower_n_m: 200.0,
                upper_n_m: 2000.0,
            },
            surface: None,
            scanning: false,
        }
    }
}

/// 1 mm per tick along x: 15 mm/s, inside the free-space speed limit.
const NOMINAL_X: [f64; 6] = [0.001, 0.0, 0.0, 0.0, 0.0, 0.0];

/// Command at 15 Hz on robot time from the state stream: `nominal(tick)` for `ticks` commands,
/// then stop sending. Returns the wall time of the last command taken.
fn stream_verified(
    driver: &Driver,
    minter: &mut Minter,
    ticks: u64,
    nominal: impl Fn(u64) -> [f64; 6],
) -> Instant {
    let rx = driver.subscribe();
    // The newest state first: a lock-step clock may be held at a tick boundary on it.
    let mut newest = driver.state();
    let mut next_s = newest.as_ref().unwrap().timestamp_s;
    let mut sent = 0;
    let mut last = Instant::now();
    while sent < ticks {
        let s = match newest.take() {
            Some(s) => s,
            None => rx.recv_timeout(Duration::from_secs(5)).unwrap(),
        };
        if s.timestamp_s + 1e-9 < next_s {
            continue;
        }
        let Some(command) = minter.mint_or_retry(driver, &s, nominal(sent)) else {
            continue;
        };
        driver.command(command).unwrap();
        last = Instant::now();
        next_s = s.timestamp_s + 1.0 / 15.0;
        sent += 1;
    }
    last
}

#[test]
fn verified_commands_from_the_safety_filter_move_the_arm() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::LockStep), Box::new(FreeSpace)).unwrap();
    let driver = Driver::connect(DriverConfig {
        lock_step: Some(LockStep::default()),
        ..config(&twin)
    })
    .unwrap();
    let kin = driver.kinematics().clone();
    let start = driver.state().unwrap();
    let mut minter = Minter::new(&driver);
    stream_verified(&driver, &mut minter, 30, |_| NOMINAL_X);
    // Then hold (zero steps, as the supervisor's hold does) for a second while the arm settles.
    stream_verified(&driver, &mut minter, 15, |_| [0.0; 6]);
    driver.stop();
    let end = wait_robot(&driver, "settle", |s| s.qd.iter().all(|v| v.abs() < 1e-5));
    let moved = end.tcp_pose.translation.vector - kin.fk(&start.q).translation.vector;
    assert!(
        (moved.x - 0.030).abs() < 1e-3 && moved.y.abs() < 1e-3 && moved.z.abs() < 1e-3,
        "moved {moved:?}"
    );
    assert!(driver.fault().is_none(), "{:?}", driver.fault());
}

#[test]
fn driver_works_over_protocol_v1_at_125_hz() {
    let cfg = TwinConfig {
        max_protocol_version: 1,
        ..TwinConfig::ephemeral(Clock::LockStep)
    };
    let twin = Twin::start(cfg, Box::new(FreeSpace)).unwrap();
    let driver = Driver::connect(config(&twin)).unwrap();
    let s = driver.state().unwrap();
    let home = driver.kinematics().fk(&s.q);
    let target = home * Isometry3::translation(0.0, 0.0, -0.002);
    driver.command_pose(1, target).unwrap();
    let end = wait_robot(&driver, "move over v1", |x| {
        x.timestamp_s > s.timestamp_s + 1.0 && x.qd.iter().all(|v| v.abs() < 1e-5)
    });
    assert!((end.tcp_pose.translation.vector - target.translation.vector).norm() < 1e-4);
    assert!(driver.fault().is_none(), "{:?}", driver.fault());
}

/// A lock-step twin whose clock moves only as the driver's ticks ask, and its driver.
fn gated_lock_step() -> (Twin, Driver) {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::LockStep), Box::new(FreeSpace)).unwrap();
    let driver = Driver::connect(DriverConfig {
        lock_step: Some(LockStep {
            clock_gate: true,
            ..LockStep::default()
        }),
        ..config(&twin)
    })
    .unwrap();
    (twin, driver)
}

#[test]
fn a_gated_lock_step_clock_runs_only_as_far_as_asked() {
    let (twin, driver) = gated_lock_step();
    // Connecting moved the gate one state at a time until READY; then the clock holds.
    let held = driver.state().unwrap().timestamp_s;
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(driver.state().unwrap().timestamp_s, held);
    // Let it run 0.5 s: it stops on the first state at or after the gate.
    driver.gate_clock(held + 0.5);
    let reached = wait_robot(&driver, "the gate", |s| s.timestamp_s + 1e-9 >= held + 0.5);
    std::thread::sleep(Duration::from_millis(200));
    let stopped = driver.state().unwrap().timestamp_s;
    assert_eq!(stopped, reached.timestamp_s);
    assert!(
        stopped - (held + 0.5) < 0.002 + 1e-9,
        "{stopped} for {}",
        held + 0.5
    );
    // A lock step whose tick wait is not a positive time is refused.
    assert!(matches!(
        Driver::connect(DriverConfig {
            lock_step: Some(LockStep {
                tick_timeout_s: f64::NAN,
                clock_gate: true,
            }),
            ..config(&twin)
        }),
        Err(DriverError::Config(_))
    ));
}

/// Scheduling slack on the shared, loaded test machine: how long the driver's or the test's
/// thread may wait for a core. The watchdog test above sees starvation of up to 50 ms.
const SCHEDULING_SLACK_S: f64 = 0.050;
/// One RTDE cycle at 500 Hz, s.
const CYCLE_S: f64 = 0.002;

fn wait_fault(driver: &Driver) -> (Fault, Instant) {
    let deadline = Instant::now() + Duration::from_secs(20);
    while Instant::now() < deadline {
        if let Some(f) = driver.fault() {
            return (f, Instant::now());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    panic!("no fault; events {:?}", driver.events());
}

#[test]
fn a_state_older_than_the_freshness_limit_gets_no_verified_command() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    let driver = Driver::connect(config(&twin)).unwrap();
    let mut minter = Minter::new(&driver);
    // Held 30 ms while the robot streams on: three times the 10 ms freshness limit, so that no
    // scheduling delay can make it look fresh. The documented response: neither the filtered
    // step nor any fallback verifies, and the decision is a safe stop (the supervisor's
    // `filter/safe_stop` fault stops the arm).
    let stale = driver.state().unwrap();
    std::thread::sleep(Duration::from_millis(30));
    let state = minter.filter_state(&driver, &stale);
    assert!(
        state.measurement_age_s >= 0.030,
        "{}",
        state.measurement_age_s
    );
    let decision = minter.filter.tick(&state, &NOMINAL_X);
    assert!(decision.command().is_none(), "{:?}", decision.outcome);
    assert!(
        decision
            .verification
            .failures()
            .contains(&safety_qp::LimitKind::Freshness),
        "{:?}",
        decision.verification
    );
    // The same step from a state just received verifies (retrying while the machine is loaded).
    let rx = driver.subscribe();
    let fresh = (0..100).find_map(|_| {
        let s = rx.recv_timeout(Duration::from_secs(5)).unwrap();
        minter.mint(&driver, &s, NOMINAL_X)
    });
    assert!(fresh.is_some(), "no fresh state verified");
    driver.stop();
}

#[test]
fn measurement_age_is_monotonic_time_since_receipt_in_real_time() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    let driver = Driver::connect(config(&twin)).unwrap();
    let rx = driver.subscribe();
    while rx.try_recv().is_ok() {}
    // A state taken the moment the driver hands it on was received within this cycle: its
    // age is the hand-over latency, well below one 2 ms cycle, plus however long either
    // thread waits for a core. The median of ten tolerates one starved hand-over; the
    // bound is one cycle plus a fifth of the slack (10 ms, the filter's freshness limit).
    let mut ages: Vec<f64> = (0..10)
        .map(|_| {
            let s = rx.recv_timeout(Duration::from_secs(5)).unwrap();
            assert!(s.received_mono_ns > 0 && s.received_mono_ns <= crate::driver::monotonic_ns());
            driver.measurement_age_s(&s)
        })
        .collect();
    ages.sort_by(f64::total_cmp);
    let fresh_bound_s = CYCLE_S + SCHEDULING_SLACK_S / 5.0;
    assert!(
        ages[0] >= 0.0 && ages[5] < fresh_bound_s,
        "fresh ages {ages:?}"
    );
    // A state kept 50 ms is at least 50 ms old, whatever the robot clock did meanwhile.
    let stale = driver.state().unwrap();
    std::thread::sleep(Duration::from_millis(50));
    let age_s = driver.measurement_age_s(&stale);
    assert!(age_s >= 0.050, "stale age {age_s}");
    assert!(
        age_s < 0.050 + fresh_bound_s + SCHEDULING_SLACK_S,
        "stale age {age_s}"
    );
}

#[test]
fn measurement_age_is_robot_time_in_lock_step() {
    let (_twin, driver) = gated_lock_step();
    // The clock is held: wall time passing does not age the newest state.
    let held = driver.state().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(driver.measurement_age_s(&held), 0.0);
    // Half a second of robot time does: the gate stops on the first state at or after it,
    // at most one 2 ms cycle later.
    driver.gate_clock(held.timestamp_s + 0.5);
    let reached = wait_robot(&driver, "the gate", |s| {
        s.timestamp_s + 1e-9 >= held.timestamp_s + 0.5
    });
    let age_s = driver.measurement_age_s(&held);
    assert!(
        (0.5 - 1e-9..=0.5 + CYCLE_S + 1e-9).contains(&age_s),
        "age {age_s}"
    );
    assert_eq!(driver.measurement_age_s(&reached), 0.0);
}

#[test]
fn command_deadline_must_be_positive_finite_and_longer_than_a_tick() {
    for bad in [0.0, -0.2, f64::NAN, f64::INFINITY, 1.0 / 15.0, 0.05] {
        let r = Driver::connect(DriverConfig {
            command_deadline_s: bad,
            ..DriverConfig::default()
        });
        assert!(matches!(r, Err(DriverError::Config(_))), "{bad}");
    }
    let d = DriverConfig::default();
    assert!((d.command_deadline_s - 0.2).abs() < 1e-12);
    d.validate().unwrap();
}

#[test]
fn command_deadline_stops_a_stalled_supervisor_in_real_time() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    let driver = Driver::connect(config(&twin)).unwrap();
    let deadline_s = DriverConfig::default().command_deadline_s;
    let mut minter = Minter::new(&driver);
    // Move along x at 15 mm/s for 8 ticks, then the supervisor stalls mid-motion.
    let last = stream_verified(&driver, &mut minter, 8, |_| NOMINAL_X);
    assert!(
        twin.snapshot().qd.iter().any(|v| v.abs() > 1e-4),
        "moving at the stall"
    );
    let (fault, seen) = wait_fault(&driver);
    let Fault::CommandDeadline { silent_s } = fault else {
        panic!("{fault:?}; events {:?}", driver.events());
    };
    // The driver checks each state on receipt: it trips on the first state received past
    // the deadline, one 2 ms cycle after it unless its thread waited for a core; this test
    // sees the fault within its 1 ms poll, plus its own wait for a core.
    assert!(silent_s > deadline_s, "silent {silent_s}");
    assert!(
        silent_s <= deadline_s + CYCLE_S + SCHEDULING_SLACK_S,
        "silent {silent_s}"
    );
    let seen_s = (seen - last).as_secs_f64();
    assert!(
        seen_s <= deadline_s + CYCLE_S + 0.001 + 2.0 * SCHEDULING_SLACK_S,
        "fault seen {seen_s} s after the last command"
    );
    // The program holds (READY, not SERVOING) and its stopj brings the arm to rest: at
    // 10 rad/s^2 from the joint speeds of a 15 mm/s motion (well under 0.1 rad/s) in under
    // 10 ms, plus the slack.
    let rest_by = seen + Duration::from_secs_f64(0.010 + SCHEDULING_SLACK_S + 0.1);
    loop {
        let snap = twin.snapshot();
        if snap.qd.iter().all(|v| *v == 0.0) && snap.program_status == Status::Ready {
            break;
        }
        assert!(
            Instant::now() < rest_by,
            "not at rest and holding: {:?} {:?}",
            snap.qd,
            snap.program_status
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    let rest = twin.snapshot();
    std::thread::sleep(Duration::from_millis(200));
    let later = twin.snapshot();
    assert_eq!(later.q, rest.q, "stays at rest");
    assert_eq!(later.program_status, Status::Ready);
    assert!(
        driver
            .events()
            .iter()
            .any(|e| e.what.contains("command deadline")),
        "{:?}",
        driver.events()
    );
    // Latched: a verified command is refused until a deliberate re-arm.
    let rx = driver.subscribe();
    let command = loop {
        let s = rx.recv_timeout(Duration::from_secs(5)).unwrap();
        if let Some(c) = minter.mint_or_retry(&driver, &s, NOMINAL_X) {
            break c;
        }
    };
    assert!(matches!(
        driver.command(command),
        Err(DriverError::Faulted(Fault::CommandDeadline { .. }))
    ));
    driver.rearm(Duration::from_secs(5)).unwrap();
    assert!(driver.fault().is_none());
    let mut minter = Minter::new(&driver);
    let command = loop {
        let s = rx.recv_timeout(Duration::from_secs(5)).unwrap();
        if let Some(c) = minter.mint_or_retry(&driver, &s, [0.0; 6]) {
            break c;
        }
    };
    driver.command(command).unwrap();
    driver.stop();
}

#[test]
fn a_steady_15_hz_command_stream_never_trips_the_deadline() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    let driver = Driver::connect(config(&twin)).unwrap();
    let mut minter = Minter::new(&driver);
    // 3 s at 15 Hz, out along x and back.
    stream_verified(&driver, &mut minter, 45, |k| {
        if k < 22 {
            NOMINAL_X
        } else {
            [-0.001, 0.0, 0.0, 0.0, 0.0, 0.0]
        }
    });
    assert!(driver.fault().is_none(), "{:?}", driver.fault());
    assert!(
        !driver
            .events()
            .iter()
            .any(|e| e.what.contains("command deadline"))
    );
    driver.stop();
    // Holding (after `stop`) needs no commands.
    std::thread::sleep(Duration::from_millis(400));
    assert!(driver.fault().is_none(), "{:?}", driver.fault());
}

#[test]
fn command_deadline_runs_on_robot_time_in_lock_step() {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::LockStep), Box::new(FreeSpace)).unwrap();
    let driver = Driver::connect(DriverConfig {
        lock_step: Some(LockStep {
            tick_timeout_s: 1.0,
            clock_gate: false,
        }),
        ..config(&twin)
    })
    .unwrap();
    let deadline_s = DriverConfig::default().command_deadline_s;
    let mut minter = Minter::new(&driver);
    stream_verified(&driver, &mut minter, 5, |_| NOMINAL_X);
    // 300 ms of wall time with the clock held at the tick boundary: robot time stands still,
    // so the supervisor is not late.
    std::thread::sleep(Duration::from_millis(300));
    assert!(driver.fault().is_none(), "{:?}", driver.fault());
    stream_verified(&driver, &mut minter, 5, |_| NOMINAL_X);
    // Silence: after the 1 s tick-sync timeout the clock runs on; the deadline trips on
    // the first state more than the deadline after the last command, within one cycle.
    let (fault, _) = wait_fault(&driver);
    let Fault::CommandDeadline { silent_s } = fault else {
        panic!("{fault:?}; events {:?}", driver.events());
    };
    assert!(
        silent_s > deadline_s && silent_s <= deadline_s + CYCLE_S + 1e-9,
        "silent {silent_s}"
    );
    assert!(
        driver
            .events()
            .iter()
            .any(|e| e.what.contains("tick sync: no command within the timeout"))
    );
}
