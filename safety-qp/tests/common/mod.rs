//! Scenario builders shared by the integration tests: a probe above (or on) a flat skin.
#![allow(dead_code)]

use nalgebra::{Isometry3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3, Vector6};
use safety_qp::{
    FilterState, JointState, Limits, Pose, Step, StiffnessBounds, SurfaceSpec, Wrench,
};

/// Tolerance of the oracle's limit checks.
pub const EPS: f64 = 1e-12;

/// Height of the flat test skin in the base frame, m.
pub const SKIN_Z: f64 = 0.20;
/// 15 Hz.
pub const DT: f64 = 1.0 / 15.0;

/// A probe at `position`, pointing straight down (rotation of pi about x), at rest, with an
/// identity Jacobian, mid-range joints and a flat height-map skin at `SKIN_Z`.
pub fn probe_at(position: [f64; 3]) -> FilterState {
    let pose = Pose {
        position_m: position,
        rotation_vector_rad: [std::f64::consts::PI, 0.0, 0.0],
    };
    let mut jacobian = [[0.0; 6]; 6];
    for (i, row) in jacobian.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    FilterState {
        tick: 7,
        tick_period_s: DT,
        commanded_pose: pose,
        previous_step: Step::default(),
        measured_pose: pose,
        measured_wrench: Wrench::default(),
        measurement_age_s: 0.002,
        joints: JointState {
            positions_rad: safety_qp::MID_BAND_JOINTS_RAD,
            jacobian,
            lower_rad: [-3.0; 6],
            upper_rad: [3.0; 6],
        },
        contact_normal: None,
        normal_bound: safety_qp::NormalBound::Exact,
        stiffness: StiffnessBounds::default(),
        surface: Some(flat_skin()),
        scanning: false,
    }
}

/// Rotation vector of a probe pointing straight down, turned by `yaw` about its axis, then
/// tilted by `tilt_rad` about the horizontal axis at `tilt_azimuth` (rad) from base x.
pub fn rotation_down_tilted(tilt_rad: f64, tilt_azimuth: f64, yaw: f64) -> [f64; 3] {
    let axis = Vector3::new(tilt_azimuth.cos(), tilt_azimuth.sin(), 0.0);
    let q = UnitQuaternion::from_scaled_axis(axis * tilt_rad)
        * UnitQuaternion::from_scaled_axis(Vector3::x() * std::f64::consts::PI)
        * UnitQuaternion::from_scaled_axis(Vector3::z() * yaw);
    q.scaled_axis().into()
}

/// The report of one constraint family in a decision (a family the filter did not report
/// fails the test).
pub fn report(
    decision: &safety_qp::Decision,
    kind: safety_qp::ConstraintKind,
) -> &safety_qp::ConstraintReport {
    decision
        .constraints
        .iter()
        .find(|c| c.kind == kind)
        .unwrap_or_else(|| panic!("{kind:?} not reported: {:?}", decision.constraints))
}

/// The flat skin as a height map.
pub fn flat_skin() -> SurfaceSpec {
    SurfaceSpec::HeightMap {
        origin_m: [-1.0, -1.0],
        spacing_m: 0.25,
        nx: 9,
        ny: 9,
        heights_m: vec![SKIN_Z; 81],
    }
}

/// A probe pressed `depth` m into the skin with the normal force the spring gives.
pub fn pressed(depth: f64, force_n: f64) -> FilterState {
    let mut state = probe_at([0.0, 0.0, SKIN_Z - depth]);
    state.measured_wrench.force_n = [0.0, 0.0, force_n];
    state
}

/// Margins the oracle computes for a command, by limit name; negative means violated.
#[derive(Debug)]
pub struct OracleMargins(pub Vec<(&'static str, f64, f64)>);

impl OracleMargins {
    /// Names of the limits the command violates.
    pub fn violated(&self) -> Vec<&'static str> {
        self.0
            .iter()
            .filter(|(_, _, after)| *after < -EPS)
            .map(|(n, _, _)| *n)
            .collect()
    }
}

/// Recomputes every limit for `step` from the state (flat skin at SKIN_Z or none), returning
/// (name, margin before, margin after).
pub fn oracle(state: &FilterState, limits: &Limits, step: &Step) -> OracleMargins {
    let l = limits;
    let dt = state.tick_period_s;
    let p = Vector3::from(state.commanded_pose.position_m);
    let dp = step.dp();
    let dphi = step.dphi();
    let p_new = p + dp;
    let rot =
        UnitQuaternion::from_scaled_axis(Vector3::from(state.commanded_pose.rotation_vector_rad));
    let rot_new = UnitQuaternion::from_scaled_axis(dphi) * rot;
    let normal = state
        .contact_normal
        .map(|n| Vector3::from(n).normalize())
        .unwrap_or_else(Vector3::z);
    let force = Vector3::from(state.measured_wrench.force_n);
    let f_n = force.dot(&normal);
    let f_t = force - normal * f_n;
    let distance = state.surface.as_ref().map(|_| (p.z - SKIN_Z) * normal.z);
    let distance_new = state
        .surface
        .as_ref()
        .map(|_| (p_new.z - SKIN_Z) * normal.z);
    let contact = f_n >= l.force.contact_threshold_n || distance.is_some_and(|d| d <= 0.0);
    let near =
        contact || distance.is_none_or(|d| d - l.speed.free_m_s * dt <= l.speed.near_distance_m);
    let v_max = match distance {
        Some(d) if !contact => {
            let ramp = ((d - l.speed.free_m_s * dt - l.speed.near_distance_m)
                / l.speed.near_ramp_m)
                .clamp(0.0, 1.0);
            l.speed.near_m_s + (l.speed.free_m_s - l.speed.near_m_s) * ramp
        }
        _ => l.speed.near_m_s,
    };
    let prev = &state.previous_step;
    let mut m: Vec<(&'static str, f64, f64)> = vec![
        ("speed", 0.0, v_max * dt - dp.norm()),
        (
            "angular_speed",
            0.0,
            l.speed.angular_rad_s * dt - dphi.norm(),
        ),
        (
            "acceleration",
            0.0,
            l.acceleration.linear_m_s2 * dt * dt - (dp - prev.dp()).norm(),
        ),
        (
            "angular_acceleration",
            0.0,
            l.acceleration.angular_rad_s2 * dt * dt - (dphi - prev.dphi()).norm(),
        ),
    ];
    if near {
        m.push((
            "into_tissue",
            0.0,
            l.speed.into_tissue_m_s * dt + normal.dot(&dp),
        ));
    }
    let box_margin = |q: &Vector3<f64>| {
        (0..3)
            .map(|i| (l.workspace.max_m[i] - q[i]).min(q[i] - l.workspace.min_m[i]))
            .fold(f64::INFINITY, f64::min)
    };
    m.push(("workspace", box_margin(&p), box_margin(&p_new)));
    if let (Some(d), Some(d_new)) = (distance, distance_new) {
        m.push((
            "depth",
            d + l.workspace.max_indentation_m,
            d_new + l.workspace.max_indentation_m,
        ));
    }
    // The probe face as a 60 mm x 22 mm rectangle in the TCP's x-y plane: each of its corners
    // moves from where the arm measures it to where the step puts it, and the tissue under
    // the corner that moves most pushes back (a linear spring of either stiffness bound).
    let measured = state.measured_pose.to_isometry();
    let commanded_new = Isometry3::from_parts(Translation3::from(p_new), rot_new);
    let corner_moves: Vec<Vector3<f64>> = [
        (0.030, 0.011),
        (0.030, -0.011),
        (-0.030, 0.011),
        (-0.030, -0.011),
    ]
    .iter()
    .map(|&(x, y)| {
        let corner = Point3::new(x, y, 0.0);
        commanded_new * corner - measured * corner
    })
    .collect();
    let ks = [state.stiffness.lower_n_m, state.stiffness.upper_n_m];
    // The most the normal force grows: the corner that moves in most, at either stiffness.
    let pressed_in = ks
        .iter()
        .flat_map(|k| corner_moves.iter().map(move |d| k * (-normal.dot(d))))
        .fold(f64::NEG_INFINITY, f64::max);
    let tilt = |r: &UnitQuaternion<f64>| (r * Vector3::z()).angle(&-normal);
    if near {
        m.push((
            "force",
            l.force.hard_max_n - f_n,
            l.force.hard_max_n - (f_n + pressed_in),
        ));
    }
    if contact {
        // Coulomb's law on the face: the tangential force is the measured one less friction of
        // up to μ times the pressure on the face (at most |F|, the pressure being orthogonal to
        // the friction) in any direction of the tangent plane, plus friction of up to μ times
        // the new pressure in any other (a face that sticks pulls the skin by no more). The
        // pressure grows along the probe axis, so by the normal force's change at the corner
        // that moves in most over the cosine of the axis' tilt from the normal. The worst is
        // searched over 16 directions for each.
        let mu = l.force.friction_max;
        let helper = if normal.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let t1 = normal.cross(&helper).normalize();
        let t2 = normal.cross(&t1);
        let directions: Vec<Vector3<f64>> = (0..16)
            .map(|i| {
                let a = std::f64::consts::TAU * i as f64 / 16.0;
                t1 * a.cos() + t2 * a.sin()
            })
            .collect();
        // The pressure, along the axis tilted by `t` from the normal, is `P cos t` along the
        // normal, and the friction takes at most `μ P sin t` from that: `P <= F_n / (cos t -
        // μ sin t)`, and at most |F|.
        let tilted = tilt(&rot).cos() - mu * tilt(&rot).sin();
        let pressure_now = if tilted > 0.0 {
            force.norm().min(f_n.max(0.0) / tilted)
        } else {
            force.norm()
        };
        let worst_with = |pressure_change: f64| {
            let pressure_new = (pressure_now + pressure_change).max(0.0);
            let mut worst: f64 = 0.0;
            for u in &directions {
                for v in &directions {
                    let shear = f_t - u * (mu * pressure_now) + v * (mu * pressure_new);
                    worst = worst.max(shear.norm());
                }
            }
            worst
        };
        m.push((
            "lateral",
            l.force.lateral_max_n - worst_with(0.0),
            l.force.lateral_max_n - worst_with(pressed_in / tilt(&rot_new).cos()),
        ));
    }
    m.push((
        "tilt",
        l.tilt_max_rad() - tilt(&rot),
        l.tilt_max_rad() - tilt(&rot_new),
    ));
    let j = Matrix6::from_fn(|r, c| state.joints.jacobian[r][c]);
    let q = Vector6::from(state.joints.positions_rad);
    let dq = j.try_inverse().unwrap() * Vector6::from(step.to_array());
    let joint_margin = |q: &Vector6<f64>| {
        (0..6)
            .map(|i| {
                let lo = state.joints.lower_rad[i] + l.joints.margin_rad;
                let hi = state.joints.upper_rad[i] - l.joints.margin_rad;
                (q[i] - lo).min(hi - q[i])
            })
            .fold(f64::INFINITY, f64::min)
    };
    m.push(("joints", joint_margin(&q), joint_margin(&(q + dq))));
    // The elbow (q3) and wrist 2 (q5) are singular wherever sin q = 0: keep each at least
    // the margin from the nearest multiple of pi.
    let singular_margin = |q: &Vector6<f64>| {
        [2, 4]
            .map(|i| {
                let nearest = (q[i] / std::f64::consts::PI).round() * std::f64::consts::PI;
                (q[i] - nearest).abs() - l.joints.singularity_margin_rad
            })
            .into_iter()
            .fold(f64::INFINITY, f64::min)
    };
    m.push((
        "singularity",
        singular_margin(&q),
        singular_margin(&(q + dq)),
    ));
    OracleMargins(m)
}
