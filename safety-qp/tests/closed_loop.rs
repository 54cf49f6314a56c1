//! Closed loop at 15 Hz: a probe that follows every verified command exactly, touching a
//! spring skin, driven by adversarial nominal steps. No limit is ever exceeded, and the filter
//! never paints itself into a corner where only a safe stop remains (the barrier forms let it
//! brake in time before every wall, the tilt cone and the joint limits).

mod common;

use common::*;
use nalgebra::Vector3;
use safety_qp::*;

fn run(mut state: FilterState, adversary: impl Fn(u64, &FilterState) -> Vec<f64>, ticks: u64) {
    let limits = Limits::default();
    let mut filter = SafetyFilter::new(limits.clone(), FilterSettings::default()).unwrap();
    let stiffness_n_m = 1200.0;
    for tick in 0..ticks {
        state.tick = tick;
        let nominal = adversary(tick, &state);
        let decision = filter.tick(&state, &nominal);
        let command = decision
            .command()
            .unwrap_or_else(|| panic!("safe stop at tick {tick}: {:?}", decision.outcome));
        let violated = oracle(&state, &limits, &command.step()).violated();
        assert!(violated.is_empty(), "tick {tick}: {violated:?}");
        state.previous_step = command.step();
        state.commanded_pose = command.target();
        state.measured_pose = command.target();
        let depth = (SKIN_Z - state.commanded_pose.position_m[2]).max(0.0);
        state.measured_wrench.force_n = [0.0, 0.0, stiffness_n_m * depth];
        assert!(state.measured_wrench.force_n[2] <= limits.force.hard_max_n + 1e-9);
        // The joints follow the identity Jacobian.
        for i in 0..6 {
            state.joints.positions_rad[i] += command.step().to_array()[i];
        }
    }
}

#[test]
fn spinning_toward_the_tilt_limit_brakes_in_time() {
    run(
        probe_at([0.0, 0.0, 0.4]),
        |_, _| vec![0.0, 0.0, 0.0, 0.05, 0.0, 0.0],
        200,
    );
}

#[test]
fn racing_into_the_workspace_wall_brakes_in_time() {
    run(
        probe_at([0.6, 0.0, 0.4]),
        |_, _| vec![0.05, 0.0, 0.0, 0.0, 0.0, 0.0],
        200,
    );
}

#[test]
fn pushing_into_the_patient_stops_at_the_force_limit() {
    run(
        probe_at([0.0, 0.0, 0.3]),
        |_, _| vec![0.0, 0.0, -0.05, 0.0, 0.0, 0.0],
        600,
    );
}

#[test]
fn driving_a_joint_to_its_limit_brakes_in_time() {
    let mut state = probe_at([0.0, 0.0, 0.4]);
    state.joints.positions_rad[5] = 2.5;
    run(state, |_, _| vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.05], 200);
}

#[test]
fn reversing_spins_and_jumps_never_corner_the_filter() {
    run(
        probe_at([0.0, 0.0, 0.25]),
        |tick, s| {
            let sign = if (tick / 20) % 2 == 0 { 1.0 } else { -1.0 };
            let toward_skin = (SKIN_Z - 0.01 - s.commanded_pose.position_m[2]).min(0.0);
            let v = Vector3::new(0.02 * sign, -0.01 * sign, toward_skin);
            vec![v.x, v.y, v.z, 0.1 * sign, -0.08, 0.3 * sign]
        },
        600,
    );
}
