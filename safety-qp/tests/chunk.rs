//! The chunk filter: one banded QP over a whole chunk.

mod common;

use common::*;
use nalgebra::Vector3;
use safety_qp::*;

fn filter() -> SafetyFilter {
    SafetyFilter::new(Limits::default(), FilterSettings::default()).unwrap()
}

fn down() -> [f64; 3] {
    [std::f64::consts::PI, 0.0, 0.0]
}

fn line(start: [f64; 3], step: [f64; 3], n: usize) -> Vec<Pose> {
    (1..=n)
        .map(|k| Pose {
            position_m: [0, 1, 2].map(|i| start[i] + step[i] * k as f64),
            rotation_vector_rad: down(),
        })
        .collect()
}

#[test]
fn a_safe_chunk_passes_unchanged() {
    let start = [0.0, 0.0, 0.4];
    let chunk = line(start, [0.0005, 0.0, -0.0002], 50);
    let decision = filter().chunk(&probe_at(start), &chunk);
    assert_eq!(decision.solver.status, SolverStatus::NominalFeasible);
    assert_eq!(decision.filtered.as_deref(), Some(chunk.as_slice()));
    assert_eq!(decision.margins.len(), 50);
}

#[test]
fn a_chunk_pushing_into_the_patient_is_slowed_and_stopped_at_the_limits() {
    let start = [0.0, 0.0, SKIN_Z + 0.004];
    let chunk = line(start, [0.0, 0.0, -0.004], 50);
    let decision = filter().chunk(&probe_at(start), &chunk);
    assert!(decision.solver.status.usable(), "{:?}", decision.solver);
    let filtered = decision.filtered.expect("filtered chunk");
    let limits = Limits::default();
    let mut previous = Vector3::from(start);
    let mut previous_step = Vector3::zeros();
    for pose in &filtered {
        let p = Vector3::from(pose.position_m);
        let step = p - previous;
        // Near the skin: into-tissue speed, with a little room for the solver's accuracy.
        assert!(
            -step.z <= limits.speed.into_tissue_m_s * DT + 1e-9,
            "{step:?}"
        );
        assert!((step - previous_step).norm() <= limits.acceleration.linear_m_s2 * DT * DT + 1e-9);
        assert!(p.z >= SKIN_Z - limits.workspace.max_indentation_m - 1e-9);
        previous = p;
        previous_step = step;
    }
    // The force barrier (k_hi = 2 N/mm, 20 N) stops the descent near 10 mm of indentation.
    assert!(
        filtered[49].position_m[2] > SKIN_Z - 0.0101,
        "{:?}",
        filtered[49]
    );
    let active: usize = decision
        .margins
        .iter()
        .filter(|m| m.constraints.iter().any(|c| c.active))
        .count();
    assert!(active > 40, "{active}");
}

#[test]
fn jumps_and_spins_are_smoothed_by_acceleration_coupling() {
    let start = [0.0, 0.0, 0.45];
    let mut chunk = line(start, [0.0, 0.0, 0.0], 50);
    for pose in chunk.iter_mut().skip(10) {
        pose.position_m[0] += 0.05;
        pose.rotation_vector_rad = [0.0, std::f64::consts::PI, 0.0];
    }
    let decision = filter().chunk(&probe_at(start), &chunk);
    let filtered = decision.filtered.expect("filtered chunk");
    let limits = Limits::default();
    let mut previous = Vector3::from(start);
    for pose in &filtered {
        let p = Vector3::from(pose.position_m);
        assert!((p - previous).norm() <= limits.speed.free_m_s * DT + 1e-9);
        previous = p;
    }
    assert!(
        filtered[49].position_m[0] > 0.02,
        "the chunk still heads for the target: {:?}",
        filtered[49]
    );
}

#[test]
fn malformed_chunks_are_refused_with_a_reason() {
    let state = probe_at([0.0, 0.0, 0.45]);
    let mut f = filter();
    assert!(
        f.chunk(&state, &[])
            .nominal_rejected
            .unwrap()
            .contains("length")
    );
    let mut nan = line([0.0, 0.0, 0.45], [0.0; 3], 50);
    nan[3].position_m[1] = f64::NAN;
    assert!(
        f.chunk(&state, &nan)
            .nominal_rejected
            .unwrap()
            .contains("pose 3")
    );
    let far = line([0.0, 0.0, 0.45], [1.0, 0.0, 0.0], 3);
    assert!(
        f.chunk(&state, &far)
            .nominal_rejected
            .unwrap()
            .contains("away")
    );
    let long = line([0.0, 0.0, 0.45], [0.0; 3], MAX_CHUNK_LENGTH + 1);
    assert!(f.chunk(&state, &long).filtered.is_none());
}

/// The most negative margin any reported row of the decision has, with its family and step.
fn worst_margin(decision: &ChunkDecision) -> (f64, Option<(usize, ConstraintKind)>) {
    decision
        .margins
        .iter()
        .flat_map(|m| {
            m.constraints
                .iter()
                .map(move |c| (c.margin, Some((m.step, c.kind))))
        })
        .fold((f64::INFINITY, None), |worst, this| {
            if this.0 < worst.0 { this } else { worst }
        })
}

/// Every reported row's margin is measured against its tightened bound (each hard row is
/// tightened by 1e-6 of its unit), so a margin down to -1e-6 still keeps the limit itself.
const TIGHTENING: f64 = 1e-6;

#[test]
fn a_reduced_accuracy_chunk_that_breaks_a_reported_row_is_not_used() {
    // Found by the property below: the elbow 0.24 rad from straight, a chunk 1.7 mm a step
    // sideways 2 mm above the skin. The solver stops at its iteration cap with a solution of
    // reduced accuracy that breaks a joint row of a later step by 2e-5 rad.
    let start = [0.0, 0.0, SKIN_Z + 0.002];
    let mut state = probe_at(start);
    state.joints.positions_rad = [0.0, 0.0, 0.24314638076914002, 0.0, 0.0, 0.0];
    let decision = filter().chunk(&state, &line(start, [0.0, -0.00166416649979819, 0.0], 50));
    let (worst, at) = worst_margin(&decision);
    if decision.solver.status.usable() {
        assert!(worst >= -TIGHTENING, "{worst} at {at:?}");
    } else {
        assert_eq!(decision.solver.status, SolverStatus::Inaccurate);
        assert!(decision.filtered.is_none());
        assert!(worst < -TIGHTENING, "{worst} at {at:?}");
    }
}

#[test]
fn a_chunk_driving_a_joint_into_its_limit_stops_the_joint_there() {
    // Identity Jacobian: joint 0 turns 1 rad per metre along x. At 2.85 rad, 0.1 rad short of
    // its upper limit of 3 rad less the default margin of 0.05 rad, a chunk moving 3 mm per
    // step along x (0.15 rad in all) would take it 0.05 rad past.
    let start = [0.0, 0.0, 0.45];
    let mut state = probe_at(start);
    state.joints.positions_rad[0] = 2.85;
    let chunk = line(start, [0.003, 0.0, 0.0], 50);
    let decision = filter().chunk(&state, &chunk);
    assert!(decision.solver.status.usable(), "{:?}", decision.solver);
    let filtered = decision.filtered.as_ref().expect("filtered chunk");
    let limits = Limits::default();
    let upper = 3.0 - limits.joints.margin_rad;
    let furthest = filtered
        .iter()
        .map(|p| 2.85 + (p.position_m[0] - start[0]))
        .fold(f64::NEG_INFINITY, f64::max);
    assert!(furthest <= upper + 1e-9, "joint 0 reaches {furthest} rad");
    // The barrier approaches the limit geometrically: within 5 mrad by the end of the chunk.
    assert!(
        furthest > upper - 0.005,
        "the chunk still goes most of the way: {furthest}"
    );
    let (worst, at) = worst_margin(&decision);
    assert!(worst >= -TIGHTENING, "{worst} at {at:?}");
}

/// 48 cases from a fixed seed, so that a run repeats; `PROPTEST_RNG_SEED` explores further.
fn config() -> proptest::prelude::ProptestConfig {
    let from_env = proptest::prelude::ProptestConfig::with_cases(48);
    let seeded = std::env::var_os("PROPTEST_RNG_SEED").is_some();
    proptest::prelude::ProptestConfig {
        rng_seed: if seeded {
            from_env.rng_seed
        } else {
            proptest::test_runner::RngSeed::Fixed(2026)
        },
        ..from_env
    }
}

proptest::proptest! {
    #![proptest_config(config())]

    /// Rows left out of the solver because they provably cannot bind hold at the solution like
    /// the solved ones: no reported row of any step is violated, whatever the joints' distance
    /// from their limits and the chunk's direction.
    #[test]
    fn no_reported_row_of_a_filtered_chunk_is_violated(
        joints in proptest::array::uniform6(-2.99f64..2.99),
        step in proptest::array::uniform3(-0.004f64..0.004),
        height in 0.002f64..0.05,
    ) {
        let start = [0.0, 0.0, SKIN_Z + height];
        let mut state = probe_at(start);
        state.joints.positions_rad = joints;
        let decision = filter().chunk(&state, &line(start, step, 50));
        proptest::prop_assume!(decision.solver.status.usable());
        let (worst, at) = worst_margin(&decision);
        proptest::prop_assert!(worst >= -TIGHTENING, "{} at {:?}", worst, at);
    }
}
