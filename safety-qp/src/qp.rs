//! A small builder for the filter's conic QPs and a Clarabel solver reused while the sparsity
//! pattern stays the same.
//!
//! Problem form (Clarabel's): minimise `0.5 x'Px + q'x` subject to `b - Ax ∈ K`, where `K` is a
//! product of a non-negative orthant (the linear rows, `a·x <= b`) and second-order cones
//! (`(t, v) ∈ SOC` means `t >= |v|`). `P` is diagonal here.
//!
//! The pattern changes only when a family starts or stops applying (contact, scanning,
//! nearing a wall); otherwise the cached solver is updated in place.
//!
//! Determinism: equilibration and presolve are off, so a reused solver holds no scaling learnt
//! from earlier data and gives the same bits as a fresh one on the same problem (tested).

use crate::decision::{ConstraintKind, SolverStatus};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SupportedConeT,
};

/// Sparse coefficients `(column, value)` of one row, each column at most once.
pub(crate) type Terms = Vec<(usize, f64)>;

/// One constraint row `a·x <= b` (or one coordinate of a cone), stored sparsely.
#[derive(Clone, Debug, Default)]
pub(crate) struct Row {
    entries: Terms,
    bound: f64,
}

impl Row {
    /// A row with bound `b` and no coefficients yet.
    pub(crate) fn with_bound(bound: f64) -> Self {
        Self {
            entries: Terms::new(),
            bound,
        }
    }

    /// A row `entries·x <= bound`; `entries` holds each column at most once.
    pub(crate) fn new(bound: f64, entries: Terms) -> Self {
        Self { entries, bound }
    }

    fn value(&self, x: &[f64]) -> f64 {
        self.entries.iter().map(|(c, a)| a * x[*c]).sum()
    }
}

/// A constraint block: one linear row or one second-order cone, tagged for reporting.
#[derive(Clone, Debug)]
pub(crate) struct Block {
    /// Which constraint and which step of the path it belongs to.
    pub(crate) kind: ConstraintKind,
    /// Step index within the path (0 for the tick filter).
    pub(crate) step: usize,
    /// Whether the block goes to the solver. Blocks that provably cannot bind anywhere inside
    /// the speed cones stay out of it (the optimum is the same without them) but are still
    /// reported and checked.
    pub(crate) in_solver: bool,
    /// Whether the block is a reported constraint (bounds on slack variables are not).
    pub(crate) reported: bool,
    rows: Vec<Row>,
    cone: bool,
}

impl Block {
    /// Slack of the block at `x`: `b - a·x` for a row, `t - |v|` for a cone (same units as
    /// the rows). Non-negative means satisfied.
    pub(crate) fn margin(&self, x: &[f64]) -> f64 {
        let mut slacks = self.rows.iter().map(|r| r.bound - r.value(x));
        let first = slacks.next().unwrap_or(0.0);
        if self.cone {
            first - slacks.map(|s| s * s).sum::<f64>().sqrt()
        } else {
            first
        }
    }
}

/// A conic QP under construction.
#[derive(Clone, Debug)]
pub(crate) struct ConicProblem {
    /// Number of variables.
    pub(crate) n: usize,
    /// Diagonal of `P`.
    pub(crate) p_diag: Vec<f64>,
    /// Linear cost `q`.
    pub(crate) q: Vec<f64>,
    /// Constraint blocks in insertion order.
    pub(crate) blocks: Vec<Block>,
}

impl ConicProblem {
    /// An unconstrained problem with `n` variables and zero cost.
    pub(crate) fn new(n: usize) -> Self {
        Self {
            n,
            p_diag: vec![0.0; n],
            q: vec![0.0; n],
            blocks: Vec::new(),
        }
    }

    /// Adds `0.5 * weight * (x[col] - target)^2` to the objective.
    pub(crate) fn track(&mut self, col: usize, weight: f64, target: f64) {
        self.p_diag[col] += weight;
        self.q[col] -= weight * target;
    }

    /// Scales the objective so that its largest linear coefficient is at most 1. A positive
    /// multiple of the objective has the same minimiser, so the answer does not change; but the
    /// constraints are of unit order by construction (mm, mrad, N), and an interior-point
    /// solver whose objective is of that order too needs far fewer iterations (a 50-step chunk
    /// with targets 100 mm away: 25 unscaled, 11 scaled).
    pub(crate) fn normalise_objective(&mut self) {
        let largest = self.q.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if largest.is_finite() && largest > 1.0 {
            let scale = 1.0 / largest;
            self.p_diag.iter_mut().for_each(|v| *v *= scale);
            self.q.iter_mut().for_each(|v| *v *= scale);
        }
    }

    /// Adds the linear constraint `a·x <= b`.
    pub(crate) fn linear(&mut self, kind: ConstraintKind, step: usize, in_solver: bool, row: Row) {
        self.push(kind, step, in_solver, true, vec![row], false);
    }

    /// Adds a bound on a slack variable: solved, never reported.
    pub(crate) fn slack_bound(&mut self, kind: ConstraintKind, step: usize, row: Row) {
        self.push(kind, step, true, false, vec![row], false);
    }

    /// Adds the cone `(t, v) ∈ SOC`, each coordinate given as a row's slack `b - a·x`.
    pub(crate) fn cone(
        &mut self,
        kind: ConstraintKind,
        step: usize,
        in_solver: bool,
        rows: Vec<Row>,
    ) {
        self.push(kind, step, in_solver, true, rows, true);
    }

    /// Adds the cone `(t, v) ∈ SOC` on an auxiliary variable: solved, never reported.
    pub(crate) fn slack_cone(&mut self, kind: ConstraintKind, step: usize, rows: Vec<Row>) {
        self.push(kind, step, true, false, rows, true);
    }

    fn push(
        &mut self,
        kind: ConstraintKind,
        step: usize,
        in_solver: bool,
        reported: bool,
        rows: Vec<Row>,
        cone: bool,
    ) {
        self.blocks.push(Block {
            kind,
            step,
            in_solver,
            reported,
            rows,
            cone,
        });
    }

    /// Whether `x` satisfies every block exactly (no tolerance).
    pub(crate) fn is_feasible(&self, x: &[f64]) -> bool {
        self.blocks.iter().all(|b| b.margin(x) >= 0.0)
    }

    /// Solver blocks in solver order: all linear rows first, then the cones in insertion order.
    fn ordered_blocks(&self) -> impl Iterator<Item = &Block> {
        let solved = self.blocks.iter().filter(|b| b.in_solver);
        solved
            .clone()
            .filter(|b| !b.cone)
            .chain(solved.filter(|b| b.cone))
    }

    fn assemble(&self) -> Assembled {
        let mut b = Vec::new();
        let mut cones = Vec::new();
        let mut linear_rows = 0;
        let mut colptr = vec![0usize; self.n + 1];
        let solver_rows = || self.ordered_blocks().flat_map(|block| block.rows.iter());
        for block in self.ordered_blocks() {
            if block.cone {
                cones.push(block.rows.len());
            } else {
                linear_rows += 1;
            }
        }
        // Compressed columns by counting: entries per column, their starts, then each row's
        // entries in row order, so that every column's rows come out ascending (a row holds
        // each column at most once, see `Row::new`).
        for row in solver_rows() {
            b.push(row.bound);
            for (c, _) in &row.entries {
                colptr[c + 1] += 1;
            }
        }
        for c in 0..self.n {
            colptr[c + 1] += colptr[c];
        }
        let nnz = colptr[self.n];
        let mut next = colptr.clone();
        let mut rowval = vec![0usize; nnz];
        let mut nzval = vec![0.0; nnz];
        for (r, row) in solver_rows().enumerate() {
            for (c, v) in &row.entries {
                rowval[next[*c]] = r;
                nzval[next[*c]] = *v;
                next[*c] += 1;
            }
        }
        let m = b.len();
        let a = CscMatrix::new(m, self.n, colptr, rowval, nzval);
        let p = CscMatrix::new(
            self.n,
            self.n,
            (0..=self.n).collect(),
            (0..self.n).collect(),
            self.p_diag.clone(),
        );
        Assembled {
            p,
            a,
            b,
            linear_rows,
            cones,
        }
    }
}

/// A filter QP in Clarabel's own types, for benchmarks and offline inspection.
pub struct ExportedQp {
    /// Quadratic cost (upper triangle, diagonal here).
    pub p: CscMatrix<f64>,
    /// Linear cost.
    pub q: Vec<f64>,
    /// Constraint matrix.
    pub a: CscMatrix<f64>,
    /// Constraint bounds.
    pub b: Vec<f64>,
    /// Cones in row order.
    pub cones: Vec<SupportedConeT<f64>>,
}

impl ConicProblem {
    /// The problem in Clarabel's types.
    pub(crate) fn export(&self) -> ExportedQp {
        let assembled = self.assemble();
        let cones = assembled.cone_list();
        ExportedQp {
            p: assembled.p,
            q: self.q.clone(),
            a: assembled.a,
            b: assembled.b,
            cones,
        }
    }
}

struct Assembled {
    p: CscMatrix<f64>,
    a: CscMatrix<f64>,
    b: Vec<f64>,
    linear_rows: usize,
    cones: Vec<usize>,
}

impl Assembled {
    fn signature(&self) -> Signature {
        Signature {
            n: self.a.n,
            m: self.a.m,
            colptr: self.a.colptr.clone(),
            rowval: self.a.rowval.clone(),
            linear_rows: self.linear_rows,
            cones: self.cones.clone(),
        }
    }

    fn cone_list(&self) -> Vec<SupportedConeT<f64>> {
        let mut cones = Vec::with_capacity(self.cones.len() + 1);
        if self.linear_rows > 0 {
            cones.push(SupportedConeT::NonnegativeConeT(self.linear_rows));
        }
        cones.extend(
            self.cones
                .iter()
                .map(|&d| SupportedConeT::SecondOrderConeT(d)),
        );
        cones
    }
}

#[derive(Clone, PartialEq, Debug)]
struct Signature {
    n: usize,
    m: usize,
    colptr: Vec<usize>,
    rowval: Vec<usize>,
    linear_rows: usize,
    cones: Vec<usize>,
}

/// Result of one solve.
#[derive(Clone, Debug)]
pub(crate) struct SolveResult {
    pub(crate) status: SolverStatus,
    pub(crate) x: Vec<f64>,
    pub(crate) iterations: u32,
    pub(crate) solve_time_s: f64,
}

/// Clarabel with its last sparsity pattern, reused when the next problem has the same one.
pub(crate) struct CachedSolver {
    time_limit_s: f64,
    max_iterations: u32,
    cached: Option<(Signature, DefaultSolver<f64>)>,
}

impl CachedSolver {
    /// A cache for solves limited to `time_limit_s` seconds and `max_iterations` iterations.
    pub(crate) fn new(time_limit_s: f64, max_iterations: u32) -> Self {
        Self {
            time_limit_s,
            max_iterations,
            cached: None,
        }
    }

    /// The settings every filter solve uses (also for benchmarks of the raw solve).
    pub(crate) fn settings(&self) -> Option<DefaultSettings<f64>> {
        DefaultSettingsBuilder::default()
            .verbose(false)
            .time_limit(self.time_limit_s)
            .max_iter(self.max_iterations)
            .equilibrate_enable(false)
            .presolve_enable(false)
            .input_sparse_dropzeros(false)
            // Our problems are scaled to unit order by construction (mm, mrad, N), so the
            // factorisation is accurate without refinement, which costs half the solve time;
            // every answer is re-checked by the verifier anyway.
            .iterative_refinement_enable(false)
            .build()
            .ok()
    }

    /// Solves the problem, reusing the solver if the pattern matches.
    pub(crate) fn solve(&mut self, problem: &ConicProblem) -> SolveResult {
        let assembled = problem.assemble();
        let signature = assembled.signature();
        let reused = match &mut self.cached {
            Some((cached_signature, solver)) if *cached_signature == signature => solver
                .update_P(&assembled.p.nzval)
                .and_then(|_| solver.update_q(&problem.q))
                .and_then(|_| solver.update_A(&assembled.a.nzval))
                .and_then(|_| solver.update_b(&assembled.b))
                .is_ok(),
            _ => false,
        };
        if !reused {
            self.cached = None;
            let Some(settings) = self.settings() else {
                return SolveResult::failed(problem.n, SolverStatus::SetupFailed);
            };
            match DefaultSolver::new(
                &assembled.p,
                &problem.q,
                &assembled.a,
                &assembled.b,
                &assembled.cone_list(),
                settings,
            ) {
                Ok(solver) => self.cached = Some((signature, solver)),
                Err(_) => return SolveResult::failed(problem.n, SolverStatus::SetupFailed),
            }
        }
        let Some((_, solver)) = self.cached.as_mut() else {
            return SolveResult::failed(problem.n, SolverStatus::SetupFailed);
        };
        solver.solve();
        let solution = &solver.solution;
        SolveResult {
            status: SolverStatus::from_clarabel(solution.status),
            x: solution.x.clone(),
            iterations: solution.iterations,
            solve_time_s: solution.solve_time,
        }
    }
}

impl SolveResult {
    fn failed(n: usize, status: SolverStatus) -> Self {
        Self {
            status,
            x: vec![f64::NAN; n],
            iterations: 0,
            solve_time_s: 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// min (x0 - 3)^2 + (x1 - 4)^2 subject to |x| <= 1 and x0 <= 0.5: the projection of (3, 4).
    fn toy(target_scale: f64) -> ConicProblem {
        let mut p = ConicProblem::new(2);
        p.track(0, 1.0, 3.0 * target_scale);
        p.track(1, 1.0, 4.0 * target_scale);
        let radius = Row::new(1.0, vec![(0, 0.0)]);
        let c0 = Row::new(0.0, vec![(0, -1.0)]);
        let c1 = Row::new(0.0, vec![(1, -1.0)]);
        p.cone(ConstraintKind::Speed, 0, true, vec![radius, c0, c1]);
        p.linear(
            ConstraintKind::Workspace,
            0,
            true,
            Row::new(0.5, vec![(0, 1.0)]),
        );
        p
    }

    #[test]
    fn solves_a_projection_onto_a_ball_and_a_half_space() {
        let mut solver = CachedSolver::new(1.0, 100);
        let result = solver.solve(&toy(1.0));
        assert_eq!(result.status, SolverStatus::Solved);
        assert!(
            (result.x[0] - 0.5).abs() < 1e-6 && (result.x[1] - 0.75f64.sqrt()).abs() < 1e-6,
            "{:?}",
            result.x
        );
        assert!(!toy(1.0).is_feasible(&[3.0, 4.0]));
        assert!(toy(1.0).is_feasible(&[0.1, 0.1]));
    }

    #[test]
    fn normalising_the_objective_keeps_the_answer() {
        // Targets 100 times further away: the projection is the same point, with the
        // objective scaled to unit order or not.
        let far = toy(100.0);
        let mut normalised = far.clone();
        normalised.normalise_objective();
        assert!(normalised.q.iter().all(|v| v.abs() <= 1.0 + 1e-12));
        let a = CachedSolver::new(1.0, 100).solve(&far);
        let b = CachedSolver::new(1.0, 100).solve(&normalised);
        assert_eq!(a.status, SolverStatus::Solved);
        assert_eq!(b.status, SolverStatus::Solved);
        for (x, y) in a.x.iter().zip(&b.x) {
            assert!((x - y).abs() < 1e-6, "{:?} vs {:?}", a.x, b.x);
        }
        // Already of unit order: untouched.
        let mut near = toy(0.1);
        let before = near.q.clone();
        near.normalise_objective();
        assert_eq!(near.q, before);
    }

    #[test]
    fn a_reused_solver_gives_the_bits_of_a_fresh_one() {
        let mut reused = CachedSolver::new(1.0, 100);
        reused.solve(&toy(1.0));
        reused.solve(&toy(-2.0));
        let again = reused.solve(&toy(0.7));
        let fresh = CachedSolver::new(1.0, 100).solve(&toy(0.7));
        assert_eq!(again.x, fresh.x);
        assert_eq!(again.iterations, fresh.iterations);
    }
}
