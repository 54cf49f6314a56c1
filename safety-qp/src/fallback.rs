//! The two fallbacks. Both are shaped by the acceleration limit so that they can pass the
//! verifier from a moving state: each moves the previous step toward its target step by at
//! most `a_max dt²` (translation) and `alpha_max dt²` (rotation).

use crate::decision::FallbackKind;
use crate::geometry::Step;
use crate::limits::Limits;
use crate::situation::Situation;
use crate::state::FilterState;
use nalgebra::Vector3;

/// Keeps candidates strictly inside their limits despite rounding.
const SHRINK: f64 = 1.0 - 1.0e-9;

/// The step a fallback commands this tick.
pub(crate) fn candidate(
    kind: FallbackKind,
    state: &FilterState,
    limits: &Limits,
    situation: &Situation,
) -> Step {
    let dt = situation.dt;
    let target_dp = match kind {
        FallbackKind::Hold => Vector3::zeros(),
        // Out of the patient along the probe axis at the near-skin speed.
        FallbackKind::Retract => {
            -situation.probe_axis() * (situation.v_max_m_s.min(limits.speed.near_m_s) * dt * SHRINK)
        }
    };
    let previous = &state.previous_step;
    let dp = toward(
        previous.dp(),
        target_dp,
        limits.acceleration.linear_m_s2 * dt * dt * SHRINK,
    );
    let dphi = toward(
        previous.dphi(),
        Vector3::zeros(),
        limits.acceleration.angular_rad_s2 * dt * dt * SHRINK,
    );
    Step {
        dp_m: dp.into(),
        dphi_rad: dphi.into(),
    }
}

/// `from` moved toward `to` by at most `max_change`.
fn toward(from: Vector3<f64>, to: Vector3<f64>, max_change: f64) -> Vector3<f64> {
    let change = to - from;
    let length = change.norm();
    if length <= max_change {
        to
    } else {
        from + change * (max_change / length)
    }
}

/// Fallbacks in the order to try them: retract first when the state already presses too hard,
/// too deep or on the edge of the probe face (centre of pressure outside it), hold first
/// otherwise.
pub(crate) fn order(limits: &Limits, situation: &Situation) -> [FallbackKind; 2] {
    let too_hard = situation.normal_force_n > limits.force.hard_max_n;
    let too_deep = situation
        .distance_m
        .is_some_and(|d| d + limits.workspace.max_indentation_m < 0.0);
    let edge_loaded = situation.loaded_edge_m(limits).is_some();
    if too_hard || too_deep || edge_loaded {
        [FallbackKind::Retract, FallbackKind::Hold]
    } else {
        [FallbackKind::Hold, FallbackKind::Retract]
    }
}
