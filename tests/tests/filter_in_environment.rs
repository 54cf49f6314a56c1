//! The safety filter against the twin's environment contract: force is measured in the world
//! (`ur7e_twin::SpringPlane`), never taken from the filter's own prediction, and the stiffness
//! the filter assumes comes from the online estimator, not from the truth.

use nalgebra::Vector3;
use safety_qp::*;
use ur7e_twin::{Environment, SpringPlane};

fn state(
    tick: u64,
    pose: Pose,
    previous: Step,
    force: Vector3<f64>,
    stiffness: StiffnessBounds,
) -> FilterState {
    let mut jacobian = [[0.0; 6]; 6];
    for (i, row) in jacobian.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    FilterState {
        tick,
        tick_period_s: 1.0 / 15.0,
        commanded_pose: pose,
        previous_step: previous,
        measured_pose: pose,
        measured_wrench: Wrench {
            force_n: force.into(),
            torque_n_m: [0.0; 3],
        },
        measurement_age_s: 0.002,
        joints: JointState {
            positions_rad: safety_qp::MID_BAND_JOINTS_RAD,
            jacobian,
            lower_rad: [-6.0; 6],
            upper_rad: [6.0; 6],
        },
        contact_normal: Some([0.0, 0.0, 1.0]),
        normal_bound: safety_qp::NormalBound::Exact,
        stiffness,
        surface: None,
        scanning: false,
    }
}

#[test]
fn pressing_hard_on_skins_of_every_stiffness_never_exceeds_the_hard_maximum() {
    for stiffness_n_mm in [0.2, 0.5, 1.0, 2.0] {
        let mut skin = SpringPlane {
            surface_z_m: 0.2,
            stiffness_n_m: stiffness_n_mm * 1000.0,
            damping_n_s_m: 2.0,
        };
        let mut filter = SafetyFilter::new(Limits::default(), FilterSettings::default()).unwrap();
        let mut estimator = StiffnessEstimator::new(StiffnessConfig::default()).unwrap();
        let mut pose = Pose {
            position_m: [0.0, 0.0, 0.22],
            rotation_vector_rad: [std::f64::consts::PI, 0.0, 0.0],
        };
        let mut previous = Step::default();
        let mut force = Vector3::zeros();
        let mut max_force: f64 = 0.0;
        for tick in 0..900 {
            let bounds = estimator.bounds();
            let decision = filter.tick(
                &state(tick, pose, previous, force, bounds),
                &[0.0, 0.0, -0.01, 0.0, 0.0, 0.0],
            );
            let command = decision.command().expect("never cornered");
            previous = command.step();
            pose = command.target();
            let iso = pose.to_isometry();
            force = skin
                .contact(&iso, &(previous.dp() * 15.0), tick as f64 / 15.0)
                .force_n;
            let indentation = 0.2 - pose.position_m[2];
            if indentation > 0.0 {
                estimator.update(indentation, force.z).unwrap();
            }
            max_force = max_force.max(force.z);
        }
        assert!(
            max_force <= 20.0 + 0.05,
            "{stiffness_n_mm} N/mm: {max_force} N"
        );
        assert!(
            max_force > 15.0,
            "{stiffness_n_mm} N/mm: the push should get close to the limit, got {max_force} N"
        );
    }
}
