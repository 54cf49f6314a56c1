//! What the filter reports for every tick and every chunk. These records go into the audit log
//! and are compared bit for bit on replay (wall-clock fields excepted, see
//! `safety_wire::replay_view`).

use crate::geometry::{Pose, Step};
use crate::verifier::{Verification, VerifiedCommand};
use schemars::JsonSchema;
use serde::Serialize;

/// The constraint families of the QPs (DESIGN.md section 4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, JsonSchema, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum ConstraintKind {
    /// `|dp| <= v_max dt` (mm).
    Speed,
    /// `|dphi| <= w_max dt` (mrad).
    AngularSpeed,
    /// `|dp_k - dp_{k-1}| <= a_max dt^2` (mm).
    Acceleration,
    /// `|dphi_k - dphi_{k-1}| <= alpha_max dt^2` (mrad).
    AngularAcceleration,
    /// `-n·dp <= v_into dt` near the skin (mm).
    IntoTissue,
    /// Box and keep-in half-spaces `G p <= h` (mm).
    Workspace,
    /// Barrier on the depth below the registered surface (mm).
    SurfaceDepth,
    /// Barrier on the predicted normal force with both stiffness bounds (N).
    ContactForce,
    /// Soft minimum scanning force, with slack (N).
    ScanForce,
    /// Predicted lateral (shear) force cone, both stiffness bounds (N).
    LateralForce,
    /// Probe axis within the tilt cone about the reference axis, `θ_max - δ` near the skin
    /// for a normal bound `δ`.
    Tilt,
    /// Near the skin with no normal bound: sideways motion only braking, approach along the
    /// probe axis at most at the into-tissue speed (mm).
    NormalUnknownTranslation,
    /// Near the skin with no normal bound: turning only braking (mrad).
    NormalUnknownRotation,
    /// Centre of pressure outside the probe face: no push along the probe axis, no turn of
    /// the loaded edge inward beyond braking (mm).
    EdgeLoad,
    /// Linearised joint positions within limits minus margin (rad).
    Joints,
    /// Linearised joint step `|(J⁻¹ u_k)_i| <= q̇_max dt`, or braking from a faster previous
    /// step (rad).
    JointSpeed,
}

/// Solver outcome, mapped from Clarabel's and extended with our own cases.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SolverStatus {
    /// The nominal input already satisfies every row; it is the QP's optimum and no solve ran.
    NominalFeasible,
    /// Solved to full accuracy.
    Solved,
    /// Solved to reduced accuracy.
    AlmostSolved,
    /// A solution (of reduced accuracy, as a rule) that breaks a reported row past its
    /// tightening, that is the limit itself: not used.
    Inaccurate,
    /// Primal infeasible (the safe set is empty under the linearised model).
    Infeasible,
    /// Iteration limit reached.
    MaxIterations,
    /// Time limit reached.
    MaxTime,
    /// Numerical failure or lack of progress.
    NumericalError,
    /// The solver could not be set up.
    SetupFailed,
    /// No solve was attempted (bad state or bad nominal input).
    NotRun,
}

impl SolverStatus {
    pub(crate) fn from_clarabel(status: clarabel::solver::SolverStatus) -> Self {
        use clarabel::solver::SolverStatus as C;
        match status {
            C::Solved => Self::Solved,
            C::AlmostSolved => Self::AlmostSolved,
            C::PrimalInfeasible
            | C::AlmostPrimalInfeasible
            | C::DualInfeasible
            | C::AlmostDualInfeasible => Self::Infeasible,
            C::MaxIterations => Self::MaxIterations,
            C::MaxTime => Self::MaxTime,
            C::NumericalError | C::InsufficientProgress | C::CallbackTerminated | C::Unsolved => {
                Self::NumericalError
            }
        }
    }

    /// Whether the solution may be used (it still has to pass the verifier).
    pub fn usable(self) -> bool {
        matches!(
            self,
            Self::NominalFeasible | Self::Solved | Self::AlmostSolved
        )
    }
}

/// Solver facts for one QP.
#[derive(Clone, Debug, PartialEq, Serialize, JsonSchema)]
pub struct SolverReport {
    /// Outcome.
    pub status: SolverStatus,
    /// Interior-point iterations.
    pub iterations: u32,
    /// Clarabel's own solve time, s (wall clock: excluded from replay comparison).
    pub solve_time_s: f64,
}

/// One constraint's margin at the filtered solution, in the QP's units (see
/// [`ConstraintKind`]); non-negative means satisfied.
#[derive(Clone, Debug, PartialEq, Serialize, JsonSchema)]
pub struct ConstraintReport {
    /// Constraint family.
    pub kind: ConstraintKind,
    /// Smallest margin over the family's rows.
    pub margin: f64,
    /// Whether some row of the family is binding (margin within 1e-6 of zero).
    pub active: bool,
}

/// The two fallbacks of DESIGN.md section 4.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum FallbackKind {
    /// Come to rest: brake toward a zero step as fast as the acceleration limit allows.
    Hold,
    /// Back off along the probe axis (out of the patient) at limited speed.
    Retract,
}

/// Why a fallback replaced the filtered step.
#[derive(Clone, Debug, PartialEq, Serialize, JsonSchema)]
pub struct FallbackReport {
    /// Which fallback was sent (absent when none verified and the arm stops).
    pub used: Option<FallbackKind>,
    /// One-line reason.
    pub reason: String,
}

/// What goes to the driver.
#[derive(Clone, Debug, PartialEq, Serialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// A verified command.
    Command(VerifiedCommand),
    /// Nothing verified: the driver must stop the arm.
    SafeStop {
        /// One-line reason.
        reason: String,
    },
}

/// Everything decided at one tick.
#[derive(Clone, Debug, PartialEq, Serialize, JsonSchema)]
pub struct Decision {
    /// Tick number.
    pub tick: u64,
    /// Hash of the effective limits.
    pub limits_hash: String,
    /// The nominal step as given (untrusted; may be malformed).
    pub nominal: Vec<f64>,
    /// Why the nominal input was refused before the QP, if it was.
    pub nominal_rejected: Option<String>,
    /// The QP's step, when the solver produced a usable one.
    pub filtered: Option<Step>,
    /// Solver facts.
    pub solver: SolverReport,
    /// Margins of each constraint family at the filtered step.
    pub constraints: Vec<ConstraintReport>,
    /// Verifier verdict on the step actually sent (or on the last candidate tried).
    pub verification: Verification,
    /// Verifier verdict on the QP's filtered step when it was rejected and a fallback was
    /// tried instead (absent when the filtered step passed or no QP step was verified).
    pub rejected_verification: Option<Verification>,
    /// Fallback used instead of the filtered step, and why.
    pub fallback: Option<FallbackReport>,
    /// The command sent, or a safe stop.
    pub outcome: Outcome,
}

impl Decision {
    /// The verified command, if the outcome is one.
    pub fn command(&self) -> Option<&VerifiedCommand> {
        match &self.outcome {
            Outcome::Command(command) => Some(command),
            Outcome::SafeStop { .. } => None,
        }
    }

    /// Whether the filter changed the nominal step (or replaced it).
    pub fn intervened(&self) -> bool {
        self.fallback.is_some() || self.solver.status != SolverStatus::NominalFeasible
    }
}

/// Margins of one chunk step.
#[derive(Clone, Debug, PartialEq, Serialize, JsonSchema)]
pub struct StepMargins {
    /// Step index in the chunk (0-based).
    pub step: usize,
    /// Margins per constraint family.
    pub constraints: Vec<ConstraintReport>,
}

/// Everything decided for one chunk.
#[derive(Clone, Debug, PartialEq, Serialize, JsonSchema)]
pub struct ChunkDecision {
    /// Tick of the state the chunk was filtered against.
    pub tick: u64,
    /// Hash of the effective limits.
    pub limits_hash: String,
    /// Number of nominal poses given.
    pub nominal_length: usize,
    /// Why the chunk was refused before the QP, if it was.
    pub nominal_rejected: Option<String>,
    /// Solver facts.
    pub solver: SolverReport,
    /// Filtered absolute poses, one per nominal pose (absent when refused or not solved).
    pub filtered: Option<Vec<Pose>>,
    /// Per-step margins of the filtered chunk.
    pub margins: Vec<StepMargins>,
}
