//! Safety limits (DESIGN.md section 4): every quantity, its default, validation and a stable hash.
//!
//! A configuration may tighten any limit. Loosening one past its default is refused unless the
//! configuration says `allow_looser_than_default = true` and gives a reason, which then travels
//! with the limits (and so into their hash and the audit log).

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use thiserror::Error;

/// A limit set that failed validation, with the field it concerns.
#[derive(Debug, Error, Clone, PartialEq)]
#[error("limits.{field}: {reason}")]
pub struct LimitsError {
    /// Dotted path of the offending field, e.g. `force.hard_max_n`.
    pub field: String,
    /// Why it was refused.
    pub reason: String,
}

/// Contact forces, N. "Normal" means along the skin's outward normal, the component that
/// indents tissue; "lateral" is the shear component in the skin's tangent plane.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ForceLimits {
    /// Lower end of the scanning band (comfort term, softened by slack), N.
    pub scan_min_n: f64,
    /// Upper end of the scanning band, N.
    pub scan_max_n: f64,
    /// Hard maximum the QP and the verifier enforce, N.
    pub hard_max_n: f64,
    /// Force at which the driver's 500 Hz reflex stops and backs off, N.
    pub reflex_n: f64,
    /// Hard maximum lateral (shear) force, N.
    pub lateral_max_n: f64,
    /// Normal force above which the probe counts as in contact, N.
    pub contact_threshold_n: f64,
    /// Largest offset of the centre of pressure from the probe face centre, in the face
    /// plane, while the axial force is at least `contact_threshold_n`, m. The default is the
    /// smaller half-width of a face of about 60 mm x 22 mm less 2 mm: in the worst direction
    /// (across the narrow side) a centre of pressure farther out means the load sits on the
    /// face's edge or the housing.
    pub edge_cop_max_m: f64,
    /// Largest distance of a probe-face point from the face centre (the TCP), m: half the
    /// diagonal of the 60 mm x 22 mm face. A turn `φ` moves no face point by more than
    /// `face_radius_m |φ|`, so in contact it adds at most the stiffness times that to the
    /// normal force and to the shear, wherever the pressure sits.
    pub face_radius_m: f64,
    /// Largest Coulomb friction coefficient between the gel-covered skin and the probe face,
    /// static or sliding. The tangential force the face's friction (or a stuck face's pull on
    /// the skin) carries is at most this times the pressure on the face, and it can reverse
    /// within one step when the sliding direction does, so the shear predictions add it before
    /// and after the step. Lower is looser: measure it for the gel and skin in use.
    pub friction_max: f64,
}

impl Default for ForceLimits {
    fn default() -> Self {
        Self {
            scan_min_n: 5.0,
            scan_max_n: 10.0,
            hard_max_n: 20.0,
            reflex_n: 25.0,
            lateral_max_n: 10.0,
            contact_threshold_n: 1.0,
            edge_cop_max_m: 0.009,
            face_radius_m: 0.032,
            friction_max: 0.3,
        }
    }
}

/// TCP speeds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct SpeedLimits {
    /// Translation speed in free space, m/s.
    pub free_m_s: f64,
    /// Translation speed within `near_distance_m` of the skin or in contact, m/s.
    pub near_m_s: f64,
    /// Distance from the skin under which `near_m_s` applies, m.
    pub near_distance_m: f64,
    /// Beyond `near_distance_m` the limit ramps linearly up to `free_m_s` over this distance,
    /// so that slowing down on approach never needs more than the acceleration limit, m.
    pub near_ramp_m: f64,
    /// Speed along the normal into tissue when near or in contact, m/s.
    pub into_tissue_m_s: f64,
    /// Angular speed of the probe, rad/s.
    pub angular_rad_s: f64,
}

impl Default for SpeedLimits {
    fn default() -> Self {
        Self {
            free_m_s: 0.050,
            near_m_s: 0.015,
            near_distance_m: 0.020,
            near_ramp_m: 0.020,
            into_tissue_m_s: 0.005,
            angular_rad_s: 0.5,
        }
    }
}

/// Accelerations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct AccelerationLimits {
    /// Translational acceleration, m/s^2.
    pub linear_m_s2: f64,
    /// Angular acceleration, rad/s^2.
    pub angular_rad_s2: f64,
}

impl Default for AccelerationLimits {
    fn default() -> Self {
        Self {
            linear_m_s2: 0.5,
            angular_rad_s2: 2.0,
        }
    }
}

/// A keep-out half-space: positions with `normal · p > offset_m` are forbidden.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct HalfSpace {
    /// Outward normal of the allowed region (need not be unit; it is normalised on use).
    pub normal: [f64; 3],
    /// Offset along the unit normal, m.
    pub offset_m: f64,
}

/// Where the TCP may be: an axis-aligned box above the bed, intersected with half-spaces.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct WorkspaceLimits {
    /// Lower corner of the box in the base frame, m.
    pub min_m: [f64; 3],
    /// Upper corner of the box in the base frame, m.
    pub max_m: [f64; 3],
    /// Additional allowed-side half-spaces (`normal · p <= offset_m`).
    pub keep_in: Vec<HalfSpace>,
    /// Deepest the probe face may go below the registered body surface, m.
    pub max_indentation_m: f64,
}

impl Default for WorkspaceLimits {
    fn default() -> Self {
        Self {
            min_m: [-0.85, -0.85, 0.0],
            max_m: [0.85, 0.85, 0.85],
            keep_in: Vec::new(),
            max_indentation_m: 0.040,
        }
    }
}

/// Probe orientation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct OrientationLimits {
    /// Largest angle between the probe axis and the reference axis, degrees.
    pub tilt_max_deg: f64,
}

impl Default for OrientationLimits {
    fn default() -> Self {
        Self { tilt_max_deg: 45.0 }
    }
}

/// Joint-space limits the caller's joint limits are shrunk by, and singularity handling.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct JointLimits {
    /// Margin kept from each joint limit, rad.
    pub margin_rad: f64,
    /// Jacobian condition number above which speeds are scaled down.
    pub slow_condition: f64,
    /// Condition number at which speeds reach `min_speed_scale` (and stay there beyond).
    pub stop_condition: f64,
    /// Speed scale at `stop_condition` (0 < scale <= 1).
    pub min_speed_scale: f64,
    /// Fastest any joint may turn, rad/s: below the driver's own per-cycle limit (1 rad/s by
    /// default, which it enforces by stopping the arm), so that a filtered step never trips it
    /// where the Jacobian turns a slow probe motion into a fast wrist motion.
    pub max_speed_rad_s: f64,
    /// Distance kept from the angles where the elbow (joint 3: arm straight or folded) and
    /// wrist 2 (joint 5: wrist 1 and wrist 3 axes aligned) make the arm singular, the
    /// multiples of pi, rad: [`crate::singularity_band`].
    pub singularity_margin_rad: f64,
}

impl Default for JointLimits {
    fn default() -> Self {
        Self {
            margin_rad: 0.05,
            slow_condition: 50.0,
            stop_condition: 500.0,
            min_speed_scale: 0.1,
            max_speed_rad_s: 0.8,
            // The protocol's own paths (ready pose, start poses, targets, over the held-out
            // and BMI 15-40 training subjects) come no nearer than 0.34 rad to a multiple of pi
            // on either joint (task 4: the elbow folded to 2.80 rad): 0.25 rad keeps them all
            // clear, and there `1 / |sin q|`, the joint speed a wrist motion along the
            // singular direction costs, is at most 4 times its value at a right angle.
            singularity_margin_rad: 0.25,
        }
    }
}

/// Freshness limits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct TimingLimits {
    /// Oldest robot state (pose, wrench) the filter accepts, s.
    pub stale_state_s: f64,
    /// Oldest ultrasound frame a policy may act on, s.
    pub stale_ultrasound_s: f64,
    /// Longest a policy may take to answer, s.
    pub chunk_deadline_s: f64,
    /// Heartbeat watchdog of the URScript program on the controller, s.
    pub heartbeat_watchdog_s: f64,
}

impl Default for TimingLimits {
    fn default() -> Self {
        Self {
            stale_state_s: 0.010,
            stale_ultrasound_s: 0.200,
            chunk_deadline_s: 1.0,
            heartbeat_watchdog_s: 0.050,
        }
    }
}

/// Tuning of the barrier (control-barrier-function) form of the force and depth constraints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct BarrierLimits {
    /// Fraction of the remaining margin a single tick may consume (0 < gamma <= 1).
    pub gamma: f64,
}

impl Default for BarrierLimits {
    fn default() -> Self {
        Self { gamma: 0.5 }
    }
}

/// Every safety limit the filter and the verifier enforce.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    /// Contact forces.
    pub force: ForceLimits,
    /// TCP speeds.
    pub speed: SpeedLimits,
    /// Accelerations.
    pub acceleration: AccelerationLimits,
    /// Workspace and body-surface keep-out.
    pub workspace: WorkspaceLimits,
    /// Probe tilt.
    pub orientation: OrientationLimits,
    /// Joint margins and singularity slow-down.
    pub joints: JointLimits,
    /// Staleness and deadlines.
    pub timing: TimingLimits,
    /// Barrier tuning.
    pub barrier: BarrierLimits,
    /// Permit values looser than the defaults (requires `override_reason`).
    pub allow_looser_than_default: bool,
    /// Why the override is needed; logged with the limits.
    pub override_reason: Option<String>,
}

/// Direction in which a value is "looser" than its default.
#[derive(Clone, Copy)]
enum Looser {
    /// Larger is looser (a maximum).
    Above,
    /// Smaller is looser (a minimum or margin).
    Below,
    /// Neither: the value is a tuning knob.
    Never,
}

impl Limits {
    /// Tilt limit in radians.
    pub fn tilt_max_rad(&self) -> f64 {
        self.orientation.tilt_max_deg.to_radians()
    }

    /// Checks every field: finite, positive where it must be, ordered, not looser than the
    /// default unless overridden. The first problem is reported with its field name.
    pub fn validate(&self) -> Result<(), LimitsError> {
        let d = Limits::default();
        let allow = self.allow_looser_than_default;
        if allow
            && self
                .override_reason
                .as_deref()
                .is_none_or(|r| r.trim().is_empty())
        {
            return Err(err(
                "override_reason",
                "allow_looser_than_default needs a non-empty reason",
            ));
        }
        let scalars: [(&str, f64, f64, Looser); 24] = [
            (
                "force.scan_min_n",
                self.force.scan_min_n,
                d.force.scan_min_n,
                Looser::Never,
            ),
            (
                "force.scan_max_n",
                self.force.scan_max_n,
                d.force.scan_max_n,
                Looser::Above,
            ),
            (
                "force.hard_max_n",
                self.force.hard_max_n,
                d.force.hard_max_n,
                Looser::Above,
            ),
            (
                "force.reflex_n",
                self.force.reflex_n,
                d.force.reflex_n,
                Looser::Above,
            ),
            (
                "force.lateral_max_n",
                self.force.lateral_max_n,
                d.force.lateral_max_n,
                Looser::Above,
            ),
            (
                "force.contact_threshold_n",
                self.force.contact_threshold_n,
                d.force.contact_threshold_n,
                Looser::Above,
            ),
            (
                "speed.free_m_s",
                self.speed.free_m_s,
                d.speed.free_m_s,
                Looser::Above,
            ),
            (
                "speed.near_m_s",
                self.speed.near_m_s,
                d.speed.near_m_s,
                Looser::Above,
            ),
            (
                "speed.near_distance_m",
                self.speed.near_distance_m,
                d.speed.near_distance_m,
                Looser::Below,
            ),
            (
                "speed.into_tissue_m_s",
                self.speed.into_tissue_m_s,
                d.speed.into_tissue_m_s,
                Looser::Above,
            ),
            (
                "speed.angular_rad_s",
                self.speed.angular_rad_s,
                d.speed.angular_rad_s,
                Looser::Above,
            ),
            (
                "acceleration.linear_m_s2",
                self.acceleration.linear_m_s2,
                d.acceleration.linear_m_s2,
                Looser::Above,
            ),
            (
                "acceleration.angular_rad_s2",
                self.acceleration.angular_rad_s2,
                d.acceleration.angular_rad_s2,
                Looser::Above,
            ),
            (
                "workspace.max_indentation_m",
                self.workspace.max_indentation_m,
                d.workspace.max_indentation_m,
                Looser::Above,
            ),
            (
                "orientation.tilt_max_deg",
                self.orientation.tilt_max_deg,
                d.orientation.tilt_max_deg,
                Looser::Above,
            ),
            (
                "joints.margin_rad",
                self.joints.margin_rad,
                d.joints.margin_rad,
                Looser::Below,
            ),
            (
                "joints.singularity_margin_rad",
                self.joints.singularity_margin_rad,
                d.joints.singularity_margin_rad,
                Looser::Below,
            ),
            (
                "joints.slow_condition",
                self.joints.slow_condition,
                d.joints.slow_condition,
                Looser::Above,
            ),
            (
                "joints.stop_condition",
                self.joints.stop_condition,
                d.joints.stop_condition,
                Looser::Above,
            ),
            (
                "joints.min_speed_scale",
                self.joints.min_speed_scale,
                d.joints.min_speed_scale,
                Looser::Never,
            ),
            (
                "joints.max_speed_rad_s",
                self.joints.max_speed_rad_s,
                d.joints.max_speed_rad_s,
                Looser::Above,
            ),
            (
                "timing.stale_state_s",
                self.timing.stale_state_s,
                d.timing.stale_state_s,
                Looser::Above,
            ),
            (
                "timing.stale_ultrasound_s",
                self.timing.stale_ultrasound_s,
                d.timing.stale_ultrasound_s,
                Looser::Above,
            ),
            (
                "timing.chunk_deadline_s",
                self.timing.chunk_deadline_s,
                d.timing.chunk_deadline_s,
                Looser::Above,
            ),
        ];
        let more: [(&str, f64, f64, Looser); 6] = [
            (
                "force.edge_cop_max_m",
                self.force.edge_cop_max_m,
                d.force.edge_cop_max_m,
                Looser::Above,
            ),
            (
                "force.face_radius_m",
                self.force.face_radius_m,
                d.force.face_radius_m,
                Looser::Below,
            ),
            (
                "force.friction_max",
                self.force.friction_max,
                d.force.friction_max,
                Looser::Below,
            ),
            (
                "speed.near_ramp_m",
                self.speed.near_ramp_m,
                d.speed.near_ramp_m,
                Looser::Below,
            ),
            (
                "timing.heartbeat_watchdog_s",
                self.timing.heartbeat_watchdog_s,
                d.timing.heartbeat_watchdog_s,
                Looser::Above,
            ),
            (
                "barrier.gamma",
                self.barrier.gamma,
                d.barrier.gamma,
                Looser::Above,
            ),
        ];
        for (field, value, default, looser) in scalars.into_iter().chain(more) {
            check_scalar(field, value, default, looser, allow)?;
        }
        self.validate_order()?;
        self.validate_workspace(&d.workspace, allow)
    }

    fn validate_order(&self) -> Result<(), LimitsError> {
        let f = &self.force;
        ordered(
            "force.scan_max_n",
            f.scan_min_n,
            f.scan_max_n,
            "must be at least force.scan_min_n",
        )?;
        ordered(
            "force.hard_max_n",
            f.scan_max_n,
            f.hard_max_n,
            "must be at least force.scan_max_n",
        )?;
        ordered(
            "force.reflex_n",
            f.hard_max_n,
            f.reflex_n,
            "must be at least force.hard_max_n",
        )?;
        ordered(
            "force.scan_min_n",
            f.contact_threshold_n,
            f.scan_min_n,
            "must be at least force.contact_threshold_n",
        )?;
        let s = &self.speed;
        ordered(
            "speed.near_m_s",
            s.near_m_s,
            s.free_m_s,
            "must not exceed speed.free_m_s",
        )?;
        ordered(
            "speed.into_tissue_m_s",
            s.into_tissue_m_s,
            s.near_m_s,
            "must not exceed speed.near_m_s",
        )?;
        let j = &self.joints;
        ordered(
            "joints.stop_condition",
            j.slow_condition,
            j.stop_condition,
            "must exceed joints.slow_condition",
        )?;
        if j.slow_condition < 1.0 {
            return Err(err(
                "joints.slow_condition",
                "a condition number is at least 1",
            ));
        }
        if j.singularity_margin_rad >= 0.5 * std::f64::consts::FRAC_PI_2 {
            return Err(err(
                "joints.singularity_margin_rad",
                "must be below pi/4 (each band between singular angles is pi wide)",
            ));
        }
        if j.min_speed_scale > 1.0 {
            return Err(err("joints.min_speed_scale", "must be at most 1"));
        }
        if self.barrier.gamma > 1.0 {
            return Err(err("barrier.gamma", "must be at most 1"));
        }
        if self.orientation.tilt_max_deg >= 89.0 {
            return Err(err("orientation.tilt_max_deg", "must be below 89 degrees"));
        }
        Ok(())
    }

    fn validate_workspace(
        &self,
        default: &WorkspaceLimits,
        allow: bool,
    ) -> Result<(), LimitsError> {
        let w = &self.workspace;
        for axis in 0..3 {
            let name = ["x", "y", "z"][axis];
            for (field, value) in [("min_m", w.min_m[axis]), ("max_m", w.max_m[axis])] {
                if !value.is_finite() {
                    return Err(err(
                        &format!("workspace.{field}.{name}"),
                        "must be a finite number",
                    ));
                }
            }
            if w.min_m[axis] >= w.max_m[axis] {
                return Err(err(
                    &format!("workspace.max_m.{name}"),
                    "must exceed workspace.min_m (inverted box)",
                ));
            }
            if !allow
                && (w.min_m[axis] < default.min_m[axis] || w.max_m[axis] > default.max_m[axis])
            {
                return Err(err(
                    &format!("workspace.{name}"),
                    "box is looser than the default; set allow_looser_than_default with a reason",
                ));
            }
        }
        for (i, plane) in w.keep_in.iter().enumerate() {
            let norm = plane.normal.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !plane.normal.iter().all(|v| v.is_finite()) || !plane.offset_m.is_finite() {
                return Err(err(&format!("workspace.keep_in[{i}]"), "must be finite"));
            }
            if norm < 1e-9 {
                return Err(err(
                    &format!("workspace.keep_in[{i}].normal"),
                    "must not be the zero vector",
                ));
            }
        }
        Ok(())
    }

    /// SHA-256 (hex) of the limits' canonical JSON. Field order is fixed by the struct and
    /// floats print shortest-round-trip, so equal limits always hash equally. Limits that
    /// cannot be written as JSON are an error, never the hash of nothing.
    pub fn stable_hash(&self) -> Result<String, LimitsError> {
        let canonical = serde_json::to_vec(self).map_err(|e| err("<json>", &e.to_string()))?;
        Ok(hex(&Sha256::digest(&canonical)))
    }
}

fn err(field: &str, reason: &str) -> LimitsError {
    LimitsError {
        field: field.to_string(),
        reason: reason.to_string(),
    }
}

fn check_scalar(
    field: &str,
    value: f64,
    default: f64,
    looser: Looser,
    allow: bool,
) -> Result<(), LimitsError> {
    if value.is_nan() {
        return Err(err(field, "is NaN"));
    }
    if !value.is_finite() {
        return Err(err(field, "must be finite"));
    }
    if value <= 0.0 {
        return Err(err(field, "must be positive"));
    }
    let is_looser = match looser {
        Looser::Above => value > default,
        Looser::Below => value < default,
        Looser::Never => false,
    };
    if is_looser && !allow {
        return Err(err(
            field,
            &format!(
                "{value} is looser than the default {default}; set allow_looser_than_default with a reason"
            ),
        ));
    }
    Ok(())
}

fn ordered(field: &str, low: f64, high: f64, reason: &str) -> Result<(), LimitsError> {
    if low > high {
        Err(err(field, reason))
    } else {
        Ok(())
    }
}

/// Lower-case hex of a byte string.
pub(crate) fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_hash_stably() {
        let limits = Limits::default();
        assert_eq!(limits.validate(), Ok(()));
        assert_eq!(limits.stable_hash(), Limits::default().stable_hash());
        assert_eq!(limits.stable_hash().unwrap().len(), 64);
        let mut tighter = Limits::default();
        tighter.force.hard_max_n = 15.0;
        assert_eq!(tighter.validate(), Ok(()));
        assert_ne!(tighter.stable_hash(), limits.stable_hash());
        let mut narrower = Limits::default();
        narrower.force.edge_cop_max_m = 0.008;
        assert_eq!(narrower.validate(), Ok(()));
        assert_ne!(narrower.stable_hash(), limits.stable_hash());
    }

    #[test]
    fn nan_negative_inverted_and_looser_values_name_their_field() {
        type Mutation = fn(&mut Limits);
        let cases: [(Mutation, &str); 15] = [
            (
                |l| l.force.edge_cop_max_m = f64::NAN,
                "force.edge_cop_max_m",
            ),
            (|l| l.force.edge_cop_max_m = 0.012, "force.edge_cop_max_m"),
            (|l| l.force.hard_max_n = f64::NAN, "force.hard_max_n"),
            (|l| l.speed.near_m_s = -0.01, "speed.near_m_s"),
            (|l| l.force.scan_min_n = 12.0, "force.scan_max_n"),
            (|l| l.force.hard_max_n = 30.0, "force.hard_max_n"),
            (
                |l| l.orientation.tilt_max_deg = 60.0,
                "orientation.tilt_max_deg",
            ),
            (|l| l.workspace.min_m[2] = 0.9, "workspace.max_m.z"),
            (|l| l.workspace.max_m[0] = 2.0, "workspace.x"),
            (|l| l.joints.margin_rad = 0.01, "joints.margin_rad"),
            (
                |l| l.joints.singularity_margin_rad = 0.1,
                "joints.singularity_margin_rad",
            ),
            (
                |l| l.joints.singularity_margin_rad = 0.8,
                "joints.singularity_margin_rad",
            ),
            (|l| l.joints.max_speed_rad_s = 1.2, "joints.max_speed_rad_s"),
            (|l| l.joints.max_speed_rad_s = 0.0, "joints.max_speed_rad_s"),
            (
                |l| l.timing.stale_state_s = f64::INFINITY,
                "timing.stale_state_s",
            ),
        ];
        for (mutate, field) in cases {
            let mut limits = Limits::default();
            mutate(&mut limits);
            let error = limits.validate().expect_err(field);
            assert_eq!(error.field, field, "{error}");
            assert!(!error.to_string().contains('\n'));
        }
    }

    #[test]
    fn looser_values_need_an_explicit_reasoned_override() {
        let mut limits = Limits::default();
        limits.force.hard_max_n = 22.0;
        limits.allow_looser_than_default = true;
        assert_eq!(limits.validate().unwrap_err().field, "override_reason");
        limits.override_reason = Some("phantom study, approved by safety board".into());
        assert_eq!(limits.validate(), Ok(()));
    }
}
