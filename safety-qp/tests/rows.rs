//! For every constraint family of the tick QP: a case where it binds and one where it does
//! not; for every verifier limit: a hand-built unsafe command that it rejects.

mod common;

use common::*;
use safety_qp::*;

fn filter() -> SafetyFilter {
    SafetyFilter::new(Limits::default(), FilterSettings::default()).unwrap()
}

/// Runs a nominal that should bind `kind` and one that should not, and checks both.
fn binds_and_not(kind: ConstraintKind, state: &FilterState, binding: [f64; 6], free: [f64; 6]) {
    binds_and_not_within(&Limits::default(), kind, state, binding, free);
}

/// [`binds_and_not`] under other limits.
fn binds_and_not_within(
    limits: &Limits,
    kind: ConstraintKind,
    state: &FilterState,
    binding: [f64; 6],
    free: [f64; 6],
) {
    let mut filter = SafetyFilter::new(limits.clone(), FilterSettings::default()).unwrap();
    let bound = filter.tick(state, &binding);
    assert!(bound.command().is_some(), "{kind:?}: {:?}", bound.outcome);
    assert!(
        bound.fallback.is_none(),
        "{kind:?} fell back: {:?}",
        bound.fallback
    );
    assert!(
        report(&bound, kind).active,
        "{kind:?} should bind: {:?}",
        bound.constraints
    );
    assert_ne!(bound.filtered.unwrap().to_array(), binding);

    let free_decision = filter.tick(state, &free);
    assert_eq!(
        free_decision.solver.status,
        SolverStatus::NominalFeasible,
        "{kind:?}"
    );
    assert!(
        !report(&free_decision, kind).active,
        "{kind:?} should not bind"
    );
    assert_eq!(free_decision.command().unwrap().step().to_array(), free);
}

const HIGH: [f64; 3] = [0.0, 0.0, 0.45];

#[test]
fn speed_binds_for_a_fast_step_only() {
    let mut state = probe_at(HIGH);
    state.previous_step = Step::from_array([0.003, 0.0, 0.0, 0.0, 0.0, 0.0]);
    binds_and_not(
        ConstraintKind::Speed,
        &state,
        [0.006, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.003, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
}

#[test]
fn angular_speed_binds_for_a_fast_rotation_only() {
    let mut state = probe_at(HIGH);
    state.previous_step = Step::from_array([0.0, 0.0, 0.0, 0.0, 0.0, 0.03]);
    binds_and_not(
        ConstraintKind::AngularSpeed,
        &state,
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.036],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.03],
    );
}

#[test]
fn acceleration_binds_for_a_sudden_start_only() {
    let state = probe_at(HIGH);
    binds_and_not(
        ConstraintKind::Acceleration,
        &state,
        [0.003, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.002, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
}

#[test]
fn angular_acceleration_binds_for_a_sudden_spin_only() {
    let state = probe_at(HIGH);
    binds_and_not(
        ConstraintKind::AngularAcceleration,
        &state,
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.02],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.008],
    );
}

#[test]
fn into_tissue_binds_when_descending_fast_near_the_skin() {
    let state = probe_at([0.0, 0.0, SKIN_Z + 0.005]);
    binds_and_not(
        ConstraintKind::IntoTissue,
        &state,
        [0.0, 0.0, -0.0008, 0.0, 0.0, 0.0],
        [0.0, 0.0, -0.0003, 0.0, 0.0, 0.0],
    );
}

#[test]
fn workspace_binds_at_the_box_edge() {
    let state = probe_at([0.8495, 0.0, 0.45]);
    binds_and_not(
        ConstraintKind::Workspace,
        &state,
        [0.001, 0.0, 0.0, 0.0, 0.0, 0.0],
        [-0.001, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
}

#[test]
fn surface_depth_binds_near_the_deepest_indentation() {
    let mut state = pressed(0.0395, 7.9);
    state.stiffness = StiffnessBounds {
        lower_n_m: 200.0,
        upper_n_m: 210.0,
    };
    binds_and_not(
        ConstraintKind::SurfaceDepth,
        &state,
        [0.0, 0.0, -0.0003, 0.0, 0.0, 0.0],
        [0.0, 0.0, -0.0001, 0.0, 0.0, 0.0],
    );
}

#[test]
fn contact_force_binds_near_the_hard_maximum() {
    // With the default 20 N the shear's friction term binds first: a face pressed at more
    // than about 16.7 N could carry 2 μ |F| > 10 N of reversing friction. Under a 12.4 N
    // hard maximum (tighter, so allowed without an override) the contact force binds 1 N
    // below it, at 11.4 N, where the friction leaves the shear 3 N.
    let mut limits = Limits::default();
    limits.force.hard_max_n = 12.4;
    let state = pressed(0.0057, 11.4);
    binds_and_not_within(
        &limits,
        ConstraintKind::ContactForce,
        &state,
        [0.0, 0.0, -0.0003, 0.0, 0.0, 0.0],
        [0.0, 0.0, -0.0002, 0.0, 0.0, 0.0],
    );
}

#[test]
fn scan_force_pulls_toward_the_band_while_scanning() {
    let mut state = pressed(0.002, 3.0);
    state.scanning = true;
    let decision = filter().tick(&state, &[0.0; 6]);
    assert!(report(&decision, ConstraintKind::ScanForce).active);
    assert!(
        decision.filtered.unwrap().dp_m[2] < -1e-5,
        "{:?}",
        decision.filtered
    );
    state.measured_wrench.force_n[2] = 7.0;
    let relaxed = filter().tick(&state, &[0.0; 6]);
    assert_eq!(relaxed.solver.status, SolverStatus::NominalFeasible);
    assert!(!report(&relaxed, ConstraintKind::ScanForce).active);
}

#[test]
fn lateral_force_binds_when_pressing_in_under_shear() {
    // 10 N pressed in with 3.5 N of shear, and the friction that may reverse, 2 μ |F| =
    // 6.36 N: 0.14 N left. 0.3 mm further in adds up to 0.6 N of normal force at the upper
    // stiffness, which brings 0.21 N of shear share and 0.25 N of friction; 0.05 mm brings
    // 0.04 N and 0.04 N.
    let mut state = pressed(0.005, 10.0);
    state.measured_wrench.force_n[0] = 3.5;
    binds_and_not(
        ConstraintKind::LateralForce,
        &state,
        [0.0, 0.0, -0.0003, 0.0, 0.0, 0.0],
        [0.0, 0.0, -0.00005, 0.0, 0.0, 0.0],
    );
}

#[test]
fn tilt_binds_at_the_cone_edge() {
    let mut state = probe_at(HIGH);
    // Pointing down, then tilted by 44.8 degrees about the base x axis.
    let tilted =
        nalgebra::UnitQuaternion::from_scaled_axis(nalgebra::Vector3::x() * 44.8f64.to_radians())
            * nalgebra::UnitQuaternion::from_scaled_axis(
                nalgebra::Vector3::x() * std::f64::consts::PI,
            );
    state.commanded_pose.rotation_vector_rad = tilted.scaled_axis().into();
    state.measured_pose = state.commanded_pose;
    binds_and_not(
        ConstraintKind::Tilt,
        &state,
        [0.0, 0.0, 0.0, 0.008, 0.0, 0.0],
        [0.0, 0.0, 0.0, -0.008, 0.0, 0.0],
    );
}

#[test]
fn joints_bind_at_the_limit_margin() {
    let mut state = probe_at(HIGH);
    state.joints.positions_rad[0] = 3.0 - 0.05 - 0.0005;
    binds_and_not(
        ConstraintKind::Joints,
        &state,
        [0.001, 0.0, 0.0, 0.0, 0.0, 0.0],
        [-0.001, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
}

/// A Jacobian whose first joint turns 20 rad per metre of x travel (a wrist near its
/// singularity does this to a slow probe motion).
fn geared(mut state: FilterState) -> FilterState {
    state.joints.jacobian[0][0] = 0.05;
    state
}

#[test]
fn joint_speed_binds_where_the_jacobian_gears_a_slow_step_up() {
    // q̇_max dt = 0.8 / 15 = 53 mrad per tick; 3 mm of x is 60 mrad of joint 0, 2 mm is 40.
    let mut state = geared(probe_at(HIGH));
    state.previous_step = Step::from_array([0.002, 0.0, 0.0, 0.0, 0.0, 0.0]);
    binds_and_not(
        ConstraintKind::JointSpeed,
        &state,
        [0.003, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.002, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
}

#[test]
fn after_a_step_faster_than_the_joint_limit_the_filter_only_slows_down() {
    // The previous step turned joint 0 by 64 mrad, over the 53 mrad limit (the Jacobian
    // changed under it): the next step must be slower, not at once within the limit.
    let mut state = geared(probe_at(HIGH));
    state.previous_step = Step::from_array([0.0032, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let decision = filter().tick(&state, &[0.0032, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let step = decision.command().expect("a command").step().to_array();
    assert!(step[0] < 0.0032 - 1e-6, "not slower: {step:?}");
    assert!(step[0] > 0.0, "stopped rather than slowed: {step:?}");
    assert!(report(&decision, ConstraintKind::JointSpeed).active);
}

#[test]
fn normal_unknown_rows_bind_for_sideways_turning_and_approaching_steps_only() {
    let mut state = probe_at([0.0, 0.0, SKIN_Z + 0.005]);
    state.normal_bound = NormalBound::Unknown;
    // Pointing straight down: backing away along the axis is along +z; an approach (-z) binds
    // like a sideways step.
    binds_and_not(
        ConstraintKind::NormalUnknownTranslation,
        &state,
        [0.0005, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0002, 0.0, 0.0, 0.0],
    );
    binds_and_not(
        ConstraintKind::NormalUnknownTranslation,
        &state,
        [0.0, 0.0, -0.0002, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0002, 0.0, 0.0, 0.0],
    );
    binds_and_not(
        ConstraintKind::NormalUnknownRotation,
        &state,
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.005],
        [0.0, 0.0, 0.0002, 0.0, 0.0, 0.0],
    );
}

#[test]
fn edge_load_binds_for_a_push_only() {
    // 10 N at 12 mm from the face centre, beyond the 9 mm the face allows.
    let mut state = pressed(0.005, 10.0);
    state.measured_wrench.torque_n_m = [0.0, -0.12, 0.0];
    binds_and_not(
        ConstraintKind::EdgeLoad,
        &state,
        [0.0, 0.0, -0.0002, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0005, 0.0, 0.0, 0.0],
    );
}

/// Asserts the verifier rejects `step` in `state` for `limit`.
fn rejects(state: &FilterState, step: [f64; 6], limit: LimitKind) {
    let verdict = check_step(state, &Limits::default(), &Step::from_array(step)).unwrap();
    assert!(!verdict.passed, "{limit:?} passed: {verdict:?}");
    assert!(
        verdict.failures().contains(&limit),
        "{limit:?} not among {:?}",
        verdict.failures()
    );
}

#[test]
fn the_verifier_rejects_a_hand_built_violation_of_every_limit() {
    let high = probe_at(HIGH);
    assert!(
        check_step(&high, &Limits::default(), &Step::default())
            .unwrap()
            .passed
    );
    rejects(
        &high,
        [f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0],
        LimitKind::Finite,
    );
    let mut stale = high.clone();
    stale.measurement_age_s = 0.05;
    rejects(&stale, [0.0; 6], LimitKind::Freshness);
    let mut moving = high.clone();
    moving.previous_step = Step::from_array([0.0033, 0.0, 0.0, 0.0, 0.0, 0.033]);
    rejects(&moving, [0.0034, 0.0, 0.0, 0.0, 0.0, 0.0], LimitKind::Speed);
    rejects(
        &moving,
        [0.0033, 0.0, 0.0, 0.0, 0.0, 0.034],
        LimitKind::AngularSpeed,
    );
    rejects(
        &high,
        [0.003, 0.0, 0.0, 0.0, 0.0, 0.0],
        LimitKind::Acceleration,
    );
    rejects(
        &high,
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.01],
        LimitKind::AngularAcceleration,
    );
    rejects(
        &probe_at([0.0, 0.0, SKIN_Z + 0.005]),
        [0.0, 0.0, -0.0004, 0.0, 0.0, 0.0],
        LimitKind::IntoTissue,
    );
    rejects(
        &probe_at([0.8495, 0.0, 0.45]),
        [0.001, 0.0, 0.0, 0.0, 0.0, 0.0],
        LimitKind::Workspace,
    );
    let mut deep = pressed(0.0398, 7.9);
    deep.stiffness = StiffnessBounds {
        lower_n_m: 200.0,
        upper_n_m: 210.0,
    };
    rejects(
        &deep,
        [0.0, 0.0, -0.0003, 0.0, 0.0, 0.0],
        LimitKind::SurfaceDepth,
    );
    rejects(
        &pressed(0.0098, 19.7),
        [0.0, 0.0, -0.0003, 0.0, 0.0, 0.0],
        LimitKind::ContactForce,
    );
    let mut sheared = pressed(0.005, 10.0);
    sheared.measured_wrench.force_n[0] = 3.5;
    rejects(
        &sheared,
        [0.0, 0.0, -0.001, 0.0, 0.0, 0.0],
        LimitKind::LateralForce,
    );
    let mut tilted = high.clone();
    let q =
        nalgebra::UnitQuaternion::from_scaled_axis(nalgebra::Vector3::x() * 44.9f64.to_radians())
            * nalgebra::UnitQuaternion::from_scaled_axis(
                nalgebra::Vector3::x() * std::f64::consts::PI,
            );
    tilted.commanded_pose.rotation_vector_rad = q.scaled_axis().into();
    rejects(&tilted, [0.0, 0.0, 0.0, 0.005, 0.0, 0.0], LimitKind::Tilt);
    rejects(
        &geared(high.clone()),
        [0.003, 0.0, 0.0, 0.0, 0.0, 0.0],
        LimitKind::JointSpeed,
    );
    // A joint at its limit margin, the elbow 0.2505 rad from straight and wrist 2 as far from
    // its singular angle, each turned toward the limit (the Jacobian is the identity: joint i
    // moves with twist component i).
    for (joint, at_rad, toward_rad) in [
        (1, 2.9495, 0.001),
        (2, 0.2505, -0.001),
        (4, -std::f64::consts::PI + 0.2505, -0.001),
    ] {
        let mut state = high.clone();
        state.joints.positions_rad[joint] = at_rad;
        let mut step = [0.0; 6];
        step[joint] = toward_rad;
        rejects(&state, step, LimitKind::Joints);
    }
}

#[test]
fn a_violated_state_accepts_only_non_worsening_commands() {
    // The patient breathed into the probe: 23 N against a 20 N maximum.
    let state = pressed(0.0115, 23.0);
    rejects(
        &state,
        [0.0, 0.0, -0.0002, 0.0, 0.0, 0.0],
        LimitKind::ContactForce,
    );
    let out = check_step(
        &state,
        &Limits::default(),
        &Step::from_array([0.0, 0.0, 0.0005, 0.0, 0.0, 0.0]),
    )
    .unwrap();
    assert!(out.passed, "{:?}", out.failures());
    let decision = filter().tick(&state, &[0.0, 0.0, -0.001, 0.0, 0.0, 0.0]);
    assert!(
        decision.command().unwrap().step().dp_m[2] > 0.0,
        "{decision:?}"
    );
}

/// The margin the verifier reports for `limit` after `step` (and before it).
fn margins_of(
    state: &FilterState,
    limits: &Limits,
    step: [f64; 6],
    limit: LimitKind,
) -> (f64, Option<f64>) {
    let verdict = check_step(state, limits, &Step::from_array(step)).unwrap();
    let margin = verdict
        .margin(limit)
        .unwrap_or_else(|| panic!("{limit:?} not checked: {verdict:?}"));
    (margin.margin, margin.before)
}

/// The verifier's margins are the physical quantities themselves, recomputed here by hand, so
/// that an arithmetic slip in any of them changes a number this test pins: the distance to a
/// keep-in plane whose normal is not a unit vector, the shear after a sideways step at the
/// stiffness bound that binds, and the margins before the step that recovery compares against
/// (shear beyond its limit and the normal force with the normal's error bound, tilt beyond its
/// cone). Every value is a few operations on numbers of order one, so 1e-12 covers the rounding.
#[test]
fn the_verifiers_margins_are_the_physical_values() {
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-12;

    // A keep-in plane z <= 0.5 m, its normal given as (0, 0, 2): 50 mm above the probe at
    // HIGH, nearer than any wall of the box; 1 mm up leaves 49 mm.
    let mut limits = Limits::default();
    limits.workspace.keep_in = vec![HalfSpace {
        normal: [0.0, 0.0, 2.0],
        offset_m: 0.5,
    }];
    let (after, before) = margins_of(
        &probe_at(HIGH),
        &limits,
        [0.0, 0.0, 0.001, 0.0, 0.0, 0.0],
        LimitKind::Workspace,
    );
    assert!(
        close(after, 0.049) && close(before.unwrap(), 0.05),
        "{after} {before:?}"
    );

    // 10 N pressed in with 3 N of shear along +x. The face's friction, at most μ times the
    // pressure (here all of |F|: its normal part over cos 45° - μ sin 45° is more), may
    // reverse: 2 μ |F| more, before and after any step. A sideways step adds nothing more: a
    // face that sticks pulls the skin by no more than the friction, either way.
    let mut sheared = pressed(0.005, 10.0);
    sheared.measured_wrench.force_n[0] = 3.0;
    let (k_lo, k_hi) = (sheared.stiffness.lower_n_m, sheared.stiffness.upper_n_m);
    let limits = Limits::default();
    let mu = limits.force.friction_max;
    let lateral_max = limits.force.lateral_max_n;
    let swing = 2.0 * mu * 3f64.hypot(10.0);
    let shear_after = |step| margins_of(&sheared, &limits, step, LimitKind::LateralForce);
    for sideways in [0.0005, -0.0005] {
        let (after, before) = shear_after([sideways, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert!(close(after, lateral_max - 3.0 - swing), "{after}");
        assert!(
            close(before.unwrap(), lateral_max - 3.0 - swing),
            "{before:?}"
        );
    }
    // 0.2 mm further in at the upper stiffness: the normal force grows by K 0.2 mm, the
    // pressure by as much over cos 45°, and the friction that may reverse by μ times that;
    // the force's shear share (3 N per 10 N) rides on the normal force's change too.
    let (pressed_in, _) = shear_after([0.0, 0.0, -0.0002, 0.0, 0.0, 0.0]);
    let grown_n = k_hi * 0.0002;
    let expected = 3.0 + 0.3 * grown_n + swing + mu * grown_n / 45f64.to_radians().cos();
    assert!(close(pressed_in, lateral_max - expected), "{pressed_in}");
    // 0.2 mm out at the lower stiffness: the friction surely loses μ K 0.2 mm, and the
    // shear share stays (a face that sticks keeps it).
    let (released, _) = shear_after([0.0, 0.0, 0.0002, 0.0, 0.0, 0.0]);
    let expected = 3.0 + swing - mu * k_lo * 0.0002;
    assert!(close(released, lateral_max - expected), "{released}");

    // 12 N of shear with a normal known to within 0.1 rad: the margin before is the limit less
    // the measured shear and the most the error may hide, |F| sin 0.1.
    let mut over = pressed(0.005, 10.0);
    over.measured_wrench.force_n[0] = 12.0;
    over.normal_bound = NormalBound::Within {
        error_rad: 0.1,
        growth_rad_per_m: 0.0,
    };
    let (_, before) = margins_of(&over, &limits, [0.0; 6], LimitKind::LateralForce);
    let hidden = 12.0f64.hypot(10.0) * 0.1f64.sin();
    let swing_over = 2.0 * mu * 12.0f64.hypot(10.0);
    assert!(
        close(before.unwrap(), lateral_max - 12.0 - hidden - swing_over),
        "{before:?}"
    );
    // The same force's part along a normal 0.1 rad nearer to it than the estimate: |F| times
    // the cosine of its angle from the estimate, atan(12 / 10), less 0.1.
    let (_, before) = margins_of(&over, &limits, [0.0; 6], LimitKind::ContactForce);
    let along_true = 12.0f64.hypot(10.0) * (12.0f64.atan2(10.0) - 0.1).cos();
    assert!(
        close(before.unwrap(), limits.force.hard_max_n - along_true),
        "{before:?}"
    );

    // A pure 2 mrad turn about the probe axis with 3 N of shear: the turn drags the face's
    // rim up to `a` times its angle along the skin, presses it in by as much (which the
    // friction may carry, μ / cos 45° per newton) and turns the force with the face, so the
    // shear may grow by (K a (1 + μ / cos 45°) + |F|) 2 mrad, most at the upper stiffness.
    let face = limits.force.face_radius_m;
    let (turned, _) = shear_after([0.0, 0.0, 0.0, 0.0, 0.0, 0.002]);
    let pressed_per_n = 1.0 + mu / 45f64.to_radians().cos();
    let grown = (k_hi * face * pressed_per_n + 3.0f64.hypot(10.0)) * 0.002;
    assert!(close(turned, lateral_max - 3.0 - swing - grown), "{turned}");

    // 5 mm above the skin with a normal known to within 0.1 rad: a step 0.6 mm sideways and
    // 0.3 mm down moves in by 0.3 mm about the estimate, and by up to 2 sin(0.05) |dp| more
    // about the true normal.
    let mut near = probe_at([0.0, 0.0, SKIN_Z + 0.005]);
    near.normal_bound = over.normal_bound;
    let step = [0.0006, 0.0, -0.0003, 0.0, 0.0, 0.0];
    let (into, _) = margins_of(&near, &limits, step, LimitKind::IntoTissue);
    let length = 0.0006f64.hypot(0.0003);
    let inward = 0.0003 + 2.0 * 0.05f64.sin() * length;
    let allowed = limits.speed.into_tissue_m_s * near.tick_period_s;
    assert!(close(into, allowed - inward), "{into}");
    assert!(
        into < 0.0,
        "the step must be refused about the true normal: {into}"
    );

    // Far from the skin, tilted 50 degrees: 5 degrees outside the cone before and after a
    // step that does not turn.
    let mut tilted = probe_at(HIGH);
    tilted.commanded_pose.rotation_vector_rad = rotation_down_tilted(50f64.to_radians(), 0.4, 0.0);
    tilted.measured_pose = tilted.commanded_pose;
    let (after, before) = margins_of(&tilted, &limits, [0.0; 6], LimitKind::Tilt);
    let outside = -5f64.to_radians();
    assert!(
        close(after, outside) && close(before.unwrap(), outside),
        "{after} {before:?}"
    );
}

/// What the driver receives is what was verified: the command of a tick carries that tick,
/// the step sent, the target it reaches from the commanded pose (recomputed here as `p + dp`
/// and `exp(dphi) R`) and the hash of the limits it was checked against.
#[test]
fn a_verified_command_carries_its_tick_step_target_and_limits() {
    let mut state = probe_at(HIGH);
    state.tick = 41;
    let step = [0.001, -0.0005, 0.0002, 0.0, 0.003, -0.002];
    let decision = filter().tick(&state, &step);
    let command = decision.command().expect("a safe step is sent");
    assert_eq!(command.tick(), 41);
    assert_eq!(command.step().to_array(), step);
    let start = state.commanded_pose.to_isometry();
    let turned = nalgebra::UnitQuaternion::from_scaled_axis(nalgebra::Vector3::new(
        step[3], step[4], step[5],
    )) * start.rotation;
    let target = command.target_pose();
    for i in 0..3 {
        assert!((target.translation.vector[i] - (HIGH[i] + step[i])).abs() <= 1e-15);
        assert!((command.target().position_m[i] - (HIGH[i] + step[i])).abs() <= 1e-15);
    }
    assert!(target.rotation.angle_to(&turned) <= 1e-12, "{target:?}");
    assert_eq!(
        command.limits_hash(),
        Limits::default().stable_hash().unwrap()
    );
}
