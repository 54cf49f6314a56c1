//! Contact-model benchmark: one `contact_detail` call (the twin calls it at 500 Hz, the system
//! tests' monitor thread as fast as it can) for a straight press, a tilted press and a hovering
//! probe (the no-contact early-out).
#![allow(missing_docs)] // criterion_group! generates undocumented functions

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use sim::{Subject, VirtualPatient, probe_rotation};
use std::hint::black_box;

/// A probe at `depth_m` below the skin under base `(0.44, 0.02)`, beam down, turned by
/// `tilt_rad` about its own `x` (across the flat face direction).
fn pose(patient: &VirtualPatient, depth_m: f64, tilt_rad: f64) -> Isometry3<f64> {
    let (skin, _) = patient
        .skin_along(&Point3::new(0.44, 0.02, 1.0), &-Vector3::z(), 0.0)
        .expect("skin below");
    let rotation = probe_rotation(-Vector3::z(), Vector3::y())
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt_rad);
    Isometry3::from_parts(
        Translation3::from(skin.coords - Vector3::z() * depth_m),
        rotation,
    )
}

/// CPU time this thread has used, s (Linux `/proc`, 10 ms ticks).
fn thread_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    let fields: Vec<&str> = stat.rsplit(')').next()?.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

fn bench(c: &mut Criterion) {
    let patient = VirtualPatient::new(Subject::held_out()[1].clone());
    let velocity = Vector3::new(0.005, 0.0, -0.001);
    let cases = [
        ("contact_detail_pressed", pose(&patient, 0.006, 0.0)),
        (
            "contact_detail_tilted_15deg",
            pose(&patient, 0.006, 15f64.to_radians()),
        ),
        ("contact_detail_hovering", pose(&patient, -0.02, 0.0)),
    ];
    for (name, p) in &cases {
        c.bench_function(name, |b| {
            b.iter(|| black_box(patient.contact_detail(black_box(p), &velocity, 0.3)))
        });
    }
    // CPU time per call: meaningful on a loaded shared machine, where wall time is not.
    let n = 200_000;
    for (name, p) in &cases {
        let Some(t0) = thread_cpu_s() else { return };
        for i in 0..n {
            black_box(patient.contact_detail(black_box(p), &velocity, 0.3 + i as f64 * 1e-7));
        }
        let Some(t1) = thread_cpu_s() else { return };
        println!(
            "cpu-time {name}: {:.3} us per call",
            (t1 - t0) * 1e6 / n as f64
        );
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
