//! The trusted safety core of the US-VLA supervisor (DESIGN.md section 4).
//!
//! Every step a policy proposes passes through here before it can reach the robot:
//!
//! 1. [`SafetyFilter::chunk`] projects a whole chunk of absolute poses into the safe set
//!    predicted from the current state: one sparse, banded Clarabel QP over all steps
//!    (per-step limits, speed and acceleration coupling between steps).
//! 2. [`SafetyFilter::tick`] re-filters the next step against the measured state with the same
//!    formulation at one step (module `path`; every constraint row carries its math).
//! 3. The independent verifier (module `verifier`) re-derives each limit from the physical
//!    model on the final command. Only it can construct a [`VerifiedCommand`], the one type the
//!    driver accepts, so an unverified command cannot reach the robot.
//! 4. When the QP fails, is slow or its answer does not verify, the fallbacks (hold, retract
//!    along the probe axis) are tried and verified in turn; if none verifies the decision is
//!    [`Outcome::SafeStop`].
//!
//! This crate must never depend on another crate of the project, never know which robot it
//! protects (joints, Jacobian and joint limits come from the caller), never relax a hard
//! limit, and never produce motion from a state or input it cannot read: those become a safe
//! stop. It is deterministic: the same inputs give bit-identical decisions (solve times
//! excepted), which audit replay relies on. It reads no file or wire format: the JSON-lines
//! protocol, the replay comparison and the limits' TOML are the `safety-wire` crate's.

mod decision;
mod fallback;
mod filter;
mod geometry;
mod limits;
mod path;
mod qp;
mod situation;
mod state;
mod stiffness;
mod surface;
mod verifier;

pub use decision::{
    ChunkDecision, ConstraintKind, ConstraintReport, Decision, FallbackKind, FallbackReport,
    Outcome, SolverReport, SolverStatus, StepMargins,
};
pub use filter::{FilterSettings, MAX_CHUNK_LENGTH, SafetyFilter};
pub use geometry::{Pose, Step, angle_between, probe_axis};
pub use limits::{
    AccelerationLimits, BarrierLimits, ForceLimits, HalfSpace, JointLimits, Limits, LimitsError,
    OrientationLimits, SpeedLimits, TimingLimits, WorkspaceLimits,
};
pub use qp::ExportedQp;
pub use situation::{MID_BAND_JOINTS_RAD, SINGULAR_JOINTS, singularity_band};
pub use state::{FilterState, JointState, NormalBound, StiffnessBounds, Wrench};
pub use stiffness::{StiffnessConfig, StiffnessError, StiffnessEstimator};
pub use surface::{BodySurface, HEIGHT_MAP_EDGE_BLEND_M, SurfaceError, SurfaceQuery, SurfaceSpec};
pub use verifier::{LimitKind, LimitMargin, Verification, VerifiedCommand, check_step};
