//! The orientation rows of the path QP: the tilt cone about the reference axis, tightened by
//! the skin normal's error bound, and the rows that hold a probe still where the normal is
//! unknown.

use super::*;

impl PathBuilder<'_> {
    /// The tilt limit at step k about the reference axis, rad; `None` where no cone is left.
    /// Far from the skin it is `θ_max` (the reference needs no bound there). Near it is
    /// `θ_max - δ_k` for the state's normal bound, with `δ_k = error + growth · k v_max dt`:
    /// the distance of step k from the commanded position is at most the sum of the step
    /// lengths, each at most `v_max dt` by the speed rows (the limit ahead never exceeds this
    /// tick's), a constant bound where the exact `|x_k|` would make the cone non-convex.
    ///
    /// Where a bounded normal's cone is used up by the growth alone before step k (a chunk's
    /// later steps on a curved skin), step k keeps the narrowest cone left: the normal there
    /// is not unknown, only not yet measured from here, and the tick QP filters each step
    /// again with the bound at its own position when it comes.
    pub(super) fn tilt_limit_rad(&self, k: usize) -> Option<f64> {
        let tilt_max = self.limits.tilt_max_rad();
        if !self.near_at(k) {
            return Some(tilt_max);
        }
        let s = self.situation;
        let bound = &self.state.normal_bound;
        (1..=k).rev().find_map(|j| {
            let travel_bound_m = j as f64 * s.v_max_m_s * s.dt;
            bound
                .tilt_limit_rad(tilt_max, travel_bound_m)
                .filter(|limit| *limit > TILT_TIGHTEN_RAD)
        })
    }

    /// Near the skin with no cone left (normal bound unknown, or `θ_max - δ_k` at most the
    /// tilt tightening), step k may only move along the current probe axis `z` and brake any
    /// turn and sideways motion (the verifier's `normal_unknown_*` limits):
    /// - rotation: `(ρ_k, ω_k + δ_k - δ_{k-1}) ∈ SOC`, `ρ_k = max(ε, |dphi_prev| - k α dt² / 2)`;
    /// - sideways: `(ρ'_k, e1·dp_k, e2·dp_k) ∈ SOC` with `e1, e2` completing `z`,
    ///   `ρ'_k = max(ε, |P dp_prev| - k a dt² / 2)` (`P` removes the part along `z`);
    /// - approach: `ρ''_k - z·dp_k >= 0`, `ρ''_k = max(ε, z·dp_prev - k a dt² / 2)`: an
    ///   approach brakes to rest too, because the probe would touch the skin at a tilt no
    ///   bound covers (without a touchdown alignment, no approach into unknown skin is safe).
    ///
    /// `ε` is the verifier's [`STILL_PER_TICK`]. Each radius falls by half of what the
    /// acceleration rows let a step remove, so the rows stay feasible from a moving state and
    /// the motion brakes to rest. The tilt row is left out: the axis cannot turn, so a tilt
    /// recovery could only make the QP infeasible.
    pub(super) fn add_unknown_normal(&self, problem: &mut ConicProblem, k: usize, here: &Twist) {
        let (l, s) = (self.limits, self.situation);
        let dt = s.dt;
        let previous = &self.state.previous_step;
        let z = s.probe_axis();
        let (e1, e2) = crate::geometry::orthonormal_complement(&z);
        let steps = k as f64;
        let turn_mrad = braking_radius(
            previous.dphi().norm() * MM,
            l.acceleration.angular_rad_s2 * dt * dt * MM,
            steps,
        );
        cone(
            problem,
            ConstraintKind::NormalUnknownRotation,
            k - 1,
            turn_mrad - TIGHTEN,
            here.dphi.clone(),
        );
        let dp_prev = previous.dp();
        let sideways_mm = braking_radius(
            (dp_prev - z * z.dot(&dp_prev)).norm() * MM,
            l.acceleration.linear_m_s2 * dt * dt * MM,
            steps,
        );
        let translation = &here.dp;
        problem.cone(
            ConstraintKind::NormalUnknownTranslation,
            k - 1,
            true,
            vec![
                Row::with_bound(sideways_mm - TIGHTEN),
                dot(&e1, translation).row(),
                dot(&e2, translation).row(),
            ],
        );
        let approach_mm = braking_radius(
            z.dot(&dp_prev).max(0.0) * MM,
            l.acceleration.linear_m_s2 * dt * dt * MM,
            steps,
        );
        let approach = Affine::constant(approach_mm - TIGHTEN).plus(&dot(&z, translation), -1.0);
        problem.linear(
            ConstraintKind::NormalUnknownTranslation,
            k - 1,
            true,
            approach.row(),
        );
    }

    /// Tilt: with `z' = z + δ × z` (z the reference pose's probe axis, δ in rad) and `e1, e2`
    /// completing the reference axis `r`, `(tan θ r·z', e1·z', e2·z') ∈ SOC` says the angle of
    /// `z'` from `r` is at most θ. Using `r·(δ×z) = δ·(z×r)`, every coordinate is affine in δ.
    /// The cone's angle is `limit_rad` (see [`Self::tilt_limit_rad`]) less [`TILT_TIGHTEN_RAD`].
    pub(super) fn add_tilt(&self, problem: &mut ConicProblem, k: usize, w_dt: f64, limit_rad: f64) {
        let s = self.situation;
        let r = s.reference_axis;
        let (e1, e2) = crate::geometry::orthonormal_complement(&r);
        let tilt_qp = limit_rad - TILT_TIGHTEN_RAD;
        let tilt_now = crate::geometry::angle_between(&s.probe_axis(), &r);
        let tilt = if tilt_now > tilt_qp {
            // Recovery: demand half of what the axis can turn back by step k (all of the
            // turn that cannot be avoided when it is still turning away).
            let reach = self.tilt_reach_rad(k, w_dt / MM);
            let demanded = if reach > 0.0 {
                0.5 * reach
            } else {
                2.0 * reach
            };
            tilt_qp.max(tilt_now - demanded).min(88f64.to_radians())
        } else {
            // Barrier on the angle: the remaining margin shrinks by at most the fraction γ per
            // tick, θ_k <= θ_max - (1 - γ)^k (θ_max - θ_now), so the rotation can always brake.
            let remaining = (1.0 - self.gamma_rotation()).powi(k as i32);
            tilt_qp - remaining * (tilt_qp - tilt_now)
        };
        // The probe turns by at most k w dt by step k; twice that covers the first-order axis.
        let may_bind = tilt - tilt_now <= 2.0 * k as f64 * w_dt / MM;
        let z = self.references[k - 1].rotation * Vector3::z();
        let delta = |coefs: Vector3<f64>| -> Affine {
            (0..3).fold(Affine::default(), |acc, i| {
                acc.plus_term(col_delta(k, i), coefs[i] / MM)
            })
        };
        let tan = tilt.tan();
        // The axis coordinate carries the tightening like every hard row.
        let axial = delta(z.cross(&r) * tan).plus_constant(tan * r.dot(&z) - TIGHTEN);
        let first = delta(z.cross(&e1)).plus_constant(e1.dot(&z));
        let second = delta(z.cross(&e2)).plus_constant(e2.dot(&z));
        problem.cone(
            ConstraintKind::Tilt,
            k - 1,
            may_bind,
            vec![axial.row(), first.row(), second.row()],
        );
    }

    /// The most the tilt can fall by step `k`, rad. With `ê = z × r / |z × r|`,
    /// `dθ = -ω·ê` (from `d cos θ = ω·(z × r)`), so the fastest way back turns about `ê`:
    /// each step's turn is at most `w dt` and differs from the one before by at most `α dt²`,
    /// starting from the previous commanded step's turn about `ê`. Negative when the axis
    /// still turns away faster than one step can brake.
    fn tilt_reach_rad(&self, k: usize, w_dt_rad: f64) -> f64 {
        let s = self.situation;
        let axis = s.probe_axis().cross(&s.reference_axis);
        let Some(back) = axis.try_normalize(1e-12) else {
            return 0.0;
        };
        let alpha_dt2 = self.limits.acceleration.angular_rad_s2 * s.dt * s.dt;
        let mut turn = self.state.previous_step.dphi().dot(&back);
        (0..k).fold(0.0, |fallen, _| {
            turn = (turn + alpha_dt2).min(w_dt_rad);
            fallen + turn
        })
    }
}
