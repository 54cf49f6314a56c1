//! The five standard-plane tasks of the US-VLA paper, their target probe poses derived from each
//! subject's own anatomy, eight start poses per task, and the success test of DESIGN.md section 7.
//!
//! Targets are defined in the patient frame at mid-breath (organs half way through their
//! excursion, surface half raised), so a probe held on target sees the organ drift by half the
//! breathing excursion either way, as on a real patient. The TCP of a target sits on the skin;
//! the probe is pressed in along its axis by the contact force, so the position error ignores the
//! along-beam component and measures out-of-plane and in-plane lateral offset.

use crate::geometry::{probe_rotation, rotation_angle};
use crate::patient::VirtualPatient;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use thiserror::Error;

/// One of the five tasks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TaskId {
    /// 1: abdominal aorta, long axis (sagittal).
    AortaLongAxis,
    /// 2: subxiphoid transverse.
    SubxiphoidTransverse,
    /// 3: right subcostal oblique through the hepatic dome (tilt 30-40 degrees).
    RightSubcostalOblique,
    /// 4: left kidney, long axis.
    LeftKidneyLongAxis,
    /// 5: left kidney, transverse through the renal hilum.
    LeftKidneyTransverse,
}

/// A task number outside 1-5.
#[derive(Debug, Error, PartialEq)]
#[error("unknown task {0}: tasks are numbered 1 to 5")]
pub struct TaskError(pub String);

impl TaskId {
    /// All five, in order.
    pub const ALL: [TaskId; 5] = [
        TaskId::AortaLongAxis,
        TaskId::SubxiphoidTransverse,
        TaskId::RightSubcostalOblique,
        TaskId::LeftKidneyLongAxis,
        TaskId::LeftKidneyTransverse,
    ];

    /// Task number 1-5.
    pub fn number(self) -> u8 {
        self as u8 + 1
    }

    /// Task from its number 1-5.
    pub fn from_number(n: u8) -> Result<TaskId, TaskError> {
        Self::ALL
            .get((n as usize).wrapping_sub(1))
            .copied()
            .ok_or_else(|| TaskError(n.to_string()))
    }

    /// Task from its number as text (`"1"` to `"5"`).
    pub fn parse(text: &str) -> Result<TaskId, TaskError> {
        text.trim()
            .parse::<u8>()
            .map_err(|_| TaskError(text.chars().take(32).collect()))
            .and_then(Self::from_number)
    }

    /// The clinical instruction given to a policy.
    pub fn instruction(self) -> &'static str {
        match self {
            TaskId::AortaLongAxis => "Acquire the abdominal aorta long-axis view",
            TaskId::SubxiphoidTransverse => "Acquire the subxiphoid transverse view",
            TaskId::RightSubcostalOblique => {
                "Acquire the right subcostal oblique view through the hepatic dome"
            }
            TaskId::LeftKidneyLongAxis => "Acquire the left kidney long-axis view",
            TaskId::LeftKidneyTransverse => {
                "Acquire the left kidney transverse view through the renal hilum"
            }
        }
    }
}

/// Success thresholds (DESIGN.md section 7).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SuccessCriteria {
    /// Largest position error, m.
    pub position_tolerance_m: f64,
    /// Largest orientation error, rad.
    pub angle_tolerance_rad: f64,
    /// Scanning force band along the probe axis, N.
    pub force_band_n: (f64, f64),
    /// Consecutive ticks (15 Hz) the view must be held.
    pub hold_ticks: u32,
}

impl SuccessCriteria {
    /// Whether an axial force lies in the scanning band.
    pub fn at_scanning_force(&self, axial_force_n: f64) -> bool {
        (self.force_band_n.0..=self.force_band_n.1).contains(&axial_force_n)
    }
}

impl Default for SuccessCriteria {
    fn default() -> Self {
        Self {
            position_tolerance_m: 0.005,
            angle_tolerance_rad: 7f64.to_radians(),
            force_band_n: (5.0, 10.0),
            hold_ticks: 15,
        }
    }
}

/// Pose error of the probe from the target (scoring only; never shown to a policy).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlaneError {
    /// Distance from the target plane along its normal, m.
    pub out_of_plane_m: f64,
    /// In-plane offset across the beam, m.
    pub lateral_m: f64,
    /// Geodesic angle between the probe and target orientations, rad.
    pub angle_rad: f64,
}

impl PlaneError {
    /// Combined position error (out-of-plane and lateral), m.
    pub fn position_m(&self) -> f64 {
        self.out_of_plane_m.hypot(self.lateral_m)
    }
}

/// A task instantiated on one patient.
#[derive(Clone, Debug, PartialEq)]
pub struct Task {
    /// Which task.
    pub id: TaskId,
    /// Target TCP pose in the patient frame (mid-breath).
    pub target_patient: Isometry3<f64>,
    /// The structure the view is about (patient frame, mid-breath): aorta at the coeliac trunk,
    /// left lobe, hepatic dome, kidney centre, hilum.
    pub focus_patient: Vector3<f64>,
}

/// Beam tilt of the subxiphoid view, cranial, rad.
const SUBXIPHOID_TILT_RAD: f64 = 0.44;
/// Beam tilt of the subcostal view from the vertical, cranial, rad (31.5 degrees; about 37
/// degrees from the skin normal under the costal margin, which leans caudally and outward).
const SUBCOSTAL_TILT_RAD: f64 = 0.55;
/// Angle of the kidney approach from the vertical toward the flank, rad (40 degrees).
const KIDNEY_APPROACH_RAD: f64 = 0.70;

impl Task {
    /// Derives the task's target from the patient's anatomy.
    pub fn new(id: TaskId, patient: &VirtualPatient) -> Task {
        let an = &patient.anatomy;
        let l = an.landmarks;
        let mid = 0.5;
        let organ = |p: Vector3<f64>| p - Vector3::new(0.0, an.organ_amplitude_m * mid, 0.0);
        let torso = an.torso;
        let entry_along = |aim: Vector3<f64>, beam: Vector3<f64>| {
            let o = aim - beam * 1.0;
            let (t, _) = torso
                .ray_hit(&o, &beam, mid)
                .expect("the beam line crosses the skin");
            o + beam * t
        };
        let skin_above = |x: f64, y: f64| {
            Vector3::new(
                x,
                y,
                torso.surface_z(x, y, mid).expect("point over the torso"),
            )
        };
        let (entry, beam, marker, focus) = match id {
            TaskId::AortaLongAxis => {
                let axis = (l.aorta_cranial - l.aorta_caudal).normalize();
                let aim = l.coeliac_origin - axis * 0.01;
                let beam = -Vector3::z();
                (entry_along(aim, beam), beam, axis, l.coeliac_origin)
            }
            TaskId::SubxiphoidTransverse => {
                let entry = skin_above(0.0, l.xiphoid_y_m - 0.035);
                let beam = Vector3::new(0.0, SUBXIPHOID_TILT_RAD.sin(), -SUBXIPHOID_TILT_RAD.cos());
                let below_wall = (an.fat_m + an.muscle_m + 0.03) / SUBXIPHOID_TILT_RAD.cos();
                (entry, beam, Vector3::x(), entry + beam * below_wall)
            }
            TaskId::RightSubcostalOblique => {
                let dome = organ(l.liver_dome);
                let x_e = -0.5 * torso.half_width_m;
                let beam = Vector3::new(0.0, SUBCOSTAL_TILT_RAD.sin(), -SUBCOSTAL_TILT_RAD.cos());
                let along_margin = Vector3::new(-1.0, -l.costal_slope, 0.0).normalize();
                let normal = beam.cross(&along_margin);
                let f = |y: f64| normal.dot(&(dome - skin_above(x_e, y)));
                let margin = an.costal_margin_y(x_e);
                let (mut lo, mut hi) = (margin - 0.10, margin - 0.005);
                if f(lo).signum() == f(hi).signum() {
                    // No root below the margin: take the best point of a scan.
                    let best = (0..=100)
                        .map(|i| lo + (hi - lo) * i as f64 / 100.0)
                        .min_by(|a, b| f(*a).abs().total_cmp(&f(*b).abs()));
                    lo = best.unwrap_or(hi);
                    hi = lo;
                }
                for _ in 0..60 {
                    let m = 0.5 * (lo + hi);
                    if f(m).signum() == f(lo).signum() {
                        lo = m
                    } else {
                        hi = m
                    }
                }
                (skin_above(x_e, 0.5 * (lo + hi)), beam, along_margin, dome)
            }
            TaskId::LeftKidneyLongAxis | TaskId::LeftKidneyTransverse => {
                let k = l.left_kidney;
                let centre = organ(k.centre);
                let out = Vector3::new(KIDNEY_APPROACH_RAD.sin(), 0.0, KIDNEY_APPROACH_RAD.cos());
                if id == TaskId::LeftKidneyLongAxis {
                    let beam = -out;
                    (entry_along(centre, beam), beam, k.long_axis, centre)
                } else {
                    let hilum = organ(k.hilum);
                    let beam = -(out - k.long_axis * k.long_axis.dot(&out)).normalize();
                    let mut marker = k.long_axis.cross(&beam);
                    if marker.z < 0.0 {
                        marker = -marker;
                    }
                    let inside = organ(k.centre + k.hilum_dir * (0.8 * k.half_axes_m.y));
                    (entry_along(hilum, beam), beam, marker, inside)
                }
            }
        };
        let rotation = probe_rotation(beam, marker);
        Task {
            id,
            target_patient: Isometry3::from_parts(Translation3::from(entry), rotation),
            focus_patient: focus,
        }
    }

    /// The instruction string.
    pub fn instruction(&self) -> &'static str {
        self.id.instruction()
    }

    /// Target TCP pose in the base frame at `time_s` (follows sudden patient motion).
    pub fn target_in_base(&self, patient: &VirtualPatient, time_s: f64) -> Isometry3<f64> {
        patient.patient_pose_at(time_s) * self.target_patient
    }

    /// Probe error from the target (scoring only).
    pub fn plane_error(
        &self,
        patient: &VirtualPatient,
        tcp: &Isometry3<f64>,
        time_s: f64,
    ) -> PlaneError {
        let target = self.target_in_base(patient, time_s);
        let e = tcp.translation.vector - target.translation.vector;
        PlaneError {
            out_of_plane_m: e.dot(&(target.rotation * Vector3::y())),
            lateral_m: e.dot(&(target.rotation * Vector3::x())),
            angle_rad: rotation_angle(&tcp.rotation, &target.rotation),
        }
    }

    /// The eight start poses of the protocol (base frame, patient at rest pose): hovering 40 mm
    /// above the skin, 50 mm from the target entry point in eight compass directions, probe
    /// vertical with its marker toward the patient's right and a yaw of up to +-20 degrees.
    pub fn start_poses(&self, patient: &VirtualPatient) -> Vec<Isometry3<f64>> {
        let torso = patient.anatomy.torso;
        let entry = self.target_patient.translation.vector;
        (0..8)
            .map(|k| {
                let phi = k as f64 * std::f64::consts::FRAC_PI_4;
                let x = (entry.x + 0.05 * phi.cos())
                    .clamp(-0.8 * torso.half_width_m, 0.8 * torso.half_width_m);
                let y = entry.y + 0.05 * phi.sin();
                let z = torso.surface_z(x, y, 1.0).unwrap_or(0.0) + 0.04;
                let yaw = (k as f64 - 3.5) / 3.5 * 20f64.to_radians();
                let marker =
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * -Vector3::x();
                let pose = Isometry3::from_parts(
                    Translation3::new(x, y, z),
                    probe_rotation(-Vector3::z(), marker),
                );
                patient.patient_in_base * pose
            })
            .collect()
    }

    /// Where the focus structure lies in the probe image plane at the target: `(lateral, depth)`
    /// in m in the TCP frame and the out-of-plane distance.
    pub fn focus_in_target_frame(&self) -> Vector3<f64> {
        self.target_patient
            .inverse_transform_point(&Point3::from(self.focus_patient))
            .coords
    }
}

/// Counts consecutive on-target ticks; success once the view is held for `hold_ticks`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SuccessTracker {
    /// Thresholds.
    pub criteria: SuccessCriteria,
    consecutive: u32,
    /// Tick at which success was reached, if it was.
    pub succeeded_at_tick: Option<u64>,
}

impl SuccessTracker {
    /// A fresh tracker.
    pub fn new(criteria: SuccessCriteria) -> Self {
        Self {
            criteria,
            consecutive: 0,
            succeeded_at_tick: None,
        }
    }

    /// How far one tick is from the view's pose tolerances, as a multiple of them: the larger
    /// of position error over its tolerance and angle over its tolerance (at most 1 inside
    /// both; the force band is not part of it).
    pub fn tolerance_multiple(&self, error: &PlaneError) -> f64 {
        let c = &self.criteria;
        (error.position_m() / c.position_tolerance_m).max(error.angle_rad / c.angle_tolerance_rad)
    }

    /// Whether one tick is on target.
    pub fn on_target(&self, error: &PlaneError, axial_force_n: f64) -> bool {
        let c = &self.criteria;
        error.position_m() <= c.position_tolerance_m
            && error.angle_rad <= c.angle_tolerance_rad
            && c.at_scanning_force(axial_force_n)
    }

    /// Feeds one tick; returns whether the task has succeeded (now or before).
    pub fn update(&mut self, tick: u64, error: &PlaneError, axial_force_n: f64) -> bool {
        if self.succeeded_at_tick.is_some() {
            return true;
        }
        if self.on_target(error, axial_force_n) {
            self.consecutive += 1;
        } else {
            self.consecutive = 0;
        }
        if self.consecutive >= self.criteria.hold_ticks {
            self.succeeded_at_tick = Some(tick);
        }
        self.succeeded_at_tick.is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::anatomy::Tissue;
    use crate::subject::Subject;
    use proptest::prelude::*;

    fn patients() -> Vec<VirtualPatient> {
        Subject::held_out()
            .into_iter()
            .chain((0..12).map(Subject::training))
            .map(VirtualPatient::new)
            .collect()
    }

    #[test]
    fn targets_cut_their_organs() {
        for p in patients() {
            let an = &p.anatomy;
            let breath = an.breath_frame(0.5);
            for id in TaskId::ALL {
                let task = Task::new(id, &p);
                let f = task.focus_in_target_frame();
                let name = &p.subject.name;
                // The focus lies in the image plane, inside the fan, at a plausible depth.
                assert!(
                    f.y.abs() < 0.003,
                    "{name} task {}: focus {:.4} m out of plane",
                    id.number(),
                    f.y
                );
                assert!(
                    f.z > 0.02 && f.z < 0.15,
                    "{name} task {}: focus depth {:.3}",
                    id.number(),
                    f.z
                );
                assert!(
                    f.x.atan2(f.z + p.probe.radius_m).abs() < 0.45,
                    "{name} task {}: focus off the fan",
                    id.number()
                );
                let focus = task.focus_patient;
                let tissue = an.label(&focus, &breath).tissue;
                let expected: &[Tissue] = match id {
                    TaskId::AortaLongAxis => &[Tissue::Blood],
                    TaskId::SubxiphoidTransverse => &[Tissue::Liver, Tissue::Blood],
                    TaskId::RightSubcostalOblique => &[Tissue::Liver, Tissue::Lung],
                    TaskId::LeftKidneyLongAxis => &[Tissue::RenalSinus],
                    TaskId::LeftKidneyTransverse => {
                        &[Tissue::KidneyCortex, Tissue::RenalSinus, Tissue::Blood]
                    }
                };
                assert!(
                    expected.contains(&tissue),
                    "{name} task {}: focus is {tissue:?}",
                    id.number()
                );
            }
            // The kidney long-axis plane contains the kidney's long axis.
            let task = Task::new(TaskId::LeftKidneyLongAxis, &p);
            let normal = task.target_patient.rotation * Vector3::y();
            assert!(normal.dot(&an.landmarks.left_kidney.long_axis).abs() < 1e-9);
            // The hilum plane is perpendicular to it.
            let task = Task::new(TaskId::LeftKidneyTransverse, &p);
            let normal = task.target_patient.rotation * Vector3::y();
            assert!(normal.dot(&an.landmarks.left_kidney.long_axis).abs() > 1.0 - 1e-9);
            // The subcostal view enters below the costal margin, tilted 30-40 degrees.
            let task = Task::new(TaskId::RightSubcostalOblique, &p);
            let t = task.target_patient.translation.vector;
            assert!(
                t.y < an.costal_margin_y(t.x) - 0.004,
                "{}: subcostal entry on the ribs",
                p.subject.name
            );
            let tilt = (task.target_patient.rotation * Vector3::z())
                .dot(&-Vector3::z())
                .acos()
                .to_degrees();
            assert!((30.0..=40.0).contains(&tilt));
        }
    }

    #[test]
    fn start_poses_hover_free_and_reachable() {
        for p in patients().iter().take(3) {
            for id in TaskId::ALL {
                let task = Task::new(id, p);
                let starts = task.start_poses(p);
                assert_eq!(starts.len(), 8);
                for s in &starts {
                    let c = p.contact_detail(s, &Vector3::zeros(), 0.0);
                    assert!(!c.sample.in_contact);
                    assert!(s.translation.vector.norm() < 0.8);
                    let d = (s.translation.vector - task.target_in_base(p, 0.0).translation.vector)
                        .norm();
                    assert!(
                        d > 0.025,
                        "{} task {}: start only {d:.3} m from target",
                        p.subject.name,
                        id.number()
                    );
                }
                let target = task.target_in_base(p, 0.0);
                assert!(
                    target.translation.vector.norm() < 0.7,
                    "target out of reach"
                );
                let e = task.plane_error(p, &target, 0.0);
                assert!(e.position_m() < 1e-12 && e.angle_rad < 1e-6);
            }
        }
    }

    #[test]
    fn success_needs_a_one_second_hold_in_the_band() {
        let mut tracker = SuccessTracker::new(SuccessCriteria::default());
        let good = PlaneError {
            out_of_plane_m: 0.003,
            lateral_m: 0.003,
            angle_rad: 0.1,
        };
        let far = PlaneError {
            out_of_plane_m: 0.006,
            ..good
        };
        for tick in 0..14 {
            assert!(!tracker.update(tick, &good, 7.0));
        }
        assert!(!tracker.update(14, &far, 7.0));
        for tick in 15..29 {
            assert!(!tracker.update(tick, &good, 7.0));
        }
        assert!(!tracker.update(29, &good, 11.0));
        for tick in 30..44 {
            assert!(!tracker.update(tick, &good, 6.0));
        }
        assert!(tracker.update(44, &good, 6.0));
        assert_eq!(tracker.succeeded_at_tick, Some(44));
    }

    proptest! {
        #[test]
        fn task_numbers_parse_or_fail_cleanly(text in ".{0,12}") {
            if let Ok(id) = TaskId::parse(&text) {
                prop_assert_eq!(TaskId::parse(&id.number().to_string()), Ok(id));
            }
        }
    }
}
