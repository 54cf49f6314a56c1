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

/// CPU time this thread has used, s (Linux `/proc`, 10 ms ticks); wall-clock numbers on a loaded
/// shared machine overstate the cost, CPU time does not.
fn thread_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    let fields: Vec<&str> = stat.rsplit(')').next()?.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

fn cpu_time(c: &mut Criterion) {
    let _ = c;
    let patient = VirtualPatient::new(Subject::held_out()[1].clone());
    let pose = pressed_pose(&patient);
    let mut renderer = ImageRenderer::new(&patient);
    let side = PinholeCamera::side(224);
    let wrist = PinholeCamera::wrist(&pose, 224);
    let n = 100;
    let measure = |name: &str, f: &mut dyn FnMut()| {
        let Some(t0) = thread_cpu_s() else { return };
        (0..n).for_each(|_| f());
        let Some(t1) = thread_cpu_s() else { return };
        let ms = (t1 - t0) * 1000.0 / n as f64;
        println!(
            "cpu-time {name}: {ms:.2} ms per call ({:.2} x the 66.7 ms tick, {:.2} x the 20 ms target)",
            ms / 66.7,
            ms / 20.0
        );
    };
    measure("ultrasound_480x640", &mut || {
        drop(black_box(renderer.ultrasound.render(&patient, &pose, 0.3)))
    });
    measure("side_rgb_depth_224", &mut || {
        drop(black_box(render_rgb_depth(&side, &patient, &pose, 0.3)))
    });
    measure("wrist_rgb_224", &mut || {
        drop(black_box(render_rgb(&wrist, &patient, &pose, 0.3)))
    });
    measure("tick_contact_and_all_images", &mut || {
        let contact = patient.contact_detail(&pose, &Vector3::zeros(), 0.3);
        drop(black_box((contact, renderer.render(&patient, &pose, 0.3))))
    });
}

criterion_group!(benches, bench, cpu_time);
criterion_main!(benches);
