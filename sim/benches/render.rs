//! Rendering benchmarks: ultrasound frame, cameras and one full simulated tick.
#![allow(missing_docs)] // criterion_group! generates undocumented functions

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use sim::{
    ImageRenderer, PinholeCamera, Subject, VirtualPatient, probe_rotation, render_rgb,
    render_rgb_depth,
};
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
    let mut renderer = ImageRenderer::new(&patient);
    c.bench_function("ultrasound_480x640", |b| {
        b.iter(|| black_box(renderer.ultrasound.render(&patient, &pose, 0.3)))
    });
    let side = PinholeCamera::side(224);
    c.bench_function("side_rgb_depth_224", |b| {
        b.iter(|| black_box(render_rgb_depth(&side, &patient, &pose, 0.3)))
    });
    let wrist = PinholeCamera::wrist(&pose, 224);
    c.bench_function("wrist_rgb_224", |b| {
        b.iter(|| black_box(render_rgb(&wrist, &patient, &pose, 0.3)))
    });
    // One full simulated tick: contact plus every image.
    c.bench_function("tick_contact_and_all_images", |b| {
        b.iter(|| {
            let contact = patient.contact_detail(&pose, &Vector3::zeros(), 0.3);
            black_box((contact, renderer.render(&patient, &pose, 0.3)))
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
