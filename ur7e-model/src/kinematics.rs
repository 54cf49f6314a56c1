//! UR7e kinematics read from the shipped URDF: forward kinematics, geometric Jacobian, closed-form
//! inverse kinematics (the eight UR solutions) with a damped-least-squares fallback, joint limits
//! and the Jacobian's condition number.
//!
//! The chain is read from `urdf/ur7e.urdf` with urdf-rs; every joint transform comes from the file
//! (plus the configured [`ProbeTool`]). The closed form needs the UR's DH structure, so the loader
//! derives the DH lengths from the URDF and checks that a DH chain with those lengths reproduces the
//! URDF at a set of probe configurations; a file that breaks the structure is refused.

use nalgebra::{Isometry3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};

/// The shipped URDF text (UR5e kinematics, default probe tool).
pub const UR7E_URDF: &str = include_str!("../urdf/ur7e.urdf");

/// Number of arm joints.
pub const JOINTS: usize = 6;

/// Joint vector, rad, in the order base, shoulder, elbow, wrist 1, wrist 2, wrist 3.
pub type Joints = [f64; JOINTS];

/// Names of the six revolute joints, in chain order.
pub const JOINT_NAMES: [&str; JOINTS] = [
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
];

/// Errors from loading the model or solving inverse kinematics.
#[derive(Debug, thiserror::Error)]
pub enum KinematicsError {
    /// The URDF text did not parse.
    #[error("URDF parse error: {0}")]
    Urdf(String),
    /// The URDF lacks an element the UR chain needs, or has one of the wrong kind.
    #[error("URDF structure: {0}")]
    Structure(String),
    /// A pose or joint vector was not finite.
    #[error("non-finite input to kinematics")]
    NonFinite,
    /// Neither the closed form nor the numerical fallback reached the pose within limits.
    #[error(
        "no inverse kinematics solution within joint limits (residual {residual_m:.3e} m, {residual_rad:.3e} rad)"
    )]
    Unreachable {
        /// Position residual of the best attempt, m.
        residual_m: f64,
        /// Orientation residual of the best attempt, rad.
        residual_rad: f64,
    },
}

/// The probe tool mounted on the flange: holder offset from `tool0`, then the probe body along the
/// holder's z axis to the probe face (the TCP). The TCP's z axis is the holder's z axis (the beam).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeTool {
    /// Holder origin in the flange frame `tool0`, m.
    pub holder_xyz_m: [f64; 3],
    /// Holder orientation relative to `tool0`, URDF roll-pitch-yaw, rad.
    pub holder_rpy_rad: [f64; 3],
    /// Distance from the holder origin to the probe face along the holder z axis, m.
    pub probe_length_m: f64,
}

impl Default for ProbeTool {
    fn default() -> Self {
        Self {
            holder_xyz_m: [0.0, 0.0, 0.035],
            holder_rpy_rad: [0.0; 3],
            probe_length_m: 0.125,
        }
    }
}

impl ProbeTool {
    /// The transform from `tool0` to the TCP.
    pub fn flange_to_tcp(&self) -> Isometry3<f64> {
        let [x, y, z] = self.holder_xyz_m;
        let [r, p, yaw] = self.holder_rpy_rad;
        let holder = Isometry3::from_parts(
            Translation3::new(x, y, z),
            UnitQuaternion::from_euler_angles(r, p, yaw),
        );
        holder * Isometry3::translation(0.0, 0.0, self.probe_length_m)
    }
}

/// Limits of one joint.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct JointLimit {
    /// Lower position limit, rad.
    pub lower_rad: f64,
    /// Upper position limit, rad.
    pub upper_rad: f64,
    /// Speed limit, rad/s.
    pub velocity_rad_s: f64,
    /// Torque limit, N·m.
    pub effort_n_m: f64,
}

/// Standard DH lengths of the UR chain (a2, a3 negative as in Universal Robots' tables), m.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DhLengths {
    /// Base to shoulder height.
    pub d1: f64,
    /// Upper arm length (negative).
    pub a2: f64,
    /// Forearm length (negative).
    pub a3: f64,
    /// Wrist 1 offset.
    pub d4: f64,
    /// Wrist 2 offset.
    pub d5: f64,
    /// Wrist 3 offset (to the flange).
    pub d6: f64,
}

impl DhLengths {
    /// The six DH link transforms for joint angles `q` (Rz(q) Tz(d) Tx(a) Rx(alpha)).
    fn link(&self, i: usize, q: f64) -> Isometry3<f64> {
        let half_pi = std::f64::consts::FRAC_PI_2;
        let (a, alpha, d) = match i {
            0 => (0.0, half_pi, self.d1),
            1 => (self.a2, 0.0, 0.0),
            2 => (self.a3, 0.0, 0.0),
            3 => (0.0, half_pi, self.d4),
            4 => (0.0, -half_pi, self.d5),
            _ => (0.0, 0.0, self.d6),
        };
        Isometry3::rotation(Vector3::z() * q)
            * Isometry3::translation(a, 0.0, d)
            * Isometry3::rotation(Vector3::x() * alpha)
    }

    /// Flange pose of the DH chain.
    fn flange(&self, q: &Joints) -> Isometry3<f64> {
        (0..JOINTS).fold(Isometry3::identity(), |t, i| t * self.link(i, q[i]))
    }
}

/// The UR7e kinematic model with its probe tool.
#[derive(Clone, Debug)]
pub struct Ur7e {
    /// Parent-to-joint transforms of the six revolute joints (joint i at angle 0).
    origins: [Isometry3<f64>; JOINTS],
    /// Joint axes in their joint frames (unit).
    axes: [Vector3<f64>; JOINTS],
    /// wrist_3_link to tool0.
    wrist_to_flange: Isometry3<f64>,
    /// tool0 to the TCP.
    flange_to_tcp: Isometry3<f64>,
    limits: [JointLimit; JOINTS],
    dh: DhLengths,
}

fn pose_of(origin: &urdf_rs::Pose) -> Isometry3<f64> {
    let [x, y, z] = origin.xyz.0;
    let [r, p, yaw] = origin.rpy.0;
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(r, p, yaw),
    )
}

/// Pose error `(position, rotation vector)` taking `from` to `to`, base frame.
fn pose_error(from: &Isometry3<f64>, to: &Isometry3<f64>) -> Vector6<f64> {
    let dp = to.translation.vector - from.translation.vector;
    let dr = (to.rotation * from.rotation.inverse()).scaled_axis();
    Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

fn wrap_pi(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}

impl Ur7e {
    /// The shipped model with the tool of the URDF file.
    pub fn shipped() -> Self {
        Self::from_urdf_str(UR7E_URDF).expect("the shipped URDF is checked by the crate's tests")
    }

    /// The shipped model with a configured probe tool.
    pub fn with_probe(tool: &ProbeTool) -> Self {
        Self::shipped().with_tool(tool)
    }

    /// Replace the tool (tool0 to TCP) by `tool`.
    pub fn with_tool(mut self, tool: &ProbeTool) -> Self {
        self.flange_to_tcp = tool.flange_to_tcp();
        self
    }

    /// Read the chain `base .. wrist_3_link .. tool0 .. probe_holder .. tcp` from URDF text.
    pub fn from_urdf_str(text: &str) -> Result<Self, KinematicsError> {
        let robot =
            urdf_rs::read_from_string(text).map_err(|e| KinematicsError::Urdf(e.to_string()))?;
        let find = |name: &str| {
            robot
                .joints
                .iter()
                .find(|j| j.name == name)
                .ok_or_else(|| KinematicsError::Structure(format!("joint `{name}` missing")))
        };
        let mut origins = [Isometry3::identity(); JOINTS];
        let mut axes = [Vector3::z(); JOINTS];
        let mut limits = [JointLimit {
            lower_rad: 0.0,
            upper_rad: 0.0,
            velocity_rad_s: 0.0,
            effort_n_m: 0.0,
        }; JOINTS];
        let mut parent = "base".to_string();
        for (i, name) in JOINT_NAMES.iter().enumerate() {
            let j = find(name)?;
            if j.joint_type != urdf_rs::JointType::Revolute {
                return Err(KinematicsError::Structure(format!(
                    "joint `{name}` is not revolute"
                )));
            }
            if j.parent.link != parent {
                return Err(KinematicsError::Structure(format!(
                    "joint `{name}` has parent `{}`, expected `{parent}`",
                    j.parent.link
                )));
            }
            parent = j.child.link.clone();
            origins[i] = pose_of(&j.origin);
            let axis = Vector3::from(j.axis.xyz.0);
            if axis.norm().is_nan() || axis.norm() == 0.0 {
                return Err(KinematicsError::Structure(format!(
                    "joint `{name}` has a zero axis"
                )));
            }
            axes[i] = axis.normalize();
            let l = &j.limit;
            if !(l.lower < l.upper && l.velocity > 0.0) {
                return Err(KinematicsError::Structure(format!(
                    "joint `{name}` has invalid limits"
                )));
            }
            limits[i] = JointLimit {
                lower_rad: l.lower,
                upper_rad: l.upper,
                velocity_rad_s: l.velocity,
                effort_n_m: l.effort,
            };
        }
        let fixed =
            |name: &str, parent: &str, child: &str| -> Result<Isometry3<f64>, KinematicsError> {
                let j = find(name)?;
                if j.joint_type != urdf_rs::JointType::Fixed
                    || j.parent.link != parent
                    || j.child.link != child
                {
                    return Err(KinematicsError::Structure(format!(
                        "joint `{name}` must be fixed from `{parent}` to `{child}`"
                    )));
                }
                Ok(pose_of(&j.origin))
            };
        let wrist_to_flange = fixed("wrist_3_tool0", &parent, "tool0")?;
        let holder = fixed("tool0_probe_holder", "tool0", "probe_holder")?;
        let tcp = fixed("probe_holder_tcp", "probe_holder", "tcp")?;
        let dh = DhLengths {
            d1: origins[0].translation.z,
            a2: origins[2].translation.x,
            a3: origins[3].translation.x,
            d4: origins[3].translation.z,
            d5: -origins[4].translation.y,
            d6: origins[5].translation.y,
        };
        let model = Self {
            origins,
            axes,
            wrist_to_flange,
            flange_to_tcp: holder * tcp,
            limits,
            dh,
        };
        model.check_dh_structure()?;
        Ok(model)
    }

    fn check_dh_structure(&self) -> Result<(), KinematicsError> {
        let samples: [Joints; 4] = [
            [0.0; JOINTS],
            [0.3, -1.1, 1.4, -0.7, -1.5, 0.4],
            [-2.0, -0.4, -2.1, 1.9, 0.8, -2.7],
            [1.2, -2.5, 0.6, 2.9, 2.2, 1.3],
        ];
        for q in &samples {
            let err = pose_error(&self.flange(q), &self.dh.flange(q));
            if err.norm() > 1e-6 {
                return Err(KinematicsError::Structure(format!(
                    "chain is not a UR DH chain (mismatch {:.3e} at {q:?})",
                    err.norm()
                )));
            }
        }
        Ok(())
    }

    /// DH lengths derived from the URDF.
    pub fn dh(&self) -> DhLengths {
        self.dh
    }

    /// Joint limits from the URDF.
    pub fn limits(&self) -> &[JointLimit; JOINTS] {
        &self.limits
    }

    /// The tool transform tool0 to TCP.
    pub fn flange_to_tcp(&self) -> Isometry3<f64> {
        self.flange_to_tcp
    }

    /// Whether every joint is within its position limits shrunk by `margin_rad`.
    pub fn within_limits(&self, q: &Joints, margin_rad: f64) -> bool {
        q.iter().zip(&self.limits).all(|(q, l)| {
            q.is_finite() && *q >= l.lower_rad + margin_rad && *q <= l.upper_rad - margin_rad
        })
    }

    /// Frames of the six joints (after their origin, before their rotation) and the flange pose.
    fn joint_frames(&self, q: &Joints) -> ([Isometry3<f64>; JOINTS], Isometry3<f64>) {
        let mut frames = [Isometry3::identity(); JOINTS];
        let mut t = Isometry3::identity();
        for i in 0..JOINTS {
            t *= self.origins[i];
            frames[i] = t;
            t *= Isometry3::rotation(self.axes[i] * q[i]);
        }
        (frames, t * self.wrist_to_flange)
    }

    /// Link frames in the base frame: index 0 the base, index i the child link of joint i
    /// (shoulder, upper arm, forearm, wrist 1, wrist 2, wrist 3).
    pub fn link_frames(&self, q: &Joints) -> [Isometry3<f64>; JOINTS + 1] {
        let (frames, _) = self.joint_frames(q);
        let mut out = [Isometry3::identity(); JOINTS + 1];
        for i in 0..JOINTS {
            out[i + 1] = frames[i] * Isometry3::rotation(self.axes[i] * q[i]);
        }
        out
    }

    /// Flange (`tool0`) pose in the base frame.
    pub fn flange(&self, q: &Joints) -> Isometry3<f64> {
        self.joint_frames(q).1
    }

    /// TCP pose in the base frame.
    pub fn fk(&self, q: &Joints) -> Isometry3<f64> {
        self.flange(q) * self.flange_to_tcp
    }

    /// Geometric Jacobian of the TCP in the base frame: rows vx, vy, vz, wx, wy, wz.
    pub fn jacobian(&self, q: &Joints) -> Matrix6<f64> {
        let (frames, flange) = self.joint_frames(q);
        let p_tcp = (flange * self.flange_to_tcp).translation.vector;
        let mut j = Matrix6::zeros();
        for (i, (frame, axis)) in frames.iter().zip(&self.axes).enumerate() {
            let z = frame.rotation * axis;
            let v = z.cross(&(p_tcp - frame.translation.vector));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        j
    }

    /// Ratio of the largest to the smallest singular value of the Jacobian (infinite at a
    /// singularity). Linear rows are in m/rad, angular rows in rad/rad.
    pub fn condition_number(&self, q: &Joints) -> f64 {
        let sv = self.jacobian(q).singular_values();
        let max = sv.max();
        let min = sv.min();
        if min <= 0.0 { f64::INFINITY } else { max / min }
    }

    /// The closed-form solutions (up to eight, joints wrapped to (-pi, pi]) for a TCP pose, each
    /// checked against the DH chain. `q6_hint` is used for wrist 3 at a wrist singularity.
    pub fn ik_closed_form(&self, tcp: &Isometry3<f64>, q6_hint: f64) -> Vec<Joints> {
        let dh = self.dh;
        let flange = tcp * self.flange_to_tcp.inverse() * self.wrist_to_flange.inverse();
        let p06 = flange.translation.vector;
        let p05 = (flange * Translation3::new(0.0, 0.0, -dh.d6))
            .translation
            .vector;
        let r = p05.x.hypot(p05.y);
        if !(r.is_finite()) || r < dh.d4.abs() {
            return Vec::new();
        }
        let psi = p05.y.atan2(p05.x);
        let phi = (dh.d4 / r).clamp(-1.0, 1.0).acos();
        let t60 = flange.inverse().to_homogeneous();
        let mut out = Vec::with_capacity(8);
        for s1 in [1.0, -1.0] {
            let q1 = psi + s1 * phi + std::f64::consts::FRAC_PI_2;
            let (sn1, c1) = q1.sin_cos();
            let c5 = (p06.x * sn1 - p06.y * c1 - dh.d4) / dh.d6;
            if c5.abs() > 1.0 + 1e-12 {
                continue;
            }
            let acos5 = c5.clamp(-1.0, 1.0).acos();
            for s5 in [1.0, -1.0] {
                let q5 = s5 * acos5;
                let sn5 = q5.sin();
                let q6 = if sn5.abs() < 1e-10 {
                    q6_hint
                } else {
                    ((-t60[(1, 0)] * sn1 + t60[(1, 1)] * c1) / sn5)
                        .atan2((t60[(0, 0)] * sn1 - t60[(0, 1)] * c1) / sn5)
                };
                let t14 = dh.link(0, q1).inverse()
                    * flange
                    * dh.link(5, q6).inverse()
                    * dh.link(4, q5).inverse();
                let p14 = t14.translation.vector;
                let c3 = (p14.x * p14.x + p14.y * p14.y - dh.a2 * dh.a2 - dh.a3 * dh.a3)
                    / (2.0 * dh.a2 * dh.a3);
                if c3.abs() > 1.0 + 1e-12 {
                    continue;
                }
                let acos3 = c3.clamp(-1.0, 1.0).acos();
                for s3 in [1.0, -1.0] {
                    let q3 = s3 * acos3;
                    let (sn3, cs3) = q3.sin_cos();
                    let q2 = p14.y.atan2(p14.x) - (dh.a3 * sn3).atan2(dh.a2 + dh.a3 * cs3);
                    let t34 = (dh.link(1, q2) * dh.link(2, q3)).inverse() * t14;
                    let m = t34.rotation.to_rotation_matrix();
                    let q4 = m[(1, 0)].atan2(m[(0, 0)]);
                    let q = [q1, q2, q3, q4, q5, q6].map(wrap_pi);
                    if pose_error(&dh.flange(&q), &flange).norm() < 1e-7 {
                        out.push(q);
                    }
                }
            }
        }
        out
    }

    /// Move each joint of `q` by whole turns to the value nearest `reference` that stays within
    /// limits; `None` when some joint cannot be brought within limits.
    fn nearest_turns(&self, q: &Joints, reference: &Joints) -> Option<Joints> {
        let mut out = *q;
        for i in 0..JOINTS {
            let l = &self.limits[i];
            let tau = std::f64::consts::TAU;
            let k = ((reference[i] - q[i]) / tau).round();
            let mut best: Option<f64> = None;
            for dk in [-1.0, 0.0, 1.0] {
                let v = q[i] + (k + dk) * tau;
                if v >= l.lower_rad
                    && v <= l.upper_rad
                    && best.is_none_or(|b| (v - reference[i]).abs() < (b - reference[i]).abs())
                {
                    best = Some(v);
                }
            }
            out[i] = best?;
        }
        Some(out)
    }

    /// Damped least squares from `seed` toward `tcp`. Returns the joints and the final error.
    pub fn ik_dls(
        &self,
        tcp: &Isometry3<f64>,
        seed: &Joints,
        iterations: usize,
    ) -> (Joints, Vector6<f64>) {
        let mut q = *seed;
        let mut err = pose_error(&self.fk(&q), tcp);
        for _ in 0..iterations {
            if err.fixed_rows::<3>(0).norm() < 1e-11 && err.fixed_rows::<3>(3).norm() < 1e-11 {
                break;
            }
            let j = self.jacobian(&q);
            // Damping grows near singularities so that steps stay bounded.
            let lambda2 = if err.norm() < 1e-6 { 1e-12 } else { 1e-4 };
            let jjt = j * j.transpose() + Matrix6::identity() * lambda2;
            let Some(step) = jjt.lu().solve(&err).map(|y| j.transpose() * y) else {
                break;
            };
            let scale = (0.5 / step.amax()).min(1.0);
            let mut candidate = q;
            for i in 0..JOINTS {
                candidate[i] += scale * step[i];
            }
            let candidate_err = pose_error(&self.fk(&candidate), tcp);
            q = candidate;
            err = candidate_err;
        }
        (q, err)
    }

    /// How far the elbow stands above the straight line from the shoulder to wrist 1, m
    /// (vertical component of its offset from the nearest point of that segment; negative: the
    /// elbow hangs below it). An elbow-up arm keeps its upper arm and elbow high over a patient
    /// lying in front of it; an elbow-down one sweeps them low beside the body.
    pub fn elbow_rise_m(&self, q: &Joints) -> f64 {
        let frames = self.link_frames(q);
        let shoulder = frames[2].translation.vector;
        let elbow = frames[3].translation.vector;
        let wrist = frames[4].translation.vector;
        let line = wrist - shoulder;
        let s = ((elbow - shoulder).dot(&line) / line.norm_squared().max(1e-12)).clamp(0.0, 1.0);
        (elbow - (shoulder + line * s)).z
    }

    /// Inverse kinematics restricted to elbow-up solutions ([`Self::elbow_rise_m`] > 0): the
    /// one nearest `current` within limits, polished on the URDF chain. For choosing the
    /// configuration an arm is brought to over a patient; [`Self::ik`] then stays on its branch.
    pub fn ik_elbow_up(
        &self,
        tcp: &Isometry3<f64>,
        current: &Joints,
    ) -> Result<Joints, KinematicsError> {
        self.ik_among(tcp, current, |q| self.elbow_rise_m(q) > 0.0, false)
    }

    /// Inverse kinematics: the closed-form solution nearest `current` (joint-space distance) that
    /// lies within limits, polished on the URDF chain; the damped-least-squares fallback from
    /// `current` when the closed form gives nothing usable. The result reproduces `tcp` to 1e-9.
    pub fn ik(&self, tcp: &Isometry3<f64>, current: &Joints) -> Result<Joints, KinematicsError> {
        self.ik_among(tcp, current, |_| true, true)
    }

    /// The closed-form solutions that `accept` admits, nearest `current` first, polished; with
    /// `fallback`, damped least squares from `current` when none reaches the pose.
    fn ik_among(
        &self,
        tcp: &Isometry3<f64>,
        current: &Joints,
        accept: impl Fn(&Joints) -> bool,
        fallback: bool,
    ) -> Result<Joints, KinematicsError> {
        let finite = tcp.translation.vector.iter().all(|v| v.is_finite())
            && tcp.rotation.coords.iter().all(|v| v.is_finite())
            && current.iter().all(|v| v.is_finite());
        if !finite {
            return Err(KinematicsError::NonFinite);
        }
        let mut candidates: Vec<(f64, Joints)> = self
            .ik_closed_form(tcp, current[5])
            .iter()
            .filter_map(|q| self.nearest_turns(q, current))
            .filter(|q| accept(q))
            .map(|q| {
                (
                    q.iter()
                        .zip(current)
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum::<f64>(),
                    q,
                )
            })
            .collect();
        candidates.sort_by(|a, b| a.0.total_cmp(&b.0));
        let tol = |e: &Vector6<f64>| {
            e.fixed_rows::<3>(0).norm() < 1e-9 && e.fixed_rows::<3>(3).norm() < 1e-9
        };
        let mut best_err = Vector6::repeat(f64::INFINITY);
        for (_, q) in candidates.iter().take(2) {
            let (q, e) = self.ik_dls(tcp, q, 20);
            if tol(&e) && self.within_limits(&q, 0.0) && accept(&q) {
                return Ok(q);
            }
            if e.norm() < best_err.norm() {
                best_err = e;
            }
        }
        if fallback {
            let (q, e) = self.ik_dls(tcp, current, 200);
            if tol(&e) && self.within_limits(&q, 0.0) {
                return Ok(q);
            }
            if e.norm() < best_err.norm() {
                best_err = e;
            }
        }
        Err(KinematicsError::Unreachable {
            residual_m: best_err.fixed_rows::<3>(0).norm(),
            residual_rad: best_err.fixed_rows::<3>(3).norm(),
        })
    }
}

/// Pose interpolation: translation linear, rotation spherical, `s` in [0, 1].
pub fn interpolate_pose(from: &Isometry3<f64>, to: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    let s = s.clamp(0.0, 1.0);
    let t = from.translation.vector.lerp(&to.translation.vector, s);
    let r = from
        .rotation
        .try_slerp(&to.rotation, s, 1e-12)
        .unwrap_or(to.rotation);
    Isometry3::from_parts(Translation3::from(t), r)
}

/// A UR pose vector `[x, y, z, rx, ry, rz]` (m, rotation vector in rad) from an isometry.
pub fn pose_to_ur(pose: &Isometry3<f64>) -> [f64; 6] {
    let t = pose.translation.vector;
    let r = pose.rotation.scaled_axis();
    [t.x, t.y, t.z, r.x, r.y, r.z]
}

/// An isometry from a UR pose vector `[x, y, z, rx, ry, rz]`.
pub fn pose_from_ur(v: &[f64; 6]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_rotation_matrix(&Rotation3::new(Vector3::new(v[3], v[4], v[5]))),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// An independent DH forward kinematics with plain 4x4 arrays, Universal Robots' published
    /// UR5e table (standard DH): d1 0.1625, a2 -0.425, a3 -0.3922, d4 0.1333, d5 0.0997, d6 0.0996.
    fn dh_reference(q: &Joints) -> [[f64; 4]; 4] {
        let a = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0];
        let d = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996];
        let alpha = [
            std::f64::consts::FRAC_PI_2,
            0.0,
            0.0,
            std::f64::consts::FRAC_PI_2,
            -std::f64::consts::FRAC_PI_2,
            0.0,
        ];
        let mut t = [[0.0; 4]; 4];
        for (i, row) in t.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        for i in 0..6 {
            let (st, ct) = q[i].sin_cos();
            let (sa, ca) = alpha[i].sin_cos();
            let m = [
                [ct, -st * ca, st * sa, a[i] * ct],
                [st, ct * ca, -ct * sa, a[i] * st],
                [0.0, sa, ca, d[i]],
                [0.0, 0.0, 0.0, 1.0],
            ];
            let mut n = [[0.0; 4]; 4];
            for r in 0..4 {
                for c in 0..4 {
                    n[r][c] = (0..4).map(|k| t[r][k] * m[k][c]).sum();
                }
            }
            t = n;
        }
        t
    }

    fn random_joints(rng: &mut ChaCha8Rng) -> Joints {
        let mut q = [0.0; 6];
        for (i, v) in q.iter_mut().enumerate() {
            let span = if i == 2 { 3.0 } else { 6.0 };
            *v = rng.random_range(-span..span);
        }
        q
    }

    #[test]
    fn shipped_urdf_loads_and_is_a_ur_chain() {
        let m = Ur7e::shipped();
        let dh = m.dh();
        assert!((dh.d1 - 0.1625).abs() < 1e-12 && (dh.a2 + 0.425).abs() < 1e-12);
        assert!((dh.a3 + 0.3922).abs() < 1e-12 && (dh.d4 - 0.1333).abs() < 1e-12);
        assert!((dh.d5 - 0.0997).abs() < 1e-12 && (dh.d6 - 0.0996).abs() < 1e-12);
        assert!((m.limits()[2].upper_rad - std::f64::consts::PI).abs() < 1e-12);
        assert!((m.flange_to_tcp().translation.z - 0.16).abs() < 1e-12);
    }

    #[test]
    fn broken_urdf_is_refused() {
        let swapped = UR7E_URDF.replace("xyz=\"-0.425 0 0\"", "xyz=\"0 0 -0.425\"");
        assert!(matches!(
            Ur7e::from_urdf_str(&swapped),
            Err(KinematicsError::Structure(_))
        ));
        assert!(matches!(
            Ur7e::from_urdf_str("<robot"),
            Err(KinematicsError::Urdf(_))
        ));
        let no_tcp = UR7E_URDF.replace("probe_holder_tcp", "other");
        assert!(Ur7e::from_urdf_str(&no_tcp).is_err());
    }

    #[test]
    fn fk_matches_independent_dh() {
        let m = Ur7e::shipped();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..2000 {
            let q = random_joints(&mut rng);
            let r = dh_reference(&q);
            let f = m.flange(&q).to_homogeneous();
            for row in 0..3 {
                for col in 0..4 {
                    assert!(
                        (f[(row, col)] - r[row][col]).abs() < 1e-9,
                        "q {q:?} entry {row},{col}"
                    );
                }
            }
            // The TCP sits probe-length along the flange z axis with the default tool.
            let tcp = m.fk(&q);
            let expect = m.flange(&q) * Translation3::new(0.0, 0.0, 0.16);
            assert!((tcp.translation.vector - expect.translation.vector).norm() < 1e-12);
        }
    }

    #[test]
    fn configured_probe_tool_moves_the_tcp() {
        let tool = ProbeTool {
            holder_xyz_m: [0.01, 0.0, 0.02],
            holder_rpy_rad: [0.0, 0.3, 0.0],
            probe_length_m: 0.1,
        };
        let m = Ur7e::with_probe(&tool);
        let q = [0.1, -1.2, 1.3, -1.6, -1.5, 0.2];
        let tcp = m.fk(&q);
        let flange = m.flange(&q);
        let local = flange.inverse() * tcp;
        assert!(
            (local.translation.vector
                - Vector3::new(0.01 + 0.1 * 0.3f64.sin(), 0.0, 0.02 + 0.1 * 0.3f64.cos()))
            .norm()
                < 1e-12
        );
        // The beam (TCP z) is the holder z axis.
        let beam = local.rotation * Vector3::z();
        assert!((beam - Vector3::new(0.3f64.sin(), 0.0, 0.3f64.cos())).norm() < 1e-12);
    }

    #[test]
    fn closed_form_gives_eight_exact_solutions() {
        let m = Ur7e::shipped();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut total = 0;
        for _ in 0..300 {
            let q = random_joints(&mut rng);
            let target = m.fk(&q);
            let sols = m.ik_closed_form(&target, q[5]);
            assert!(!sols.is_empty(), "no solution for {q:?}");
            total += sols.len();
            for s in &sols {
                assert!(pose_error(&m.fk(s), &target).norm() < 1e-8);
            }
            // The generating joints are among the solutions (modulo whole turns).
            assert!(
                sols.iter()
                    .any(|s| s.iter().zip(&q).all(|(a, b)| wrap_pi(a - b).abs() < 1e-6))
            );
        }
        // Where both shoulder branches reach the wrist, all eight exist; on average well over half.
        assert!(
            total > 300 * 5,
            "closed form found too few solutions ({total})"
        );
    }

    #[test]
    fn ik_elbow_up_gives_an_elbow_up_solution_of_the_pose_or_none() {
        let m = Ur7e::shipped();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (mut up, mut down_only) = (0, 0);
        for _ in 0..500 {
            let q: Joints = std::array::from_fn(|_| rng.random_range(-3.0..3.0));
            let target = m.fk(&q);
            let elbow_up_exists = m
                .ik_closed_form(&target, q[5])
                .iter()
                .any(|s| m.elbow_rise_m(s) > 0.0 && m.within_limits(s, 0.0));
            match m.ik_elbow_up(&target, &[0.0; 6]) {
                Ok(sol) => {
                    up += 1;
                    assert!(m.elbow_rise_m(&sol) > 0.0);
                    let e = pose_error(&m.fk(&sol), &target);
                    assert!(e.norm() < 1e-8, "error {e}");
                }
                Err(_) => {
                    down_only += 1;
                    assert!(!elbow_up_exists, "an elbow-up solution of {q:?} was missed");
                }
            }
        }
        assert!(
            up > 100,
            "only {up} elbow-up solutions ({down_only} without)"
        );
    }

    #[test]
    fn ik_round_trip_to_1e_9_and_nearest_to_current() {
        let m = Ur7e::shipped();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..1000 {
            let q = random_joints(&mut rng);
            let target = m.fk(&q);
            // Current joints near the generating ones: the nearest solution is the generating one.
            let mut current = q;
            for v in current.iter_mut() {
                *v += rng.random_range(-0.05..0.05);
            }
            let sol = m.ik(&target, &current).expect("reachable");
            let e = pose_error(&m.fk(&sol), &target);
            assert!(e.fixed_rows::<3>(0).norm() < 1e-9 && e.fixed_rows::<3>(3).norm() < 1e-9);
            // The chosen solution is at least as near the current joints as the generating one.
            let dist = |a: &Joints| {
                a.iter()
                    .zip(&current)
                    .map(|(x, y)| (x - y) * (x - y))
                    .sum::<f64>()
            };
            assert!(
                dist(&sol) <= dist(&q) + 1e-9,
                "{sol:?} farther than {q:?} from {current:?}"
            );
        }
    }

    #[test]
    fn ik_refuses_unreachable_and_non_finite() {
        let m = Ur7e::shipped();
        let far = Isometry3::translation(3.0, 0.0, 0.5);
        assert!(matches!(
            m.ik(&far, &[0.0; 6]),
            Err(KinematicsError::Unreachable { .. })
        ));
        let nan = Isometry3::translation(f64::NAN, 0.0, 0.5);
        assert!(matches!(
            m.ik(&nan, &[0.0; 6]),
            Err(KinematicsError::NonFinite)
        ));
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let m = Ur7e::shipped();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let h = 1e-6;
        for _ in 0..200 {
            let q = random_joints(&mut rng);
            let j = m.jacobian(&q);
            for i in 0..6 {
                let mut qp = q;
                let mut qm = q;
                qp[i] += h;
                qm[i] -= h;
                let fp = m.fk(&qp);
                let fm = m.fk(&qm);
                let dp = (fp.translation.vector - fm.translation.vector) / (2.0 * h);
                let dr = (fp.rotation * fm.rotation.inverse()).scaled_axis() / (2.0 * h);
                for r in 0..3 {
                    assert!((j[(r, i)] - dp[r]).abs() < 1e-7);
                    assert!((j[(r + 3, i)] - dr[r]).abs() < 1e-7);
                }
            }
        }
    }

    #[test]
    fn condition_number_blows_up_at_singularities() {
        let m = Ur7e::shipped();
        // Wrist singularity: wrist 2 at zero aligns the wrist 1 and wrist 3 axes.
        assert!(m.condition_number(&[0.0, -1.2, 1.3, -1.6, 0.0, 0.2]) > 1e8);
        let good = m.condition_number(&[0.0, -1.2, 1.3, -1.6, -1.5, 0.2]);
        assert!(good.is_finite() && good < 100.0, "{good}");
    }

    #[test]
    fn ur_pose_vectors_round_trip() {
        let p = pose_from_ur(&[0.1, -0.2, 0.3, 0.4, -1.0, 2.0]);
        let v = pose_to_ur(&p);
        let back = pose_from_ur(&v);
        assert!(pose_error(&p, &back).norm() < 1e-12);
        let half = interpolate_pose(&Isometry3::identity(), &p, 0.5);
        assert!((half.translation.vector * 2.0 - p.translation.vector).norm() < 1e-12);
    }
}
