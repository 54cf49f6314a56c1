//! Latency of the tick filter, the chunk filter and the verifier, with the raw Clarabel solve
//! of the same problems beside them (overhead ratio = filter time / raw solve time). Two
//! chunks: a synthetic descent onto a flat skin (identity Jacobian, far from every joint
//! limit), and a scan chunk recorded from a lock-step session (`scan_chunk_request.json`: task
//! 4, in contact and scanning, the UR7e's own Jacobian), whose lateral-force cones,
//! scanning-force rows and joint-speed rows can all bind.
//!
//! `cargo bench -p safety-qp`. Criterion prints medians; the p99 lines are ours, from the same
//! closures timed again sample by sample.

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use clarabel::solver::{DefaultSolver, IPSolver};
use criterion::{Criterion, criterion_group, criterion_main};
use safety_qp::*;
use safety_wire::{FilterRequest, Nominal};
use std::hint::black_box;
use std::time::Instant;

#[path = "../tests/common/mod.rs"]
mod common;

fn down_chunk(start: [f64; 3], dz: f64) -> Vec<Pose> {
    (1..=50)
        .map(|k| Pose {
            position_m: [
                start[0] + 0.0004 * k as f64,
                start[1],
                start[2] + dz * k as f64,
            ],
            rotation_vector_rad: [std::f64::consts::PI, 0.0, 0.0],
        })
        .collect()
}

/// A Clarabel solver set up once on the exported problem; each `solve()` starts from
/// Clarabel's default point, so repeated solves time the raw solve alone.
fn raw_solver(
    qp: &ExportedQp,
    settings: &clarabel::solver::DefaultSettings<f64>,
) -> DefaultSolver<f64> {
    DefaultSolver::new(&qp.p, &qp.q, &qp.a, &qp.b, &qp.cones, settings.clone()).expect("setup")
}

fn raw_solve(solver: &mut DefaultSolver<f64>) -> f64 {
    solver.solve();
    solver.solution.x[0]
}

/// Median and p99 of `runs` timings of `f`, microseconds.
fn percentiles(runs: usize, mut f: impl FnMut()) -> (f64, f64) {
    let mut samples: Vec<f64> = (0..runs)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    samples.sort_by(f64::total_cmp);
    (samples[runs / 2], samples[runs * 99 / 100])
}

fn benches(c: &mut Criterion) {
    let limits = Limits::default();
    let mut filter = SafetyFilter::new(limits.clone(), FilterSettings::default()).unwrap();
    // A probe pressed 5 mm into the skin, asked to push 1 mm deeper and slide: several rows bind.
    let state = common::pressed(0.005, 9.0);
    let unsafe_step = [0.002, 0.0, -0.001, 0.0, 0.0, 0.02];
    let safe_step = [0.0001, 0.0, -0.0001, 0.0, 0.0, 0.001];
    let (tick_qp, tick_settings) = filter.tick_qp(&state, &unsafe_step).unwrap();
    let mut tick_raw = raw_solver(&tick_qp, &tick_settings);
    let chunk_state = common::probe_at([0.0, 0.0, common::SKIN_Z + 0.01]);
    let chunk = down_chunk([0.0, 0.0, common::SKIN_Z + 0.01], -0.002);
    let (chunk_qp, chunk_settings) = filter.chunk_qp(&chunk_state, &chunk).unwrap();
    let mut chunk_raw = raw_solver(&chunk_qp, &chunk_settings);
    let scan: FilterRequest =
        serde_json::from_str(include_str!("scan_chunk_request.json")).expect("recorded request");
    let Nominal::Chunk(scan_chunk) = &scan.nominal else {
        panic!("the recorded request holds a chunk")
    };
    let mut scan_filter = SafetyFilter::new(scan.limits.clone(), scan.settings.clone()).unwrap();
    let (scan_qp, scan_settings) = scan_filter.chunk_qp(&scan.state, scan_chunk).unwrap();
    let mut scan_raw = raw_solver(&scan_qp, &scan_settings);

    c.bench_function("tick filter (solve)", |b| {
        b.iter(|| black_box(filter.tick(&state, &unsafe_step)))
    });
    c.bench_function("tick raw clarabel solve", |b| {
        b.iter(|| black_box(raw_solve(&mut tick_raw)))
    });
    c.bench_function("tick filter (nominal already safe)", |b| {
        b.iter(|| black_box(filter.tick(&state, &safe_step)))
    });
    c.bench_function("verifier alone", |b| {
        b.iter(|| black_box(check_step(&state, &limits, &Step::from_array(safe_step))))
    });
    let mut group = c.benchmark_group("chunk");
    group.sample_size(30);
    group.bench_function("chunk filter (50 steps)", |b| {
        b.iter(|| black_box(filter.chunk(&chunk_state, &chunk)))
    });
    group.bench_function("chunk raw clarabel solve", |b| {
        b.iter(|| black_box(raw_solve(&mut chunk_raw)))
    });
    group.bench_function("scan chunk filter (recorded)", |b| {
        b.iter(|| black_box(scan_filter.chunk(&scan.state, scan_chunk)))
    });
    group.bench_function("scan chunk raw clarabel solve", |b| {
        b.iter(|| black_box(raw_solve(&mut scan_raw)))
    });
    group.finish();

    let (tick_med, tick_p99) = percentiles(2000, || {
        black_box(filter.tick(&state, &unsafe_step));
    });
    let (raw_med, raw_p99) = percentiles(2000, || {
        black_box(raw_solve(&mut tick_raw));
    });
    let (verify_med, verify_p99) = percentiles(2000, || {
        black_box(check_step(&state, &limits, &Step::from_array(safe_step)).ok());
    });
    let (chunk_med, chunk_p99) = percentiles(200, || {
        black_box(filter.chunk(&chunk_state, &chunk));
    });
    let (chunk_raw_med, chunk_raw_p99) = percentiles(200, || {
        black_box(raw_solve(&mut chunk_raw));
    });
    let (scan_med, scan_p99) = percentiles(100, || {
        black_box(scan_filter.chunk(&scan.state, scan_chunk));
    });
    let (scan_raw_med, scan_raw_p99) = percentiles(100, || {
        black_box(raw_solve(&mut scan_raw));
    });
    println!("\nsummary (microseconds)         median        p99");
    println!("tick filter (solve)        {tick_med:10.1} {tick_p99:10.1}");
    println!(
        "tick raw clarabel solve          {raw_med:10.1} {raw_p99:10.1}   overhead ratio {:.2}",
        tick_med / raw_med
    );
    println!("verifier alone             {verify_med:10.1} {verify_p99:10.1}");
    println!("chunk filter (50 steps)    {chunk_med:10.1} {chunk_p99:10.1}");
    println!(
        "chunk raw clarabel         {chunk_raw_med:10.1} {chunk_raw_p99:10.1}   overhead ratio {:.2}",
        chunk_med / chunk_raw_med
    );
    println!("scan chunk filter (recorded) {scan_med:10.1} {scan_p99:10.1}");
    println!(
        "scan chunk raw clarabel    {scan_raw_med:10.1} {scan_raw_p99:10.1}   overhead ratio {:.2}   ({} rows, {} variables)",
        scan_med / scan_raw_med,
        scan_qp.a.m,
        scan_qp.a.n
    );
}

criterion_group!(filter_benches, benches);
criterion_main!(filter_benches);
