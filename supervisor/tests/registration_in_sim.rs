//! Body-surface registration from the virtual patient's side depth camera, against the
//! patient's true skin.

use supervisor::config::SessionConfig;
use supervisor::registration::{ArmMask, RegisteredSurface};
use supervisor::scene::Scene;
use supervisor::sensors::{GroundTruth, Sensors, SimSensors};

#[test]
fn the_registered_surface_matches_the_true_skin_within_millimetres() {
    for task in 1..=5 {
        let mut config = SessionConfig::default();
        config.task.task = task;
        let scene = Scene::from_config(&config, &hw_ur7e::ProbeTool::default()).unwrap();
        let mut sensors = SimSensors::new(scene.patient.clone());
        let depth = sensors.depth(&scene.ready_pose, 0.0).unwrap();
        let kin = hw_ur7e::Ur7e::with_probe(&hw_ur7e::ProbeTool::default());
        let geometry = hw_ur7e::geometry::ArmGeometry::shipped().unwrap();
        let mask = ArmMask {
            kinematics: &kin,
            geometry: &geometry,
            q_rad: scene.ready_q_rad,
            margin_m: 0.03,
            probe_radius_m: 0.04,
        };
        let surface =
            RegisteredSurface::fit(&depth, scene.region.scaled(2.0), Some(&mask)).unwrap();
        let truth = GroundTruth::new(scene.patient.clone(), scene.task.clone());
        let (rms, max) = surface.error_against(&scene.region, |x, y| truth.skin_height(x, y, 0.0));
        println!(
            "task {task}: {} points, {} rejected, coverage {:.0}%, residual {:.2} mm, error rms {:.2} mm max {:.2} mm",
            surface.points_used,
            surface.points_rejected,
            surface.coverage() * 100.0,
            surface.rms_residual_m * 1e3,
            rms * 1e3,
            max * 1e3
        );
        // Where the camera saw the skin, the fit must be within millimetres; elsewhere in the
        // region it is interpolated (reported, not asserted).
        let (rms_seen, _) = surface.error_against(&scene.region, |x, y| {
            surface
                .is_covered(x, y)
                .then(|| truth.skin_height(x, y, 0.0))
                .flatten()
        });
        assert!(rms_seen < 0.003, "task {task}: rms where seen {rms_seen}");
        assert!(rms < 0.01, "task {task}: rms over the region {rms}");
    }
}
