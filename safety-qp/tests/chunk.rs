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
