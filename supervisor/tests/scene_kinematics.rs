//! Every task's ready pose is reachable away from singularities, and the descent to the scan
//! pose needs no large joint motion.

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
            assert!(
                dq < 0.3,
                "task {task} pose {start_pose}: descent moves a joint {dq} rad"
            );
        }
    }
}
