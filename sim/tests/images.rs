//! Image properties: determinism, sensitivity to pose, coupling, shadowing, cameras.

use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use sim::{ImageRenderer, Subject, Task, TaskId, Tissue, VirtualPatient};

fn mean(data: &[u8]) -> f64 {
    data.iter().map(|&v| v as f64).sum::<f64>() / data.len() as f64
}

fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .sum::<f64>()
        / a.len() as f64
}

fn correlation(a: &[u8], b: &[u8]) -> f64 {
    // Over the fan only (pixels lit in either image).
    let (a, b): (Vec<u8>, Vec<u8>) = a
        .iter()
        .zip(b)
        .filter(|(x, y)| **x > 0 || **y > 0)
        .map(|(x, y)| (*x, *y))
        .unzip();
    let (ma, mb) = (mean(&a), mean(&b));
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(&b) {
        let (dx, dy) = (x as f64 - ma, y as f64 - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    sab / (saa * sbb).sqrt().max(1e-9)
}

fn setup(subject: usize, id: TaskId) -> (VirtualPatient, Task, Isometry3<f64>) {
    let p = VirtualPatient::new(Subject::held_out()[subject].clone());
    let task = Task::new(id, &p);
    let target = p
        .press_to_force(&task.target_in_base(&p, 0.0), 0.0, 7.5)
        .expect("target reaches 7.5 N");
    (p, task, target)
}

#[test]
fn ultrasound_is_deterministic_and_revisits_give_the_same_speckle() {
    let (mut p, _, target) = setup(1, TaskId::LeftKidneyLongAxis);
    p.breathing_enabled = false;
    let mut a = ImageRenderer::new(&p);
    let mut b = ImageRenderer::new(&p);
    let first = a.ultrasound.render(&p, &target, 0.0);
    assert_eq!(first, b.ultrasound.render(&p, &target, 0.0));
    assert_eq!((first.height, first.width, first.channels), (480, 640, 1));
    // Go away and come back later: same tissue, same speckle.
    let mut away = target;
    away.translation.vector += Vector3::new(0.01, 0.0, 0.0);
    let _ = a.ultrasound.render(&p, &away, 1.0);
    assert_eq!(first, a.ultrasound.render(&p, &target, 3.7));
    assert!(
        mean(&first.data) > 10.0,
        "an image at the target should show tissue"
    );
    let again = VirtualPatient::new(Subject::held_out()[1].clone());
    assert_eq!(
        a.render(&p, &target, 0.0),
        ImageRenderer::new(&again).render(&again_with_no_breath(again.clone()), &target, 0.0)
    );
}

fn again_with_no_breath(mut p: VirtualPatient) -> VirtualPatient {
    p.breathing_enabled = false;
    p
}

#[test]
fn ultrasound_at_the_target_differs_from_10_mm_and_10_degrees_away() {
    for id in TaskId::ALL {
        let (mut p, _, target) = setup(1, id);
        p.breathing_enabled = false;
        let mut r = ImageRenderer::new(&p);
        let at = r.ultrasound.render(&p, &target, 0.0).data;
        let normal = target.rotation * Vector3::y();
        let mut shifted = target;
        shifted.translation.vector += normal * 0.010;
        let shifted = p
            .press_to_force(&shifted, 0.0, 7.5)
            .expect("shifted pose reaches 7.5 N");
        let axis = target.rotation * Vector3::z();
        let mut turned = target;
        turned.rotation = UnitQuaternion::from_axis_angle(
            &nalgebra::Unit::new_normalize(axis),
            10f64.to_radians(),
        ) * target.rotation;
        for (what, pose) in [("10 mm", shifted), ("10 deg", turned)] {
            let other = r.ultrasound.render(&p, &pose, 0.0).data;
            let diff = mean_abs_diff(&at, &other);
            let corr = correlation(&at, &other);
            eprintln!(
                "task {} {what}: mean |diff| {diff:.2}, correlation {corr:.3}",
                id.number()
            );
            assert!(
                diff > 4.0 && corr < 0.9,
                "task {} {what}: mean |diff| {diff:.2}, correlation {corr:.3}",
                id.number()
            );
        }
    }
}

#[test]
fn no_coupling_gives_a_dark_image() {
    let (p, task, target) = setup(0, TaskId::AortaLongAxis);
    let mut r = ImageRenderer::new(&p);
    let start = task.start_poses(&p)[3];
    assert!(mean(&r.ultrasound.render(&p, &start, 0.0).data) < 0.5);
    let mut lifted = target;
    lifted.translation.vector.z += 0.03;
    assert!(mean(&r.ultrasound.render(&p, &lifted, 0.0).data) < 0.5);
    assert!(mean(&r.ultrasound.render(&p, &target, 0.0).data) > 10.0);
}

#[test]
fn bone_casts_a_shadow() {
    // Over the ribs, the region below the rib is darker than the same depth below the margin.
    let (p, _, _) = setup(1, TaskId::AortaLongAxis);
    let an = &p.anatomy;
    let x = -0.5 * an.torso.half_width_m;
    let breath = an.breath_frame(0.0);
    let pp = p.patient_pose_at(0.0);
    let mut r = ImageRenderer::new(&p);
    let mut deep_mean = |y: f64| {
        let z = an.torso.surface_z(x, y, 0.0).unwrap();
        let pose = pp
            * Isometry3::from_parts(
                nalgebra::Translation3::new(x, y, z),
                sim::probe_rotation(-Vector3::z(), Vector3::x()),
            );
        let pose = p.press_to_force(&pose, 0.0, 7.5).unwrap();
        let img = r.ultrasound.render(&p, &pose, 0.0);
        let rows = 200..300;
        let cols = 290..350;
        let mut sum = 0.0;
        for row in rows.clone() {
            for col in cols.clone() {
                sum += img.data[row * img.width + col] as f64;
            }
        }
        sum / (rows.len() * cols.len()) as f64
    };
    // Find a rib centre above the costal margin along the centre line.
    let margin = an.costal_margin_y(x);
    let rib_y = margin + 0.006;
    let depth = an.torso.surface_z(x, rib_y, 0.0).unwrap() - an.fat_m - an.muscle_m - 0.002;
    assert_eq!(
        an.label(&Vector3::new(x, rib_y, depth), &breath).tissue,
        Tissue::Bone
    );
    let over_rib = deep_mean(rib_y);
    let below_margin = deep_mean(margin - 0.03);
    assert!(
        over_rib + 15.0 < below_margin,
        "shadow {over_rib:.1} vs {below_margin:.1}"
    );
}

#[test]
fn cameras_render_the_scene() {
    let (p, task, target) = setup(2, TaskId::RightSubcostalOblique);
    let mut r = ImageRenderer::new(&p);
    let at = r.render(&p, &target, 0.0);
    let start = r.render(&p, &task.start_poses(&p)[0], 0.0);
    for img in [&at.side, &at.wrist] {
        assert_eq!((img.height, img.width, img.channels), (224, 224, 3));
    }
    assert_ne!(at.side, start.side, "the side camera sees the probe move");
    assert_ne!(at.wrist, start.wrist);
    // The depth image sees the body about 1 m away, nothing beyond a few metres.
    let valid: Vec<f32> = at
        .side_depth
        .depth_m
        .iter()
        .cloned()
        .filter(|d| *d > 0.0)
        .collect();
    assert!(valid.len() > 224 * 224 / 2);
    assert!(valid.iter().all(|d| d.is_finite() && *d > 0.05));
    let centre = at.side_depth.depth_m[112 * 224 + 112];
    assert!((0.5..1.6).contains(&centre), "centre depth {centre}");
    // Skin-coloured pixels in both cameras.
    let skin = |img: &policy_api::Image| {
        img.data
            .chunks(3)
            .filter(|c| c[0] > c[2] + 30 && c[0] > 120)
            .count()
    };
    assert!(skin(&at.side) > 2000 && skin(&at.wrist) > 2000);
}
