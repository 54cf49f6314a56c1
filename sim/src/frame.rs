//! All images of one simulated tick, and the observation a policy is shown.

use crate::camera::{
    DepthImage, PinholeCamera, StaticLayerCache, render_rgb, render_rgb_depth_cached,
};
use crate::geometry::xyz_rpy_from_pose;
use crate::patient::{ContactDetail, VirtualPatient};
use crate::ultrasound::{UltrasoundConfig, UltrasoundRenderer};
use nalgebra::Isometry3;
use policy_api::{Image, Observation};

/// Default camera image size, px (square).
pub const CAMERA_SIZE: usize = 224;

/// The images of one tick.
#[derive(Clone, Debug, PartialEq)]
pub struct SimImages {
    /// B-mode frame, grey, native size (480x640 by default).
    pub ultrasound: Image,
    /// Side camera, RGB.
    pub side: Image,
    /// Side camera depth, for body-surface registration.
    pub side_depth: DepthImage,
    /// Wrist camera, RGB.
    pub wrist: Image,
}

/// Renders every image of a tick; keeps the ultrasound scan-conversion tables between ticks.
#[derive(Clone, Debug)]
pub struct ImageRenderer {
    /// The ultrasound renderer.
    pub ultrasound: UltrasoundRenderer,
    /// The fixed side camera.
    pub side_camera: PinholeCamera,
    /// Wrist camera size, px.
    pub wrist_size: usize,
    side_cache: StaticLayerCache,
}

impl ImageRenderer {
    /// Default sizes: ultrasound 480x640, cameras 224x224.
    pub fn new(patient: &VirtualPatient) -> Self {
        Self::with_config(patient, UltrasoundConfig::default(), CAMERA_SIZE)
    }

    /// Chosen ultrasound settings and camera size.
    pub fn with_config(
        patient: &VirtualPatient,
        config: UltrasoundConfig,
        camera_size: usize,
    ) -> Self {
        Self {
            ultrasound: UltrasoundRenderer::new(config, patient),
            side_camera: PinholeCamera::side(camera_size),
            wrist_size: camera_size,
            side_cache: StaticLayerCache::default(),
        }
    }

    /// All images for the probe at `tcp` (base frame) at `time_s`.
    pub fn render(
        &mut self,
        patient: &VirtualPatient,
        tcp: &Isometry3<f64>,
        time_s: f64,
    ) -> SimImages {
        let ultrasound = self.ultrasound.render(patient, tcp, time_s);
        let (side, side_depth) = render_rgb_depth_cached(
            &self.side_camera,
            patient,
            tcp,
            time_s,
            &mut self.side_cache,
        );
        let wrist = render_rgb(
            &PinholeCamera::wrist(tcp, self.wrist_size),
            patient,
            tcp,
            time_s,
        );
        SimImages {
            ultrasound,
            side,
            side_depth,
            wrist,
        }
    }
}

/// The observation a policy sees: instruction, probe state (US-VLA convention), measured wrench
/// and, where given, the images. No ground truth goes in.
pub fn observation(
    tick: u64,
    time_s: f64,
    prompt: &str,
    tcp: &Isometry3<f64>,
    contact: &ContactDetail,
    images: Option<&SimImages>,
) -> Observation {
    let f = contact.sample.force_n;
    let t = contact.sample.torque_n_m;
    Observation {
        tick,
        robot_time_s: time_s,
        prompt: prompt.to_string(),
        state: xyz_rpy_from_pose(tcp).to_vec(),
        side_camera: images.map(|i| i.side.clone()),
        wrist_camera: images.map(|i| i.wrist.clone()),
        ultrasound: images.map(|i| i.ultrasound.clone()),
        wrench: [f.x, f.y, f.z, t.x, t.y, t.z],
    }
}
