//! The physical reading of a [`FilterState`]: skin normal, surface distance, contact, centre of
//! pressure, which speed limits apply, Jacobian conditioning. The QP builds its rows from this
//! reading; the verifier shares the sensor values but decides for itself where contact is
//! possible (its independence is from the QP's formulation: matrices, linearisations,
//! barriers, tightening, and from the contact flags here).

use crate::geometry::probe_axis;
use crate::limits::Limits;
use crate::state::{FilterState, Wrench};
use crate::surface::{BodySurface, SurfaceError};
use nalgebra::{Isometry3, Matrix6, Vector3, Vector6};

/// Jacobians whose condition number exceeds this are treated as singular.
const SINGULAR_CONDITION: f64 = 1.0e9;

/// Derived quantities for one tick.
#[derive(Clone, Debug)]
pub(crate) struct Situation {
    /// Tick period, s.
    pub(crate) dt: f64,
    /// Last commanded pose.
    pub(crate) commanded: Isometry3<f64>,
    /// Commanded minus measured position, m (tracking lag).
    pub(crate) lag_m: Vector3<f64>,
    /// Rotation from the measured to the commanded orientation, rad (rotation vector).
    pub(crate) lag_turn_rad: Vector3<f64>,
    /// Outward unit skin normal.
    pub(crate) normal: Vector3<f64>,
    /// Reference axis for tilt: the inward normal.
    pub(crate) reference_axis: Vector3<f64>,
    /// Registered surface, validated.
    pub(crate) surface: Option<BodySurface>,
    /// Signed distance of the commanded position from the skin, m, when a surface is known.
    pub(crate) distance_m: Option<f64>,
    /// The surface's own outward normal at the commanded position: the gradient of
    /// `distance_m`, which the surface-depth row is linearised along (the contact normal the
    /// state reports may differ, and a row along it would mispredict the depth to first order).
    pub(crate) surface_normal: Option<Vector3<f64>>,
    /// Measured force along the outward normal (compressive contact force), N.
    pub(crate) normal_force_n: f64,
    /// Measured force in the skin's tangent plane, N.
    pub(crate) lateral_force_n: Vector3<f64>,
    /// Magnitude of the measured force, N.
    pub(crate) force_magnitude_n: f64,
    /// Shear that comes with each newton of normal force, `F_t / max(F_n, threshold)`: the
    /// force keeps its direction in the probe's frame as the tissue is pressed further.
    pub(crate) shear_per_normal_n: Vector3<f64>,
    /// Most the face's friction can add to the shear within a step at an unchanged pressing
    /// force, N: `2 μ |P|` for the bound `|P|` on the tissue's pressure on the face (see
    /// [`Situation::read`]).
    pub(crate) friction_swing_n: f64,
    /// Friction the reversal may carry per newton of normal force pressed in, `μ / cos θ_max`
    /// (see [`Situation::read`]).
    pub(crate) friction_per_pressed_n: f64,
    /// Friction the reversal surely loses per newton of normal force released, `μ`.
    pub(crate) friction_per_released_n: f64,
    /// Most the shear about the true normal can exceed `lateral_force_n`, N: `|F| sin δ` for
    /// the normal's error bound `δ` at the commanded position.
    pub(crate) hidden_shear_n: f64,
    /// Most the normal force about the true normal can exceed `normal_force_n`, N:
    /// `|F| cos(max(a - δ, 0)) - F·n̂` for the force's angle `a` from the estimate and the
    /// normal's error bound `δ` at the commanded position.
    pub(crate) hidden_normal_force_n: f64,
    /// Whether the probe touches the skin: a measured force of at least the contact threshold
    /// in any direction (a force mostly tangential to a wrong normal estimate still counts),
    /// or the commanded position on or below the surface.
    pub(crate) in_contact: bool,
    /// Measured probe axis (into the patient), the normal of the probe face.
    pub(crate) face_axis: Vector3<f64>,
    /// Centre of pressure on the probe face relative to its centre, m, when the axial
    /// compressive force is at least the contact threshold (see [`centre_of_pressure_m`]).
    pub(crate) centre_of_pressure_m: Option<Vector3<f64>>,
    /// Singularity speed scale in (0, 1].
    pub(crate) speed_scale: f64,
    /// Translation speed limit this tick, m/s.
    pub(crate) v_max_m_s: f64,
    /// Angular speed limit this tick, rad/s.
    pub(crate) w_max_rad_s: f64,
    /// Joint positions, rad.
    pub(crate) q: Vector6<f64>,
    /// Jacobian.
    pub(crate) jacobian: Matrix6<f64>,
    /// Its inverse (present because singular states are refused).
    pub(crate) jacobian_inverse: Matrix6<f64>,
    /// Joint limits shrunk by the margin, rad.
    pub(crate) q_lower: Vector6<f64>,
    /// Joint limits shrunk by the margin, rad.
    pub(crate) q_upper: Vector6<f64>,
}

/// The joints of a UR arm whose angle makes it singular at every multiple of pi: the elbow
/// (index 2: `sin q3 = 0`, the arm straight or folded, where the wrist cannot move along the
/// line from the shoulder) and wrist 2 (index 4: `sin q5 = 0`, wrist 1 and wrist 3 turning about
/// one axis).
pub const SINGULAR_JOINTS: [usize; 2] = [2, 4];

/// Joint positions with the elbow and wrist 2 at right angles, the middle of their singularity
/// bands, and every other joint at zero: a test rig's configuration (one whose Jacobian is the
/// identity) that no singularity row binds.
pub const MID_BAND_JOINTS_RAD: [f64; 6] = [
    0.0,
    0.0,
    std::f64::consts::FRAC_PI_2,
    0.0,
    std::f64::consts::FRAC_PI_2,
    0.0,
];

/// The joint range a singular joint at `q_rad` keeps to: the interval between the two
/// multiples of pi around it, `[kπ + margin, (k + 1)π - margin]` with `k = ⌊q / π⌋`. The
/// joint cannot leave it without passing through a singularity, so the band is the one the arm
/// is on; a joint already within `margin` of a multiple of pi lies outside its band, and the
/// joint rows let it only move back in.
pub fn singularity_band(q_rad: f64, margin_rad: f64) -> (f64, f64) {
    let k = (q_rad / std::f64::consts::PI).floor();
    (
        k * std::f64::consts::PI + margin_rad,
        (k + 1.0) * std::f64::consts::PI - margin_rad,
    )
}

impl Situation {
    /// Reads the state. Errors are states that can yield no motion at all.
    pub(crate) fn read(state: &FilterState, limits: &Limits) -> Result<Self, String> {
        if let Some(defect) = state.defect() {
            return Err(defect);
        }
        let commanded = state.commanded_pose.to_isometry();
        let measured = state.measured_pose.to_isometry();
        let surface = match &state.surface {
            Some(spec) => Some(
                BodySurface::from_spec(spec).map_err(|SurfaceError(e)| format!("surface: {e}"))?,
            ),
            None => None,
        };
        let position = commanded.translation.vector;
        let query = surface.as_ref().map(|s| s.query(&position));
        let normal = match (state.contact_normal, query) {
            (Some(n), _) => Vector3::from(n).normalize(),
            (None, Some(q)) => q.normal,
            (None, None) => Vector3::z(),
        };
        let force = Vector3::from(state.measured_wrench.force_n);
        let normal_force_n = force.dot(&normal);
        let lateral_force_n = force - normal * normal_force_n;
        // The true normal is within δ of the estimate, so the force's angle from it is at most
        // its angle from the estimate plus δ, and `sin(a + δ) <= sin a + sin δ` (a, δ in
        // [0, π/2]): the true shear exceeds the estimated one by at most `|F| sin δ`. An
        // unknown bound allows no sideways motion near the skin (its own rows), so it adds
        // nothing here.
        // The tissue pushes back on the face along the face's own normal, so the force keeps
        // its direction in the probe's frame as it grows: each newton more along the normal
        // brings `F_t / F_n` of shear with it. That ratio is the tangent of the face's tilt
        // from the skin, which the tilt limit keeps within `tan θ_max`; a larger one (a light
        // touch, a push from the side) is cut to it.
        let shear_per_normal_n = {
            let ratio = lateral_force_n / normal_force_n.max(limits.force.contact_threshold_n);
            let most = limits.tilt_max_rad().tan();
            if ratio.norm() > most {
                ratio * (most / ratio.norm())
            } else {
                ratio
            }
        };
        let hidden_shear_n = state.normal_bound.error_rad(0.0).map_or(0.0, |delta| {
            force.norm() * delta.min(std::f64::consts::FRAC_PI_2).sin()
        });
        // The force's angle from the true normal is at least its angle `a` from the estimate
        // less δ, so its component along the true normal is at most `|F| cos(max(a - δ, 0))`.
        // As for the shear, an unknown bound adds nothing: its own rows allow only slow motion
        // along the probe axis.
        let hidden_normal_force_n = match state.normal_bound.error_rad(0.0) {
            Some(delta) if force.norm() > 0.0 => {
                let angle = force.angle(&normal);
                force.norm() * (angle - delta).max(0.0).cos() - normal_force_n
            }
            _ => 0.0,
        };
        // Friction. The force on the face is the tissue's pressure `P` along the face normals
        // plus the friction `f` in the face's plane, and Coulomb's law keeps `|f| <= μ |P|`
        // (`force.friction_max`) whether the face slides or sticks and stretches the skin:
        // more would make it slide. The measured shear may hold `μ |P|` of friction one way,
        // and after a step that slides the other way the friction may hold `μ |P'|` the other
        // way, so the shear may grow by `μ (|P| + |P'|)` beyond what the pressure alone does
        // (the twin measures 6 N jumps between ticks at 20 N).
        // - `|P| <= |F|`, since `P` and `f` are orthogonal. And with the face tilted by `t`
        //   from the true skin, `P` is `|P| cos t` along the normal and `f` at most `μ |P|
        //   sin t` against it, so `|P| <= F_n* / (cos t - μ sin t)` for the true normal force
        //   `F_n* <= F_n + H` (`hidden_normal_force_n`) and `t <= θ_max`, where the
        //   denominator is positive: a force mostly sideways carries little friction.
        // - The pressure grows along its own direction: a change `ΔF_n` of its normal part
        //   changes `|P|` by `ΔF_n / cos t`, at most `ΔF_n / cos θ_max` pressing in and at
        //   least `|ΔF_n|` releasing. So `|P'| <= |P| + ΔF_n / cos θ_max` for `ΔF_n >= 0` and
        //   `|P| + ΔF_n` for `ΔF_n < 0` (a negative value means the face lifts off, and then
        //   no shear is left at all).
        let mu = limits.force.friction_max;
        let (sin_max, cos_max) = limits.tilt_max_rad().sin_cos();
        let pressure_n = {
            let tilted = cos_max - mu * sin_max;
            if tilted > 0.0 {
                force
                    .norm()
                    .min((normal_force_n + hidden_normal_force_n).max(0.0) / tilted)
            } else {
                force.norm()
            }
        };
        let friction_swing_n = 2.0 * mu * pressure_n;
        let friction_per_pressed_n = mu / cos_max;
        let friction_per_released_n = mu;
        let distance_m = query.map(|q| q.distance_m);
        let surface_normal = query.map(|q| q.normal);
        let dt = state.tick_period_s;
        let in_contact = force.norm() >= limits.force.contact_threshold_n
            || distance_m.is_some_and(|d| d <= 0.0);
        let face_axis = probe_axis(&measured);

        let j = &state.joints;
        let jacobian = Matrix6::from_fn(|r, c| j.jacobian[r][c]);
        let singular_values = jacobian.singular_values();
        let smallest = singular_values.min();
        let condition = if smallest > 0.0 {
            singular_values.max() / smallest
        } else {
            f64::INFINITY
        };
        if !(condition.is_finite() && condition < SINGULAR_CONDITION) {
            return Err(format!(
                "Jacobian is singular (condition number {condition:.3e})"
            ));
        }
        let jacobian_inverse = jacobian.try_inverse().ok_or("Jacobian is not invertible")?;
        let jl = &limits.joints;
        let speed_scale = if condition <= jl.slow_condition {
            1.0
        } else {
            let t = ((condition - jl.slow_condition) / (jl.stop_condition - jl.slow_condition))
                .min(1.0);
            1.0 - (1.0 - jl.min_speed_scale) * t
        };
        let v_base = translation_speed_limit(limits, in_contact, distance_m, dt);
        let q = Vector6::from(j.positions_rad);
        let mut q_lower = Vector6::from(j.lower_rad).add_scalar(jl.margin_rad);
        let mut q_upper = Vector6::from(j.upper_rad).add_scalar(-jl.margin_rad);
        for joint in SINGULAR_JOINTS {
            let (low, high) = singularity_band(q[joint], jl.singularity_margin_rad);
            q_lower[joint] = q_lower[joint].max(low);
            q_upper[joint] = q_upper[joint].min(high);
        }
        Ok(Self {
            dt,
            commanded,
            lag_m: position - measured.translation.vector,
            lag_turn_rad: (commanded.rotation * measured.rotation.inverse()).scaled_axis(),
            normal,
            reference_axis: -normal,
            surface,
            distance_m,
            surface_normal,
            normal_force_n,
            lateral_force_n,
            force_magnitude_n: force.norm(),
            shear_per_normal_n,
            friction_swing_n,
            friction_per_pressed_n,
            friction_per_released_n,
            hidden_shear_n,
            hidden_normal_force_n,
            in_contact,
            face_axis,
            centre_of_pressure_m: centre_of_pressure_m(
                &face_axis,
                &state.measured_wrench,
                limits.force.contact_threshold_n,
            ),
            speed_scale,
            v_max_m_s: v_base * speed_scale,
            w_max_rad_s: limits.speed.angular_rad_s * speed_scale,
            q,
            jacobian,
            jacobian_inverse,
            q_lower,
            q_upper,
        })
    }

    /// Translation speed limit for a step `k` ticks ahead (1 = this tick), m/s, before the
    /// singularity scale: see [`translation_speed_limit`].
    pub(crate) fn speed_limit_ahead(&self, limits: &Limits, k: usize) -> f64 {
        let travelled = limits.speed.free_m_s * self.dt * (k.saturating_sub(1)) as f64;
        let distance = self.distance_m.map(|d| d - travelled);
        translation_speed_limit(limits, self.in_contact, distance, self.dt) * self.speed_scale
    }

    /// Whether near-skin limits apply `k` steps ahead: in contact, with no known surface, or
    /// when the probe could be within the near distance after `k` free-space steps.
    pub(crate) fn near_ahead(&self, limits: &Limits, k: usize) -> bool {
        let travelled = limits.speed.free_m_s * self.dt * k as f64;
        self.in_contact
            || self
                .distance_m
                .is_none_or(|d| d - travelled <= limits.speed.near_distance_m)
    }

    /// Whether the end of `step` from the commanded pose lies within the near distance of the
    /// surface (where the verifier applies the near-skin limits whatever the start's distance).
    pub(crate) fn step_ends_near(&self, limits: &Limits, step: &crate::Step) -> bool {
        self.surface.as_ref().is_some_and(|surface| {
            let end = step.apply(&self.commanded).translation.vector;
            let d = surface.query(&end).distance_m;
            d.is_nan() || d <= limits.speed.near_distance_m
        })
    }

    /// Current probe axis (commanded pose).
    pub(crate) fn probe_axis(&self) -> Vector3<f64> {
        probe_axis(&self.commanded)
    }

    /// The centre of pressure when it lies outside the probe face (edge loading), m.
    pub(crate) fn loaded_edge_m(&self, limits: &Limits) -> Option<Vector3<f64>> {
        self.centre_of_pressure_m
            .filter(|r| r.norm().is_nan() || r.norm() > limits.force.edge_cop_max_m)
    }

    /// Tangent-plane basis of the skin at the contact.
    pub(crate) fn tangent_basis(&self) -> (Vector3<f64>, Vector3<f64>) {
        crate::geometry::orthonormal_complement(&self.normal)
    }
}

/// Centre of pressure on the probe face, relative to the face centre (the TCP), m; `None`
/// while the compressive axial force `F_a = -F·z` is below `threshold_n`.
///
/// The contact force `F` acts at a point `r` of the face plane (`r·z = 0`), so the torque
/// about the TCP is `M = r × F`. Then `M × z = (r × F) × z = F (r·z) - r (F·z) = -r (F·z)
/// = r F_a`, hence `r = (M × z) / F_a`, whatever the tangential part of `F` (it only adds
/// torque along `z`, which `× z` removes).
pub(crate) fn centre_of_pressure_m(
    axis: &Vector3<f64>,
    wrench: &Wrench,
    threshold_n: f64,
) -> Option<Vector3<f64>> {
    let force = Vector3::from(wrench.force_n);
    let torque = Vector3::from(wrench.torque_n_m);
    let axial_n = -force.dot(axis);
    (axial_n >= threshold_n).then(|| torque.cross(axis) / axial_n)
}

/// Translation speed limit at a commanded position `distance_m` from the skin, m/s.
///
/// `v = v_near` in contact, with no registered surface, or when the closest the probe can
/// come during one free-space step, `d - v_free dt`, is within `near_distance`; beyond that
/// it ramps linearly to `v_free` over `near_ramp`. Distance is 1-Lipschitz in position, so the
/// whole step stays at least `d - v_free dt` from the skin, and the ramp makes the required
/// slow-down per tick `(v_free - v_near) / ramp * |dp|`, well inside `a_max dt`.
pub(crate) fn translation_speed_limit(
    limits: &Limits,
    in_contact: bool,
    distance_m: Option<f64>,
    dt: f64,
) -> f64 {
    let s = &limits.speed;
    match distance_m {
        Some(d) if !in_contact => {
            let closest = d - s.free_m_s * dt;
            let ramp = ((closest - s.near_distance_m) / s.near_ramp_m).clamp(0.0, 1.0);
            s.near_m_s + (s.free_m_s - s.near_m_s) * ramp
        }
        _ => s.near_m_s,
    }
}
