//! Audit log throughput, per-call cost and verify speed.
//!
//! `cargo bench -p audit-logs --bench audit`
//!
//! - `sustained/*`: a full-rate session (480x640 RGB ultrasound and two 224x224 RGB cameras at
//!   15 Hz, robot state at 500 Hz, ticks, chunks, poses, transforms), written as fast as the
//!   writer thread takes it; throughput in records and in file bytes per second. Robot seconds
//!   per wall second = (records/s) / (records per robot second, printed).
//! - `log_call/*`: the cost of one `SessionWriter::log` call; median and p99 are printed.
//! - `verify`: `verify` over a full-rate session file, bytes per second.

// `criterion_group!` defines an undocumented public function.
#![allow(missing_docs)]

use std::hint::black_box;
use std::time::{Duration, Instant};

use audit_logs::synthetic::{self, Script};
use audit_logs::*;
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use ed25519_dalek::SigningKey;

fn full_script(ticks: u64) -> Script {
    Script {
        ticks,
        states_per_tick: 33,
        ultrasound: Some((640, 480, 3)),
        cameras: Some((224, 224)),
    }
}

fn write_full(
    dir: &std::path::Path,
    name: &str,
    ticks: u64,
    compression: ChunkCompression,
) -> (SessionStats, Duration) {
    let path = dir.join(name);
    let _ = std::fs::remove_file(&path);
    let opts = WriterOptions {
        compression,
        ..WriterOptions::default()
    };
    let start = Instant::now();
    let stats = synthetic::write_session(
        &path,
        SigningKey::from_bytes(&[5; 32]),
        &full_script(ticks),
        opts,
    )
    .unwrap();
    (stats, start.elapsed())
}

fn sustained(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    let ticks = 30; // 2 s of robot time
    for (label, compression) in [
        ("lz4", ChunkCompression::Lz4),
        ("none", ChunkCompression::None),
    ] {
        let (stats, _) = write_full(dir.path(), "probe.mcap", ticks, compression);
        eprintln!(
            "sustained/{label}: {} records, {:.1} MB file per {} robot s ({:.0} records per robot s)",
            stats.records,
            stats.file_bytes as f64 / 1e6,
            ticks as f64 / 15.0,
            stats.records as f64 * 15.0 / ticks as f64
        );
        let mut g = c.benchmark_group(format!("sustained/{label}"));
        g.sample_size(10)
            .measurement_time(Duration::from_secs(8))
            .warm_up_time(Duration::from_secs(1));
        g.throughput(Throughput::Elements(stats.records));
        g.bench_function("records", |b| {
            b.iter_custom(|iters| {
                (0..iters)
                    .map(|_| write_full(dir.path(), "s.mcap", ticks, compression).1)
                    .sum()
            })
        });
        g.throughput(Throughput::Bytes(stats.file_bytes));
        g.bench_function("file_bytes", |b| {
            b.iter_custom(|iters| {
                (0..iters)
                    .map(|_| write_full(dir.path(), "s.mcap", ticks, compression).1)
                    .sum()
            })
        });
        g.finish();
    }
}

fn percentiles(label: &str, mut ns: Vec<u64>) {
    ns.sort_unstable();
    let at = |q: f64| ns[((ns.len() - 1) as f64 * q) as usize];
    eprintln!(
        "log_call/{label}: n={} median {} ns, p99 {} ns, max {} ns",
        ns.len(),
        at(0.5),
        at(0.99),
        at(1.0)
    );
}

fn log_call(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("calls.mcap");
    let w = SessionWriter::create(
        &path,
        SessionInfo::new("bench", "p"),
        SigningKey::from_bytes(&[5; 32]),
        WriterOptions::default(),
    )
    .unwrap();
    let mut t_ns = 0u64;
    // Per-call distribution at the robot's own pace: one tick's worth of records, then a pause.
    let mut state_ns = Vec::new();
    let mut tick_ns = Vec::new();
    let mut image_ns = Vec::new();
    for tick in 0..300u64 {
        for _ in 0..33 {
            t_ns += 2_000_000;
            let r = synthetic::robot_state(t_ns);
            let s = Instant::now();
            let ok = w.log(r);
            state_ns.push(s.elapsed().as_nanos() as u64);
            ok.unwrap();
        }
        let img = synthetic::image(640, 480, 3, t_ns, "ultrasound", tick);
        let s = Instant::now();
        let ok = w.log(Entry::Image {
            topic: "/camera/ultrasound".into(),
            image: img,
        });
        image_ns.push(s.elapsed().as_nanos() as u64);
        ok.unwrap();
        let rec = synthetic::tick_record(tick);
        let s = Instant::now();
        let ok = w.log(rec);
        tick_ns.push(s.elapsed().as_nanos() as u64);
        ok.unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }
    percentiles("robot_state", state_ns);
    percentiles("tick", tick_ns);
    percentiles("image_480x640_rgb", image_ns);
    let mut g = c.benchmark_group("log_call");
    g.sample_size(20).measurement_time(Duration::from_secs(3));
    g.bench_function("robot_state", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                t_ns += 2_000_000;
                let r = synthetic::robot_state(t_ns);
                let s = Instant::now();
                let ok = black_box(w.log(r));
                total += s.elapsed();
                if ok.is_err() {
                    // Queue full: let the writer drain (not timed).
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
            total
        })
    });
    g.finish();
    let refused = w.rejected();
    w.finish("bench end", t_ns).unwrap();
    eprintln!("log_call: {refused} calls refused by a full queue during the criterion loop");
}

fn verify_speed(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    let (stats, _) = write_full(dir.path(), "v.mcap", 30, ChunkCompression::Lz4);
    let path = dir.path().join("v.mcap");
    assert_eq!(
        verify(&path, &VerifyOptions::default()).unwrap().status,
        VerifyStatus::Verified
    );
    let mut g = c.benchmark_group("verify");
    g.sample_size(10).measurement_time(Duration::from_secs(6));
    g.throughput(Throughput::Bytes(stats.file_bytes));
    g.bench_function("full_rate_lz4", |b| {
        b.iter(|| black_box(verify(&path, &VerifyOptions::default()).unwrap()))
    });
    g.finish();
}

criterion_group!(benches, log_call, sustained, verify_speed);
criterion_main!(benches);
