//! Body-surface registration from the virtual patient's side depth camera, against the
//! patient's true skin.

use supervisor::config::SessionConfig;
use supervisor::registration::{
    ARM_MASK_MARGIN_M, ArmMask, FIT_REGION_SCALE, PROBE_MASK_RADIUS_M, RegisteredSurface,
};
use supervisor::scene::Scene;
use supervisor::sensors::{GroundTruth, Sensors, SimSensors};

#[test]
fn the_registered_surface_matches_the_true_skin_within_millimetres() {
    for task in 1..=5 {
        let mut config = SessionConfig::default();
        config.task.task = task;
        let scene = Scene::from_config(&config, &hw_ur7e::ProbeTool::default()).unwrap();
        let mut sensors = SimSensors::new(scene.patient.clone());
        let depth = sensors
            .depth(supervisor::sensors::DepthView::Side, &scene.ready_pose, 0.0)
            .unwrap();
        let kin = hw_ur7e::Ur7e::with_probe(&hw_ur7e::ProbeTool::default());
        let geometry = hw_ur7e::geometry::ArmGeometry::shipped().unwrap();
        let mask = ArmMask::new(
            &kin,
            &geometry,
            scene.ready_q_rad,
            ARM_MASK_MARGIN_M,
            PROBE_MASK_RADIUS_M,
        );
        let surface =
            RegisteredSurface::fit(&depth, scene.region.scaled(FIT_REGION_SCALE), Some(&mask))
                .unwrap();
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
        let (rms_seen, max_seen) = surface.error_against(&scene.region, |x, y| {
            surface
                .is_covered(x, y)
                .then(|| truth.skin_height(x, y, 0.0))
                .flatten()
        });
        println!(
            "task {task}: where seen rms {:.2} mm max {:.2} mm",
            rms_seen * 1e3,
            max_seen * 1e3
        );
        // The skin model's normal bounds take a height where points support it to be no
        // further off than one depth point's noise (`survey.depth_noise_m`): a fitted height
        // beyond it would break the premise of every bound.
        let noise_m = SessionConfig::default().survey.depth_noise_m;
        assert!(
            max_seen <= noise_m,
            "task {task}: largest error where seen {max_seen} m, above the {noise_m} m noise"
        );
        assert!(rms < 0.01, "task {task}: rms over the region {rms}");
    }
}

/// The survey as the session runs it (side camera, then the wrist camera at the ready pose and
/// at each viewpoint), for every task and held-out subject, against the twin's true skin: the
/// approach target's contact region has a bounded normal in every cell, no cell of the scan
/// region has its true normal outside its bound, and the turn rate the bound grows by covers
/// the true skin's around the target.
#[test]
fn the_survey_bounds_the_true_skin_normal_on_every_task() {
    use supervisor::registration::skin_points;
    use supervisor::sensors::DepthView;
    use supervisor::survey::{self, NormalErrorBudget, SkinModel};

    let kin = hw_ur7e::Ur7e::with_probe(&hw_ur7e::ProbeTool::default());
    let geometry = hw_ur7e::geometry::ArmGeometry::shipped().unwrap();
    let defaults = SessionConfig::default();
    let v = &defaults.survey;
    let budget = NormalErrorBudget {
        calibration_rad: v.calibration_deg.to_radians(),
        breathing_rad: v.breathing_deg.to_radians(),
        depth_noise_m: v.depth_noise_m,
    };
    let mut failures = Vec::new();
    // Every task from each of its eight protocol start poses, the three held-out subjects in
    // turn.
    for (subject, task, start_pose) in (1..=5u8).flat_map(|task| {
        (0..8).map(move |pose| {
            (
                sim::HELD_OUT_NAMES[(usize::from(task) + pose) % 3],
                task,
                pose,
            )
        })
    }) {
        {
            let mut config = SessionConfig::default();
            config.task.task = task;
            config.task.start_pose = start_pose;
            config.sensors.subject = subject.into();
            let scene = Scene::from_config(&config, &hw_ur7e::ProbeTool::default()).unwrap();
            let mut sensors = SimSensors::new(scene.patient.clone());
            let fit_region = scene.region.scaled(2.0);
            let view = |sensors: &mut SimSensors, which: DepthView, pose, q, t| {
                let depth = sensors.depth(which, pose, t).unwrap();
                let mask = ArmMask::new(&kin, &geometry, q, 0.03, 0.04);
                skin_points(&depth, &fit_region, Some(&mask), which.min_upward_normal()).unwrap()
            };
            let ready = scene.ready_pose;
            let mut views = vec![
                view(
                    &mut sensors,
                    DepthView::Side,
                    &ready,
                    scene.ready_q_rad,
                    0.0,
                ),
                view(
                    &mut sensors,
                    DepthView::Wrist,
                    &ready,
                    scene.ready_q_rad,
                    0.0,
                ),
            ];
            let first =
                SkinModel::register(&views, fit_region, &scene.region, 0.01, &budget).unwrap();
            let waypoints = survey::waypoints(
                &scene.start_pose,
                &v.offsets_m,
                v.clearance_m,
                30f64.to_radians(),
                &first,
            );
            let mut q = scene.ready_q_rad;
            for (i, pose) in waypoints.iter().enumerate() {
                q = kin.ik(pose, &q).unwrap();
                let t = 2.0 * (i + 1) as f64;
                views.push(view(&mut sensors, DepthView::Wrist, pose, q, t));
            }
            let skin =
                SkinModel::register(&views, fit_region, &scene.region, 0.01, &budget).unwrap();
            let truth = GroundTruth::new(scene.patient.clone(), scene.task.clone());
            let target = skin.estimate(&scene.start_pose);
            let covered =
                skin.normals
                    .coverage_within(target.point.x, target.point.y, v.required_radius_m);
            // The growth the filter is given bounds how fast the true normal turns around the
            // target (central differences over 4 mm, in x and in y).
            let (x, y) = (target.point.x, target.point.y);
            let mut rate_misses = 0;
            for (dx, dy) in [
                (-0.01, 0.0),
                (0.0, 0.0),
                (0.01, 0.0),
                (0.0, -0.01),
                (0.0, 0.01),
            ] {
                let Some(cell) = skin.normals.at(x + dx, y + dy) else {
                    continue;
                };
                let h = 0.002;
                for (ax, ay) in [(h, 0.0), (0.0, h)] {
                    let a = truth.skin_normal(x + dx + ax, y + dy + ay, 0.0);
                    let b = truth.skin_normal(x + dx - ax, y + dy - ay, 0.0);
                    if let (Some(a), Some(b)) = (a, b) {
                        rate_misses +=
                            usize::from(a.angle(&b) / (2.0 * h) > cell.turn_rate_rad_per_m);
                    }
                }
            }
            let mut worst_deg = 0.0f64;
            let mut misses = 0;
            // The bound must hold at every instant of the session, not only at the views'.
            for t in [0.0, 1.7, 3.4] {
                let (worst, miss) =
                    survey::error_against_truth(&skin.normals, &scene.region, |x, y| {
                        truth.skin_normal(x, y, t)
                    });
                worst_deg = worst_deg.max(worst.to_degrees());
                misses += miss;
            }
            let bounds: Vec<f64> = skin
                .normals
                .cells()
                .filter_map(|(_, c)| c.map(|c| c.error_rad.to_degrees()))
                .collect();
            let max_bound = bounds.iter().copied().fold(0.0, f64::max);
            println!(
                "{subject} task {task} start {start_pose}: {} views, normals on {:.0}% of the fit region, target \
                 region {:.0}%, bound max {max_bound:.1} deg, true error max {worst_deg:.1} deg, \
                 {misses} misses, turn rate max {:.1} rad/m",
                views.len(),
                skin.normals.coverage() * 100.0,
                covered * 100.0,
                skin.normals
                    .cells()
                    .filter_map(|(_, c)| c.map(|c| c.turn_rate_rad_per_m))
                    .fold(0.0, f64::max)
            );
            if covered < 1.0 || misses > 0 || rate_misses > 0 {
                failures.push(format!(
                    "{subject} task {task} start {start_pose}: target coverage {covered:.3}, {misses} misses, \
                     {rate_misses} turn rates above their bound"
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}
