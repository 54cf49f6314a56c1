//! The tasks need the ultrasound: how well the body surface alone places each target view.
//!
//! The cameras see the torso's surface, so the best a camera-only policy can do is to predict
//! the target from what shapes that surface. Over many training subjects this fits the target
//! position (patient frame) by least squares on the surface's parameters (half-width, depth)
//! and the BMI, a generous camera-only model (BMI is not visible, and a policy also has to see
//! the surface, which the fit assumes perfectly). The residual along the target plane's normal
//! and across the beam is what the cameras cannot know; where it exceeds the 5 mm tolerance of
//! the success test, only the ultrasound image can bring the probe onto the plane.

use nalgebra::{DMatrix, DVector, Quaternion, UnitQuaternion, Vector3};
use sim::patient::VirtualPatient;
use sim::subject::Subject;
use sim::tasks::{SuccessCriteria, Task, TaskId};

/// Subjects in the fit: enough that four coefficients are fitted from 50 times as many
/// samples, so the residual is not shrunk by over-fitting (by `n / (n - 4)` about 2 %).
const SUBJECTS: u64 = 200;

/// What a camera-only model gets right on one task, over the subjects.
struct CameraOnly {
    /// RMS of the position error in the plane's terms (out-of-plane and lateral), m.
    rms_position_m: f64,
    /// RMS of the orientation error, rad.
    rms_angle_rad: f64,
    /// Share of the subjects on whom the camera-only pose is within both tolerances.
    within_tolerance: f64,
}

/// The camera-only model of `task`: positions fitted on the surface's parameters and the BMI,
/// the orientation the subjects' mean (their quaternions averaged, signs aligned; the spread is
/// a few degrees, where that mean is the least-squares rotation to first order).
fn camera_only(task: TaskId) -> CameraOnly {
    let criteria = SuccessCriteria::default();
    let mut features = Vec::new();
    let mut targets = Vec::new();
    for seed in 0..SUBJECTS {
        let subject = Subject::training(seed);
        features.push([1.0, subject.half_width_m, subject.depth_m, subject.bmi]);
        let patient = VirtualPatient::new(subject);
        targets.push(Task::new(task, &patient).target_patient);
    }
    let n = features.len();
    let x = DMatrix::from_fn(n, 4, |i, j| features[i][j]);
    let svd = x.clone().svd(true, true);
    let mut predicted = vec![Vector3::zeros(); n];
    for axis in 0..3 {
        let y = DVector::from_fn(n, |i, _| targets[i].translation.vector[axis]);
        let beta = svd.solve(&y, 1e-12).expect("the features are independent");
        let fit = &x * beta;
        for (i, p) in predicted.iter_mut().enumerate() {
            p[axis] = fit[i];
        }
    }
    let first = targets[0].rotation.coords;
    let sum = targets.iter().fold(nalgebra::Vector4::zeros(), |acc, t| {
        let q = t.rotation.coords;
        if q.dot(&first) < 0.0 {
            acc - q
        } else {
            acc + q
        }
    });
    let mean = UnitQuaternion::from_quaternion(Quaternion::from_vector(sum));
    let (mut position_sq, mut angle_sq, mut within) = (0.0, 0.0, 0);
    for (target, p) in targets.iter().zip(&predicted) {
        let e = p - target.translation.vector;
        let out_of_plane = e.dot(&(target.rotation * Vector3::y()));
        let lateral = e.dot(&(target.rotation * Vector3::x()));
        let position = out_of_plane.hypot(lateral);
        let angle = mean.angle_to(&target.rotation);
        position_sq += position * position;
        angle_sq += angle * angle;
        if position <= criteria.position_tolerance_m && angle <= criteria.angle_tolerance_rad {
            within += 1;
        }
    }
    CameraOnly {
        rms_position_m: (position_sq / n as f64).sqrt(),
        rms_angle_rad: (angle_sq / n as f64).sqrt(),
        within_tolerance: within as f64 / n as f64,
    }
}

/// Share of the subjects below which a camera-only model fails on most of them: there the
/// ultrasound is needed for a majority of the scans.
const MAJORITY: f64 = 0.5;

#[test]
fn the_kidney_views_need_the_ultrasound_and_the_upper_abdominal_views_do_not() {
    let mut shares = Vec::new();
    for task in TaskId::ALL {
        let c = camera_only(task);
        eprintln!(
            "{task:?}: camera-only RMS {:.1} mm and {:.1} deg; within 5 mm and 7 deg on {:.0} % \
             of {SUBJECTS} subjects",
            c.rms_position_m * 1e3,
            c.rms_angle_rad.to_degrees(),
            100.0 * c.within_tolerance
        );
        shares.push((task, c.within_tolerance));
    }
    for (task, share) in shares {
        match task {
            // The kidney's place (plus or minus 5 mm across, 8 mm along the body) and its
            // tilt and turn (4 and 6 degrees) vary behind an unchanged surface.
            TaskId::LeftKidneyLongAxis | TaskId::LeftKidneyTransverse => {
                assert!(share < MAJORITY, "{task:?}: {share}")
            }
            // The aorta, the xiphoid and the hepatic dome move by a few millimetres and their
            // planes do not turn: the surface places these views on most subjects. This is the
            // anatomy as it is, not as the tasks want it (the trained policies' notes report
            // it); widening the variation is a change of the virtual patient and its data.
            _ => assert!(share >= MAJORITY, "{task:?}: {share}"),
        }
    }
}
