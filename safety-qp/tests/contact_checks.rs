//! Checks that need no surface model: edge loading from the measured moment, and the
//! verifier's own decision where contact is possible. Also the rejected QP step's verdict in
//! the decision.

mod common;

use common::*;
use safety_qp::*;
use safety_wire::{FilterRequest, Nominal, replay};

fn filter() -> SafetyFilter {
    SafetyFilter::new(Limits::default(), FilterSettings::default()).unwrap()
}

fn verdict(state: &FilterState, step: [f64; 6]) -> Verification {
    verdict_within(&Limits::default(), state, step)
}

fn verdict_within(limits: &Limits, state: &FilterState, step: [f64; 6]) -> Verification {
    check_step(state, limits, &Step::from_array(step)).unwrap()
}

/// Asserts that the verifier refuses `step` as it stands on `limit`, and returns the filter's
/// decision on it with the step it sends (a filtered step must be sent).
fn refused_then_filtered(
    state: &FilterState,
    step: [f64; 6],
    limit: LimitKind,
) -> (Decision, Step) {
    refused_then_filtered_within(&Limits::default(), state, step, limit)
}

/// [`refused_then_filtered`] under other limits.
fn refused_then_filtered_within(
    limits: &Limits,
    state: &FilterState,
    step: [f64; 6],
    limit: LimitKind,
) -> (Decision, Step) {
    let refused = verdict_within(limits, state, step);
    assert!(!margin(&refused, limit).passed, "{refused:?}");
    let mut filter = SafetyFilter::new(limits.clone(), FilterSettings::default()).unwrap();
    let decision = filter.tick(state, &step);
    let sent = decision.command().expect("a verified step").step();
    (decision, sent)
}

fn margin(verification: &Verification, limit: LimitKind) -> &LimitMargin {
    verification
        .margin(limit)
        .unwrap_or_else(|| panic!("{limit:?} not checked: {verification:?}"))
}

/// Pressed 5 mm in with 10 N, pointing straight down, the centre of pressure `offset_m` along
/// base x from the face centre: the torque about the TCP is `r × F` with `F = (0, 0, 10)`.
/// The shear the verifier allows itself to predict after `step` at stiffness `k`, worked out
/// by hand for a state pressed along the normal (`-z`) with `shear_n` of measured shear and
/// `|F| = force_n`: the shear share `share` per newton pressed in (none back pulling out), the
/// turn pressing a face point in by `a θ` and turning the force, and the face's friction at
/// `μ`, which may reverse (`2 μ |F|`) and grows by `μ / cos 45°` per newton pressed in or falls
/// by `μ` per newton released.
fn predicted_shear_n(shear_n: f64, share: f64, force_n: f64, k: f64, step: &Step) -> f64 {
    let limits = Limits::default();
    let mu = limits.force.friction_max;
    let per_pressed_n = mu / 45f64.to_radians().cos();
    let face = limits.force.face_radius_m;
    let turn_rad = nalgebra::Vector3::from(step.dphi_rad).norm();
    let normal_change_n = -k * step.dp_m[2];
    let friction_n = if normal_change_n >= 0.0 {
        per_pressed_n * normal_change_n
    } else {
        mu * normal_change_n
    };
    shear_n
        + share * normal_change_n.max(0.0)
        + (k * face * (1.0 + per_pressed_n) + force_n) * turn_rad
        + 2.0 * mu * force_n
        + friction_n
}

fn loaded_at(offset_m: f64) -> FilterState {
    let mut state = pressed(0.005, 10.0);
    state.measured_wrench.torque_n_m = [0.0, -10.0 * offset_m, 0.0];
    state
}

/// 0.2 mm further in (down).
const PUSH: [f64; 6] = [0.0, 0.0, -0.0002, 0.0, 0.0, 0.0];
/// 0.5 mm out (up).
const RETRACT: [f64; 6] = [0.0, 0.0, 0.0005, 0.0, 0.0, 0.0];
/// Turning about base y: the face point at +x moves down (`ω × r = (0, 0, -ω r)`), into the
/// patient.
const EDGE_IN: [f64; 6] = [0.0, 0.0, 0.0, 0.0, 0.005, 0.0];
const EDGE_OUT: [f64; 6] = [0.0, 0.0, 0.0, 0.0, -0.005, 0.0];

#[test]
fn an_edge_load_refuses_pushing_in_and_turning_the_loaded_edge_in() {
    // 12 mm from the centre: outside the 9 mm the face allows.
    let state = loaded_at(0.012);
    let pushed = verdict(&state, PUSH);
    assert!(!margin(&pushed, LimitKind::EdgeLoad).passed, "{pushed:?}");
    let edge = margin(&pushed, LimitKind::EdgeLoad);
    assert!((edge.before.unwrap() - (0.009 - 0.012)).abs() < 1e-12);
    assert!(!verdict(&state, EDGE_IN).passed);
    assert!(verdict(&state, RETRACT).passed);
    assert!(verdict(&state, EDGE_OUT).passed);
    assert!(verdict(&state, [0.0; 6]).passed);
}

#[test]
fn a_centre_of_pressure_inside_the_face_changes_nothing() {
    let state = loaded_at(0.005);
    for step in [PUSH, EDGE_IN, RETRACT] {
        let verification = verdict(&state, step);
        assert!(verification.passed, "{:?}", verification.failures());
        assert!((margin(&verification, LimitKind::EdgeLoad).margin - 0.004).abs() < 1e-12);
    }
    let decision = filter().tick(&state, &PUSH);
    assert_eq!(decision.solver.status, SolverStatus::NominalFeasible);
    assert_eq!(decision.command().unwrap().step().to_array(), PUSH);
}

#[test]
fn the_qp_stops_pushing_and_the_fallback_retracts_from_an_edge_load() {
    let state = loaded_at(0.012);
    let decision = filter().tick(&state, &PUSH);
    assert!(decision.fallback.is_none(), "{:?}", decision.fallback);
    let edge = decision
        .constraints
        .iter()
        .find(|c| c.kind == ConstraintKind::EdgeLoad)
        .expect("edge rows");
    assert!(edge.active, "{edge:?}");
    // No push beyond the verifier's 1e-8 m of standing still.
    assert!(decision.command().unwrap().step().dp_m[2] >= -1e-8);
    let fallen_back = filter().tick(&state, &[f64::NAN; 6]);
    assert_eq!(
        fallen_back.fallback.as_ref().and_then(|f| f.used),
        Some(FallbackKind::Retract)
    );
    assert!(fallen_back.command().unwrap().step().dp_m[2] > 0.0);
}

#[test]
fn a_large_tangential_force_far_above_the_skin_still_gets_the_contact_checks() {
    // 100 mm above the skin, 15 N sideways, 0.5 N along the given normal: the normal
    // component alone is below the 1 N contact threshold.
    let mut state = probe_at([0.0, 0.0, SKIN_Z + 0.1]);
    state.contact_normal = Some([0.0, 0.0, 1.0]);
    state.measured_wrench.force_n = [15.0, 0.0, 0.5];
    let inward = verdict(&state, [0.0, 0.0, -0.0004, 0.0, 0.0, 0.0]);
    assert!(
        inward.failures().contains(&LimitKind::IntoTissue),
        "{inward:?}"
    );
    assert!(margin(&inward, LimitKind::ContactForce).passed);
    assert!(verdict(&state, [0.0, 0.0, 0.0004, 0.0, 0.0, 0.0]).passed);
    // Without the force the same step is free-space motion.
    state.measured_wrench.force_n = [0.0; 3];
    assert!(verdict(&state, [0.0, 0.0, -0.0004, 0.0, 0.0, 0.0]).passed);
}

#[test]
fn a_rejected_filtered_step_keeps_its_verdict_next_to_the_fallbacks() {
    // No surface known, so the verifier always checks the lateral force; the measured pose
    // lags 5 mm behind, above the commanded one. The QP (not in contact) has no lateral row
    // and no row binds its step; the verifier predicts the step to press in by 5 mm, 10 N at
    // 2 N/mm, and the friction that may come with it, 10 N x μ / cos 45° = 4.24 N, against a
    // lateral maximum of 4 N (tighter than the default, so allowed without an override).
    let mut limits = Limits::default();
    limits.force.lateral_max_n = 4.0;
    let mut state = probe_at([0.0, 0.0, 0.45]);
    state.surface = None;
    state.measured_pose.position_m[2] += 0.005;
    let nominal = vec![0.0008, 0.0, 0.0, 0.0, 0.0, 0.0];
    let mut filter = SafetyFilter::new(limits.clone(), FilterSettings::default()).unwrap();
    let decision = filter.tick(&state, &nominal);
    assert!(
        decision.constraints.iter().all(|c| !c.active),
        "{:?}",
        decision.constraints
    );
    let rejected = decision
        .rejected_verification
        .as_ref()
        .expect("the rejected verdict");
    assert_eq!(rejected.failures(), vec![LimitKind::LateralForce]);
    // A hold would press in by the lag too; the retract, along the probe axis out of the
    // patient, is what passes.
    assert_eq!(
        decision.fallback.as_ref().and_then(|f| f.used),
        Some(FallbackKind::Retract)
    );
    assert!(decision.verification.passed);
    // It is logged and replays bit for bit.
    let request = FilterRequest {
        state,
        limits,
        settings: FilterSettings::default(),
        nominal: Nominal::Step(nominal),
    };
    let logged = serde_json::to_value(request.evaluate().unwrap()).unwrap();
    assert!(logged["tick"]["rejected_verification"]["margins"].is_array());
    assert_eq!(replay(&request, &logged).unwrap(), None);
    // A verified QP step leaves it empty.
    let mut clean = request.clone();
    clean.state.measured_pose = clean.state.commanded_pose;
    let response = serde_json::to_value(clean.evaluate().unwrap()).unwrap();
    assert!(response["tick"]["rejected_verification"].is_null());
}

#[test]
fn a_step_into_the_near_zone_across_a_slope_jump_gets_the_near_skin_limits() {
    // A height map whose bilinear slope jumps from 0.8 to 2 at x = 0.01 (a steep flank sampled
    // at 10 mm): its first-order distance drops from 25 mm to 14 mm across that line, so a
    // step of 0.4 mm that starts beyond the near distance (20 mm, plus one free-space step of
    // 3.3 mm) ends within it, where the verifier applies the into-tissue limit.
    let spec = SurfaceSpec::HeightMap {
        origin_m: [0.0, -0.01],
        spacing_m: 0.01,
        nx: 3,
        ny: 2,
        heights_m: vec![0.0, 0.008, 0.028, 0.0, 0.008, 0.028],
    };
    let surface = BodySurface::from_spec(&spec).unwrap();
    let x = 0.0099;
    let z = 0.8 * x + 0.025 * nalgebra::Vector3::new(-0.8, 0.0, 1.0).norm();
    let mut state = probe_at([x, 0.0, z]);
    state.surface = Some(spec);
    let start = surface.query(&nalgebra::Vector3::new(x, 0.0, z)).distance_m;
    let end = surface
        .query(&nalgebra::Vector3::new(x + 0.0004, 0.0, z - 0.0004))
        .distance_m;
    assert!(start > 0.0234 && end < 0.02, "{start} -> {end}");
    // 0.4 mm along x and 0.4 mm down: (0.8 * 0.4 + 0.4) / 1.28 = 0.56 mm into the skin along
    // the start's normal, beyond the into-tissue limit of 5 mm/s, 0.33 mm per tick.
    let nominal = [0.0004, 0.0, -0.0004, 0.0, 0.0, 0.0];
    let decision = filter().tick(&state, &nominal);
    assert!(
        decision.fallback.is_none(),
        "fell back: {:?}",
        decision.fallback
    );
    assert!(decision.command().is_some());
    assert!(
        report(&decision, ConstraintKind::IntoTissue).active,
        "{:?}",
        decision.constraints
    );
}

#[test]
fn a_turn_in_contact_counts_toward_the_contact_force_whichever_way_it_turns() {
    // Centre of pressure inside the face (no edge load), 0.05 N below a 12 N hard maximum
    // (tighter than the default, whose 20 N the shear's reversing friction, 2 μ |F|, would
    // reach first).
    let mut limits = Limits::default();
    limits.force.hard_max_n = 12.0;
    let mut state = loaded_at(0.005);
    state.measured_wrench.force_n = [0.0, 0.0, 11.95];
    state.measured_wrench.torque_n_m = [0.0, -11.95 * 0.005, 0.0];
    // A 5 mrad turn may press a face point up to 32 mm out by 0.16 mm into the tissue: at
    // the upper stiffness that is more than the 0.05 N left, whichever way the face turns
    // (a turn away from the centre of pressure can bring the lifted side down).
    let k_hi = state.stiffness.upper_n_m;
    let face = limits.force.face_radius_m;
    assert!(
        k_hi * face * 0.005 > 0.05,
        "stiffness {k_hi} N/m too low for this test"
    );
    for turn in [EDGE_IN, EDGE_OUT] {
        // The filter lifts the probe by what its turn may press in, and its step passes.
        let (decision, step) =
            refused_then_filtered_within(&limits, &state, turn, LimitKind::ContactForce);
        let turn_rad = nalgebra::Vector3::from(step.dphi_rad).norm();
        let pressed_in_m = face * turn_rad - step.dp_m[2];
        assert!(pressed_in_m * k_hi <= 0.05 + 1e-6, "{step:?}");
        assert!(step.dp_m[2] > 0.0, "{step:?}");
        let row = decision
            .constraints
            .iter()
            .find(|c| c.kind == ConstraintKind::ContactForce)
            .expect("contact-force rows");
        assert!(row.active, "{row:?}");
    }
    // Lifting clear of the limit leaves room to turn.
    let lifted = verdict_within(&limits, &state, [0.0, 0.0, 0.0002, 0.0, 0.001, 0.0]);
    assert!(lifted.passed, "{:?}", lifted.failures());
}

#[test]
fn a_turn_in_contact_counts_toward_the_shear_whichever_way_it_turns() {
    // Centre of pressure at the face centre, 10 N pressed in, 3.578 N of shear along x, and
    // the face's friction (μ = 0.3 of the pressure, all of |F| = 10.621 N here) may reverse:
    // 3.578 + 2 μ |F| = 9.950 N, 0.05 N below the lateral maximum.
    let mut state = loaded_at(0.0);
    let shear_n = 3.578;
    state.measured_wrench.force_n[0] = shear_n;
    let limits = Limits::default();
    let mu = limits.force.friction_max;
    let force_n = shear_n.hypot(10.0);
    let swing_n = 2.0 * mu * force_n;
    assert!((10.0 - shear_n - swing_n - 0.05).abs() < 1e-3);
    // A 5 mrad turn presses a face point up to 32 mm out in by 0.16 mm: at the upper
    // stiffness that is more than the 0.05 N left, whichever way it turns.
    let (k_lo, k_hi) = (state.stiffness.lower_n_m, state.stiffness.upper_n_m);
    let face = limits.force.face_radius_m;
    assert!(
        k_hi * face * 0.005 > 0.05,
        "stiffness {k_hi} N/m too low for this test"
    );
    for turn in [EDGE_IN, EDGE_OUT, [0.0, 0.0, 0.0, 0.0, 0.0, 0.005]] {
        // The filter's step passes, and it turns at most what the shear left allows after its
        // own motion (lifting sheds friction; a sideways step neither adds nor relieves).
        let (decision, step) = refused_then_filtered(&state, turn, LimitKind::LateralForce);
        for k in [k_lo, k_hi] {
            let sheared_n = predicted_shear_n(shear_n, shear_n / 10.0, force_n, k, &step);
            assert!(sheared_n <= 10.0 + 1e-6, "{sheared_n} N after {step:?}");
        }
        let row = decision
            .constraints
            .iter()
            .find(|c| c.kind == ConstraintKind::LateralForce)
            .expect("lateral-force rows");
        assert!(row.active, "{row:?}");
    }
}

#[test]
fn pulling_out_of_the_skin_never_relieves_the_shear_in_the_prediction() {
    // 10 N pressed in with 3.536 N of shear along +x; with the friction that may reverse,
    // 2 μ |F| = 6.364 N, 0.1 N is left of the lateral maximum. A step 0.5 mm out that turns
    // the probe by 5 mrad about its axis: at the upper stiffness bound (2 N/mm) the turn may
    // add (K a (1 + μ / cos 45°) + |F|) 5 mrad = 0.51 N, and the lighter normal force sheds
    // friction, μ K 0.5 mm = 0.3 N: 0.21 N, more than the 0.1 N left. The shear share of the
    // force (0.3536 N per N) stays while the face sticks: crediting it for the normal force's
    // fall (0.3536 K 0.5 mm = 0.35 N) would wrongly pass this step.
    let mut state = pressed(0.005, 10.0);
    let shear_n = 3.536;
    state.measured_wrench.force_n[0] = shear_n;
    let limits = Limits::default();
    let mu = limits.force.friction_max;
    let force_n = shear_n.hypot(10.0);
    let swing_n = 2.0 * mu * force_n;
    assert!((10.0 - shear_n - swing_n - 0.1).abs() < 1e-3);
    let (k_lo, k_hi) = (state.stiffness.lower_n_m, state.stiffness.upper_n_m);
    let per_pressed_n = mu / 45f64.to_radians().cos();
    let face = limits.force.face_radius_m;
    let (out_m, turn_rad) = (0.0005, 0.005);
    let added_n = |k: f64| (k * face * (1.0 + per_pressed_n) + force_n) * turn_rad - mu * k * out_m;
    assert!(
        added_n(k_hi) > 0.1 && added_n(k_hi) - 0.3536 * k_hi * out_m < 0.1,
        "stiffness {k_hi} N/m does not test the credit"
    );
    let out_and_turn = [0.0, 0.0, out_m, 0.0, 0.0, turn_rad];
    // The filter's own step keeps the shear within the limit at both stiffness bounds, and
    // pulling straight out still passes.
    let (_, step) = refused_then_filtered(&state, out_and_turn, LimitKind::LateralForce);
    for k in [k_lo, k_hi] {
        let sheared_n = predicted_shear_n(shear_n, shear_n / 10.0, force_n, k, &step);
        assert!(sheared_n <= 10.0 + 1e-6, "{sheared_n} N after {step:?}");
    }
    let lifted = verdict(&state, RETRACT);
    assert!(
        margin(&lifted, LimitKind::LateralForce).passed,
        "{lifted:?}"
    );
}
