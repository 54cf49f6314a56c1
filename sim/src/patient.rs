//! The virtual patient in the robot base frame: pose on the bed, breathing, sudden motion, probe
//! contact (implements [`ur7e_twin::Environment`]) and the body-surface height map.
//!
//! Patient pose (see [`VirtualPatient::default_patient_pose`]): supine on a bed in front of the
//! robot, head toward base `-y`, so the patient's left (`+x` patient) is toward the robot
//! (base `-x`); the midline runs along base `y` at base `x = 0.45 m`; the bed top is at base
//! `z = -0.05 m`, which puts the anterior skin 0.12-0.25 m above the base depending on BMI, and
//! every target of the five tasks within 0.35-0.6 m of the base axis (UR7e reach 0.85 m).

use crate::anatomy::Anatomy;
pub use crate::contact::ContactDetail;
use crate::contact::{Skin, TissueLaw, face_contact};
use crate::subject::Subject;
use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use ur7e_twin::{ContactSample, Environment};

/// Characteristic indentation of the stiffening law, m: tangent stiffness is `k (1 + d / D0)`.
pub const STIFFENING_DEPTH_M: f64 = 0.02;

/// Probe geometry: a convex (curvilinear) abdominal probe. TCP at the face centre, `z` along
/// the beam, `x` toward the marker; the image plane is the TCP `x-z` plane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProbeGeometry {
    /// Radius of curvature of the face, m.
    pub radius_m: f64,
    /// Field of view (full fan angle), rad.
    pub fov_rad: f64,
    /// Half size of the probe body along TCP `x`, m.
    pub body_half_x_m: f64,
    /// Half size of the probe body along TCP `y`, m.
    pub body_half_y_m: f64,
    /// Length of the probe body behind the face, m.
    pub body_length_m: f64,
    /// Length of the holder between the probe body and the flange, m.
    pub holder_length_m: f64,
}

impl Default for ProbeGeometry {
    fn default() -> Self {
        Self {
            radius_m: 0.05,
            fov_rad: 60f64.to_radians(),
            body_half_x_m: 0.03,
            body_half_y_m: 0.011,
            body_length_m: 0.11,
            holder_length_m: 0.06,
        }
    }
}

impl ProbeGeometry {
    /// Point of the face at fan angle `theta` (TCP frame).
    pub fn face_point(&self, theta: f64) -> Vector3<f64> {
        Vector3::new(
            self.radius_m * theta.sin(),
            0.0,
            self.radius_m * (theta.cos() - 1.0),
        )
    }

    /// Beam direction at fan angle `theta` (TCP frame).
    pub fn beam_dir(&self, theta: f64) -> Vector3<f64> {
        Vector3::new(theta.sin(), 0.0, theta.cos())
    }
}

/// A sudden patient movement for fault tests: between `start_s` and `start_s + duration_s` the
/// patient translates by `translation_m` (base frame) and turns by `yaw_rad` about base `z`,
/// along a smooth ramp, and stays there.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SuddenMotion {
    /// Start time, s (robot clock).
    pub start_s: f64,
    /// Ramp duration, s.
    pub duration_s: f64,
    /// Total displacement, m, base frame.
    pub translation_m: Vector3<f64>,
    /// Total rotation about base `z`, rad.
    pub yaw_rad: f64,
}

impl SuddenMotion {
    fn offset(&self, time_s: f64) -> Isometry3<f64> {
        let u = ((time_s - self.start_s) / self.duration_s.max(1e-6)).clamp(0.0, 1.0);
        let w = u * u * (3.0 - 2.0 * u);
        Isometry3::from_parts(
            Translation3::from(self.translation_m * w),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw_rad * w),
        )
    }
}

/// A regular grid of surface heights in the robot base frame: `heights_m[iy * nx + ix]` is the
/// base-frame `z` of the top surface (skin, else bed) at `x = origin_m[0] + ix * spacing_m`,
/// `y = origin_m[1] + iy * spacing_m`.
#[derive(Clone, Debug, PartialEq)]
pub struct HeightMap {
    /// Base-frame `x, y` of sample `(0, 0)`, m.
    pub origin_m: [f64; 2],
    /// Grid spacing, m.
    pub spacing_m: f64,
    /// Samples along `x`.
    pub nx: usize,
    /// Samples along `y`.
    pub ny: usize,
    /// Heights, m, row-major in `y`.
    pub heights_m: Vec<f64>,
}

impl HeightMap {
    /// Bilinear height at a base-frame `(x, y)`; `None` outside the grid.
    pub fn height_at(&self, x: f64, y: f64) -> Option<f64> {
        let fx = (x - self.origin_m[0]) / self.spacing_m;
        let fy = (y - self.origin_m[1]) / self.spacing_m;
        if !(fx >= 0.0 && fy >= 0.0 && fx <= (self.nx - 1) as f64 && fy <= (self.ny - 1) as f64) {
            return None;
        }
        let (ix, iy) = (
            (fx as usize).min(self.nx - 2),
            (fy as usize).min(self.ny - 2),
        );
        let (u, v) = (fx - ix as f64, fy - iy as f64);
        let h = |i: usize, j: usize| self.heights_m[j * self.nx + i];
        Some(
            h(ix, iy) * (1.0 - u) * (1.0 - v)
                + h(ix + 1, iy) * u * (1.0 - v)
                + h(ix, iy + 1) * (1.0 - u) * v
                + h(ix + 1, iy + 1) * u * v,
        )
    }
}

/// A face point closer than this to the skin (gel layer) still couples acoustically, m.
pub const GEL_TOLERANCE_M: f64 = 0.0005;

/// The top surface over one point of the bed ([`VirtualPatient::surface_at`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfacePoint {
    /// Base-frame height, m.
    pub height_m: f64,
    /// Whether it is the patient's skin (else the bed top).
    pub skin: bool,
}

/// The virtual patient: subject, anatomy, pose on the bed, breathing and sudden motion.
#[derive(Clone, Debug)]
pub struct VirtualPatient {
    /// Who this is.
    pub subject: Subject,
    /// The labelled phantom.
    pub anatomy: Anatomy,
    /// Breathing on (default) or frozen at end-expiration.
    pub breathing_enabled: bool,
    /// Patient frame in the base frame before any sudden motion.
    pub patient_in_base: Isometry3<f64>,
    /// The probe the robot holds.
    pub probe: ProbeGeometry,
    motions: Vec<SuddenMotion>,
}

impl VirtualPatient {
    /// A patient on the bed in the default pose, breathing.
    pub fn new(subject: Subject) -> VirtualPatient {
        let anatomy = Anatomy::new(&subject);
        VirtualPatient {
            subject,
            anatomy,
            breathing_enabled: true,
            patient_in_base: Self::default_patient_pose(),
            probe: ProbeGeometry::default(),
            motions: Vec::new(),
        }
    }

    /// Patient frame in the base frame: rotated by pi about `z` (head toward base `-y`, patient's
    /// left toward the robot), midline at base `x = 0.55 m`, bed top at base `z = -0.05 m`.
    pub fn default_patient_pose() -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.55, 0.0, -0.05),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI),
        )
    }

    /// Adds a sudden motion (fault tests).
    pub fn add_sudden_motion(&mut self, motion: SuddenMotion) {
        self.motions.push(motion);
    }

    /// Breathing state in `[0, 1]` at `time_s` (0 when breathing is off).
    pub fn breathing_state(&self, time_s: f64) -> f64 {
        if self.breathing_enabled {
            self.subject.breathing.state(time_s)
        } else {
            0.0
        }
    }

    /// Patient frame in the base frame at `time_s`, sudden motions included.
    pub fn patient_pose_at(&self, time_s: f64) -> Isometry3<f64> {
        self.motions
            .iter()
            .fold(self.patient_in_base, |pose, m| m.offset(time_s) * pose)
    }

    /// Small-indentation and worst-case tangent stiffness (N/m) up to `max_force_n`, the
    /// interval a safety filter must assume.
    pub fn stiffness_bounds_n_per_m(&self, max_force_n: f64) -> (f64, f64) {
        let k = self.subject.stiffness_n_per_mm * 1000.0;
        let d0 = STIFFENING_DEPTH_M;
        let d = d0 * (-1.0 + (1.0 + 2.0 * max_force_n.max(0.0) / (k * d0)).sqrt());
        (k, k * (1.0 + d / d0))
    }

    /// The subject's tissue law (whole-probe stiffness with stiffening, damping, friction).
    pub fn tissue_law(&self) -> TissueLaw {
        TissueLaw {
            stiffness_n_m: self.subject.stiffness_n_per_mm * 1000.0,
            stiffening_depth_m: STIFFENING_DEPTH_M,
            damping_n_s_m: self.subject.damping_n_s_m,
            friction: self.subject.friction,
        }
    }

    /// Normal force of the tissue law for indentation `d` (m) and indentation rate `rate` (m/s):
    /// the axial force of the probe pressed straight into a flat skin with its face centre at
    /// that indentation.
    pub fn normal_force_n(&self, indentation_m: f64, rate_m_s: f64) -> f64 {
        self.tissue_law().normal_force_n(indentation_m, rate_m_s)
    }

    /// Face points (base frame) and their signed skin distances (m, negative inside) at `time_s`.
    pub fn face_distances(
        &self,
        tcp: &Isometry3<f64>,
        time_s: f64,
        thetas: &[f64],
    ) -> Vec<(Point3<f64>, f64, Vector3<f64>)> {
        let patient = self.patient_pose_at(time_s);
        let s = self.breathing_state(time_s);
        thetas
            .iter()
            .map(|&theta| {
                let fb = tcp * Point3::from(self.probe.face_point(theta));
                let fp = patient.inverse_transform_point(&fb);
                let (sd, n) = self.anatomy.torso.signed_distance(&fp.coords, s);
                (fb, sd, patient.rotation * n)
            })
            .collect()
    }

    /// The contact model ([`crate::contact::face_contact`]): the subject's tissue law as a
    /// Winkler pressure over the probe face, each element pushing back along its own face normal,
    /// Coulomb friction (regularised below 2 mm/s) against the sliding velocity, torque about the
    /// TCP from the pressure distribution. The skin's own motion (breathing, sudden motion)
    /// enters the damping through the indentation rate.
    pub fn contact_detail(
        &self,
        tcp: &Isometry3<f64>,
        velocity_m_s: &Vector3<f64>,
        time_s: f64,
    ) -> ContactDetail {
        let skin = PatientSkin::new(self, time_s);
        face_contact(&self.probe, &self.tissue_law(), &skin, tcp, velocity_m_s)
    }

    /// The body surface (skin where the torso is, bed top elsewhere) as a base-frame height map
    /// over `x_range` x `y_range` (m) at `spacing_m`, at robot time `time_s`. Assumes the patient
    /// is only turned about the vertical, as [`SuddenMotion`] guarantees.
    pub fn surface_height_map(
        &self,
        time_s: f64,
        x_range: (f64, f64),
        y_range: (f64, f64),
        spacing_m: f64,
    ) -> HeightMap {
        let spacing_m = spacing_m.max(1e-4);
        let nx = (((x_range.1 - x_range.0) / spacing_m).floor() as usize + 1).max(2);
        let ny = (((y_range.1 - y_range.0) / spacing_m).floor() as usize + 1).max(2);
        let patient = self.patient_pose_at(time_s);
        let s = self.breathing_state(time_s);
        let mut heights_m = Vec::with_capacity(nx * ny);
        for iy in 0..ny {
            for ix in 0..nx {
                let x = x_range.0 + ix as f64 * spacing_m;
                let y = y_range.0 + iy as f64 * spacing_m;
                heights_m.push(self.surface_under(&patient, s, x, y).height_m);
            }
        }
        HeightMap {
            origin_m: [x_range.0, y_range.0],
            spacing_m,
            nx,
            ny,
            heights_m,
        }
    }

    /// The top surface over base-frame `(x, y)` at `time_s`: the skin where the torso is, the
    /// bed top elsewhere.
    pub fn surface_at(&self, x: f64, y: f64, time_s: f64) -> SurfacePoint {
        self.surface_under(
            &self.patient_pose_at(time_s),
            self.breathing_state(time_s),
            x,
            y,
        )
    }

    fn surface_under(&self, patient: &Isometry3<f64>, s: f64, x: f64, y: f64) -> SurfacePoint {
        let p = patient.inverse_transform_point(&Point3::new(x, y, 0.0));
        let skin = self.anatomy.torso.surface_z(p.x, p.y, s);
        SurfacePoint {
            height_m: (patient * Point3::new(p.x, p.y, skin.unwrap_or(0.0))).z,
            skin: skin.is_some(),
        }
    }

    /// The default height map: the whole bed at 5 mm spacing.
    pub fn default_height_map(&self, time_s: f64) -> HeightMap {
        let c = self.patient_pose_at(time_s).translation.vector;
        self.surface_height_map(
            time_s,
            (c.x - 0.35, c.x + 0.35),
            (c.y - 0.45, c.y + 0.45),
            0.005,
        )
    }

    /// Base-frame point and outward normal of the skin where the line `point + t * dir` meets it
    /// from outside (at breathing state of `time_s`).
    pub fn skin_along(
        &self,
        point: &Point3<f64>,
        dir: &Vector3<f64>,
        time_s: f64,
    ) -> Option<(Point3<f64>, Vector3<f64>)> {
        let patient = self.patient_pose_at(time_s);
        let o = patient.inverse_transform_point(point);
        let d = patient.inverse_transform_vector(dir).normalize();
        let (t, n) = self
            .anatomy
            .torso
            .ray_hit(&o.coords, &d, self.breathing_state(time_s))?;
        Some((patient * (o + d * t), patient.rotation * n))
    }
}

impl VirtualPatient {
    /// The pose `pose` moved along its own beam axis until the axial contact force is
    /// `force_n` (static, at `time_s`); `None` if no depth within 60 mm reaches it.
    pub fn press_to_force(
        &self,
        pose: &Isometry3<f64>,
        time_s: f64,
        force_n: f64,
    ) -> Option<Isometry3<f64>> {
        let axis = pose.rotation * Vector3::z();
        let at = |d: f64| {
            let mut p = *pose;
            p.translation.vector += axis * d;
            p
        };
        let force = |d: f64| {
            self.contact_detail(&at(d), &Vector3::zeros(), time_s)
                .axial_force_n
        };
        let (mut lo, mut hi) = (-0.06, 0.06);
        if force(hi) < force_n || force(lo) > force_n {
            return None;
        }
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if force(mid) < force_n {
                lo = mid
            } else {
                hi = mid
            }
        }
        Some(at(0.5 * (lo + hi)))
    }
}

/// The patient's skin at one instant, as the contact model sees it (the patient pose kept as
/// a rotation matrix: the contact model evaluates a few dozen points per call).
struct PatientSkin<'a> {
    patient: &'a VirtualPatient,
    time_s: f64,
    /// Patient to base rotation.
    rotation: Rotation3<f64>,
    /// Patient origin in the base frame, m.
    origin_m: Vector3<f64>,
    state: f64,
}

impl<'a> PatientSkin<'a> {
    fn new(patient: &'a VirtualPatient, time_s: f64) -> Self {
        let pose = patient.patient_pose_at(time_s);
        PatientSkin {
            patient,
            time_s,
            rotation: pose.rotation.to_rotation_matrix(),
            origin_m: pose.translation.vector,
            state: patient.breathing_state(time_s),
        }
    }
}

impl Skin for PatientSkin<'_> {
    fn signed_distance(&self, point: &Point3<f64>) -> (f64, Vector3<f64>) {
        let p = self
            .rotation
            .inverse_transform_vector(&(point.coords - self.origin_m));
        let (sd, n) = self.patient.anatomy.torso.signed_distance(&p, self.state);
        (sd, self.rotation * n)
    }

    fn advance_rate_m_s(&self, point: &Point3<f64>) -> f64 {
        let dt = 1e-3;
        let later = self.patient.patient_pose_at(self.time_s + dt);
        let p = later.inverse_transform_point(point);
        let s = self.patient.breathing_state(self.time_s + dt);
        let (d1, _) = self.patient.anatomy.torso.signed_distance(&p.coords, s);
        (self.signed_distance(point).0 - d1) / dt
    }
}

impl Environment for VirtualPatient {
    fn contact(
        &mut self,
        tcp_pose: &Isometry3<f64>,
        tcp_velocity_m_s: &Vector3<f64>,
        time_s: f64,
    ) -> ContactSample {
        self.contact_detail(tcp_pose, tcp_velocity_m_s, time_s)
            .sample
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::probe_rotation;

    fn patient() -> VirtualPatient {
        VirtualPatient::new(Subject::held_out()[1].clone())
    }

    fn pressed(p: &VirtualPatient, depth_m: f64, time_s: f64) -> Isometry3<f64> {
        let top = Point3::new(0.55, 0.05, 1.0);
        let (skin, _) = p.skin_along(&top, &-Vector3::z(), time_s).unwrap();
        Isometry3::from_parts(
            Translation3::from(skin.coords - Vector3::z() * depth_m),
            probe_rotation(-Vector3::z(), Vector3::y()),
        )
    }

    #[test]
    fn force_grows_with_indentation_and_is_zero_without_contact() {
        let mut p = patient();
        p.breathing_enabled = false;
        let free = p.contact(&pressed(&p, -0.01, 0.0), &Vector3::zeros(), 0.0);
        assert_eq!(free, ContactSample::free());
        let mut last = 0.0;
        for i in 1..40 {
            let d = i as f64 * 0.0005;
            let c = p.contact_detail(&pressed(&p, d, 0.0), &Vector3::zeros(), 0.0);
            assert!(c.sample.in_contact);
            assert!(
                c.axial_force_n > last,
                "force must grow: {} <= {last} at {d}",
                c.axial_force_n
            );
            last = c.axial_force_n;
        }
        let (k_lo, k_hi) = p.stiffness_bounds_n_per_m(20.0);
        assert!(k_lo >= 200.0 && k_hi <= 2000.0 * 2.0 && k_lo < k_hi);
    }

    #[test]
    fn a_probe_tilted_across_its_face_shows_the_tilt_in_the_moment() {
        let mut p = patient();
        p.breathing_enabled = false;
        let straight = pressed(&p, 0.004, 0.0);
        let c0 = p.contact_detail(&straight, &Vector3::zeros(), 0.0);
        // On the midline the skin is symmetric under the face: the CoP stays near the centre.
        assert!(c0.centre_of_pressure_tcp_m.xy().norm() < 1e-4);
        let tilt = 8f64.to_radians();
        let tilted = Isometry3::from_parts(
            straight.translation,
            straight.rotation * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt),
        );
        let c = p.contact_detail(&tilted, &Vector3::zeros(), 0.0);
        let f = c.sample.force_n;
        let axis = tilted.rotation * Vector3::z();
        // Across the flat face direction the force follows the probe axis, not the skin normal.
        assert!(
            f.angle(&-axis) < 0.2 * tilt,
            "{:.2} deg",
            f.angle(&-axis).to_degrees()
        );
        assert!(f.angle(&c.normal) > 0.8 * tilt);
        // The tilt shows in the moment: Winkler e = phi w^2 / (12 d) = 1.4 mm at 8 deg, 4 mm.
        let w = 2.0 * p.probe.body_half_y_m;
        let e = tilt * w * w / (12.0 * 0.004);
        let cop = c.centre_of_pressure_tcp_m.y.abs();
        assert!(cop > 0.5 * e && cop < 2.0 * e, "CoP {} mm", cop * 1e3);
        assert!(c.sample.torque_n_m.norm() > 0.5 * e * f.norm());
    }

    #[test]
    fn breathing_changes_the_force_and_the_surface() {
        let p = patient();
        let pose = pressed(&p, 0.004, 0.0);
        let period = 1.0 / p.subject.breathing.frequency_hz;
        let forces: Vec<f64> = (0..20)
            .map(|i| {
                p.contact_detail(&pose, &Vector3::zeros(), i as f64 * period / 20.0)
                    .axial_force_n
            })
            .collect();
        let (lo, hi) = forces
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), f| (a.min(*f), b.max(*f)));
        assert!(
            hi - lo > 0.5,
            "breathing should change the force: {lo}..{hi}"
        );
        let maps: Vec<_> = [0.0, 0.25, 0.5]
            .iter()
            .map(|f| p.default_height_map(f * period).heights_m)
            .collect();
        assert!(maps[0] != maps[1] || maps[0] != maps[2]);
    }

    #[test]
    fn height_map_matches_the_skin_and_sits_in_reach() {
        let p = patient();
        let map = p.default_height_map(0.0);
        let top = map.heights_m.iter().cloned().fold(f64::MIN, f64::max);
        assert!((0.1..=0.3).contains(&top), "surface top {top} m above base");
        let (skin, _) = p
            .skin_along(&Point3::new(0.50, 0.1, 1.0), &-Vector3::z(), 0.0)
            .unwrap();
        let h = map.height_at(0.50, 0.1).unwrap();
        assert!((h - skin.z).abs() < 1e-3);
        assert!(map.height_at(5.0, 0.0).is_none());
    }

    #[test]
    fn sudden_motion_moves_the_patient() {
        let mut p = patient();
        p.add_sudden_motion(SuddenMotion {
            start_s: 1.0,
            duration_s: 0.3,
            translation_m: Vector3::new(0.0, 0.02, 0.01),
            yaw_rad: 0.0,
        });
        assert_eq!(p.patient_pose_at(0.5), p.patient_in_base);
        let moved =
            p.patient_pose_at(2.0).translation.vector - p.patient_in_base.translation.vector;
        assert!((moved - Vector3::new(0.0, 0.02, 0.01)).norm() < 1e-12);
        // The patient rising 10 mm into a pressed probe raises the force.
        p.breathing_enabled = false;
        let pose = pressed(&p, 0.004, 0.0);
        let before = p
            .contact_detail(&pose, &Vector3::zeros(), 0.5)
            .axial_force_n;
        let after = p
            .contact_detail(&pose, &Vector3::zeros(), 2.0)
            .axial_force_n;
        assert!(after > before + 5.0, "{before} N -> {after} N");
    }
}
