//! The skin-normal bound: the tilt cone tightened by `δ` near the skin (QP and verifier), and
//! with no bound only motion along the probe axis. The properties check the cone against an
//! oracle of plain vector arithmetic.

mod common;

use common::*;
use nalgebra::{Rotation3, Unit, UnitQuaternion, Vector3};
use proptest::prelude::*;
use safety_qp::*;

const DEG: f64 = std::f64::consts::PI / 180.0;
/// 5 mm above the flat skin: within the near distance.
const NEAR: [f64; 3] = [0.0, 0.0, SKIN_Z + 0.005];
const HIGH: [f64; 3] = [0.0, 0.0, 0.45];

fn filter() -> SafetyFilter {
    SafetyFilter::new(Limits::default(), FilterSettings::default()).unwrap()
}

/// A probe at `position`, tilted by `tilt_rad` about base x, with the given normal bound.
fn tilted(position: [f64; 3], tilt_rad: f64, bound: NormalBound) -> FilterState {
    let mut state = probe_at(position);
    state.commanded_pose.rotation_vector_rad = rotation_down_tilted(tilt_rad, 0.0, 0.0);
    state.measured_pose = state.commanded_pose;
    state.normal_bound = bound;
    state
}

fn within(error_rad: f64, growth_rad_per_m: f64) -> NormalBound {
    NormalBound::Within {
        error_rad,
        growth_rad_per_m,
    }
}

fn verdict(state: &FilterState, step: [f64; 6]) -> Verification {
    check_step(state, &Limits::default(), &Step::from_array(step)).unwrap()
}

fn passes(state: &FilterState, step: [f64; 6]) -> bool {
    verdict(state, step).passed
}

fn fails_with(state: &FilterState, step: [f64; 6], limit: LimitKind) -> bool {
    let verdict = verdict(state, step);
    !verdict.passed && verdict.failures().contains(&limit)
}

fn axis(pose: &Pose) -> Vector3<f64> {
    probe_axis(&pose.to_isometry())
}

/// Angle between two vectors by plain arithmetic (`atan2(|a × b|, a·b)`, accurate to a few
/// ulps at every angle, unlike `acos`).
fn angle(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

#[test]
fn the_verifier_tightens_the_tilt_cone_by_the_bound_near_the_skin_only() {
    // 34.8 degrees, turning by 0.29 degrees to 35.09: inside 45, outside 45 - 10.
    let turn = [0.0, 0.0, 0.0, 0.005, 0.0, 0.0];
    assert!(passes(&tilted(NEAR, 34.8 * DEG, NormalBound::Exact), turn));
    let bounded = tilted(NEAR, 34.8 * DEG, within(10.0 * DEG, 0.0));
    assert!(fails_with(&bounded, turn, LimitKind::Tilt));
    // Turning back toward the estimate passes.
    assert!(passes(&bounded, [0.0, 0.0, 0.0, -0.005, 0.0, 0.0]));
    // Far above the skin the reference needs no bound.
    assert!(passes(
        &tilted(HIGH, 34.8 * DEG, within(10.0 * DEG, 0.0)),
        turn
    ));
}

#[test]
fn the_shear_the_normals_error_may_hide_narrows_the_lateral_limit() {
    // 10 N pressed in and 3 N of shear about the estimate. The face's friction, up to
    // μ = 0.3 times the pressure (here |F| = 10.44 N), may reverse: 2 μ |F| = 6.26 N more. So
    // 0.74 N is left of the 10 N lateral limit for an exact normal. With the estimate within
    // 10 degrees the true shear may be up to |F| sin 10° = 1.81 N more, past the limit.
    let mut exact = pressed(0.005, 10.0);
    exact.measured_wrench.force_n[0] = 3.0;
    let mut bounded = exact.clone();
    bounded.normal_bound = within(10.0 * DEG, 0.0);
    let force_n = 3f64.hypot(10.0);
    let hidden_n = force_n * (10.0 * DEG).sin();
    let left_n = 10.0 - 3.0 - 2.0 * 0.3 * force_n;
    let lateral = |state: &FilterState| {
        verdict(state, [0.0; 6])
            .margin(LimitKind::LateralForce)
            .and_then(|m| m.before)
            .expect("the lateral force is checked in contact")
    };
    assert!((lateral(&exact) - left_n).abs() < 1e-9);
    assert!((lateral(&bounded) - (left_n - hidden_n)).abs() < 1e-9);
    // A step 0.1 mm in brings the force's shear share and friction with it (at the upper
    // stiffness 0.2 N more normal force: 0.06 N of share, 0.085 N of friction): an exact
    // normal leaves room for it, the bounded one refuses it, and the tick QP's step does not
    // press in.
    let press = [0.0, 0.0, -0.0001, 0.0, 0.0, 0.0];
    assert!(passes(&exact, press));
    assert!(fails_with(&bounded, press, LimitKind::LateralForce));
    let decision = filter().tick(&bounded, &press);
    let step = decision.command().expect("a verified step").step();
    assert!(step.dp_m[2] >= 0.0, "{step:?}");
}

#[test]
fn the_verifiers_bound_grows_with_the_steps_exact_travel() {
    // At 34.99 degrees a 0.9 mm sideways step with a growth of 1 rad/m adds 0.05 degrees to
    // the 10 degrees of the bound: the axis, unchanged, is then outside the tightened cone.
    let sideways = [0.0009, 0.0, 0.0, 0.0, 0.0, 0.0];
    assert!(passes(
        &tilted(NEAR, 34.99 * DEG, within(10.0 * DEG, 0.0)),
        sideways
    ));
    let growing = tilted(NEAR, 34.99 * DEG, within(10.0 * DEG, 1.0));
    assert!(fails_with(&growing, sideways, LimitKind::Tilt));
    assert!(passes(&growing, [0.0; 6]));
}

#[test]
fn the_tick_qp_keeps_the_axis_inside_the_tightened_cone() {
    let (error, growth) = (10.0 * DEG, 0.5);
    let mut state = tilted(NEAR, 34.6 * DEG, within(error, growth));
    // Already turning, so that the acceleration limit allows the nominal's turn.
    state.previous_step = Step::from_array([0.0, 0.0, 0.0, 0.005, 0.0, 0.0]);
    let decision = filter().tick(&state, &[0.0005, 0.0, 0.0, 0.012, 0.0, 0.0]);
    assert!(decision.fallback.is_none(), "{:?}", decision.fallback);
    assert!(report(&decision, ConstraintKind::Tilt).active);
    let command = decision.command().unwrap();
    let travel = command.step().dp().norm();
    let tilt = angle(&axis(&command.target()), &-Vector3::z());
    // The nominal would reach 35.29 degrees; the true normal may be 10 degrees plus the growth
    // over the step's travel away.
    assert!(
        tilt <= 45.0 * DEG - error - growth * travel,
        "{}",
        tilt / DEG
    );
    assert!(tilt > 34.6 * DEG);
}

#[test]
fn the_chunk_qp_tightens_each_step_by_its_distance_from_the_start() {
    let (error, growth) = (5.0 * DEG, 2.0);
    let start = [0.0, 0.0, SKIN_Z + 0.010];
    let state = tilted(start, 30.0 * DEG, within(error, growth));
    // Sideways at 0.9 mm per tick while tilting toward 44 degrees.
    let chunk: Vec<Pose> = (1..=50)
        .map(|k| Pose {
            position_m: [0.0, 0.0009 * k as f64, start[2]],
            rotation_vector_rad: rotation_down_tilted(
                (30.0 + 14.0 * k as f64 / 50.0) * DEG,
                0.0,
                0.0,
            ),
        })
        .collect();
    let decision = filter().chunk(&state, &chunk);
    assert!(decision.solver.status.usable(), "{:?}", decision.solver);
    let filtered = decision.filtered.unwrap();
    let p0 = Vector3::from(start);
    for (k, pose) in filtered.iter().enumerate() {
        let travel = (Vector3::from(pose.position_m) - p0).norm();
        let tilt = angle(&axis(pose), &-Vector3::z());
        // The QP's first-order cone carries its own tightening: the exact tilt is inside.
        assert!(
            tilt <= 45.0 * DEG - error - growth * travel,
            "step {k}: {} degrees after {travel} m",
            tilt / DEG
        );
    }
    let last = filtered.last().unwrap();
    assert!(angle(&axis(last), &-Vector3::z()) > 32.0 * DEG);
}

#[test]
fn a_chunk_whose_cone_the_growth_uses_up_still_descends_along_the_axis() {
    // 10 degrees at the start growing by 10 degrees per mm: no cone is left after 3 mm of
    // travel, but the normal is bounded here and the chunk's later steps are filtered again by
    // the tick QP, so the chunk keeps the narrowest cone, not the unknown-normal rows (which
    // would hold the descent).
    let start = [0.0, 0.0, SKIN_Z + 0.010];
    let state = tilted(start, 5.0 * DEG, within(10.0 * DEG, 10.0 * DEG / 0.001));
    let chunk: Vec<Pose> = (1..=20)
        .map(|k| Pose {
            position_m: [0.0, 0.0, start[2] - 0.0002 * k as f64],
            rotation_vector_rad: state.commanded_pose.rotation_vector_rad,
        })
        .collect();
    let decision = filter().chunk(&state, &chunk);
    assert!(decision.solver.status.usable(), "{:?}", decision.solver);
    let last = decision.filtered.unwrap().last().unwrap().position_m[2];
    // 20 steps of 0.2 mm: the nominal descent, to the solver's accuracy.
    assert!((last - (start[2] - 0.004)).abs() < 1e-6, "{last}");
}

#[test]
fn an_unknown_normal_near_the_skin_leaves_only_retracting_along_the_probe_axis() {
    let state = tilted(NEAR, 20.0 * DEG, NormalBound::Unknown);
    // Sideways, turning, and backing away along the axis (+z of the base, against a probe
    // pointing down): only the last survives.
    let nominal = [0.0005, 0.0, 0.0003, 0.005, 0.0, 0.0];
    let decision = filter().tick(&state, &nominal);
    assert!(decision.fallback.is_none(), "{:?}", decision.fallback);
    assert!(report(&decision, ConstraintKind::NormalUnknownRotation).active);
    assert!(report(&decision, ConstraintKind::NormalUnknownTranslation).active);
    let step = decision.command().unwrap().step();
    let z = axis(&state.commanded_pose);
    let along = z.dot(&Vector3::new(nominal[0], nominal[1], nominal[2]));
    // The verifier's tolerance for standing still is 1e-8 m and rad per tick.
    assert!(step.dphi().norm() <= 1e-8, "{step:?}");
    assert!(
        (step.dp() - z * z.dot(&step.dp())).norm() <= 1e-8,
        "{step:?}"
    );
    // The nominal's retract along the axis survives (to the solver's accuracy, 1e-9 m).
    assert!(along < 0.0);
    assert!((z.dot(&step.dp()) - along).abs() <= 1e-8, "{step:?}");
    // An approach from rest (down, with the probe pointing down) does not.
    let down = filter().tick(&state, &[0.0, 0.0, -0.0003, 0.0, 0.0, 0.0]);
    assert!(z.dot(&Vector3::new(0.0, 0.0, -0.0003)) > 0.0);
    assert!(z.dot(&down.command().unwrap().step().dp()) <= 1e-8);
}

#[test]
fn the_verifier_refuses_turns_and_sideways_steps_with_an_unknown_normal() {
    let unknown = tilted(NEAR, 40.0 * DEG, NormalBound::Unknown);
    let exact = tilted(NEAR, 40.0 * DEG, NormalBound::Exact);
    let z = axis(&unknown.commanded_pose);
    let sideways = [0.0005, 0.0, 0.0, 0.0, 0.0, 0.0];
    let turn = [0.0, 0.0, 0.0, 0.0, 0.0, 0.005];
    // 0.3 mm along the axis from rest: inside the into-tissue limit, and an approach, which an
    // unknown normal does not allow (the probe would touch at a tilt no bound covers).
    let approach = [0.0003 * z.x, 0.0003 * z.y, 0.0003 * z.z, 0.0, 0.0, 0.0];
    let retract = [-0.0009 * z.x, -0.0009 * z.y, -0.0009 * z.z, 0.0, 0.0, 0.0];
    for step in [sideways, turn, approach] {
        assert!(passes(&exact, step), "{step:?}");
    }
    assert!(fails_with(
        &unknown,
        sideways,
        LimitKind::NormalUnknownTranslation
    ));
    assert!(fails_with(
        &unknown,
        approach,
        LimitKind::NormalUnknownTranslation
    ));
    assert!(fails_with(&unknown, turn, LimitKind::NormalUnknownRotation));
    assert!(passes(&unknown, retract));
    assert!(passes(&unknown, [0.0; 6]));
    // A bound as large as the cone leaves no cone: as unknown.
    let no_cone = tilted(NEAR, 40.0 * DEG, within(46.0 * DEG, 0.0));
    assert!(fails_with(
        &no_cone,
        sideways,
        LimitKind::NormalUnknownTranslation
    ));
    // Far above the skin an unknown normal changes nothing.
    let high = tilted(HIGH, 40.0 * DEG, NormalBound::Unknown);
    for step in [sideways, turn] {
        assert!(passes(&high, step), "{step:?}");
    }
    let decision = filter().tick(&high, &[0.0005, 0.0, 0.0, 0.0, 0.0, 0.005]);
    assert_eq!(decision.solver.status, SolverStatus::NominalFeasible);
}

#[test]
fn braking_to_rest_verifies_with_an_unknown_normal() {
    let mut state = tilted(NEAR, 20.0 * DEG, NormalBound::Unknown);
    // Moving sideways and turning when the bound was lost.
    state.previous_step = Step::from_array([0.0006, 0.0, 0.0, 0.02, 0.0, 0.0]);
    let limits = Limits::default();
    let alpha_dt2 = limits.acceleration.angular_rad_s2 * DT * DT;
    let held = filter().tick(&state, &[f64::NAN; 6]);
    assert_eq!(
        held.fallback.as_ref().and_then(|f| f.used),
        Some(FallbackKind::Hold)
    );
    let hold = held.command().expect("the braking hold verifies").step();
    assert!(hold.dphi().norm() < 0.02);
    // The QP brakes too: the turn falls by at least half of what one step can remove, and the
    // sideways motion (0.6 mm, less than one step's 2.2 mm of braking) stops.
    let decision = filter().tick(&state, &[0.0; 6]);
    assert!(decision.fallback.is_none(), "{:?}", decision.fallback);
    let step = decision.command().unwrap().step();
    assert!(
        step.dphi().norm() <= 0.02 - 0.5 * alpha_dt2 + 1e-9,
        "{step:?}"
    );
    let z = axis(&state.commanded_pose);
    assert!(
        (step.dp() - z * z.dot(&step.dp())).norm() <= 1e-8,
        "{step:?}"
    );
}

/// A unit vector from three coordinates, or `None` near the origin.
fn unit(v: [f64; 3]) -> Option<Vector3<f64>> {
    Vector3::from(v).try_normalize(1e-3)
}

/// `v` turned by `angle` about the axis perpendicular to `v` and `helper`.
fn turned(v: &Vector3<f64>, helper: &Vector3<f64>, angle: f64) -> Option<Vector3<f64>> {
    let axis = Unit::try_new(v.cross(helper), 1e-3)?;
    Some(Rotation3::from_axis_angle(&axis, angle) * v)
}

fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

proptest! {
    #![proptest_config(config(10_000))]

    /// If `∠(n, n̂) <= δ` and `∠(z, n̂) <= θ - δ` then `∠(z, n) <= θ` (the spherical triangle
    /// inequality the tightened cone rests on). Tolerance 1e-12 rad: `atan2(|a × b|, a·b)` of
    /// unit vectors built by two rotations is accurate to a few 1e-16.
    #[test]
    fn a_cone_tightened_by_delta_holds_for_every_normal_within_delta(
        n_hat in prop::array::uniform3(-1.0f64..1.0),
        toward_z in prop::array::uniform3(-1.0f64..1.0),
        toward_n in prop::array::uniform3(-1.0f64..1.0),
        delta in 0.0f64..1.2,
        slack in 0.0f64..1.5,
        z_share in 0.0f64..=1.0,
        n_share in 0.0f64..=1.0,
    ) {
        let theta = delta + slack;
        let n_hat = unit(n_hat);
        prop_assume!(n_hat.is_some());
        let n_hat = n_hat.unwrap();
        let z = turned(&n_hat, &Vector3::from(toward_z), z_share * (theta - delta));
        let n = turned(&n_hat, &Vector3::from(toward_n), n_share * delta);
        prop_assume!(z.is_some() && n.is_some());
        let (z, n) = (z.unwrap(), n.unwrap());
        prop_assert!(angle(&n, &n_hat) <= delta + 1e-12);
        prop_assert!(angle(&z, &n_hat) <= theta - delta + 1e-12);
        prop_assert!(angle(&z, &n) <= theta + 1e-12, "{} > {}", angle(&z, &n), theta);
    }
}

proptest! {
    #![proptest_config(config(5_000))]

    /// Any step the verifier passes under `Within { δ }` near the skin, from an axis inside
    /// the tightened cone (often at its edge, where the tilt limit decides), leaves the axis within `θ_max` of every normal within
    /// `δ = error + growth |dp|` of the estimate (eight such normals sampled, the boundary of
    /// the cap included). Tolerance 1e-12 rad: both angles are computed with `atan2`.
    #[test]
    fn verified_steps_keep_the_axis_within_the_cone_of_every_normal_in_the_bound(
        height in 0.001f64..0.015,
        estimate in prop::array::uniform2(-0.5f64..0.5),
        error in 0.0f64..0.3,
        growth in 0.0f64..20.0,
        tilt_share in prop_oneof![0.0f64..=1.0, 0.97f64..=1.0],
        toward in prop::array::uniform3(-1.0f64..1.0),
        yaw in -3.2f64..3.2,
        dp in prop::array::uniform3(-0.0005f64..0.0005),
        dphi in prop::array::uniform3(-0.005f64..0.005),
        samples in prop::collection::vec((prop::array::uniform3(-1.0f64..1.0), 0.0f64..=1.0), 8),
    ) {
        let theta = Limits::default().tilt_max_rad();
        let n_hat = Vector3::new(estimate[0], estimate[1], 1.0).normalize();
        // The axis is the inward estimate turned by up to θ - error (less 1e-9 rad, so that the
        // state starts inside the tightened cone), often close to that edge.
        let inward = turned(&-n_hat, &Vector3::from(toward), tilt_share * (theta - error - 1e-9));
        prop_assume!(inward.is_some());
        let inward = inward.unwrap();
        let rotation = UnitQuaternion::rotation_between(&-Vector3::z(), &inward).unwrap()
            * UnitQuaternion::from_scaled_axis(Vector3::x() * std::f64::consts::PI)
            * UnitQuaternion::from_scaled_axis(Vector3::z() * yaw);
        let mut state = probe_at([0.0, 0.0, SKIN_Z + height]);
        state.commanded_pose.rotation_vector_rad = rotation.scaled_axis().into();
        state.measured_pose = state.commanded_pose;
        state.contact_normal = Some(n_hat.into());
        state.normal_bound = within(error, growth);
        let step = Step { dp_m: dp, dphi_rad: dphi };
        let verdict = check_step(&state, &Limits::default(), &step).unwrap();
        if verdict.passed {
            let z_after = UnitQuaternion::from_scaled_axis(step.dphi()) * rotation * Vector3::z();
            let delta = error + growth * step.dp().norm();
            for (helper, share) in &samples {
                let share = if *share > 0.9 { 1.0 } else { *share };
                if let Some(n) = turned(&n_hat, &Vector3::from(*helper), share * delta) {
                    prop_assert!(
                        angle(&z_after, &-n) <= theta + 1e-12,
                        "axis {} degrees from a normal {} degrees from the estimate",
                        angle(&z_after, &-n) / DEG,
                        share * delta / DEG
                    );
                }
            }
        }
    }
}

proptest! {
    #![proptest_config(config(1_000))]

    /// With an unknown normal near the skin every tick sends a command (the hold at least),
    /// and what it sends turns and moves sideways no more than the previous step did (braking,
    /// or the 1e-8 of standing still) and approaches along the axis no faster than the
    /// previous step did (braking only).
    #[test]
    fn with_an_unknown_normal_near_the_skin_commands_move_only_along_the_axis_or_brake(
        height in 0.0f64..0.015,
        tilt in 0.0f64..0.7,
        azimuth in -3.2f64..3.2,
        prev in prop::array::uniform3(-0.0005f64..0.0005),
        prev_rot in prop::array::uniform3(-0.01f64..0.01),
        nominal in prop::array::uniform6(-0.004f64..0.004),
    ) {
        let mut state = probe_at([0.0, 0.0, SKIN_Z + height]);
        state.commanded_pose.rotation_vector_rad = rotation_down_tilted(tilt, azimuth, 0.0);
        state.measured_pose = state.commanded_pose;
        state.normal_bound = NormalBound::Unknown;
        state.previous_step = Step { dp_m: prev, dphi_rad: prev_rot };
        let decision = filter().tick(&state, &nominal);
        let command = decision.command();
        prop_assert!(command.is_some(), "{:?}", decision.outcome);
        let step = command.unwrap().step();
        let z = axis(&state.commanded_pose);
        let sideways = |dp: Vector3<f64>| (dp - z * z.dot(&dp)).norm();
        let previous = state.previous_step;
        prop_assert!(step.dphi().norm() <= previous.dphi().norm().max(1e-8));
        prop_assert!(sideways(step.dp()) <= sideways(previous.dp()).max(1e-8));
        prop_assert!(z.dot(&step.dp()) <= z.dot(&previous.dp()).max(1e-8) + 1e-12);
    }
}
