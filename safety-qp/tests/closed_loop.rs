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

/// Pushing into a curved, soft flank, sliding off the registered map and back up the flank:
/// the surface-depth limit binds (the skin's spring stays far below the force limit) and every
/// tick still gets a verified filtered step, never a fallback. Before the depth row followed
/// the surface's own normal, the map's edge continued smoothly and the tick QP corrected the
/// row for curvature, the linear row and the verifier's exact query disagreed and ticks fell
/// back to a hold.
#[test]
fn pushing_down_a_curved_flank_and_off_the_map_keeps_verified_steps() {
    // A cylinder of radius 0.12 m along y, top at z = 0.2 m, sampled every 10 mm over
    // |x|, |y| <= 0.08 m (edge slope 0.89).
    let (radius, axis_z, spacing, n) = (0.12f64, 0.08, 0.01, 17usize);
    let origin = [-0.08, -0.08];
    let heights = (0..n * n)
        .map(|k| {
            let x = origin[0] + (k % n) as f64 * spacing;
            axis_z + (radius * radius - x * x).sqrt()
        })
        .collect();
    let spec = SurfaceSpec::HeightMap {
        origin_m: origin,
        spacing_m: spacing,
        nx: n,
        ny: n,
        heights_m: heights,
    };
    let skin = BodySurface::from_spec(&spec).unwrap();
    let limits = Limits::default();
    let mut filter = SafetyFilter::new(limits.clone(), FilterSettings::default()).unwrap();
    let mut state = probe_at([0.03, 0.0, 0.21]);
    state.surface = Some(spec);
    let stiffness_n_m = 200.0;
    let mut deepest = 0.0f64;
    let mut furthest_x = 0.0f64;
    for tick in 0..900 {
        state.tick = tick;
        let p = Vector3::from(state.measured_pose.position_m);
        let touch = skin.query(&p);
        let depth = (-touch.distance_m).max(0.0);
        state.measured_wrench.force_n = (touch.normal * (stiffness_n_m * depth)).into();
        // The supervisor reports a contact normal of its own (here: the true one).
        state.contact_normal = Some(touch.normal.into());
        // Down the flank toward x = 0.06 m, pressing hard and drifting along y off the map,
        // then out past the map's x edge.
        let goal_x = if tick < 450 { 0.06 } else { 0.12 };
        let outward = 0.0008 * (goal_x - state.commanded_pose.position_m[0]).signum();
        let decision = filter.tick(&state, &[outward, 0.0005, -0.003, 0.0, 0.0, 0.0]);
        let command = decision
            .command()
            .unwrap_or_else(|| panic!("safe stop at tick {tick}: {:?}", decision.outcome));
        assert!(
            decision.fallback.is_none(),
            "tick {tick} at {p:?}: {:?}",
            decision.fallback
        );
        let end = Vector3::from(command.target().position_m);
        let after = skin.query(&end).distance_m;
        assert!(
            after >= -limits.workspace.max_indentation_m - 1e-9,
            "tick {tick}: {after}"
        );
        deepest = deepest.max(-after);
        furthest_x = furthest_x.max(end.x);
        state.previous_step = command.step();
        state.commanded_pose = command.target();
        state.measured_pose = command.target();
    }
    // The run did what it is for: the depth limit bound, and the probe left the map.
    assert!(
        deepest > limits.workspace.max_indentation_m - 0.001,
        "{deepest}"
    );
    assert!(furthest_x > 0.09, "{furthest_x}");
}
