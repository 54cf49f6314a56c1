//! Every task's ready pose is reachable elbow-up away from singularities, and the descent to
//! the scan pose needs no large joint motion and keeps the elbow up.

use supervisor::config::SessionConfig;
use supervisor::scene::Scene;

#[test]
fn ready_poses_are_well_conditioned() {
    let kin = hw_ur7e::Ur7e::with_probe(&hw_ur7e::ProbeTool::default());
    for task in 1..=5 {
        for start_pose in 0..8 {
            let mut config = SessionConfig::default();
            config.task.task = task;
            config.task.start_pose = start_pose;
            let scene = Scene::from_config(&config, &hw_ur7e::ProbeTool::default()).unwrap();
            let q = scene.ready_q_rad;
            let cond = kin.condition_number(&q);
            let q_start = kin.ik(&scene.start_pose, &q).unwrap();
            let dq = q
                .iter()
                .zip(&q_start)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            println!("task {task} pose {start_pose}: q {q:.3?} cond {cond:.1} descent dq {dq:.3}");
            assert!(
                cond < 60.0,
                "task {task} pose {start_pose}: condition {cond}"
            );
            // Elbow up (above the straight line from the shoulder to wrist 1): the upper arm and
            // elbow stay high over the patient and out of the wrist camera's view of the skin.
            for (name, q) in [("ready", &q), ("start", &q_start)] {
                let rise = kin.elbow_rise_m(q);
                assert!(
                    rise > 0.0,
                    "task {task} pose {start_pose}: {name} elbow {rise:.3} m above the shoulder-wrist line"
                );
            }
            assert!(
                dq < 0.3,
                "task {task} pose {start_pose}: descent moves a joint {dq} rad"
            );
        }
    }
}
