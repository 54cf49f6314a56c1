//! Driver cycle benchmarks against the in-process twin over loopback.
//!
//! - `driver/real_time_latency`: time from a state package received to the command sent, in
//!   real-time mode (500 Hz twin), while the driver servos a stream of verified commands (one
//!   IK per cycle; the commands come from `safety_qp::SafetyFilter` at 15 Hz on another thread,
//!   30 mm out and back along x at 15 mm/s). Also prints median and p99 over a 4 s run.
//! - `driver/lock_step_cycle_hold`: wall time of one full lock-step cycle (twin step + RTDE both
//!   ways + driver monitors) holding still; before it, the multiple of real time while servoing
//!   verified commands (IK every cycle) is printed.
//! - `kinematics/ik_nearest`: one inverse kinematics solve as the driver calls it.

// `criterion_group!` generates an undocumented public function.
#![allow(missing_docs)]

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};
use hw_ur7e::{Driver, DriverConfig, Ur7e};
use safety_qp::{
    FilterSettings, FilterState, JointState, Limits, NormalBound, Pose, SafetyFilter, Step,
    StiffnessBounds, Wrench,
};
use ur7e_twin::{Clock, FreeSpace, Twin, TwinConfig};

fn driver_for(twin: &Twin) -> Driver {
    Driver::connect(DriverConfig {
        stale_wall_s: 0.5,
        ..DriverConfig::for_controller(&twin.controller_address(), twin.config().tool)
    })
    .expect("driver connects to the twin")
}

/// Until `done`: verified commands at 15 Hz on robot time, 1 mm per tick along x, reversing
/// every 30 ticks (30 mm out and back in free space), as the supervisor would send them.
fn stream_verified(driver: &Driver, done: &AtomicBool) {
    let mut filter = SafetyFilter::new(Limits::default(), FilterSettings::default())
        .expect("default limits are valid");
    let kin = driver.kinematics().clone();
    let rx = driver.subscribe();
    let mut commanded: Option<Pose> = None;
    let mut previous = Step::default();
    let (mut tick, mut sent) = (0_u64, 0_u64);
    let mut next_s = 0.0;
    while !done.load(Ordering::Relaxed) {
        let Ok(mut s) = rx.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        // Act on the newest state, as the supervisor does.
        while let Ok(newer) = rx.try_recv() {
            s = newer;
        }
        if s.timestamp_s + 1e-9 < next_s {
            continue;
        }
        let j = kin.jacobian(&s.q);
        let limits = kin.limits();
        tick += 1;
        let state = FilterState {
            tick,
            tick_period_s: 1.0 / 15.0,
            commanded_pose: commanded.unwrap_or_else(|| Pose::from_isometry(&kin.fk(&s.q))),
            previous_step: previous,
            measured_pose: Pose::from_isometry(&s.tcp_pose),
            measured_wrench: Wrench {
                force_n: [s.tcp_force[0], s.tcp_force[1], s.tcp_force[2]],
                torque_n_m: [0.0; 3],
            },
            measurement_age_s: driver.measurement_age_s(&s),
            joints: JointState {
                positions_rad: s.q,
                jacobian: std::array::from_fn(|r| std::array::from_fn(|c| j[(r, c)])),
                lower_rad: std::array::from_fn(|i| limits[i].lower_rad),
                upper_rad: std::array::from_fn(|i| limits[i].upper_rad),
            },
            contact_normal: None,
            normal_bound: NormalBound::Exact,
            stiffness: StiffnessBounds {
                lower_n_m: 200.0,
                upper_n_m: 2000.0,
            },
            surface: None,
            scanning: false,
        };
        let dx_m = if (sent / 30) % 2 == 0 { 0.001 } else { -0.001 };
        let decision = filter.tick(&state, &[dx_m, 0.0, 0.0, 0.0, 0.0, 0.0]);
        // A refusal (a state past the filter's freshness limit) is retried on the next state.
        let Some(command) = decision.command().cloned() else {
            continue;
        };
        previous = command.step();
        commanded = Some(command.target());
        driver
            .command(command)
            .expect("the driver takes a verified command");
        next_s = s.timestamp_s + 1.0 / 15.0;
        sent += 1;
    }
    driver.stop();
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn real_time(c: &mut Criterion) {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    let driver = driver_for(&twin);
    let done = AtomicBool::new(false);
    std::thread::scope(|scope| {
        scope.spawn(|| stream_verified(&driver, &done));
        real_time_while_servoing(c, &driver);
        done.store(true, Ordering::Relaxed);
    });
    assert!(driver.fault().is_none(), "{:?}", driver.fault());
}

fn real_time_while_servoing(c: &mut Criterion, driver: &Driver) {
    let skip = driver.cycle_latencies().len();
    std::thread::sleep(Duration::from_secs(4));
    let mut lat: Vec<Duration> = driver.cycle_latencies()[skip..].to_vec();
    lat.sort();
    eprintln!(
        "real-time cycle latency over {} cycles: median {:?}, p99 {:?}, max {:?}",
        lat.len(),
        percentile(&lat, 0.5),
        percentile(&lat, 0.99),
        lat.last().unwrap()
    );
    c.bench_function("driver/real_time_latency", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            let mut got = 0;
            let mut seen = driver.cycles();
            while got < iters {
                std::thread::sleep(Duration::from_millis(2));
                let now = driver.cycles();
                let new = (now - seen).min(iters - got) as usize;
                let l = driver.cycle_latencies();
                total += l[l.len() - new..].iter().sum::<Duration>();
                got += new as u64;
                seen = now;
            }
            total
        })
    });
}

fn lock_step(c: &mut Criterion) {
    {
        let twin =
            Twin::start(TwinConfig::ephemeral(Clock::LockStep), Box::new(FreeSpace)).unwrap();
        let driver = driver_for(&twin);
        let (c0, t0, w0) = (
            driver.cycles(),
            driver.state().unwrap().timestamp_s,
            Instant::now(),
        );
        let done = AtomicBool::new(false);
        let (wall, robot) = std::thread::scope(|scope| {
            scope.spawn(|| stream_verified(&driver, &done));
            while driver.state().unwrap().timestamp_s < t0 + 3.0 {
                std::thread::sleep(Duration::from_millis(1));
            }
            let wall = w0.elapsed().as_secs_f64();
            let robot = driver.state().unwrap().timestamp_s - t0;
            done.store(true, Ordering::Relaxed);
            (wall, robot)
        });
        eprintln!(
            "lock-step while servoing: {} cycles, {:.1} s robot time in {:.3} s wall: {:.1}x real time",
            driver.cycles() - c0,
            robot,
            wall,
            robot / wall
        );
        assert!(driver.fault().is_none(), "{:?}", driver.fault());
    }
    let twin = Twin::start(TwinConfig::ephemeral(Clock::LockStep), Box::new(FreeSpace)).unwrap();
    let driver = driver_for(&twin);
    c.bench_function("driver/lock_step_cycle_hold", |b| {
        b.iter_custom(|iters| {
            let c0 = driver.cycles();
            let t = Instant::now();
            while driver.cycles() < c0 + iters {
                std::hint::spin_loop();
            }
            t.elapsed()
        })
    });
}

fn kinematics(c: &mut Criterion) {
    let kin = Ur7e::shipped();
    let q = [0.1, -1.4, 1.5, -1.7, -1.55, 0.2];
    let target = kin.fk(&[0.12, -1.38, 1.49, -1.71, -1.56, 0.21]);
    c.bench_function("kinematics/ik_nearest", |b| {
        b.iter(|| kin.ik(std::hint::black_box(&target), &q).unwrap())
    });
}

criterion_group!(benches, kinematics, lock_step, real_time);
criterion_main!(benches);
