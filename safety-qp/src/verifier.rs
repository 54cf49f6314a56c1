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
//! unsafe command. It shares with the QP only the reading of the sensors ([`Situation`]), and
//! even from that it does not take the contact flags: whether the skin is close enough for the
//! into-tissue, contact-force, lateral-force and normal-bound checks it decides itself, from the
//! measured force's magnitude and its own exact surface queries (see [`Checker::skin_within`]).
//!
//! Recovery: where the current state already violates a state-dependent limit (the patient
//! breathed into the probe), a command passes that limit if it does not make it worse.
//!
//! Fail closed: every margin is a plain minimum in which any NaN gives NaN ([`min_margin`]),
//! and a NaN margin never passes, whether after the step or before it.

use crate::geometry::{Pose, Step, angle_between, probe_axis};
use crate::limits::Limits;
use crate::situation::Situation;
use crate::state::{FilterState, NormalBound};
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
    /// Probe tilt from the reference axis (rad), near the skin within `θ_max - δ` of the
    /// skin-normal estimate for a normal bound `δ`.
    Tilt,
    /// Near the skin with no normal bound: translation only along the current probe axis,
    /// approaching at most at the into-tissue speed; sideways motion may only brake (m per
    /// tick).
    NormalUnknownTranslation,
    /// Near the skin with no normal bound: no rotation beyond braking (rad per tick).
    NormalUnknownRotation,
    /// Centre of pressure inside the probe face (m); while it is outside, no step may push
    /// the probe in along its axis or turn the loaded edge further in.
    EdgeLoad,
    /// Joint positions within limits minus margin (rad).
    Joints,
    /// Joint speeds within `joints.max_speed_rad_s` (rad per tick); a step after a faster one
    /// may only be slower.
    JointSpeed,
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
    /// The margin of one limit, if it was checked.
    pub fn margin(&self, limit: LimitKind) -> Option<&LimitMargin> {
        self.margins.iter().find(|m| m.limit == limit)
    }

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

/// What a step may still do in a direction it must not move in (sideways or turning with an
/// unknown normal, turning the loaded edge in), m or rad per tick: the rounding of a step that
/// means to stand still, far below anything physical. At 15 Hz it adds up to at most 0.54 mm
/// and 0.03 degrees over an hour; the QP's rows keep `TIGHTEN` (1e-9 in SI units) inside it.
pub(crate) const STILL_PER_TICK: f64 = 1.0e-8;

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
    let target = step.apply(&situation.commanded);
    // The isometry itself, not its rotation vector: a NaN quaternion has no axis, and its
    // rotation vector would read as zero.
    let target_finite = target.translation.vector.iter().all(|v| v.is_finite())
        && target.rotation.coords.iter().all(|v| v.is_finite());
    if !target_finite {
        return (Verification::unusable(), None);
    }
    let checker = Checker::new(state, limits, situation, step, &target);
    let mut margins = vec![
        plain(LimitKind::Finite, 0.0),
        plain(
            LimitKind::Freshness,
            limits.timing.stale_state_s - state.measurement_age_s,
        ),
    ];
    margins.extend(checker.motion_limits());
    margins.extend(checker.state_limits(&target));
    margins.extend(checker.edge_limit());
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
    /// Exact signed surface distance before and after the step, m, when a surface is known.
    distances_m: Option<(f64, f64)>,
}

impl<'a> Checker<'a> {
    fn new(
        state: &'a FilterState,
        limits: &'a Limits,
        s: &'a Situation,
        step: &'a Step,
        target: &Isometry3<f64>,
    ) -> Self {
        let distances_m = s.surface.as_ref().map(|surface| {
            (
                surface.query(&s.commanded.translation.vector).distance_m,
                surface.query(&target.translation.vector).distance_m,
            )
        });
        Self {
            state,
            limits,
            s,
            step,
            distances_m,
        }
    }

    /// Whether the skin may be within `distance_m` of the probe during the step, from the raw
    /// state: a measured force of at least the contact threshold in any direction, no known
    /// surface, or either end of the step within `distance_m` of the surface (NaN counts as
    /// within). A mesh's distance is 1-Lipschitz, so along the straight step it stays above
    /// `(d_before + d_after - |dp|) / 2`: with both ends beyond the near distance (20 mm) and
    /// a step the speed limit passes (at most 3.3 mm) the probe cannot touch the skin. A height
    /// map's first-order distance is not: it jumps where the bilinear slope does, between cells
    /// (by a factor of up to 1.7 on a flank whose slope goes from 0.8 to 2 across one cell).
    fn skin_within(&self, distance_m: f64) -> bool {
        let force_n = Vector3::from(self.state.measured_wrench.force_n).norm();
        let within = |d: f64| d.is_nan() || d <= distance_m;
        force_n.is_nan()
            || force_n >= self.limits.force.contact_threshold_n
            || self
                .distances_m
                .is_none_or(|(before, after)| within(before) || within(after))
    }

    /// Whether near-skin limits apply: the skin may be within the near distance.
    fn near_skin(&self) -> bool {
        self.skin_within(self.limits.speed.near_distance_m)
    }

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
        if self.near_skin() {
            // Inward speed is the component of dp against the outward normal: about the
            // estimate `-n̂·dp`, about the true normal at most `|dp| 2 sin(δ/2)` more for the
            // normal's error bound δ at the step's travel, and never more than `|dp|` (an
            // unknown bound allows no sideways motion instead: `unknown_normal_limits`).
            let about_estimate = -self.s.normal.dot(&dp);
            let inward = min_margin([dp.norm(), about_estimate + self.normal_chord() * dp.norm()]);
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
        if let Some((before, after)) = self.distances_m {
            let depth = self.limits.workspace.max_indentation_m;
            margins.push(recovering(
                LimitKind::SurfaceDepth,
                before + depth,
                after + depth,
            ));
        }
        let measured_pose = self.state.measured_pose.to_isometry();
        let displacement = after_position - measured_pose.translation.vector;
        // The exact angle of the turn from the measured orientation to the target's.
        let turn_rad = target.rotation.angle_to(&measured_pose.rotation);
        let f = &self.limits.force;
        if self.near_skin() {
            margins.push(recovering(
                LimitKind::ContactForce,
                f.hard_max_n - self.s.normal_force_n - self.s.hidden_normal_force_n,
                min_margin(
                    self.stiffness_ends()
                        .map(|k| f.hard_max_n - self.normal_force(k, &displacement, turn_rad)),
                ),
            ));
        }
        if self.skin_within(0.0) {
            margins.push(recovering(
                LimitKind::LateralForce,
                f.lateral_max_n
                    - self.s.lateral_force_n.norm()
                    - self.s.hidden_shear_n
                    - self.s.friction_swing_n,
                min_margin(
                    self.stiffness_ends()
                        .map(|k| f.lateral_max_n - self.lateral_force(k, &displacement, turn_rad)),
                ),
            ));
        }
        margins.extend(self.tilt_limits(target));
        margins.push(recovering(
            LimitKind::Joints,
            self.joint_margin(&self.s.q),
            self.joint_margin(&self.predicted_joints()),
        ));
        // Joint step per tick, `J⁻¹ [dp; dφ]`, of the previous step and of this one.
        let joint_step_max = self.limits.joints.max_speed_rad_s * self.s.dt;
        let speed_margin = |step: &Step| match self.joint_step(step) {
            Some(dq) => joint_step_max - dq.amax(),
            None => f64::NAN,
        };
        margins.push(recovering(
            LimitKind::JointSpeed,
            speed_margin(&self.state.previous_step),
            speed_margin(self.step),
        ));
        margins
    }

    /// Tilt from the reference axis `r`: `θ_limit - ∠(z, r)` before and after. Near the skin
    /// `θ_limit = θ_max - δ` with `δ = error + growth |p_target - p_commanded|` (exact travel of
    /// the step), so that `∠(z, n) <= ∠(z, n̂) + ∠(n̂, n) <= θ_max` for the true normal; before
    /// the step the travel is zero. Where no cone is left (unknown bound, or `δ >= θ_max`)
    /// the cone about the estimate stays at `θ_max` and the step may not turn the probe or
    /// move it sideways (see [`Self::unknown_normal_limits`]). Far from the skin `δ = 0`.
    fn tilt_limits(&self, target: &Isometry3<f64>) -> Vec<LimitMargin> {
        let r = &self.s.reference_axis;
        let tilt_before = angle_between(&probe_axis(&self.s.commanded), r);
        let tilt_after = angle_between(&probe_axis(target), r);
        let tilt_max = self.limits.tilt_max_rad();
        let bound = if self.near_skin() {
            self.state.normal_bound
        } else {
            NormalBound::Exact
        };
        let travel_m = self.step.dp().norm();
        match (
            bound.tilt_limit_rad(tilt_max, 0.0),
            bound.tilt_limit_rad(tilt_max, travel_m),
        ) {
            (Some(before), Some(after)) => vec![recovering(
                LimitKind::Tilt,
                before - tilt_before,
                after - tilt_after,
            )],
            _ => {
                let mut margins = vec![recovering(
                    LimitKind::Tilt,
                    tilt_max - tilt_before,
                    tilt_max - tilt_after,
                )];
                margins.extend(self.unknown_normal_limits());
                margins
            }
        }
    }

    /// Near the skin without a normal bound: with `z` the current probe axis and `P dp =
    /// dp - z (z·dp)` the sideways part of a step,
    /// - translation: `|P dp| <= max(ε, |P dp_prev|)` and `z·dp <= max(ε, z·dp_prev)` (an
    ///   approach may only brake: touching skin whose normal is unknown could be at any tilt;
    ///   retract freely);
    /// - rotation: `|dphi| <= max(ε, |dphi_prev|)`,
    ///
    /// with `ε` = [`STILL_PER_TICK`]. Sideways motion and turning may only brake (never grow),
    /// so that the fallbacks, which brake at the acceleration limit, verify from a moving
    /// state; the QP brakes them to rest.
    fn unknown_normal_limits(&self) -> [LimitMargin; 2] {
        let z = probe_axis(&self.s.commanded);
        let sideways = |dp: Vector3<f64>| (dp - z * z.dot(&dp)).norm();
        let dp = self.step.dp();
        let previous = &self.state.previous_step;
        [
            plain(
                LimitKind::NormalUnknownTranslation,
                min_margin([
                    STILL_PER_TICK.max(sideways(previous.dp())) - sideways(dp),
                    STILL_PER_TICK.max(z.dot(&previous.dp())) - z.dot(&dp),
                ]),
            ),
            plain(
                LimitKind::NormalUnknownRotation,
                STILL_PER_TICK.max(previous.dphi().norm()) - self.step.dphi().norm(),
            ),
        ]
    }

    /// Edge loading, a state limit on the measured centre of pressure `r` (its offset from the
    /// face centre in the face plane, see [`crate::situation::centre_of_pressure_m`]): margin
    /// `e_max - |r|` while the axial force is at least the contact threshold. The moment after
    /// a step cannot be predicted without a contact model, so the margin after the step is the
    /// margin before; outside the face it is that less how far the step pushes the probe in along its axis `z`
    /// (`z·dp`, beyond [`STILL_PER_TICK`]) or turns the loaded edge point in (`z·(dphi × r) =
    /// dphi·(r × z)`, beyond the previous step's, so that braking passes). Recovering form:
    /// with the centre of pressure outside the face only steps that do neither pass.
    fn edge_limit(&self) -> Option<LimitMargin> {
        let r = self.s.centre_of_pressure_m?;
        let z = &self.s.face_axis;
        let before = self.limits.force.edge_cop_max_m - r.norm();
        let turn = |dphi: Vector3<f64>| dphi.dot(&r.cross(z));
        let push_m = z.dot(&self.step.dp()) - STILL_PER_TICK;
        let turn_m =
            turn(self.step.dphi()) - STILL_PER_TICK.max(turn(self.state.previous_step.dphi()));
        let after = if before >= 0.0 {
            before
        } else {
            before + min_margin([-push_m, -turn_m, 0.0])
        };
        Some(recovering(LimitKind::EdgeLoad, before, after))
    }

    /// Smallest distance inside the box and every keep-in half-space, m.
    fn workspace_margin(&self, p: &Vector3<f64>) -> f64 {
        let w = &self.limits.workspace;
        let walls = (0..3).flat_map(|axis| [w.max_m[axis] - p[axis], p[axis] - w.min_m[axis]]);
        let planes = w.keep_in.iter().map(|plane| {
            let normal = Vector3::from(plane.normal);
            plane.offset_m - normal.dot(p) / normal.norm()
        });
        min_margin(walls.chain(planes))
    }

    /// Spring model about the true normal: `F_n' = F_n + H + k (-n̂·Δp + c |Δp|) + k a θ` for
    /// a step that moves the TCP by `Δp` and turns the probe by the angle `θ` from where the
    /// force was measured: no point of a face of radius `a` (`force.face_radius_m`) travels
    /// into the tissue by more than `-n·Δp + a θ`; the true normal `n` is within δ of the
    /// estimate `n̂`, so `-n·Δp <= -n̂·Δp + c |Δp|` with the chord `c = 2 sin(δ/2)` (δ at the
    /// step's travel), and the measured force's component along it exceeds `F_n` by at most
    /// `H` (`hidden_normal_force_n`).
    fn normal_force(&self, k: f64, displacement: &Vector3<f64>, turn_rad: f64) -> f64 {
        let chord = self.normal_chord();
        self.s.normal_force_n
            + self.s.hidden_normal_force_n
            + k * (-self.s.normal.dot(displacement)
                + chord * displacement.norm()
                + self.limits.force.face_radius_m * turn_rad)
    }

    /// The chord between the estimate and the true normal at the step's travel
    /// ([`NormalBound::chord`]); an unknown bound counts as none, since its own limits allow
    /// no sideways motion and only a slow approach.
    fn normal_chord(&self) -> f64 {
        self.state
            .normal_bound
            .chord(self.step.dp().norm())
            .unwrap_or(0.0)
    }

    /// The shear after a step, Coulomb's law on the face ([`Situation`]): the pressure on the
    /// face keeps its direction in the probe's frame, so pressing in brings the force's shear
    /// share with it (`F_t / F_n` per newton, `shear_per_normal_n`), while pulling out takes
    /// none away; a turn by `θ` from the measured orientation presses no point of a face of
    /// radius `a` in by more than `a θ` and turns the force by `θ`; and the friction, which
    /// carries any pull of a face that sticks, is at most `μ` times the pressure before and
    /// after the step in any direction: `2 μ |P|`, plus `μ / cos θ_max` per newton pressed in
    /// or less `μ` per newton released. So `|F_t'| <= |F_t + (F_t / F_n) max(ΔF_n, 0)| + (k a
    /// (1 + μ / cos θ_max) + |F|) θ + 2 μ |P| + friction(ΔF_n)` with `ΔF_n = -k n·Δp`, plus the
    /// shear the normal's error may hide (`hidden_shear_n`). For one step the sign of `ΔF_n`
    /// does not depend on `k`, so the bound is a norm of an affine function of `k` plus an
    /// affine function of `k`, convex: its largest value over the interval is at one of the
    /// ends.
    fn lateral_force(&self, k: f64, displacement: &Vector3<f64>, turn_rad: f64) -> f64 {
        // Pressing in brings the shear share of the force with it; pulling out brings none
        // back (NaN stays NaN).
        let normal_change = -k * self.s.normal.dot(displacement);
        let (pressed_in, friction_change) = if normal_change < 0.0 {
            (0.0, self.s.friction_per_released_n * normal_change)
        } else {
            (normal_change, self.s.friction_per_pressed_n * normal_change)
        };
        let face_n_per_rad = k * self.limits.force.face_radius_m;
        (self.s.lateral_force_n + self.s.shear_per_normal_n * pressed_in).norm()
            + (face_n_per_rad * (1.0 + self.s.friction_per_pressed_n) + self.s.force_magnitude_n)
                * turn_rad
            + self.s.friction_swing_n
            + friction_change
            + self.s.hidden_shear_n
    }

    fn stiffness_ends(&self) -> [f64; 2] {
        [
            self.state.stiffness.lower_n_m,
            self.state.stiffness.upper_n_m,
        ]
    }

    /// `q' = q + J⁻¹ [dp; dphi]`, by an LU solve (not the QP's explicit inverse); NaN where the
    /// solve fails.
    fn predicted_joints(&self) -> Vector6<f64> {
        match self.joint_step(self.step) {
            Some(dq) => self.s.q + dq,
            None => Vector6::repeat(f64::NAN),
        }
    }

    /// The joint motion of `step` to first order, `J⁻¹ [dp; dφ]`, rad; none where the
    /// Jacobian is singular or the result is not finite.
    fn joint_step(&self, step: &Step) -> Option<Vector6<f64>> {
        let twist = Vector6::from(step.to_array());
        self.s
            .jacobian
            .lu()
            .solve(&twist)
            .filter(|dq| dq.iter().all(|v| v.is_finite()))
    }

    /// Smallest distance inside the shrunk joint limits, rad; NaN for a non-finite `q`.
    fn joint_margin(&self, q: &Vector6<f64>) -> f64 {
        if !q.iter().all(|v| v.is_finite()) {
            return f64::NAN;
        }
        min_margin((0..6).flat_map(|i| [q[i] - self.s.q_lower[i], self.s.q_upper[i] - q[i]]))
    }
}

/// The smallest of `margins` (`+∞` for none), NaN if any is NaN: unlike `f64::min`, which
/// drops a NaN operand, a margin that cannot be computed never looks satisfied.
pub(crate) fn min_margin(margins: impl IntoIterator<Item = f64>) -> f64 {
    margins.into_iter().fold(f64::INFINITY, |smallest, margin| {
        if smallest.is_nan() || margin.is_nan() {
            f64::NAN
        } else {
            smallest.min(margin)
        }
    })
}

fn plain(limit: LimitKind, margin: f64) -> LimitMargin {
    LimitMargin {
        limit,
        margin,
        before: None,
        passed: margin >= 0.0,
    }
}

/// A state limit: passes inside the limit, or, from a state already outside it, when the step
/// does not make it worse. A NaN on either side fails (NaN compares false), and so does an
/// infinitely violated margin: `-∞ >= -∞` must not count as "not worse".
fn recovering(limit: LimitKind, before: f64, after: f64) -> LimitMargin {
    let passed = !before.is_nan()
        && (after >= 0.0 || (before < 0.0 && after >= before && after > f64::NEG_INFINITY));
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose;
    use crate::state::{JointState, StiffnessBounds, Wrench};
    use crate::surface::SurfaceSpec;

    const SKIN_Z: f64 = 0.2;

    /// A probe pointing straight down at `height` m above a flat skin at `SKIN_Z`, at rest,
    /// identity Jacobian, exact normal.
    fn above_skin(height_m: f64) -> FilterState {
        let pose = Pose {
            position_m: [0.0, 0.0, SKIN_Z + height_m],
            rotation_vector_rad: [std::f64::consts::PI, 0.0, 0.0],
        };
        let mut jacobian = [[0.0; 6]; 6];
        for (i, row) in jacobian.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        FilterState {
            tick: 1,
            tick_period_s: 1.0 / 15.0,
            commanded_pose: pose,
            previous_step: Step::default(),
            measured_pose: pose,
            measured_wrench: Wrench::default(),
            measurement_age_s: 0.0,
            joints: JointState {
                positions_rad: crate::MID_BAND_JOINTS_RAD,
                jacobian,
                lower_rad: [-3.0; 6],
                upper_rad: [3.0; 6],
            },
            contact_normal: None,
            normal_bound: NormalBound::Exact,
            stiffness: StiffnessBounds::default(),
            surface: Some(SurfaceSpec::HeightMap {
                origin_m: [-1.0, -1.0],
                spacing_m: 0.25,
                nx: 9,
                ny: 9,
                heights_m: vec![SKIN_Z; 81],
            }),
            scanning: false,
        }
    }

    fn verdict(state: &FilterState, situation: &Situation, step: [f64; 6]) -> Verification {
        verify(
            state,
            &Limits::default(),
            situation,
            &Step::from_array(step),
            "",
        )
        .0
    }

    fn margin(verification: &Verification, limit: LimitKind) -> &LimitMargin {
        verification
            .margin(limit)
            .unwrap_or_else(|| panic!("{limit:?} not checked: {verification:?}"))
    }

    /// Descending 0.4 mm in a tick: 6 mm/s into tissue against 5 mm/s.
    const INWARD: [f64; 6] = [0.0, 0.0, -0.0004, 0.0, 0.0, 0.0];

    #[test]
    fn min_margin_is_nan_when_any_margin_is_nan() {
        assert!(min_margin([1.0, f64::NAN, -1.0]).is_nan());
        assert!(min_margin([f64::NAN, 1.0]).is_nan());
        assert_eq!(min_margin([2.0, -1.0, 0.5]), -1.0);
        assert_eq!(min_margin([]), f64::INFINITY);
    }

    #[test]
    fn nan_and_infinitely_violated_margins_never_pass() {
        assert!(!plain(LimitKind::Speed, f64::NAN).passed);
        assert!(!recovering(LimitKind::Workspace, f64::NAN, 1.0).passed);
        assert!(!recovering(LimitKind::Workspace, -1.0, f64::NAN).passed);
        assert!(!recovering(LimitKind::Workspace, 1.0, f64::NAN).passed);
        assert!(!recovering(LimitKind::Workspace, f64::NEG_INFINITY, f64::NEG_INFINITY).passed);
        assert!(recovering(LimitKind::Workspace, -1.0, -0.5).passed);
        assert!(!recovering(LimitKind::Workspace, -1.0, -1.5).passed);
    }

    #[test]
    fn a_nan_keep_in_plane_fails_the_workspace() {
        let state = above_skin(0.25);
        let mut limits = Limits::default();
        limits.workspace.keep_in = vec![crate::limits::HalfSpace {
            normal: [1.0, 0.0, 0.0],
            offset_m: f64::NAN,
        }];
        let verification = check_step(&state, &limits, &Step::default()).unwrap();
        let workspace = margin(&verification, LimitKind::Workspace);
        assert!(
            workspace.margin.is_nan() && !workspace.passed,
            "{workspace:?}"
        );
        assert!(!verification.passed);
    }

    #[test]
    fn nan_joint_predictions_and_forces_fail() {
        let state = above_skin(0.005);
        let limits = Limits::default();
        let situation = Situation::read(&state, &limits).unwrap();
        let step = Step::default();
        let target = step.apply(&situation.commanded);
        let checker = Checker::new(&state, &limits, &situation, &step, &target);
        let mut q = situation.q;
        q[3] = f64::NAN;
        assert!(checker.joint_margin(&q).is_nan());
        let nan = Vector3::new(0.0, f64::NAN, 0.0);
        assert!(checker.normal_force(2000.0, &nan, 0.0).is_nan());
        assert!(checker.lateral_force(2000.0, &nan, 0.0).is_nan());
        assert!(checker.workspace_margin(&nan).is_nan());
    }

    #[test]
    fn a_non_finite_target_pose_is_unusable() {
        let state = above_skin(0.25);
        // Finite numbers whose rotation angle overflows: the target orientation is NaN.
        let step = Step::from_array([0.0, 0.0, 0.0, f64::MAX, f64::MAX, f64::MAX]);
        let verification = check_step(&state, &Limits::default(), &step).unwrap();
        assert_eq!(verification.failures(), vec![LimitKind::Finite]);
    }

    #[test]
    fn nan_height_maps_are_refused_before_the_verifier() {
        let mut state = above_skin(0.25);
        if let Some(SurfaceSpec::HeightMap { heights_m, .. }) = &mut state.surface {
            heights_m[40] = f64::NAN;
        }
        assert!(check_step(&state, &Limits::default(), &Step::default()).is_err());
    }

    #[test]
    fn the_situations_contact_flags_do_not_switch_off_the_verifiers_checks() {
        let limits = Limits::default();
        // 5 mm above the skin; the situation is told the skin is a metre away and untouched.
        let close = above_skin(0.005);
        let mut situation = Situation::read(&close, &limits).unwrap();
        situation.in_contact = false;
        situation.distance_m = Some(1.0);
        let verification = verdict(&close, &situation, INWARD);
        assert!(!margin(&verification, LimitKind::IntoTissue).passed);
        assert!(margin(&verification, LimitKind::ContactForce).passed);
        // Far above the skin, but a large measured force mostly tangential to the normal.
        let mut pushed = above_skin(0.1);
        pushed.measured_wrench.force_n = [15.0, 0.0, 0.5];
        let mut situation = Situation::read(&pushed, &limits).unwrap();
        situation.in_contact = false;
        let verification = verdict(&pushed, &situation, INWARD);
        assert!(!margin(&verification, LimitKind::IntoTissue).passed);
        // The shear is already past its limit, and a step straight down presses the force's
        // shear share in with it: refused. A step straight up relieves it: passed.
        let lateral = margin(&verification, LimitKind::LateralForce);
        assert!(!lateral.passed && lateral.before.is_some_and(|b| b < 0.0));
        let outward = INWARD.map(|v| -v);
        let verification = verdict(&pushed, &situation, outward);
        assert!(margin(&verification, LimitKind::LateralForce).passed);
        // Far above the skin with no force: none of the contact checks apply.
        let far = above_skin(0.1);
        let situation = Situation::read(&far, &limits).unwrap();
        let verification = verdict(&far, &situation, INWARD);
        assert!(verification.passed, "{:?}", verification.failures());
        assert!(
            verification
                .margins
                .iter()
                .all(|m| m.limit != LimitKind::IntoTissue && m.limit != LimitKind::ContactForce)
        );
    }
}
