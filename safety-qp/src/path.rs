//! The QP over a path of `N` steps from the last commanded pose. The tick filter is the case
//! `N = 1`; the chunk filter uses `N = 50`. One formulation serves both, so the two layers
//! cannot drift apart.
//!
//! Units inside the QP are mm, mrad and N so that every variable of a tick is of order one
//! (equilibration is off for determinism, so the scaling is ours to get right).
//!
//! Variables of step `k = 1..N` (7 per step, banded in `k`):
//! - `x_k` (mm): position offset of step k's pose from the last commanded position `p0`;
//! - `δ_k` (mrad): rotation of step k's pose away from a reference orientation `R_ref,k`, so the
//!   pose is `exp(δ_k) R_ref,k`. The tick filter uses `R_ref,1 = R0`, making `δ_1` exactly the
//!   step's rotation vector; the chunk filter uses the nominal orientations rate-limited to the
//!   angular speed, so `δ_k` stays small and the first-order rotation below stays accurate;
//! - `s_k` (N): slack of the soft minimum scanning force.
//!
//! With `x_0 = 0`, `δ_0 = 0`, the translation of step k is `x_k - x_{k-1}` and its rotation, to
//! first order, `ω_k + δ_k - δ_{k-1}` with `ω_k = log(R_ref,k R_ref,k-1ᵀ)`; the steps before the
//! path are the previous commanded step. Every hard row is tightened by [`TIGHTEN`] so that the
//! interior-point solution, accurate to ~1e-8, still satisfies the exact limit.
//!
//! Recovery: a row the current state already violates (constant term `c < 0` at `x = 0`) is
//! relaxed to demand an improvement of `min(|c|, reach / 2)` per step, where `reach` is what
//! one step can surely change the row by (the slowest speed cap, or one step of acceleration
//! from rest): the violation must shrink, the QP stays feasible where one row alone is
//! violated.

use crate::decision::{ConstraintKind, ConstraintReport};
use crate::limits::Limits;
use crate::qp::{ConicProblem, Row, Terms};
use crate::situation::Situation;
use crate::state::FilterState;
use crate::verifier::STILL_PER_TICK;
use nalgebra::{UnitQuaternion, Vector3};

mod joints;
mod orientation;

/// QP units per SI unit (mm per m, mrad per rad).
pub(crate) const MM: f64 = 1000.0;
/// Tightening of every hard row, in the row's QP unit.
pub(crate) const TIGHTEN: f64 = 1.0e-6;
/// Tilt tightening covering the first-order rotation of the axis: for a rotation of angle
/// `φ <= w_max dt` the direction of `z + φ × z` is off by at most `φ - atan φ <= φ³/3`.
const TILT_TIGHTEN_RAD: f64 = 2.0e-5;
/// Variables per step.
pub(crate) const VARS_PER_STEP: usize = 7;

/// Weights of the tracking objective.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Weights {
    /// Per mm² of position error.
    pub(crate) position: f64,
    /// Per mrad² of rotation error.
    pub(crate) rotation: f64,
    /// Per N² of scanning-force slack.
    pub(crate) slack: f64,
}

/// Reference orientation of one path step.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Reference {
    /// `R_ref,k`.
    pub(crate) rotation: UnitQuaternion<f64>,
    /// `log(R_ref,k R0ᵀ)`, rad.
    pub(crate) from_start: Vector3<f64>,
    /// `log(R_ref,k R_ref,k-1ᵀ)`, rad.
    pub(crate) step: Vector3<f64>,
}

/// Nominal target of one step in QP units: position offset (mm) and rotation away from the
/// reference (mrad).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Target {
    pub(crate) position_mm: Vector3<f64>,
    pub(crate) rotation_mrad: Vector3<f64>,
}

/// `constant + Σ coef·x[col]`: the slack of a row, which must be `>= 0` (or lie in a cone).
#[derive(Clone, Debug, Default)]
struct Affine {
    /// Each column at most once.
    terms: Terms,
    constant: f64,
}

impl Affine {
    fn constant(value: f64) -> Self {
        Self {
            terms: Terms::new(),
            constant: value,
        }
    }

    fn plus_term(mut self, col: usize, coef: f64) -> Self {
        self.add_term(col, coef);
        self
    }

    fn add_term(&mut self, col: usize, coef: f64) {
        match self.terms.iter_mut().find(|(c, _)| *c == col) {
            Some(term) => term.1 += coef,
            None => {
                // One allocation holds the widest row (two steps' position and rotation).
                if self.terms.capacity() == 0 {
                    self.terms.reserve_exact(2 * (VARS_PER_STEP - 1));
                }
                self.terms.push((col, coef))
            }
        }
    }

    fn plus(mut self, other: &Affine, scale: f64) -> Self {
        for (col, coef) in &other.terms {
            self.add_term(*col, coef * scale);
        }
        self.constant += other.constant * scale;
        self
    }

    fn plus_constant(mut self, value: f64) -> Self {
        self.constant += value;
        self
    }

    /// Clarabel's `s = b - A x`: the slack equals this expression.
    fn row(mut self) -> Row {
        self.terms.iter_mut().for_each(|(_, coef)| *coef = -*coef);
        Row::new(self.constant, self.terms)
    }
}

/// A margin in barrier form: `h_k = h_const + c_k(x)` for k >= 1, `h_0` measured, the most
/// `c` can change in one step at the free-space speed cap, and the improvement of `c` that one
/// step can always deliver (in the best direction, from rest, at the slowest speed cap).
#[derive(Clone, Copy, Debug)]
struct Margin {
    h_const: f64,
    h_0: f64,
    per_step_reach: f64,
    sure_per_step: f64,
}

/// A 3-vector of affine expressions.
type Affine3 = [Affine; 3];

/// A motion as expressions, translation (mm) and first-order rotation (mrad): one step's, or
/// (for the joint rows) a step's pose offset from the start.
struct Twist {
    dp: Affine3,
    dphi: Affine3,
}

fn dot(v: &Vector3<f64>, e: &Affine3) -> Affine {
    (0..3).fold(Affine::default(), |acc, i| acc.plus(&e[i], v[i]))
}

fn sub3(a: &Affine3, b: &Affine3) -> Affine3 {
    [0, 1, 2].map(|i| a[i].clone().plus(&b[i], -1.0))
}

/// Relaxes a violated row's constant: demand at most `reach / 2` of improvement per step,
/// `reach` being what the steps can surely deliver.
fn relax(constant: f64, reach: f64) -> f64 {
    if constant < 0.0 {
        constant.max(-0.5 * reach)
    } else {
        constant
    }
}

fn col_x(k: usize, i: usize) -> usize {
    (k - 1) * VARS_PER_STEP + i
}

fn col_delta(k: usize, i: usize) -> usize {
    (k - 1) * VARS_PER_STEP + 3 + i
}

fn col_slack(k: usize) -> usize {
    (k - 1) * VARS_PER_STEP + 6
}

/// The auxiliary variable after the steps' own: `τ` (mrad), an upper bound on step 1's turn
/// `|ψ_1|` that the lateral-force rows charge for the turn's drag ([`PathBuilder::build`]).
fn col_turn_bound(steps: usize) -> usize {
    steps * VARS_PER_STEP
}

/// The QP's columns for `steps` steps: each step's, then `τ`.
pub(crate) fn columns(steps: usize) -> usize {
    steps * VARS_PER_STEP + 1
}

/// Builds the path QP.
pub(crate) struct PathBuilder<'a> {
    pub(crate) state: &'a FilterState,
    pub(crate) limits: &'a Limits,
    pub(crate) situation: &'a Situation,
    pub(crate) references: &'a [Reference],
    pub(crate) weights: Weights,
    /// Extra tightening of every surface-depth row, mm: zero on the first solve; the tick
    /// filter raises it by what the exact surface query finds the linearised row overestimated
    /// (the surface's curvature and the kinks between height-map cells), then solves again.
    pub(crate) surface_correction_mm: f64,
    /// Near-skin limits at every step whatever the distance: the tick filter sets it when the
    /// step's end lies within the near distance although its start does not (a height map's
    /// first-order distance jumps where its bilinear slope does, between cells), because the
    /// verifier then applies them.
    pub(crate) near_forced: bool,
}

impl PathBuilder<'_> {
    /// Position offset `x_k` (mm) as expressions; `x_0 = 0`.
    fn position(&self, k: usize) -> Affine3 {
        [0, 1, 2].map(|i| {
            if k == 0 {
                Affine::default()
            } else {
                Affine::default().plus_term(col_x(k, i), 1.0)
            }
        })
    }

    /// Translation and rotation of step k.
    fn twist(&self, k: usize) -> Twist {
        Twist {
            dp: self.translation_step(k),
            dphi: self.rotation_step(k),
        }
    }

    /// Translation of step k (mm); step 0 is the previous commanded step.
    fn translation_step(&self, k: usize) -> Affine3 {
        if k == 0 {
            let dp = self.state.previous_step.dp();
            return [0, 1, 2].map(|i| Affine::constant(dp[i] * MM));
        }
        sub3(&self.position(k), &self.position(k - 1))
    }

    /// Rotation of step k (mrad, first order); step 0 is the previous commanded step.
    fn rotation_step(&self, k: usize) -> Affine3 {
        if k == 0 {
            let dphi = self.state.previous_step.dphi();
            return [0, 1, 2].map(|i| Affine::constant(dphi[i] * MM));
        }
        let omega = self.references[k - 1].step;
        [0, 1, 2].map(|i| {
            let e = Affine::constant(omega[i] * MM).plus_term(col_delta(k, i), 1.0);
            if k > 1 {
                e.plus_term(col_delta(k - 1, i), -1.0)
            } else {
                e
            }
        })
    }

    /// Whether near-skin limits apply at step k ([`Situation::near_ahead`]), or at every step
    /// where the tick filter forces them.
    fn near_at(&self, k: usize) -> bool {
        self.near_forced || self.situation.near_ahead(self.limits, k)
    }

    /// Builds the problem for nominal targets (one per reference).
    pub(crate) fn build(&self, targets: &[Target]) -> ConicProblem {
        let steps = self.references.len();
        let mut problem = ConicProblem::new(columns(steps));
        for (index, target) in targets.iter().enumerate() {
            let k = index + 1;
            for i in 0..3 {
                problem.track(col_x(k, i), self.weights.position, target.position_mm[i]);
                problem.track(
                    col_delta(k, i),
                    self.weights.rotation,
                    target.rotation_mrad[i],
                );
            }
            problem.track(col_slack(k), self.weights.slack, 0.0);
        }
        for k in 1..=steps {
            self.add_step(&mut problem, k);
        }
        if steps > 0 {
            // `|ψ_1| <= τ <= w dt` (mrad): `τ` has no cost; the angular speed cone keeps
            // `|ψ_1|` within `w dt`, so the bounds never conflict, and `τ` stays bounded.
            let tau = Affine::default().plus_term(col_turn_bound(steps), 1.0);
            let mut rows = vec![tau.clone().row()];
            rows.extend(self.rotation_step(1).into_iter().map(Affine::row));
            problem.slack_cone(ConstraintKind::LateralForce, 0, rows);
            let w_dt = self.situation.w_max_rad_s * self.situation.dt * MM;
            problem.slack_bound(
                ConstraintKind::LateralForce,
                0,
                Affine::constant(w_dt).plus(&tau, -1.0).row(),
            );
        }
        problem.normalise_objective();
        problem
    }

    /// Most a position-like expression with unit slope moves in one step inside the speed
    /// cones: step k's cone has radius `speed_limit_ahead(k) dt`, which never exceeds step 1's,
    /// the state's `v_max dt`, because the distance left to the skin only shrinks along the
    /// path and the limit falls with it (in contact it is the near-skin cap throughout).
    fn fastest_step_mm(&self) -> f64 {
        self.situation.v_max_m_s * self.situation.dt * MM
    }

    /// Least a position-like expression with unit slope can surely move in one step: the
    /// slowest speed cap (in contact, singularity scale included) or, from rest, one step of
    /// the acceleration limit, `min(v_near dt, a dt²)`.
    fn sure_step_mm(&self) -> f64 {
        let (l, s) = (self.limits, self.situation);
        let speed = l.speed.near_m_s * s.speed_scale * s.dt;
        speed.min(l.acceleration.linear_m_s2 * s.dt * s.dt) * MM
    }

    /// The rotation counterpart of [`Self::sure_step_mm`], mrad: `min(w_max dt, α dt²)`.
    fn sure_turn_mrad(&self) -> f64 {
        let (l, s) = (self.limits, self.situation);
        (s.w_max_rad_s * s.dt).min(l.acceleration.angular_rad_s2 * s.dt * s.dt) * MM
    }

    fn add_step(&self, problem: &mut ConicProblem, k: usize) {
        let s = self.situation;
        let l = self.limits;
        let dt = s.dt;
        let step_index = k - 1;
        let v_dt = s.speed_limit_ahead(l, k) * dt * MM;
        let w_dt = s.w_max_rad_s * dt * MM;
        let near = self.near_at(k);
        let (here, before) = (self.twist(k), self.twist(k - 1));

        // Speed: (v dt, x_k - x_{k-1}) ∈ SOC, i.e. |dp_k| <= v_max dt.
        cone(
            problem,
            ConstraintKind::Speed,
            step_index,
            v_dt - TIGHTEN,
            here.dp.clone(),
        );
        // Angular speed: (w dt, ω_k + δ_k - δ_{k-1}) ∈ SOC, i.e. |dphi_k| <= w_max dt.
        cone(
            problem,
            ConstraintKind::AngularSpeed,
            step_index,
            w_dt - TIGHTEN,
            here.dphi.clone(),
        );
        // Acceleration: (a dt², dp_k - dp_{k-1}) ∈ SOC, i.e. |dp_k - dp_{k-1}| <= a_max dt².
        // By the triangle inequality the change is at most |dp_k| + |dp_{k-1}|, each within
        // its speed cone (step 0 is the previous commanded step, a constant): where that sum
        // is below the radius the cone cannot bind (near the skin at 15 Hz, 2 v_near dt = 2 mm
        // against a dt² = 2.2 mm).
        let a_dt2 = l.acceleration.linear_m_s2 * dt * dt * MM;
        let before_step_mm = if k == 1 {
            self.state.previous_step.dp().norm() * MM
        } else {
            s.speed_limit_ahead(l, k - 1) * dt * MM
        };
        problem.cone(
            ConstraintKind::Acceleration,
            step_index,
            may_bind(v_dt + before_step_mm, a_dt2 - TIGHTEN),
            cone_rows(a_dt2 - TIGHTEN, sub3(&here.dp, &before.dp)),
        );
        // Angular acceleration: |dphi_k - dphi_{k-1}| <= alpha_max dt², left out of the solver
        // on the same argument with the angular speed cones.
        let alpha_dt2 = l.acceleration.angular_rad_s2 * dt * dt * MM;
        let before_turn_mrad = if k == 1 {
            self.state.previous_step.dphi().norm() * MM
        } else {
            w_dt
        };
        problem.cone(
            ConstraintKind::AngularAcceleration,
            step_index,
            may_bind(w_dt + before_turn_mrad, alpha_dt2 - TIGHTEN),
            cone_rows(alpha_dt2 - TIGHTEN, sub3(&here.dphi, &before.dphi)),
        );

        if near {
            // Into tissue near the skin: -n·dp_k <= v_into dt  <=>  v_into dt + n·dp_k >= 0
            // about the estimate n̂. About the true normal n, within δ of it, the inward speed
            // is larger by at most `c |dp_k|` with the chord `c = 2 sin(δ / 2)`
            // (`NormalBound::chord`, δ at one step's travel `v_max dt`), so where c > 0 the
            // row is the cone `c |dp_k| <= v_into dt + n̂·dp_k`. The inward speed is never
            // more than `|dp_k|` either, so where `c >= 1` (δ >= 60 degrees, where the cone
            // would slow a straight descent to half or less) the row is the ball
            // `|dp_k| <= v_into dt` instead. That is for the step this tick executes (k = 1);
            // a chunk's later steps keep the row about the estimate, as for the turn terms:
            // the tick QP filters each again with its own bound, while the bound's growth over
            // a chunk's travel would slow the whole plan to the into-tissue speed. With an
            // unknown bound the unknown-normal rows allow no sideways motion.
            let chord = match k {
                1 => self
                    .state
                    .normal_bound
                    .chord(s.v_max_m_s * dt)
                    .unwrap_or(0.0),
                _ => 0.0,
            };
            let into_tissue_mm = l.speed.into_tissue_m_s * dt * MM - TIGHTEN;
            let into = dot(&s.normal, &here.dp).plus_constant(into_tissue_mm);
            if chord >= 1.0 {
                cone(
                    problem,
                    ConstraintKind::IntoTissue,
                    step_index,
                    into_tissue_mm,
                    here.dp.clone(),
                );
            } else if chord > 0.0 {
                let mut rows = vec![into.row()];
                rows.extend(
                    here.dp
                        .iter()
                        .map(|e| Affine::default().plus(e, chord).row()),
                );
                problem.cone(ConstraintKind::IntoTissue, step_index, true, rows);
            } else {
                problem.linear(ConstraintKind::IntoTissue, step_index, true, into.row());
            }
        }
        self.add_workspace(problem, k);
        self.add_barriers(problem, k, near);
        if self.state.scanning {
            self.add_scan_force(problem, k);
        }
        if s.in_contact {
            self.add_lateral(problem, k);
        }
        match self.tilt_limit_rad(k) {
            Some(limit_rad) if limit_rad > TILT_TIGHTEN_RAD => {
                self.add_tilt(problem, k, w_dt, limit_rad)
            }
            _ => self.add_unknown_normal(problem, k, &here),
        }
        if let Some(edge) = s.loaded_edge_m(l) {
            self.add_edge(problem, k, &edge, &here);
        }
        self.add_joints(problem, k, w_dt);
        self.add_joint_speed(problem, k, &here);
    }

    /// Workspace: `e_i·(p0 + x_k) <= max_i`, `e_i·(p0 + x_k) >= min_i`, `n̂·(p0 + x_k) <= h`,
    /// each in barrier form so that the probe can always brake before the wall.
    fn add_workspace(&self, problem: &mut ConicProblem, k: usize) {
        let w = &self.limits.workspace;
        let p0 = self.situation.commanded.translation.vector * MM;
        let gamma = self.gamma_translation();
        let mut walls: Vec<(Vector3<f64>, f64)> = Vec::new();
        for axis in 0..3 {
            let mut e = Vector3::zeros();
            e[axis] = 1.0;
            // margin (max - p0) - e·x_k
            walls.push((-e, w.max_m[axis] * MM - p0[axis]));
            // margin (p0 - min) + e·x_k
            walls.push((e, p0[axis] - w.min_m[axis] * MM));
        }
        for plane in &w.keep_in {
            let normal = Vector3::from(plane.normal).normalize();
            // margin (h - n̂·p0) - n̂·x_k
            walls.push((-normal, plane.offset_m * MM - normal.dot(&p0)));
        }
        for (direction, margin) in walls {
            let change = |j: usize| dot(&direction, &self.position(j));
            let margin = Margin {
                h_const: margin,
                h_0: margin,
                per_step_reach: self.fastest_step_mm(),
                sure_per_step: self.sure_step_mm(),
            };
            let (row, may_bind) = self.barrier(k, margin, &change, gamma);
            problem.linear(ConstraintKind::Workspace, k - 1, may_bind, row.row());
        }
    }

    /// Discrete barrier `h_k >= (1 - γ) h_{k-1}` on a margin `h` whose value at step k >= 1
    /// is `h_const + c_k(x)` (`c_k` affine in the step's variables), with `h_0` the measured
    /// margin:
    /// - k = 1: `h_const - (1 - γ) h_0 + c_1(x) >= 0`;
    /// - k > 1: `γ h_const + c_k(x) - (1 - γ) c_{k-1}(x) >= 0`.
    ///
    /// It lets a margin shrink by at most the fraction γ per tick, so the limit is approached
    /// geometrically and never crossed, and the approach speed falls with the margin. Returns
    /// the row and whether it can bind at all inside the speed cones.
    fn barrier(
        &self,
        k: usize,
        margin: Margin,
        change: &dyn Fn(usize) -> Affine,
        gamma: f64,
    ) -> (Affine, bool) {
        let Margin {
            h_const,
            h_0,
            per_step_reach,
            sure_per_step,
        } = margin;
        let (constant, row) = if k == 1 {
            let constant = relax(h_const - (1.0 - gamma) * h_0, sure_per_step);
            (
                constant,
                Affine::constant(constant - TIGHTEN).plus(&change(1), 1.0),
            )
        } else {
            let constant = relax(gamma * h_const, sure_per_step * k as f64);
            let row = Affine::constant(constant - TIGHTEN)
                .plus(&change(k), 1.0)
                .plus(&change(k - 1), -(1.0 - gamma));
            (constant, row)
        };
        // Inside the speed cones each step changes c by at most `reach`, and c_0 = 0, so
        // |c_{k-1}| <= (k - 1) reach. Writing c_k - (1 - γ) c_{k-1} = (c_k - c_{k-1}) + γ c_{k-1},
        // the row's value stays above constant - (1 + γ (k - 1)) reach; if that is positive
        // the row cannot bind ([`may_bind`]).
        let worst_change = per_step_reach * (1.0 + gamma * (k as f64 - 1.0));
        (row, may_bind(worst_change, constant))
    }

    /// Barrier rate for margins moved by translation. A barrier lets the step toward the limit
    /// shrink by the fraction γ per tick; starting from the speed cap `v dt` that is a change
    /// of `γ v dt`, which the acceleration limit `a dt²` must allow: `γ <= a dt / v`.
    fn gamma_translation(&self) -> f64 {
        let l = self.limits;
        let ratio = l.acceleration.linear_m_s2 * self.situation.dt / l.speed.free_m_s;
        l.barrier.gamma.min(0.9 * ratio)
    }

    /// Barrier rate for margins moved by rotation (and joints, moved by both): `γ <= α dt / w`.
    fn gamma_rotation(&self) -> f64 {
        let l = self.limits;
        let ratio = l.acceleration.angular_rad_s2 * self.situation.dt / l.speed.angular_rad_s;
        self.gamma_translation().min(0.9 * ratio)
    }

    fn add_barriers(&self, problem: &mut ConicProblem, k: usize, near: bool) {
        let s = self.situation;
        let l = self.limits;
        let n = s.normal;
        let gamma = self.gamma_translation();
        if let (Some(d), Some(n_s)) = (s.distance_m, s.surface_normal) {
            // Surface depth along the surface's own normal n_s (the gradient of d):
            // margin h = (d + n_s·x) + D_max - e (mm), c = n_s·x, where e >= 0 is the
            // tightening that covers the curvature the linearisation misses (see
            // `PathBuilder::surface_correction_mm`); h_0 is the true current margin.
            let h = (d + l.workspace.max_indentation_m) * MM;
            let margin = Margin {
                h_const: h - self.surface_correction_mm,
                h_0: h,
                per_step_reach: self.fastest_step_mm(),
                sure_per_step: self.sure_step_mm(),
            };
            let change = move |j: usize| dot(&n_s, &self.position(j));
            let (row, may_bind) = self.barrier(k, margin, &change, gamma);
            problem.linear(ConstraintKind::SurfaceDepth, k - 1, may_bind, row.row());
        }
        if !near {
            return;
        }
        // Contact force with stiffness K ∈ {k_lo, k_hi}: predicted normal force at step k is
        // F_k = F_meas + K (-n·(lag + x_k)), margin h = F_max - F_k (N), so
        // h_const = F_max - F_meas + K n·lag, c = K n·x (N per mm), h_0 = F_max - F_meas.
        //
        // The step this tick executes (k = 1) also turns the probe: no point of a face of
        // radius `a` (`force.face_radius_m`) travels into the tissue by more than the
        // translation plus `a |turn|`, so a turn adds at most `K a |turn|` wherever the
        // pressure sits (a turn about the centre of pressure can still bring a lifted side of
        // the face down). From the measured orientation `|turn| <= |φ_lag| + |ψ_1|` (rotation
        // angles obey the triangle inequality; `ψ_1` is the step's turn), so the row is the
        // cone `((barrier row) / (K a) - |φ_lag|, ψ_1) ∈ SOC` (mrad). A chunk's later steps
        // keep the translation-only row: the tick QP filters each of them again, with its own
        // measured force and turn, when it comes.
        // About the true normal, within δ of the estimate, the measured force's normal part
        // is at most `hidden_normal_force_n` more, and a displacement `d` presses in by at most
        // `c |d|` more (chord `c = 2 sin(δ/2)`, δ at one step's travel). For the step this tick
        // executes `|d| <= |lag| + v_max dt`, so `K c (|lag| + v_max dt)` tightens the row; a
        // chunk's later steps keep it too, and the tick QP filters each with its own.
        let lag_along_normal = n.dot(&s.lag_m);
        let one_step_m = s.v_max_m_s * s.dt;
        let chord = self.state.normal_bound.chord(one_step_m).unwrap_or(0.0);
        let hidden_travel_m = chord * (s.lag_m.norm() + one_step_m);
        let face_m = l.force.face_radius_m;
        let lag_turn_mrad = s.lag_turn_rad.norm() * MM;
        for stiffness in [
            self.state.stiffness.lower_n_m,
            self.state.stiffness.upper_n_m,
        ] {
            let k_mm = stiffness / MM;
            let h_0 = l.force.hard_max_n - s.normal_force_n - s.hidden_normal_force_n;
            let margin = Margin {
                h_const: h_0 + stiffness * (lag_along_normal - hidden_travel_m),
                h_0,
                per_step_reach: k_mm * self.fastest_step_mm(),
                sure_per_step: k_mm * self.sure_step_mm(),
            };
            let change = |j: usize| dot(&(n * k_mm), &self.position(j));
            let (row, may_bind) = self.barrier(k, margin, &change, gamma);
            if k == 1 {
                let scale = 1.0 / (k_mm * face_m);
                let mut rows = vec![
                    Affine::default()
                        .plus(&row, scale)
                        .plus_constant(-lag_turn_mrad)
                        .row(),
                ];
                rows.extend(self.rotation_step(1).into_iter().map(Affine::row));
                problem.cone(ConstraintKind::ContactForce, 0, true, rows);
            } else {
                problem.linear(ConstraintKind::ContactForce, k - 1, may_bind, row.row());
            }
        }
    }

    /// Soft minimum scanning force, for both stiffness bounds: `F_k + s_k >= F_min` with
    /// `F_k = F_meas - K n·lag - K n·x_k`, i.e. `(F_meas - K n·lag - F_min) - K n·x_k + s_k >= 0`
    /// (soft: `s_k >= 0` is penalised in the objective).
    fn add_scan_force(&self, problem: &mut ConicProblem, k: usize) {
        let s = self.situation;
        let n = s.normal;
        let lag_along_normal = n.dot(&s.lag_m);
        let position = self.position(k);
        for stiffness in [
            self.state.stiffness.lower_n_m,
            self.state.stiffness.upper_n_m,
        ] {
            let constant =
                s.normal_force_n - stiffness * lag_along_normal - self.limits.force.scan_min_n;
            let row = Affine::constant(constant)
                .plus(&dot(&(n * (stiffness / MM)), &position), -1.0)
                .plus_term(col_slack(k), 1.0);
            problem.linear(ConstraintKind::ScanForce, k - 1, true, row.row());
        }
        // s_k >= 0: a bound on the slack, not a limit.
        problem.slack_bound(
            ConstraintKind::ScanForce,
            k - 1,
            Affine::default().plus_term(col_slack(k), 1.0).row(),
        );
    }

    /// Lateral force in contact, for both stiffness bounds (the verifier's
    /// `Checker::lateral_force`): `(F_lat_max - F_hidden - 2 μ |P| - μ_in ΔF_n, t_j·F_t +
    /// (t_j·F_t / F_n) ΔF_n) ∈ SOC` for the tangent basis `t_1, t_2`, and the same without the
    /// shear share and with `μ_out` for `μ_in`, with `F_hidden` the shear the normal's error
    /// bound may hide, `ΔF_n = -K n·(lag + x_k)` the normal force's change and `2 μ |P| + μ_in
    /// ΔF_n` (pressing in) or `2 μ |P| + μ_out ΔF_n` (releasing) what the face's friction may
    /// add, `|P|` bounding the pressure on the face ([`Situation`]'s `friction_*`).
    fn add_lateral(&self, problem: &mut ConicProblem, k: usize) {
        let s = self.situation;
        let n = s.normal;
        let position = self.position(k);
        let (t1, t2) = s.tangent_basis();
        for stiffness in [
            self.state.stiffness.lower_n_m,
            self.state.stiffness.upper_n_m,
        ] {
            let k_mm = stiffness / MM;
            // The limit less the shear the normal's error may hide (`hidden_shear_n`) and what
            // the friction may add by reversing at the present force (`friction_swing_n`).
            // Recovery, where the measured shear with those is already past the limit (the
            // verifier's margin before the step): it may grow no further, as the verifier
            // allows. Releasing the force the friction rides on is the only way to shrink it,
            // and near the arm's singular angles the joint rows may forbid moving along the
            // normal, so a strict shrink could leave no step at all.
            let current = s.lateral_force_n.norm();
            let radius = (self.limits.force.lateral_max_n - s.hidden_shear_n - s.friction_swing_n)
                .max(current)
                - TIGHTEN;
            // The step this tick executes (k = 1) also turns the probe: no point of a face of
            // radius `a` (`force.face_radius_m`) moves in by more than `a |turn|`, which brings
            // at most `K a |turn|` of shear share (the share is at most `tan θ_max = 1`) and
            // `μ_in K a |turn|` of friction, with `|turn| <= |φ_lag| + |ψ_1|` from the measured
            // orientation and `|ψ_1| <= τ`; and the force, which keeps its direction in the
            // probe's frame, turns with it: its tangential part changes by at most `|F| |turn|`.
            // The cone's radius is then `R - (K a (1 + μ_in) + |F|) (|φ_lag| + τ)`, affine in
            // `τ`. Later steps keep the translation-only cone: the tick QP filters each again
            // with its own measured force and turn.
            let radius_row = if k == 1 {
                let n_per_rad =
                    stiffness * self.limits.force.face_radius_m * (1.0 + s.friction_per_pressed_n)
                        + s.force_magnitude_n;
                Affine::constant(radius - n_per_rad * s.lag_turn_rad.norm())
                    .plus_term(col_turn_bound(self.references.len()), -n_per_rad / MM)
            } else {
                Affine::constant(radius)
            };
            // Component along `t`: `t·F_t + (t·F_t / F_n) ΔF_n` with the normal force's change
            // `ΔF_n = -K n·(lag + x)`: pressing in brings the shear share of the force with it
            // (`shear_per_normal_n`), and the friction may carry `μ_in ΔF_n` more (the radius
            // less `μ_in ΔF_n`); releasing, it surely carries `μ_out |ΔF_n|` less, and the
            // share stays. The prediction is for `max(ΔF_n, 0)` in the share, the larger of the
            // cone that presses in and the cone that releases, so both are rows.
            // `less_friction_change` is `-μ ΔF_n` for either friction slope.
            let less_friction_change = |per_normal_n: f64| {
                Affine::constant(per_normal_n * stiffness * n.dot(&s.lag_m))
                    .plus(&dot(&(n * (per_normal_n * k_mm)), &position), 1.0)
            };
            for (shear_per_normal_n, per_normal_n) in [
                (s.shear_per_normal_n, s.friction_per_pressed_n),
                (Vector3::zeros(), s.friction_per_released_n),
            ] {
                let radius_row = radius_row
                    .clone()
                    .plus(&less_friction_change(per_normal_n), 1.0);
                let mut rows = vec![radius_row.row()];
                for t in [t1, t2] {
                    let share = t.dot(&shear_per_normal_n);
                    let component = Affine::constant(
                        t.dot(&s.lateral_force_n) - share * stiffness * n.dot(&s.lag_m),
                    )
                    .plus(&dot(&(n * (share * k_mm)), &position), -1.0);
                    rows.push(component.row());
                }
                problem.cone(ConstraintKind::LateralForce, k - 1, true, rows);
            }
        }
    }

    /// Edge loading: with the measured centre of pressure `r` outside the probe face, step k
    /// may not push the probe in along its measured axis `z`, nor turn the loaded edge point
    /// in faster than braking (the verifier's `edge_load` limit):
    /// - push: `ε - z·dp_k >= 0` (mm);
    /// - turn: `ρ_k - u·dphi_k >= 0` with `u = r × z` (m), since the edge point moves in by
    ///   `z·(dphi × r) = dphi·(r × z)`; in QP units `u·δ` (mrad times m) is mm, and
    ///   `ρ_k = max(ε, u·dphi_prev - k α dt² |u| / 2)`.
    fn add_edge(&self, problem: &mut ConicProblem, k: usize, edge_m: &Vector3<f64>, here: &Twist) {
        let (l, s) = (self.limits, self.situation);
        let z = s.face_axis;
        let push = Affine::constant(STILL_PER_TICK * MM - TIGHTEN).plus(&dot(&z, &here.dp), -1.0);
        problem.linear(ConstraintKind::EdgeLoad, k - 1, true, push.row());
        let u = edge_m.cross(&z);
        let turn_mm = braking_radius(
            u.dot(&self.state.previous_step.dphi()) * MM,
            l.acceleration.angular_rad_s2 * s.dt * s.dt * u.norm() * MM,
            k as f64,
        );
        let turn = Affine::constant(turn_mm - TIGHTEN).plus(&dot(&u, &here.dphi), -1.0);
        problem.linear(ConstraintKind::EdgeLoad, k - 1, true, turn.row());
    }
}

/// The bound on a motion that must brake to rest, at step k: `max(ε, previous - k per_step / 2)`
/// in QP units, with `ε` the verifier's [`STILL_PER_TICK`] in QP units.
fn braking_radius(previous: f64, per_step: f64, steps: f64) -> f64 {
    (STILL_PER_TICK * MM).max(previous - 0.5 * steps * per_step)
}

/// Adds `(radius, e) ∈ SOC`, always solved.
fn cone(problem: &mut ConicProblem, kind: ConstraintKind, step: usize, radius: f64, e: Affine3) {
    problem.cone(kind, step, true, cone_rows(radius, e));
}

/// The rows of `(radius, e) ∈ SOC`.
fn cone_rows(radius: f64, e: Affine3) -> Vec<Row> {
    let mut rows = vec![Row::with_bound(radius)];
    rows.extend(e.into_iter().map(Affine::row));
    rows
}

/// Whether a block whose room is `room` (its radius, or its constant term, in the block's own
/// unit) can bind when the always-solved speed cones bound the change of its expression by
/// `worst_change`. The solver meets the speed cones to about 1e-8 of a step, so the allowance
/// is relative, 1% of the change, plus ten times the rows' tightening: a block left out by
/// this test holds at the solver's answer too, and it is still checked and reported.
pub(crate) fn may_bind(worst_change: f64, room: f64) -> bool {
    room <= 1.01 * worst_change + 10.0 * TIGHTEN
}

/// Margins per constraint family of each of the path's `steps` steps at `x`, in one pass over
/// the blocks.
pub(crate) fn step_reports(
    problem: &ConicProblem,
    x: &[f64],
    steps: usize,
) -> Vec<Vec<ConstraintReport>> {
    let mut by_step: Vec<Vec<ConstraintReport>> = vec![Vec::new(); steps];
    for block in problem.blocks.iter().filter(|b| b.reported) {
        let Some(reports) = by_step.get_mut(block.step) else {
            continue;
        };
        let margin = block.margin(x);
        match reports.iter_mut().find(|r| r.kind == block.kind) {
            Some(report) => report.margin = report.margin.min(margin),
            None => reports.push(ConstraintReport {
                kind: block.kind,
                margin,
                active: false,
            }),
        }
    }
    for reports in &mut by_step {
        for report in reports.iter_mut() {
            report.active = report.margin <= 1e-6;
        }
        reports.sort_by_key(|r| r.kind);
    }
    by_step
}
