//! The safety filter: validate the nominal input, project it with the QP, verify, fall back.

use crate::decision::{
    ChunkDecision, Decision, FallbackReport, Outcome, SolverReport, SolverStatus, StepMargins,
};
use crate::fallback;
use crate::geometry::{Pose, Step};
use crate::limits::{Limits, LimitsError};
use crate::path::{
    MM, PathBuilder, Reference, TIGHTEN, Target, VARS_PER_STEP, Weights, columns, step_reports,
};
use crate::qp::{CachedSolver, ConicProblem, ExportedQp};
use crate::situation::Situation;
use crate::state::FilterState;
use crate::verifier::{Verification, verify};
use clarabel::solver::DefaultSettings;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Largest chunk the chunk filter accepts.
pub const MAX_CHUNK_LENGTH: usize = 200;
/// Largest translation a nominal step may ask for before it is refused as garbage, m.
const MAX_NOMINAL_STEP_M: f64 = 1.0;
/// Largest distance of a chunk pose from the current pose before it is refused, m.
const MAX_CHUNK_REACH_M: f64 = 2.0;

/// Solver settings and objective weights (not safety limits: they change how the filter
/// chooses within the safe set, never the set itself).
///
/// The iteration limit bounds the work deterministically; the time limits are wall-clock
/// watchdogs far above the usual solve time, so that only a pathological solve hits them (and
/// then replay reports the tick as a mismatch, because wall time cannot be replayed).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct FilterSettings {
    /// Time limit of one tick QP, s.
    pub tick_time_limit_s: f64,
    /// Time limit of one chunk QP, s.
    pub chunk_time_limit_s: f64,
    /// Iteration limit of either QP.
    pub max_iterations: u32,
    /// Objective weight per mm² of position change.
    pub position_weight: f64,
    /// Objective weight per mrad² of rotation change.
    pub rotation_weight: f64,
    /// Objective weight per N² of scanning-force slack.
    pub slack_weight: f64,
}

impl Default for FilterSettings {
    fn default() -> Self {
        Self {
            tick_time_limit_s: 0.020,
            chunk_time_limit_s: 0.250,
            max_iterations: 60,
            position_weight: 1.0,
            rotation_weight: 0.01,
            slack_weight: 1.0,
        }
    }
}

impl FilterSettings {
    fn validate(&self) -> Result<(), LimitsError> {
        let positive = [
            ("settings.tick_time_limit_s", self.tick_time_limit_s),
            ("settings.chunk_time_limit_s", self.chunk_time_limit_s),
            ("settings.position_weight", self.position_weight),
            ("settings.rotation_weight", self.rotation_weight),
            ("settings.slack_weight", self.slack_weight),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(LimitsError {
                    field: field.into(),
                    reason: "must be positive and finite".into(),
                });
            }
        }
        if self.max_iterations == 0 {
            return Err(LimitsError {
                field: "settings.max_iterations".into(),
                reason: "must be at least 1".into(),
            });
        }
        Ok(())
    }

    fn weights(&self) -> Weights {
        Weights {
            position: self.position_weight,
            rotation: self.rotation_weight,
            slack: self.slack_weight,
        }
    }
}

/// The per-tick and per-chunk safety filter. Holds validated limits and the reusable solvers.
pub struct SafetyFilter {
    limits: Limits,
    limits_hash: String,
    settings: FilterSettings,
    tick_solver: CachedSolver,
    chunk_solver: CachedSolver,
}

impl SafetyFilter {
    /// A filter for validated limits and settings.
    pub fn new(limits: Limits, settings: FilterSettings) -> Result<Self, LimitsError> {
        limits.validate()?;
        settings.validate()?;
        Ok(Self {
            limits_hash: limits.stable_hash()?,
            tick_solver: CachedSolver::new(settings.tick_time_limit_s, settings.max_iterations),
            chunk_solver: CachedSolver::new(settings.chunk_time_limit_s, settings.max_iterations),
            limits,
            settings,
        })
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Hash of the limits in force.
    pub fn limits_hash(&self) -> &str {
        &self.limits_hash
    }

    /// Filters one nominal step `[dx, dy, dz, rx, ry, rz]` (m, rad, base frame) and decides
    /// what to send. Never panics; any input gives a decision.
    pub fn tick(&mut self, state: &FilterState, nominal: &[f64]) -> Decision {
        let mut decision = Decision {
            tick: state.tick,
            limits_hash: self.limits_hash.clone(),
            nominal: nominal.to_vec(),
            nominal_rejected: None,
            filtered: None,
            solver: not_run(),
            constraints: Vec::new(),
            verification: Verification::unusable(),
            rejected_verification: None,
            fallback: None,
            outcome: Outcome::SafeStop {
                reason: String::new(),
            },
        };
        let situation = match Situation::read(state, &self.limits) {
            Ok(situation) => situation,
            Err(reason) => {
                decision.outcome = Outcome::SafeStop {
                    reason: format!("unusable state: {reason}"),
                };
                return decision;
            }
        };
        let fallback_reason = match nominal_step(nominal) {
            Err(reason) => {
                decision.nominal_rejected = Some(reason.clone());
                format!("nominal rejected: {reason}")
            }
            Ok(step) => match self.project_step(state, &situation, &step, &mut decision) {
                Some(filtered) => {
                    let (verification, command) = verify(
                        state,
                        &self.limits,
                        &situation,
                        &filtered,
                        &self.limits_hash,
                    );
                    if let Some(command) = command {
                        decision.verification = verification;
                        decision.outcome = Outcome::Command(command);
                        return decision;
                    }
                    let failures = verification.failures();
                    decision.rejected_verification = Some(verification);
                    format!("verifier rejected the filtered step: {failures:?}")
                }
                None => format!("solver status {:?}", decision.solver.status),
            },
        };
        self.fall_back(state, &situation, fallback_reason, &mut decision);
        decision
    }

    /// The tick QP this state and nominal step give, in Clarabel's types, with the settings
    /// the filter solves it with (for benchmarks of the raw solve); `None` if the state or the
    /// step is refused before any QP.
    pub fn tick_qp(
        &self,
        state: &FilterState,
        nominal: &[f64],
    ) -> Option<(ExportedQp, DefaultSettings<f64>)> {
        let situation = Situation::read(state, &self.limits).ok()?;
        let step = nominal_step(nominal).ok()?;
        let (problem, _) = self.tick_problem(state, &situation, &step, 0.0, false);
        Some((problem.export(), self.tick_solver.settings()?))
    }

    /// The chunk QP for this state and chunk, like [`Self::tick_qp`].
    pub fn chunk_qp(
        &self,
        state: &FilterState,
        nominal: &[Pose],
    ) -> Option<(ExportedQp, DefaultSettings<f64>)> {
        let situation = Situation::read(state, &self.limits).ok()?;
        check_chunk(nominal, &situation).ok()?;
        let (problem, _, _) = self.chunk_problem(state, &situation, nominal);
        Some((problem.export(), self.chunk_solver.settings()?))
    }

    /// The one-step QP for a nominal step and that step as QP variables. The reference
    /// orientation is the commanded one, so `δ_1` is exactly the step's rotation vector.
    /// `surface_correction_mm` tightens the surface-depth row (see [`Self::project_step`]).
    fn tick_problem(
        &self,
        state: &FilterState,
        situation: &Situation,
        step: &Step,
        surface_correction_mm: f64,
        near_forced: bool,
    ) -> (ConicProblem, Vec<f64>) {
        let references = [Reference {
            rotation: situation.commanded.rotation,
            from_start: Vector3::zeros(),
            step: Vector3::zeros(),
        }];
        let target = Target {
            position_mm: step.dp() * MM,
            rotation_mrad: step.dphi() * MM,
        };
        let problem = self
            .builder(
                state,
                situation,
                &references,
                surface_correction_mm,
                near_forced,
            )
            .build(&[target]);
        (problem, stack(&references, &[target]))
    }

    /// The chunk QP for a checked chunk, its reference orientations and the nominal as QP
    /// variables.
    fn chunk_problem(
        &self,
        state: &FilterState,
        situation: &Situation,
        nominal: &[Pose],
    ) -> (ConicProblem, Vec<Reference>, Vec<f64>) {
        let (references, targets) = chunk_references(situation, nominal);
        let problem = self
            .builder(state, situation, &references, 0.0, false)
            .build(&targets);
        let x = stack(&references, &targets);
        (problem, references, x)
    }

    /// Runs the tick QP; returns the filtered step if the solver gave a usable one.
    ///
    /// The surface-depth row is linear in the step (`d + n·Δp`), the skin is not. When the
    /// exact distance at the step's end falls short of the row's prediction by `e` and the
    /// margin left is within that error, the QP is solved again with the row tightened by `e`
    /// (at most [`SURFACE_RESOLVES`] times): the step the verifier then checks keeps the margin
    /// the barrier meant, instead of being refused for a fraction of a millimetre of curvature.
    /// Likewise a step that starts beyond the near distance but ends within it is solved again
    /// with the near-skin rows (one of those re-solves), as the verifier checks both ends.
    fn project_step(
        &mut self,
        state: &FilterState,
        situation: &Situation,
        step: &Step,
        decision: &mut Decision,
    ) -> Option<Step> {
        let mut correction_mm = 0.0;
        let mut near_forced = false;
        for attempt in 0..=SURFACE_RESOLVES {
            let (problem, nominal_x) =
                self.tick_problem(state, situation, step, correction_mm, near_forced);
            let (report, x) = solve_or_pass(&mut self.tick_solver, &problem, nominal_x);
            decision.solver = report;
            if !decision.solver.status.usable() {
                return None;
            }
            decision.constraints = step_reports(&problem, &x, 1).pop().unwrap_or_default();
            let filtered = if decision.solver.status == SolverStatus::NominalFeasible {
                *step
            } else {
                Step {
                    dp_m: [x[0] / MM, x[1] / MM, x[2] / MM],
                    dphi_rad: [x[3] / MM, x[4] / MM, x[5] / MM],
                }
            };
            // A step that starts beyond the near distance but ends within it gets the
            // near-skin limits the verifier will check: solved again with them.
            if attempt < SURFACE_RESOLVES
                && !near_forced
                && !situation.near_ahead(&self.limits, 1)
                && situation.step_ends_near(&self.limits, &filtered)
            {
                near_forced = true;
                continue;
            }
            match depth_shortfall_mm(situation, &self.limits, &filtered) {
                Some((short, margin_left))
                    if attempt < SURFACE_RESOLVES
                        && short > correction_mm
                        && margin_left < short =>
                {
                    correction_mm = short + SURFACE_CORRECTION_PAD_MM;
                }
                _ => {
                    decision.filtered = Some(filtered);
                    return Some(filtered);
                }
            }
        }
        // The last attempt always returns above.
        None
    }

    fn fall_back(
        &self,
        state: &FilterState,
        situation: &Situation,
        reason: String,
        decision: &mut Decision,
    ) {
        for kind in fallback::order(&self.limits, situation) {
            let step = fallback::candidate(kind, state, &self.limits, situation);
            let (verification, command) =
                verify(state, &self.limits, situation, &step, &self.limits_hash);
            decision.verification = verification;
            if let Some(command) = command {
                decision.fallback = Some(FallbackReport {
                    used: Some(kind),
                    reason,
                });
                decision.outcome = Outcome::Command(command);
                return;
            }
        }
        let failures = decision.verification.failures();
        decision.outcome = Outcome::SafeStop {
            reason: format!("{reason}; no fallback verified ({failures:?})"),
        };
        decision.fallback = Some(FallbackReport { used: None, reason });
    }

    fn builder<'a>(
        &'a self,
        state: &'a FilterState,
        situation: &'a Situation,
        references: &'a [Reference],
        surface_correction_mm: f64,
        near_forced: bool,
    ) -> PathBuilder<'a> {
        PathBuilder {
            state,
            limits: &self.limits,
            situation,
            references,
            weights: self.settings.weights(),
            surface_correction_mm,
            near_forced,
        }
    }

    /// Filters a whole chunk of absolute nominal poses against the current state: one sparse
    /// QP over all steps with per-step limits and speed and acceleration coupling.
    pub fn chunk(&mut self, state: &FilterState, nominal: &[Pose]) -> ChunkDecision {
        let mut decision = ChunkDecision {
            tick: state.tick,
            limits_hash: self.limits_hash.clone(),
            nominal_length: nominal.len(),
            nominal_rejected: None,
            solver: not_run(),
            filtered: None,
            margins: Vec::new(),
        };
        let situation = match Situation::read(state, &self.limits) {
            Ok(situation) => situation,
            Err(reason) => {
                decision.nominal_rejected = Some(format!("unusable state: {reason}"));
                return decision;
            }
        };
        if let Err(reason) = check_chunk(nominal, &situation) {
            decision.nominal_rejected = Some(reason);
            return decision;
        }
        let (problem, references, nominal_x) = self.chunk_problem(state, &situation, nominal);
        let (report, x) = solve_or_pass(&mut self.chunk_solver, &problem, nominal_x);
        decision.solver = report;
        if !decision.solver.status.usable() {
            return decision;
        }
        decision.margins = step_reports(&problem, &x, nominal.len())
            .into_iter()
            .enumerate()
            .map(|(step, constraints)| StepMargins { step, constraints })
            .collect();
        // A reduced-accuracy solve (the iteration cap) can leave a row broken. Each step would
        // still pass the tick filter and the verifier before it moved the arm, but a chunk
        // decision reports only steps whose every row holds: such a chunk is not used (its
        // margins stay in the log to show what broke).
        let broken = decision
            .margins
            .iter()
            .flat_map(|m| &m.constraints)
            .any(|c| c.margin.is_nan() || c.margin < -TIGHTEN);
        if broken {
            decision.solver.status = SolverStatus::Inaccurate;
            return decision;
        }
        decision.filtered = Some(if decision.solver.status == SolverStatus::NominalFeasible {
            nominal.to_vec()
        } else {
            chunk_poses(&situation, &references, &x)
        });
        decision
    }
}

/// Extra solves of the tick QP with a tightened surface-depth row.
const SURFACE_RESOLVES: usize = 2;
/// Added to a measured linearisation shortfall when tightening the row, mm.
const SURFACE_CORRECTION_PAD_MM: f64 = 1.0e-3;

/// How far the exact surface distance at the end of `step` falls short of the surface-depth
/// row's linear prediction, mm, with the exact depth margin left there, mm; `None` without a
/// surface or where the prediction is not too optimistic.
fn depth_shortfall_mm(situation: &Situation, limits: &Limits, step: &Step) -> Option<(f64, f64)> {
    let surface = situation.surface.as_ref()?;
    let (d, n) = (situation.distance_m?, situation.surface_normal?);
    let dp = step.dp();
    let predicted = d + n.dot(&dp);
    let exact = surface
        .query(&(situation.commanded.translation.vector + dp))
        .distance_m;
    let short = (predicted - exact) * MM;
    let margin_left = (exact + limits.workspace.max_indentation_m) * MM;
    (short > 0.0).then_some((short, margin_left))
}

fn not_run() -> SolverReport {
    SolverReport {
        status: SolverStatus::NotRun,
        iterations: 0,
        solve_time_s: 0.0,
    }
}

/// The nominal as QP variables: slack zero, and the turn bound `τ` its first step's turn
/// `|ω_1 + δ_1|` (mrad), raised by a part in 10¹² so that rounding never puts the nominal
/// outside `|ψ_1| <= τ`.
fn stack(references: &[Reference], targets: &[Target]) -> Vec<f64> {
    let mut x = Vec::with_capacity(columns(targets.len()));
    for t in targets {
        x.extend(t.position_mm.iter());
        x.extend(t.rotation_mrad.iter());
        x.push(0.0);
    }
    if let (Some(reference), Some(target)) = (references.first(), targets.first()) {
        let turn = reference.step * MM + target.rotation_mrad;
        x.push(turn.norm() * (1.0 + 1e-12));
    }
    x
}

/// If the nominal satisfies every row it is the QP's unique optimum (the objective is strictly
/// convex with its minimum there), so it passes unchanged without a solve.
fn solve_or_pass(
    solver: &mut CachedSolver,
    problem: &ConicProblem,
    nominal_x: Vec<f64>,
) -> (SolverReport, Vec<f64>) {
    if problem.is_feasible(&nominal_x) {
        return (
            SolverReport {
                status: SolverStatus::NominalFeasible,
                iterations: 0,
                solve_time_s: 0.0,
            },
            nominal_x,
        );
    }
    let result = solver.solve(problem);
    let usable = result.status.usable() && result.x.iter().all(|v| v.is_finite());
    let status = if usable || !result.status.usable() {
        result.status
    } else {
        SolverStatus::NumericalError
    };
    (
        SolverReport {
            status,
            iterations: result.iterations,
            solve_time_s: result.solve_time_s,
        },
        result.x,
    )
}

/// Validates a nominal step's shape and magnitude.
fn nominal_step(nominal: &[f64]) -> Result<Step, String> {
    let values: [f64; 6] = nominal
        .try_into()
        .map_err(|_| format!("expected 6 values, got {}", nominal.len()))?;
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(format!("value {i} is not finite"));
    }
    let step = Step::from_array(values);
    if step.dp().norm() > MAX_NOMINAL_STEP_M {
        return Err(format!(
            "translation {:.3} m exceeds {MAX_NOMINAL_STEP_M} m",
            step.dp().norm()
        ));
    }
    if step.dphi().norm() > std::f64::consts::PI {
        return Err("rotation exceeds pi".into());
    }
    Ok(step)
}

fn check_chunk(nominal: &[Pose], situation: &Situation) -> Result<(), String> {
    if nominal.is_empty() || nominal.len() > MAX_CHUNK_LENGTH {
        return Err(format!(
            "chunk length {} outside 1..={MAX_CHUNK_LENGTH}",
            nominal.len()
        ));
    }
    let p0 = situation.commanded.translation.vector;
    for (k, pose) in nominal.iter().enumerate() {
        if !pose.is_finite() {
            return Err(format!("pose {k} is not finite"));
        }
        if (Vector3::from(pose.position_m) - p0).norm() > MAX_CHUNK_REACH_M {
            return Err(format!("pose {k} is more than {MAX_CHUNK_REACH_M} m away"));
        }
    }
    Ok(())
}

/// Reference orientations: the nominal orientations rate-limited to the angular speed, and the
/// nominal targets relative to them.
fn chunk_references(situation: &Situation, nominal: &[Pose]) -> (Vec<Reference>, Vec<Target>) {
    let max_angle = situation.w_max_rad_s * situation.dt * (1.0 - 1e-3);
    let start = situation.commanded.rotation;
    let p0 = situation.commanded.translation.vector;
    let mut previous = start;
    let mut references = Vec::with_capacity(nominal.len());
    let mut targets = Vec::with_capacity(nominal.len());
    for pose in nominal {
        let wanted = UnitQuaternion::from_scaled_axis(Vector3::from(pose.rotation_vector_rad));
        let mut omega = (wanted * previous.inverse()).scaled_axis();
        let angle = omega.norm();
        if angle > max_angle {
            omega *= max_angle / angle;
        }
        let rotation = UnitQuaternion::from_scaled_axis(omega) * previous;
        references.push(Reference {
            rotation,
            from_start: (rotation * start.inverse()).scaled_axis(),
            step: omega,
        });
        targets.push(Target {
            position_mm: (Vector3::from(pose.position_m) - p0) * MM,
            rotation_mrad: (wanted * rotation.inverse()).scaled_axis() * MM,
        });
        previous = rotation;
    }
    (references, targets)
}

fn chunk_poses(situation: &Situation, references: &[Reference], x: &[f64]) -> Vec<Pose> {
    let p0 = situation.commanded.translation.vector;
    references
        .iter()
        .enumerate()
        .map(|(k, reference)| {
            let base = k * VARS_PER_STEP;
            let position = p0 + Vector3::new(x[base], x[base + 1], x[base + 2]) / MM;
            let delta = Vector3::new(x[base + 3], x[base + 4], x[base + 5]) / MM;
            let rotation = UnitQuaternion::from_scaled_axis(delta) * reference.rotation;
            Pose::from_isometry(&Isometry3::from_parts(
                Translation3::from(position),
                rotation,
            ))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decision::ConstraintKind;

    /// `0.5 x'Px + q'x`.
    fn objective(problem: &ConicProblem, x: &[f64]) -> f64 {
        (0..problem.n)
            .map(|i| 0.5 * problem.p_diag[i] * x[i] * x[i] + problem.q[i] * x[i])
            .sum()
    }

    /// Blocks left out of the solver because the speed cones keep them from binding change
    /// nothing: the recorded scan chunk (task 4, in contact and scanning, the arm's own
    /// Jacobian) solved with every block in the solver reaches the same optimum, and the
    /// left-out blocks hold at the answer without them.
    #[test]
    fn blocks_that_cannot_bind_leave_the_optimum_unchanged() {
        // A `safety_wire::FilterRequest` line; its fields are the core's own types.
        let request: serde_json::Value =
            serde_json::from_str(include_str!("../benches/scan_chunk_request.json")).unwrap();
        let field = |name: &str| request[name].clone();
        let state: FilterState = serde_json::from_value(field("state")).unwrap();
        let limits: Limits = serde_json::from_value(field("limits")).unwrap();
        let settings: FilterSettings = serde_json::from_value(field("settings")).unwrap();
        let nominal: Vec<Pose> = serde_json::from_value(request["nominal"]["chunk"].clone())
            .expect("the recorded request holds a chunk");
        let filter = SafetyFilter::new(limits, settings).unwrap();
        let situation = Situation::read(&state, &filter.limits).unwrap();
        let (pruned, _, _) = filter.chunk_problem(&state, &situation, &nominal);
        let left_out: Vec<_> = pruned.blocks.iter().filter(|b| !b.in_solver).collect();
        // Near the skin at 15 Hz the translation acceleration cones cannot bind (2 v_near dt
        // = 2 mm against a dt² = 2.2 mm), nor can walls half a metre away.
        for kind in [ConstraintKind::Acceleration, ConstraintKind::Workspace] {
            assert!(left_out.iter().any(|b| b.kind == kind), "{kind:?} stays in");
        }
        let mut full = pruned.clone();
        full.blocks.iter_mut().for_each(|b| b.in_solver = true);
        let solve = |problem: &ConicProblem| {
            let result = CachedSolver::new(10.0, 60).solve(problem);
            assert_eq!(result.status, SolverStatus::Solved);
            result.x
        };
        let (x_pruned, x_full) = (solve(&pruned), solve(&full));
        // Each answer meets Clarabel's relative gap tolerance, 1e-8 of the objective, and its
        // feasibility tolerance, 1e-8 of the data, so the two objectives agree to about 2e-8
        // of the objective; 1e-7 leaves room for the feasibility terms.
        let (f_pruned, f_full) = (objective(&pruned, &x_pruned), objective(&full, &x_full));
        assert!(
            (f_pruned - f_full).abs() <= 1e-7 * f_full.abs().max(1.0),
            "objective {f_pruned} without the left-out blocks, {f_full} with them"
        );
        for block in left_out {
            let margin = block.margin(&x_pruned);
            assert!(
                margin >= 0.0,
                "{:?} step {}: {margin}",
                block.kind,
                block.step
            );
        }
    }
}
