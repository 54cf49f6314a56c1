//! Rendering benchmarks: ultrasound frame, cameras and one full simulated tick.
#![allow(missing_docs)] // criterion_group! generates undocumented functions

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use sim::{Subject, UltrasoundConfig, UltrasoundRenderer, VirtualPatient, probe_rotation};
use std::hint::black_box;

fn pressed_pose(patient: &VirtualPatient) -> Isometry3<f64> {
    let (skin, _) = patient
        .skin_along(&Point3::new(0.44, 0.02, 1.0), &-Vector3::z(), 0.0)
        .expect("skin below");
    Isometry3::from_parts(
        Translation3::from(skin.coords - Vector3::z() * 0.005),
        probe_rotation(-Vector3::z(), Vector3::y()),
    )
}

fn bench(c: &mut Criterion) {
    let patient = VirtualPatient::new(Subject::held_out()[1].clone());
    let pose = pressed_pose(&patient);
    let mut us = UltrasoundRenderer::new(UltrasoundConfig::default(), &patient);
    c.bench_function("ultrasound_480x640", |b| {
        b.iter(|| black_box(us.render(&patient, &pose, 0.3)))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
