//! Every task's ready pose is reachable elbow-up away from singularities, the descent to
//! the scan pose needs no large joint motion and keeps the elbow up, and no protocol path comes
//! within the filter's singularity margin.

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

/// The protocol's own paths (ready pose to start pose to the task's target, held-out and
/// training subjects over the BMI range) keep the elbow and wrist 2 inside the band of the
/// filter's singularity margin (`joints.singularity_margin_rad`) that the ready pose is on, so
/// the filter's singularity rows never stall the protocol itself. The nearest approach is what
/// the margin's default is chosen against.
#[test]
fn the_protocols_paths_keep_clear_of_the_singularity_margin() {
    let tool = hw_ur7e::ProbeTool::default();
    let kin = hw_ur7e::Ur7e::with_probe(&tool);
    let margin = safety_qp::Limits::default().joints.singularity_margin_rad;
    let mut subjects: Vec<String> = sim::Subject::held_out()
        .iter()
        .map(|s| s.name.clone())
        .collect();
    for bmi in [15.0, 22.0, 30.0, 40.0] {
        subjects.push(format!("train-7-bmi{bmi:.1}"));
    }
    let mut nearest = f64::INFINITY;
    for subject in &subjects {
        for task in 1..=5 {
            for start_pose in 0..8 {
                let mut config = SessionConfig::default();
                config.sensors.subject = subject.clone();
                config.task.task = task;
                config.task.start_pose = start_pose;
                let scene = Scene::from_config(&config, &tool).unwrap();
                let target = scene.task.target_in_base(&scene.patient, 0.0);
                let ready = scene.ready_q_rad;
                let mut q = ready;
                let mut from = scene.ready_pose;
                for to in [scene.start_pose, target] {
                    for i in 1..=50 {
                        let pose =
                            hw_ur7e::kinematics::interpolate_pose(&from, &to, i as f64 / 50.0);
                        q = kin.ik(&pose, &q).unwrap_or_else(|e| {
                            panic!("{subject} task {task} pose {start_pose}: {e}")
                        });
                        for joint in safety_qp::SINGULAR_JOINTS {
                            let (low, high) = safety_qp::singularity_band(ready[joint], 0.0);
                            let clear = (q[joint] - low).min(high - q[joint]);
                            nearest = nearest.min(clear);
                            assert!(
                                clear >= margin,
                                "{subject} task {task} pose {start_pose}: joint {} {:.3} rad, \
                                 {clear:.3} rad from singular",
                                joint + 1,
                                q[joint]
                            );
                        }
                    }
                    from = to;
                }
            }
        }
    }
    println!("nearest approach to a singular angle: {nearest:.3} rad (margin {margin} rad)");
}
