//! Driver cycle benchmarks against the in-process twin over loopback.
//!
//! - `driver/real_time_latency`: time from a state package received to the command sent, in
//!   real-time mode (500 Hz twin), while the driver servos a retract (one IK per cycle). Also
//!   prints median and p99 over a 4 s run.
//! - `driver/lock_step_cycle_hold`: wall time of one full lock-step cycle (twin step + RTDE both
//!   ways + driver monitors) holding still; `lock_step_retract` prints the multiple of real time
//!   while servoing (IK every cycle).
//! - `kinematics/ik_nearest`: one inverse kinematics solve as the driver calls it.

// `criterion_group!` generates an undocumented public function.
#![allow(missing_docs)]

use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};
use hw_ur7e::twin::{Clock, FreeSpace, Twin, TwinConfig};
use hw_ur7e::{Driver, DriverConfig, Ur7e};

fn driver_for(twin: &Twin) -> Driver {
    Driver::connect(DriverConfig {
        stale_wall_s: 0.5,
        retract_max_m: 0.5,
        back_off_speed_m_s: 0.01,
        ..DriverConfig::for_twin(twin)
    })
    .expect("driver connects to the twin")
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn real_time(c: &mut Criterion) {
    let twin = Twin::start(TwinConfig::ephemeral(Clock::RealTime), Box::new(FreeSpace)).unwrap();
    let driver = driver_for(&twin);
    driver.retract(0.2).unwrap();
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
    assert!(driver.fault().is_none(), "{:?}", driver.fault());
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
        driver.retract(0.03).unwrap();
        while driver.state().unwrap().timestamp_s < t0 + 3.0 {
            std::thread::sleep(Duration::from_millis(1));
        }
        let wall = w0.elapsed().as_secs_f64();
        let robot = driver.state().unwrap().timestamp_s - t0;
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
