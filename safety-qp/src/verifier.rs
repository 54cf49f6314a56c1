//! The independent verifier: plain arithmetic on the final command, and the only code that can
//! mint a [`VerifiedCommand`].
//!
//! Why it is independent of the QP: it never looks at the QP's matrices, bounds, linearisations
//! or solution status. It takes the one step that would be sent, applies it exactly (`p + dp`,
//! `exp(dphi) R`), and re-derives each limit from the physical model: the predicted normal force
//! with both ends of the stiffness interval, the exact tilt of the rotated probe axis, the exact
//! surface distance at the new position, the workspace, the speed and acceleration of the step,
//! and the joint positions from a separate LU solve with the caller's Jacobian. A wrong row,
//! sign, unit or tightening in the QP therefore shows up here as a failed limit, not as an
//! unsafe command. It shares with the QP only the reading of the sensors ([`Situation`]).
//!
//! Recovery: where the current state already violates a state-dependent limit (the patient
//! breathed into the probe), a command passes that limit if it does not make it worse.

use crate::geometry::{Pose, Step, angle_between, probe_axis};
use crate::limits::Limits;
use crate::situation::Situation;
use crate::state::FilterState;
use nalgebra::{Isometry3, Vector3, Vector6};
use schemars::JsonSchema;
use serde::Serialize;

/// The limits the verifier checks (SI units in every margin).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum LimitKind {
    /// Every number of the command is finite.
    Finite,
    /// The measured state is fresh enough (s).
    Freshness,
    /// Translation speed (m per tick).
    Speed,
    /// Angular speed (rad per tick).
    AngularSpeed,
    /// Speed along the normal into tissue near the skin (m per tick).
    IntoTissue,
    /// Translational acceleration (m per tick^2).
    Acceleration,
    /// Angular acceleration (rad per tick^2).
    AngularAcceleration,
    /// Workspace box and half-spaces (m).
    Workspace,
    /// Depth below the registered surface (m).
    SurfaceDepth,
    /// Predicted normal contact force with either stiffness bound (N).
    ContactForce,
    /// Predicted lateral force with either stiffness bound (N).
    LateralForce,
    /// Probe tilt from the reference axis (rad).
    Tilt,
    /// Joint positions within limits minus margin (rad).
    Joints,
}

/// One limit's margin: non-negative means inside the limit.
#[derive(Clone, Debug, PartialEq, Serialize, JsonSchema)]
pub struct LimitMargin {
    /// The limit.
    pub limit: LimitKind,
    /// Margin after the command.
    pub margin: f64,
    /// Margin of the current state, for limits the state itself can violate.
    pub before: Option<f64>,
    /// Whether the limit passed (inside, or not worse than an already violated state).
    pub passed: bool,
}

/// The verifier's verdict on one command.
#[derive(Clone, Debug, PartialEq, Serialize, JsonSchema)]
pub struct Verification {
    /// Whether every limit passed.
    pub passed: bool,
    /// Every limit checked, in a fixed order.
    pub margins: Vec<LimitMargin>,
}

impl Verification {
    /// Limits that failed.
    pub fn failures(&self) -> Vec<LimitKind> {
        self.margins
            .iter()
            .filter(|m| !m.passed)
            .map(|m| m.limit)
            .collect()
    }

    /// A verdict for a state the verifier cannot use at all.
    pub(crate) fn unusable() -> Self {
        Self {
            passed: false,
            margins: vec![LimitMargin {
                limit: LimitKind::Finite,
                margin: f64::NEG_INFINITY,
                before: None,
                passed: false,
            }],
        }
    }
}

/// A command that passed the verifier. It cannot be built outside this module, so an
/// unverified command cannot reach the driver (DESIGN.md section 4). It is `Serialize` only:
/// deserialising one would be a way around the verifier.
#[derive(Clone, Debug, PartialEq, Serialize, JsonSchema)]
pub struct VerifiedCommand {
    tick: u64,
    step: Step,
    target: Pose,
    limits_hash: String,
}

impl VerifiedCommand {
    /// Tick the command belongs to.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// The verified step from the last commanded pose.
    pub fn step(&self) -> Step {
        self.step
    }

    /// Target TCP pose, base frame.
    pub fn target(&self) -> Pose {
        self.target
    }

    /// Target TCP pose as an isometry.
    pub fn target_pose(&self) -> Isometry3<f64> {
        self.target.to_isometry()
    }

    /// Hash of the limits it was verified against.
    pub fn limits_hash(&self) -> &str {
        &self.limits_hash
    }
}

/// Checks one step; returns the verdict and, if every limit passed, the command.
pub(crate) fn verify(
    state: &FilterState,
    limits: &Limits,
    situation: &Situation,
    step: &Step,
    limits_hash: &str,
) -> (Verification, Option<VerifiedCommand>) {
    if !step.to_array().iter().all(|v| v.is_finite()) {
        return (Verification::unusable(), None);
    }
    let checker = Checker {
        state,
        limits,
        s: situation,
        step,
    };
    let target = step.apply(&situation.commanded);
    let mut margins = vec![
        plain(LimitKind::Finite, 0.0),
        plain(
            LimitKind::Freshness,
            limits.timing.stale_state_s - state.measurement_age_s,
        ),
    ];
    margins.extend(checker.motion_limits());
    margins.extend(checker.state_limits(&target));
    let passed = margins.iter().all(|m| m.passed);
    let verification = Verification { passed, margins };
    let command = passed.then(|| VerifiedCommand {
        tick: state.tick,
        step: *step,
        target: Pose::from_isometry(&target),
        limits_hash: limits_hash.to_string(),
    });
    (verification, command)
}

struct Checker<'a> {
    state: &'a FilterState,
    limits: &'a Limits,
    s: &'a Situation,
    step: &'a Step,
}

impl Checker<'_> {
    /// Limits on the step itself: speed, into-tissue speed, acceleration.
    fn motion_limits(&self) -> Vec<LimitMargin> {
        let dt = self.s.dt;
        let dp = self.step.dp();
        let dphi = self.step.dphi();
        let previous = &self.state.previous_step;
        let mut margins = vec![
            plain(LimitKind::Speed, self.s.v_max_m_s * dt - dp.norm()),
            plain(
                LimitKind::AngularSpeed,
                self.s.w_max_rad_s * dt - dphi.norm(),
            ),
            plain(
                LimitKind::Acceleration,
                self.limits.acceleration.linear_m_s2 * dt * dt - (dp - previous.dp()).norm(),
            ),
            plain(
                LimitKind::AngularAcceleration,
                self.limits.acceleration.angular_rad_s2 * dt * dt - (dphi - previous.dphi()).norm(),
            ),
        ];
        if self.s.near {
            // Inward speed is the component of dp against the outward normal.
            let inward = -self.s.normal.dot(&dp);
            margins.push(plain(
                LimitKind::IntoTissue,
                self.limits.speed.into_tissue_m_s * dt - inward,
            ));
        }
        margins
    }

    /// Limits on where the step ends: workspace, surface, forces, tilt, joints.
    fn state_limits(&self, target: &Isometry3<f64>) -> Vec<LimitMargin> {
        let before_position = self.s.commanded.translation.vector;
        let after_position = target.translation.vector;
        let mut margins = vec![recovering(
            LimitKind::Workspace,
            self.workspace_margin(&before_position),
            self.workspace_margin(&after_position),
        )];
        if let Some(surface) = &self.s.surface {
            let depth = self.limits.workspace.max_indentation_m;
            margins.push(recovering(
                LimitKind::SurfaceDepth,
                surface.query(&before_position).distance_m + depth,
                surface.query(&after_position).distance_m + depth,
            ));
        }
        let measured = self.state.measured_pose.to_isometry().translation.vector;
        let displacement = after_position - measured;
        if self.s.near {
            margins.push(recovering(
                LimitKind::ContactForce,
                self.limits.force.hard_max_n - self.s.normal_force_n,
                self.limits.force.hard_max_n - self.worst_normal_force(&displacement),
            ));
        }
        if self.s.in_contact {
            margins.push(recovering(
                LimitKind::LateralForce,
                self.limits.force.lateral_max_n - self.s.lateral_force_n.norm(),
                self.limits.force.lateral_max_n - self.worst_lateral_force(&displacement),
            ));
        }
        let tilt_max = self.limits.tilt_max_rad();
        margins.push(recovering(
            LimitKind::Tilt,
            tilt_max - angle_between(&probe_axis(&self.s.commanded), &self.s.reference_axis),
            tilt_max - angle_between(&probe_axis(target), &self.s.reference_axis),
        ));
        margins.push(recovering(
            LimitKind::Joints,
            self.joint_margin(&self.s.q),
            self.joint_margin(&self.predicted_joints()),
        ));
        margins
    }

    /// Smallest distance inside the box and every keep-in half-space, m.
    fn workspace_margin(&self, p: &Vector3<f64>) -> f64 {
        let w = &self.limits.workspace;
        let mut margin = f64::INFINITY;
        for axis in 0..3 {
            margin = margin
                .min(w.max_m[axis] - p[axis])
                .min(p[axis] - w.min_m[axis]);
        }
        for plane in &w.keep_in {
            let normal = Vector3::from(plane.normal);
            margin = margin.min(plane.offset_m - normal.dot(p) / normal.norm());
        }
        margin
    }

    /// Spring model: `F_n' = F_n + k (-n · Δp)`, the larger over `k ∈ {k_lo, k_hi}`.
    fn worst_normal_force(&self, displacement: &Vector3<f64>) -> f64 {
        let indentation = -self.s.normal.dot(displacement);
        self.stiffness_ends()
            .map(|k| self.s.normal_force_n + k * indentation)
            .into_iter()
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// Tangential spring: `F_t' = F_t - k P_t Δp`; `|F_t'|` is convex in `k`, so its largest
    /// value over the interval is at one of the ends.
    fn worst_lateral_force(&self, displacement: &Vector3<f64>) -> f64 {
        let tangential = displacement - self.s.normal * self.s.normal.dot(displacement);
        self.stiffness_ends()
            .map(|k| (self.s.lateral_force_n - tangential * k).norm())
            .into_iter()
            .fold(0.0, f64::max)
    }

    fn stiffness_ends(&self) -> [f64; 2] {
        [
            self.state.stiffness.lower_n_m,
            self.state.stiffness.upper_n_m,
        ]
    }

    /// `q' = q + J⁻¹ [dp; dphi]`, by an LU solve (not the QP's explicit inverse).
    fn predicted_joints(&self) -> Vector6<f64> {
        let twist = Vector6::from(self.step.to_array());
        match self.s.jacobian.lu().solve(&twist) {
            Some(dq) => self.s.q + dq,
            None => Vector6::repeat(f64::NAN),
        }
    }

    fn joint_margin(&self, q: &Vector6<f64>) -> f64 {
        let mut margin = f64::INFINITY;
        for i in 0..6 {
            margin = margin
                .min(q[i] - self.s.q_lower[i])
                .min(self.s.q_upper[i] - q[i]);
        }
        if margin.is_nan() {
            f64::NEG_INFINITY
        } else {
            margin
        }
    }
}

fn plain(limit: LimitKind, margin: f64) -> LimitMargin {
    LimitMargin {
        limit,
        margin,
        before: None,
        passed: margin >= 0.0,
    }
}

fn recovering(limit: LimitKind, before: f64, after: f64) -> LimitMargin {
    let passed = after >= 0.0 || (before < 0.0 && after >= before);
    LimitMargin {
        limit,
        margin: after,
        before: Some(before),
        passed,
    }
}

/// The verifier's verdict on any step, without minting a command: for tests, safety campaigns
/// and audits that want to know whether a step would have passed. Errors are states that can
/// yield no motion at all.
pub fn check_step(
    state: &FilterState,
    limits: &Limits,
    step: &Step,
) -> Result<Verification, String> {
    let situation = Situation::read(state, limits)?;
    Ok(verify(state, limits, &situation, step, "").0)
}
