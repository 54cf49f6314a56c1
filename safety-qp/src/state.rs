//! What the filter is told about the world at one tick. This crate knows no robot: joint
//! positions, the Jacobian and joint limits come from the caller.

use crate::geometry::{Pose, Step};
use crate::surface::SurfaceSpec;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Measured wrench at the TCP in the base frame: what the environment exerts on the probe.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, JsonSchema, Default)]
#[serde(deny_unknown_fields)]
pub struct Wrench {
    /// Force, N.
    pub force_n: [f64; 3],
    /// Torque about the TCP, N·m.
    pub torque_n_m: [f64; 3],
}

/// Joint state with the TCP Jacobian and the robot's joint limits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct JointState {
    /// Joint positions, rad.
    pub positions_rad: [f64; 6],
    /// Geometric Jacobian of the TCP in the base frame, row-major: rows are
    /// `vx, vy, vz, wx, wy, wz`, columns the joints.
    pub jacobian: [[f64; 6]; 6],
    /// Lower joint limits, rad.
    pub lower_rad: [f64; 6],
    /// Upper joint limits, rad.
    pub upper_rad: [f64; 6],
}

/// Contact stiffness known only to lie in `[lower, upper]` (estimated online, bounded
/// conservatively).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct StiffnessBounds {
    /// Lower bound, N/m.
    pub lower_n_m: f64,
    /// Upper bound, N/m.
    pub upper_n_m: f64,
}

impl Default for StiffnessBounds {
    /// The design's per-subject range: 0.2 to 2 N/mm.
    fn default() -> Self {
        Self {
            lower_n_m: 200.0,
            upper_n_m: 2000.0,
        }
    }
}

/// How far the skin-normal estimate the filter uses (`contact_normal`, else the surface's own
/// normal at the commanded position) may be from the true skin normal.
///
/// With a bound `δ` the tilt limit is enforced as `θ_max - δ` about the estimate, so the true
/// tilt stays within `θ_max` (spherical triangle inequality: `∠(z, n) <= ∠(z, n̂) + ∠(n̂, n)`).
/// The bound grows with travel from the commanded position, because the normal turns with the
/// surface's curvature. It applies near the skin (where the near-skin speed limits apply); far
/// from it no contact depends on the tilt, and the cone stays at `θ_max`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, JsonSchema, Default)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum NormalBound {
    /// The estimate is the true normal (a surface known exactly, e.g. a test rig).
    Exact,
    /// `∠(n̂, n) <= error_rad` at the commanded position, plus `growth_rad_per_m` per metre
    /// of travel away from it.
    Within {
        /// Bound at the commanded position, rad.
        error_rad: f64,
        /// Growth of the bound per metre of travel (a curvature bound), rad/m.
        growth_rad_per_m: f64,
    },
    /// No bound (the skin there was never observed): no tilt and no lateral motion near the
    /// skin, only slow motion along the probe axis (approach, retract) and holding still.
    #[default]
    Unknown,
}

impl NormalBound {
    /// The tilt limit about the estimate at `travel_m` from the commanded position, rad:
    /// `θ_max - δ` with `δ = error_rad + growth_rad_per_m · travel_m` (`δ = 0` when exact).
    /// `None` where no cone is left: the bound is unknown, or `θ_max - δ <= 0` (or not a
    /// number); then only motion along the probe axis is allowed near the skin.
    pub fn tilt_limit_rad(&self, tilt_max_rad: f64, travel_m: f64) -> Option<f64> {
        let limit_rad = tilt_max_rad - self.error_rad(travel_m)?;
        (limit_rad > 0.0).then_some(limit_rad)
    }

    /// Most the component of a motion along the true normal can differ from its component
    /// along the estimate, per unit of the motion's length: `|(n - n̂)·v| <= |n - n̂| |v|`, and
    /// two unit vectors `δ` apart are `2 sin(δ/2)` apart (`δ` at `travel_m`, capped at π).
    /// 0 when exact; `None` when unknown.
    pub fn chord(&self, travel_m: f64) -> Option<f64> {
        self.error_rad(travel_m)
            .map(|delta| 2.0 * (0.5 * delta.min(std::f64::consts::PI)).sin())
    }

    /// How far the estimate may be from the true normal at `travel_m` from the commanded
    /// position, rad: `δ = error_rad + growth_rad_per_m · travel_m` (0 when exact); `None`
    /// when unknown.
    pub fn error_rad(&self, travel_m: f64) -> Option<f64> {
        match *self {
            Self::Exact => Some(0.0),
            Self::Within {
                error_rad,
                growth_rad_per_m,
            } => Some(error_rad + growth_rad_per_m * travel_m),
            Self::Unknown => None,
        }
    }
}

/// The filter's input state at one tick.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FilterState {
    /// Supervisor tick number.
    pub tick: u64,
    /// Tick period, s (1/15 at 15 Hz).
    pub tick_period_s: f64,
    /// Last commanded TCP pose, base frame. Steps are taken from here.
    pub commanded_pose: Pose,
    /// The step that produced `commanded_pose` (zero when at rest), for acceleration limits.
    #[serde(default)]
    pub previous_step: Step,
    /// Measured TCP pose, base frame.
    pub measured_pose: Pose,
    /// Measured wrench at the TCP, base frame.
    pub measured_wrench: Wrench,
    /// Age of the measured pose and wrench when the filter runs, s.
    pub measurement_age_s: f64,
    /// Joint positions, Jacobian and joint limits.
    pub joints: JointState,
    /// Outward skin normal estimate at the contact, base frame (need not be unit).
    #[serde(default)]
    pub contact_normal: Option<[f64; 3]>,
    /// Bound on the error of the skin-normal estimate (absent: unknown).
    #[serde(default)]
    pub normal_bound: NormalBound,
    /// Contact stiffness bounds.
    #[serde(default)]
    pub stiffness: StiffnessBounds,
    /// Registered body surface, base frame.
    #[serde(default)]
    pub surface: Option<SurfaceSpec>,
    /// Whether the session is scanning (the minimum scanning force applies, softly).
    #[serde(default)]
    pub scanning: bool,
}

impl FilterState {
    /// The first reason the state cannot be used at all, if any (non-finite or inconsistent
    /// numbers). Such a state never yields motion.
    pub fn defect(&self) -> Option<String> {
        let finite = |values: &[f64]| values.iter().all(|v| v.is_finite());
        if !(self.tick_period_s.is_finite()
            && self.tick_period_s > 0.0
            && self.tick_period_s <= 1.0)
        {
            return Some("tick_period_s must be in (0, 1] s".into());
        }
        if !self.commanded_pose.is_finite() {
            return Some("commanded_pose is not finite".into());
        }
        if !self.measured_pose.is_finite() {
            return Some("measured_pose is not finite".into());
        }
        if !finite(&self.previous_step.to_array()) {
            return Some("previous_step is not finite".into());
        }
        if !finite(&self.measured_wrench.force_n) || !finite(&self.measured_wrench.torque_n_m) {
            return Some("measured_wrench is not finite".into());
        }
        if !(self.measurement_age_s.is_finite() && self.measurement_age_s >= 0.0) {
            return Some("measurement_age_s must be finite and non-negative".into());
        }
        let j = &self.joints;
        if !finite(&j.positions_rad)
            || !finite(&j.lower_rad)
            || !finite(&j.upper_rad)
            || !j.jacobian.iter().all(|r| finite(r))
        {
            return Some("joint state is not finite".into());
        }
        if j.lower_rad
            .iter()
            .zip(&j.upper_rad)
            .any(|(lo, hi)| lo >= hi)
        {
            return Some("joint lower limit not below upper limit".into());
        }
        if let Some(n) = self.contact_normal
            && (!finite(&n) || n.iter().map(|v| v * v).sum::<f64>() < 1e-12)
        {
            return Some("contact_normal must be finite and non-zero".into());
        }
        if let NormalBound::Within {
            error_rad,
            growth_rad_per_m,
        } = self.normal_bound
            && !(error_rad.is_finite()
                && error_rad >= 0.0
                && growth_rad_per_m.is_finite()
                && growth_rad_per_m >= 0.0)
        {
            return Some("normal_bound must be finite and non-negative".into());
        }
        let k = &self.stiffness;
        if !(k.lower_n_m.is_finite()
            && k.upper_n_m.is_finite()
            && k.lower_n_m > 0.0
            && k.lower_n_m <= k.upper_n_m)
        {
            return Some("stiffness bounds must satisfy 0 < lower <= upper".into());
        }
        None
    }
}
