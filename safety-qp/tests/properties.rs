//! Properties 1-5 of DESIGN.md section 4, 10,000 cases each, checked against an oracle written
//! here from the documented limits (a third implementation, independent of the QP and of the
//! verifier).

mod common;

use common::*;
use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use safety_qp::*;
use safety_wire::replay_view;

const CASES: u32 = 10_000;
/// The seed of a run without `PROPTEST_RNG_SEED`.
const SEED: u64 = 2026;

prop_compose! {
    /// A state inside the safe set: free space above the skin or pressed into it within the
    /// force limits, tilted within the cone, joints inside their limits.
    fn safe_state()(
        xy in prop::array::uniform2(-0.4f64..0.4),
        height in -0.025f64..0.35,
        tilt in 0.0f64..40f64.to_radians(),
        azimuth in -3.2f64..3.2,
        yaw in -3.2f64..3.2,
        lag in prop::array::uniform3(-0.0005f64..0.0005),
        k_lo in 200.0f64..1000.0,
        k_span in 0.0f64..1000.0,
        k_true in 0.0f64..1.0,
        shear in prop::array::uniform2(-6.0f64..6.0),
        prev in prop::array::uniform3(-0.0005f64..0.0005),
        prev_rot in prop::array::uniform3(-0.01f64..0.01),
        q in prop::array::uniform6(-2.5f64..2.5),
        jac_noise in prop::array::uniform6(-0.3f64..0.3),
        scanning in any::<bool>(),
        surface_kind in 0u8..4,
    ) -> FilterState {
        let mut state = probe_at([xy[0], xy[1], SKIN_Z + height]);
        state.commanded_pose.rotation_vector_rad = rotation_down_tilted(tilt, azimuth, yaw);
        state.measured_pose = state.commanded_pose;
        for (coordinate, offset) in state.measured_pose.position_m.iter_mut().zip(lag) { *coordinate += offset; }
        let k_hi = (k_lo + k_span).min(2000.0);
        state.stiffness = StiffnessBounds { lower_n_m: k_lo, upper_n_m: k_hi };
        let depth = (SKIN_Z - state.measured_pose.position_m[2]).max(0.0);
        let f_n = (k_lo + k_true * (k_hi - k_lo)) * depth;
        if f_n > 0.0 {
            // Inside the safe set, where even a hold keeps the shear within its limit: the
            // friction that may reverse (2 μ |F|) included, and what the lag may press in
            // (up to K |lag|, bringing up to tan θ_max = 1 of shear share and μ / cos θ_max of
            // friction per newton). With |F| <= f_n + |s|, |s| + 2 μ |F| + c K |lag| <= 9.5 N
            // holds once |s| <= (9.5 - c K |lag| - 2 μ f_n) / (1 + 2 μ).
            let f_n = f_n.min(12.0);
            let limits = Limits::default();
            let two_mu = 2.0 * limits.force.friction_max;
            let per_pressed = 1.0 + limits.force.friction_max / limits.tilt_max_rad().cos();
            let lag_n = per_pressed * k_hi * nalgebra::Vector3::from(lag).norm();
            let most = ((9.5 - lag_n - two_mu * f_n) / (1.0 + two_mu)).max(0.0);
            let s = nalgebra::Vector2::from(shear);
            let s = if s.norm() > most { s * (most / s.norm()) } else { s };
            state.measured_wrench.force_n = [s[0], s[1], f_n];
        }
        state.previous_step = Step { dp_m: prev, dphi_rad: prev_rot };
        state.joints.positions_rad = q;
        // Elbow and wrist 2 away from their singular angles (multiples of pi) by more than the
        // margin: 0.3 to 2.5 rad either way.
        for joint in SINGULAR_JOINTS {
            let magnitude = 0.3 + (q[joint].abs() / 2.5) * 2.2;
            state.joints.positions_rad[joint] = magnitude.copysign(q[joint]);
        }
        for (i, row) in state.joints.jacobian.iter_mut().enumerate() {
            row[(i + 1) % 6] = jac_noise[i];
        }
        state.scanning = scanning;
        match surface_kind {
            0 => state.surface = None,
            1 => state.contact_normal = Some([0.0, 0.0, 2.0]),
            _ => {}
        }
        state
    }
}

/// Nominal inputs, adversarial ones included.
fn nominal() -> impl Strategy<Value = Vec<f64>> {
    prop_oneof![
        4 => prop::collection::vec(-0.004f64..0.004, 6),
        2 => prop::array::uniform6(-0.05f64..0.05).prop_map(|a| a.to_vec()),
        1 => prop::collection::vec(prop::num::f64::ANY, 6),
        1 => prop::collection::vec(-1e300f64..1e300, 6),
        1 => prop::collection::vec(-0.01f64..0.01, 0..12),
        1 => (-0.05f64..0.0).prop_map(|z| vec![0.0, 0.0, z, 0.0, 0.0, 0.0]),
        1 => (-3.0f64..3.0).prop_map(|w| vec![0.0, 0.0, 0.0, w * 0.1, 0.0, w]),
    ]
}

fn filter(settings: FilterSettings) -> SafetyFilter {
    SafetyFilter::new(Limits::default(), settings).unwrap()
}

/// [`CASES`] cases from a fixed seed, so that a run is repeatable; `PROPTEST_CASES` and
/// `PROPTEST_RNG_SEED` override both to explore further (a failure prints its seed's case).
fn config() -> ProptestConfig {
    let from_env = ProptestConfig::default();
    let set = |name: &str| std::env::var_os(name).is_some();
    ProptestConfig {
        cases: if set("PROPTEST_CASES") {
            from_env.cases
        } else {
            CASES
        },
        rng_seed: if set("PROPTEST_RNG_SEED") {
            from_env.rng_seed
        } else {
            RngSeed::Fixed(SEED)
        },
        failure_persistence: None,
        ..from_env
    }
}

proptest! {
    #![proptest_config(config())]

    /// 1. Soundness: whatever the nominal, what is sent satisfies every limit.
    #[test]
    fn soundness(state in safe_state(), nominal in nominal()) {
        let decision = filter(FilterSettings::default()).tick(&state, &nominal);
        if let Some(command) = decision.command() {
            let margins = oracle(&state, &Limits::default(), &command.step());
            prop_assert!(margins.violated().is_empty(), "violated {:?} in {:?}", margins.violated(), margins);
        }
        // A state inside the safe set always gets a command (hold at least).
        prop_assert!(decision.command().is_some(), "{:?}", decision.outcome);
    }

    /// 1b. Soundness about the true normal: the filter is told a skin normal up to δ off the
    /// truth, with the bound δ (`NormalBound::Within`), and what it sends satisfies every
    /// limit about the true normal, measured by the oracle on the true flat skin. This is the
    /// tightening of DESIGN.md section 4 end to end: the tilt cone `θ_max - δ` and the shear
    /// the error may hide, `|F| sin δ`.
    #[test]
    fn soundness_about_the_true_normal(
        state in safe_state(),
        nominal in nominal(),
        bound_fraction in 0.0f64..=1.0,
        error_fraction in 0.0f64..=1.0,
        error_azimuth in -3.2f64..3.2,
    ) {
        // Inside the cone the filter is told, `θ_max - δ` about the estimate, whatever the
        // estimate's error (at most δ): a state outside it may only recover about the estimate,
        // which bounds the true tilt by its tilt before plus δ, not by θ_max.
        // The state is drawn within 40 degrees of the truth, so δ <= (45° - tilt) / 2 keeps it
        // at least 2δ inside the cone about the truth and so inside the told one.
        let axis_down = probe_axis(&state.commanded_pose.to_isometry());
        let true_tilt = axis_down.angle(&-nalgebra::Vector3::z());
        let bound_rad = bound_fraction * 0.1f64.min(0.5 * (Limits::default().tilt_max_rad() - true_tilt));
        let mut told = state.clone();
        let error_rad = bound_rad * error_fraction;
        let axis = nalgebra::Vector3::new(error_azimuth.cos(), error_azimuth.sin(), 0.0);
        let estimate = nalgebra::UnitQuaternion::from_scaled_axis(axis * error_rad) * nalgebra::Vector3::z();
        told.contact_normal = Some(estimate.into());
        told.normal_bound = NormalBound::Within { error_rad: bound_rad, growth_rad_per_m: 0.0 };
        let decision = filter(FilterSettings::default()).tick(&told, &nominal);
        let mut truth = state;
        truth.contact_normal = None;
        truth.surface = Some(flat_skin());
        if let Some(command) = decision.command() {
            let margins = oracle(&truth, &Limits::default(), &command.step());
            for (limit, before, after) in &margins.0 {
                // A state the estimate's error puts outside a limit about the truth may only
                // recover; one inside must stay inside.
                let floor = if *before < 0.0 { *before - EPS } else { -EPS };
                prop_assert!(*after >= floor, "{limit}: {before} -> {after} (estimate {error_rad} rad off, bound {bound_rad})");
            }
        }
    }

    /// 2. Minimal intervention: an already safe step passes unchanged.
    #[test]
    fn minimal_intervention(state in safe_state(), fraction in prop::array::uniform6(-1.0f64..1.0)) {
        let mut state = state;
        // Well inside: modest force, no shear, at rest, small step.
        if state.measured_wrench.force_n[2] > 12.0 { state.measured_wrench.force_n[2] = 12.0; }
        state.measured_wrench.force_n[0] = 0.0;
        state.measured_wrench.force_n[1] = 0.0;
        state.measured_pose = state.commanded_pose;
        state.previous_step = Step::default();
        state.scanning = false;
        let step: Vec<f64> = fraction.iter().enumerate().map(|(i, f)| if i < 3 { f * 0.00018 } else { f * 0.0049 }).collect();
        let decision = filter(FilterSettings::default()).tick(&state, &step);
        let sent = decision.command().expect("safe step must be sent").step().to_array();
        prop_assert_eq!(decision.solver.status, SolverStatus::NominalFeasible);
        for (sent, wanted) in sent.iter().zip(&step) { prop_assert!((sent - wanted).abs() <= 1e-9); }
    }

    /// 3. Recovery: from outside the safe set the command never worsens the violation, and
    /// reduces it when the QP's answer is sent.
    #[test]
    fn recovery(state in safe_state(), kind in 0u8..4, amount in 0.0005f64..0.005, nominal in nominal()) {
        let mut state = state;
        state.surface = Some(flat_skin());
        state.contact_normal = None;
        match kind {
            0 => { // the patient breathed into the probe: force above the maximum
                state.commanded_pose.position_m[2] = SKIN_Z - 0.012;
                state.measured_pose.position_m = state.commanded_pose.position_m;
                state.measured_wrench.force_n = [0.0, 0.0, 20.0 + 1000.0 * amount];
            }
            1 => { // deeper than the maximum indentation
                state.commanded_pose.position_m[2] = SKIN_Z - 0.040 - amount;
                state.measured_pose.position_m = state.commanded_pose.position_m;
                state.measured_wrench.force_n = [0.0, 0.0, 15.0];
                state.stiffness = StiffnessBounds { lower_n_m: 200.0, upper_n_m: 400.0 };
            }
            2 => { // tilted past the cone
                let tilt = 45f64.to_radians() + 10.0 * amount;
                state.commanded_pose.rotation_vector_rad = rotation_down_tilted(tilt, 0.3, 0.0);
                state.measured_pose.rotation_vector_rad = state.commanded_pose.rotation_vector_rad;
            }
            _ => { // pushed out of the workspace box
                state.commanded_pose.position_m[0] = 0.85 + amount;
                state.measured_pose.position_m[0] = state.commanded_pose.position_m[0];
            }
        }
        state.previous_step = Step::default();
        let name = ["force", "depth", "tilt", "workspace"][kind as usize];
        // Wall-clock limits far away: a loaded machine's time-out is not what this is about.
        let settings = FilterSettings { tick_time_limit_s: 10.0, ..FilterSettings::default() };
        let decision = filter(settings).tick(&state, &nominal);
        // From rest with one limit violated the QP stays feasible: the way back exists. (A
        // nominal refused outright, or a solution the verifier finds a hair past a rate limit,
        // still sends the fallback; what is sent is checked below either way.)
        let infeasible = decision
            .fallback
            .as_ref()
            .is_some_and(|f| f.reason.starts_with("solver status"));
        prop_assert!(!infeasible, "{name}: fell back: {:?}", decision.fallback);
        if let Some(command) = decision.command() {
            let margins = oracle(&state, &Limits::default(), &command.step());
            for (limit, before, after) in &margins.0 {
                if *before < 0.0 {
                    prop_assert!(*after >= *before - EPS, "{limit} worsened: {before} -> {after}");
                    if decision.fallback.is_none() && *limit == name {
                        prop_assert!(*after > *before, "{limit} not reduced by the QP: {before} -> {after}");
                    }
                } else {
                    prop_assert!(*after >= -EPS, "{limit} violated while recovering {name}: {after}");
                }
            }
        }
    }

    /// 4. Determinism: the same request gives identical bits, from a fresh filter or a filter
    /// that has solved other problems before.
    #[test]
    fn determinism(state in safe_state(), other in safe_state(), nominal in nominal(), other_nominal in nominal()) {
        // Wall-clock limits far away: determinism is about the inputs, not about the machine's load.
        let settings = FilterSettings { tick_time_limit_s: 10.0, ..FilterSettings::default() };
        let mut used = filter(settings.clone());
        let _ = used.tick(&other, &other_nominal);
        let a = serde_json::to_value(used.tick(&state, &nominal)).unwrap();
        let b = serde_json::to_value(filter(settings).tick(&state, &nominal)).unwrap();
        prop_assert_eq!(replay_view(&a), replay_view(&b));
    }

    /// 5. Liveness: a failing solver (no time, one iteration) still yields, in the same call,
    /// a verified fallback or a safe stop, and what is sent is safe.
    #[test]
    fn liveness(state in safe_state(), nominal in nominal(), starve_time in any::<bool>()) {
        let settings = if starve_time {
            FilterSettings { tick_time_limit_s: 1e-12, ..FilterSettings::default() }
        } else {
            FilterSettings { max_iterations: 1, ..FilterSettings::default() }
        };
        let decision = filter(settings).tick(&state, &nominal);
        if !decision.solver.status.usable() {
            prop_assert!(decision.fallback.is_some());
        }
        match decision.command() {
            Some(command) => {
                let margins = oracle(&state, &Limits::default(), &command.step());
                prop_assert!(margins.violated().is_empty(), "{:?}", margins.violated());
            }
            None => prop_assert!(matches!(decision.outcome, Outcome::SafeStop { .. }), "no command and no safe stop"),
        }
    }
}

#[test]
fn contradictory_limits_give_a_verified_fallback() {
    let mut limits = Limits::default();
    limits.workspace.keep_in = vec![
        HalfSpace {
            normal: [1.0, 0.0, 0.0],
            offset_m: -0.1,
        },
        HalfSpace {
            normal: [-1.0, 0.0, 0.0],
            offset_m: -0.1,
        },
    ];
    let mut filter = SafetyFilter::new(limits.clone(), FilterSettings::default()).unwrap();
    let state = probe_at([0.0, 0.0, 0.45]);
    let decision = filter.tick(&state, &[0.002, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert!(!decision.solver.status.usable(), "{:?}", decision.solver);
    assert_eq!(
        decision.fallback.as_ref().and_then(|f| f.used),
        Some(FallbackKind::Hold)
    );
    let step = decision.command().unwrap().step();
    assert_eq!(step.to_array(), [0.0; 6]);
}

#[test]
fn stale_or_unreadable_states_never_move() {
    let mut stale = probe_at([0.0, 0.0, 0.45]);
    stale.measurement_age_s = 0.5;
    let decision =
        filter(FilterSettings::default()).tick(&stale, &[0.001, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert!(
        matches!(decision.outcome, Outcome::SafeStop { .. }),
        "{:?}",
        decision.outcome
    );
    let mut broken = probe_at([0.0, 0.0, 0.45]);
    broken.joints.jacobian = [[0.0; 6]; 6];
    let decision = filter(FilterSettings::default()).tick(&broken, &[0.0; 6]);
    assert!(matches!(decision.outcome, Outcome::SafeStop { .. }));
    let mut nan = probe_at([0.0, 0.0, 0.45]);
    nan.measured_wrench.force_n[1] = f64::NAN;
    assert!(
        filter(FilterSettings::default())
            .tick(&nan, &[0.0; 6])
            .command()
            .is_none()
    );
}
