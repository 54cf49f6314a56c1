//! Cameras and ultrasound as the supervisor sees them, and the simulation's ground truth.
//!
//! [`Sensors`] is what the tick loop asks for images; [`SimSensors`] renders them from the
//! virtual patient (the twin's "hardware"). [`GroundTruth`] scores a simulated session against
//! the task's target plane; it is never shown to a policy. [`openigtlink::IgtlSensors`] takes
//! the images from OpenIGTLink streams (PLUS, a scanner's bridge, `usvla twin serve --igtl`).

pub mod check;
pub mod openigtlink;

use crate::registration::{DepthCamera, DepthFrame};
use nalgebra::{Isometry3, Vector3};
use policy_api::Image;
use sim::{ImageRenderer, SuccessCriteria, SuccessTracker, Task, VirtualPatient};

/// Side depth camera resolution, px (square): finer than the 224 px policy images.
pub const DEPTH_SIZE: usize = 448;
/// Wrist depth camera resolution, px (square): at the survey's 0.15-0.2 m range a pixel spans
/// about 1 mm of skin, finer than the side camera's 2-3 mm.
pub const WRIST_DEPTH_SIZE: usize = 192;

/// Which depth camera.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthView {
    /// The fixed side camera.
    Side,
    /// The camera on the probe holder.
    Wrist,
}

impl DepthView {
    /// Smallest vertical component of a skin point's normal this camera's points keep.
    pub fn min_upward_normal(self) -> f64 {
        match self {
            Self::Side => crate::registration::MIN_UPWARD_NORMAL,
            Self::Wrist => crate::registration::WRIST_MIN_UPWARD_NORMAL,
        }
    }
}

/// The images of one observation.
#[derive(Clone, Debug, PartialEq)]
pub struct Frames {
    /// Live ultrasound frame (grey).
    pub ultrasound: Image,
    /// Robot time the ultrasound frame was acquired, s.
    pub ultrasound_time_s: f64,
    /// Side RGB camera.
    pub side: Image,
    /// Wrist RGB camera.
    pub wrist: Image,
}

/// Why a sensor could not deliver.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("sensor {sensor}: {reason}")]
pub struct SensorError {
    /// Which sensor.
    pub sensor: String,
    /// Why.
    pub reason: String,
}

/// Image sources.
pub trait Sensors: Send {
    /// The images for an observation with the probe at `tcp` (measured) at `robot_time_s`.
    fn frames(&mut self, tcp: &Isometry3<f64>, robot_time_s: f64) -> Result<Frames, SensorError>;
    /// One depth frame of a depth camera with the probe at `tcp`, for body-surface
    /// registration.
    fn depth(
        &mut self,
        view: DepthView,
        tcp: &Isometry3<f64>,
        robot_time_s: f64,
    ) -> Result<DepthFrame, SensorError>;
    /// One line naming the sources.
    fn describe(&self) -> String;
}

/// Images rendered from the virtual patient.
pub struct SimSensors {
    patient: VirtualPatient,
    renderer: ImageRenderer,
    freeze_ultrasound_after_s: Option<f64>,
    frozen: Option<(Image, f64)>,
}

impl SimSensors {
    /// Sensors looking at `patient`.
    pub fn new(patient: VirtualPatient) -> Self {
        let renderer = ImageRenderer::new(&patient);
        Self {
            patient,
            renderer,
            freeze_ultrasound_after_s: None,
            frozen: None,
        }
    }

    /// Fault injection: from `time_s` on the ultrasound keeps delivering its last frame (a
    /// frozen frame grabber), stamped with the time it was really acquired.
    pub fn freeze_ultrasound_after(&mut self, time_s: f64) {
        self.freeze_ultrasound_after_s = Some(time_s);
    }
}

impl Sensors for SimSensors {
    fn frames(&mut self, tcp: &Isometry3<f64>, robot_time_s: f64) -> Result<Frames, SensorError> {
        let images = self.renderer.render(&self.patient, tcp, robot_time_s);
        let frozen = self
            .freeze_ultrasound_after_s
            .is_some_and(|t| robot_time_s >= t);
        let (ultrasound, ultrasound_time_s) = match (&self.frozen, frozen) {
            (Some((image, time_s)), true) => (image.clone(), *time_s),
            _ => {
                self.frozen = Some((images.ultrasound.clone(), robot_time_s));
                (images.ultrasound, robot_time_s)
            }
        };
        Ok(Frames {
            ultrasound,
            ultrasound_time_s,
            side: images.side,
            wrist: images.wrist,
        })
    }

    fn depth(
        &mut self,
        view: DepthView,
        tcp: &Isometry3<f64>,
        robot_time_s: f64,
    ) -> Result<DepthFrame, SensorError> {
        let camera = match view {
            DepthView::Side => sim::PinholeCamera::side(DEPTH_SIZE),
            DepthView::Wrist => sim::PinholeCamera::wrist(tcp, WRIST_DEPTH_SIZE),
        };
        let (_, d) = sim::render_rgb_depth(&camera, &self.patient, tcp, robot_time_s);
        let c = d.camera;
        Ok(DepthFrame {
            height: d.height,
            width: d.width,
            depth_m: d.depth_m,
            camera: DepthCamera {
                eye_m: c.eye.into(),
                forward: c.forward.into(),
                right: c.right.into(),
                down: c.down.into(),
                fov_rad: c.fov_rad,
            },
        })
    }

    fn describe(&self) -> String {
        format!("virtual patient {}", self.patient.subject.name)
    }
}

/// The operator name under which the session logs the ground truth's success (the operator
/// action `finish`), so that a report can find it.
pub const SCORER_OPERATOR: &str = "sim-scorer";

/// What the simulation knows and the supervisor must not: the target plane and the true
/// contact. Scores a session with the success test of DESIGN.md section 7.
pub struct GroundTruth {
    /// The patient.
    pub patient: VirtualPatient,
    /// The task.
    pub task: Task,
    tracker: SuccessTracker,
    first_tick: Option<u64>,
}

/// One scored tick.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Score {
    /// Whether the success test has passed (view held long enough).
    pub succeeded: bool,
    /// Distance of the probe from the target plane, m.
    pub plane_distance_m: f64,
    /// Angle from the target plane, rad.
    pub plane_angle_rad: f64,
    /// True axial contact force, N.
    pub axial_force_n: f64,
    /// The pose error as a multiple of the view's tolerances
    /// (`SuccessTracker::tolerance_multiple`; at most 1 within 5 mm and 7 degrees).
    pub tolerance_multiple: f64,
    /// Whether the true force is in the scanning band.
    pub at_scanning_force: bool,
}

impl GroundTruth {
    /// Ground truth for `task` on `patient`.
    pub fn new(patient: VirtualPatient, task: Task) -> Self {
        Self {
            patient,
            task,
            tracker: SuccessTracker::new(SuccessCriteria::default()),
            first_tick: None,
        }
    }

    /// Scores the true TCP pose at `tick` (15 Hz ticks of the scan, counted from the first
    /// call).
    pub fn score(
        &mut self,
        tick: u64,
        tcp: &Isometry3<f64>,
        velocity_m_s: &Vector3<f64>,
        time_s: f64,
    ) -> Score {
        let first = *self.first_tick.get_or_insert(tick);
        let contact = self.patient.contact_detail(tcp, velocity_m_s, time_s);
        let error = self.task.plane_error(&self.patient, tcp, time_s);
        let succeeded = self
            .tracker
            .update(tick - first, &error, contact.axial_force_n);
        Score {
            succeeded,
            plane_distance_m: error.position_m(),
            plane_angle_rad: error.angle_rad,
            axial_force_n: contact.axial_force_n,
            tolerance_multiple: self.tracker.tolerance_multiple(&error),
            at_scanning_force: self
                .tracker
                .criteria
                .at_scanning_force(contact.axial_force_n),
        }
    }

    /// Scan tick (from the first scored tick) at which the success test passed.
    pub fn succeeded_at(&self) -> Option<u64> {
        self.tracker.succeeded_at_tick
    }

    /// The true skin height at a base-frame `(x, y)` at `time_s` (none off the torso), m.
    pub fn skin_height(&self, x: f64, y: f64, time_s: f64) -> Option<f64> {
        let patient = self.patient.patient_pose_at(time_s);
        let p = patient.inverse_transform_point(&nalgebra::Point3::new(x, y, 0.0));
        let z =
            self.patient
                .anatomy
                .torso
                .surface_z(p.x, p.y, self.patient.breathing_state(time_s))?;
        Some((patient * nalgebra::Point3::new(p.x, p.y, z)).z)
    }

    /// The true outward skin normal at a base-frame `(x, y)` at `time_s` (none off the torso).
    pub fn skin_normal(&self, x: f64, y: f64, time_s: f64) -> Option<Vector3<f64>> {
        let z = self.skin_height(x, y, time_s)?;
        let above = nalgebra::Point3::new(x, y, z + 0.05);
        self.patient
            .skin_along(&above, &-Vector3::z(), time_s)
            .map(|(_, n)| n)
    }
}
