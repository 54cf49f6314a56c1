//! The expert on the held-out subjects, in the simple closed loop with the speed clamp.

use sim::{Expert, LoopConfig, Subject, Task, TaskId, VirtualPatient, run_episode};

#[test]
fn expert_succeeds_on_held_out_subjects() {
    let config = LoopConfig::default();
    let trials_per_start = 2;
    let mut table = String::from("subject        | task | success | mean ticks | max force N\n");
    let (mut total, mut successes, mut over_limit) = (0, 0, 0usize);
    for (si, subject) in Subject::held_out().into_iter().enumerate() {
        let patient = VirtualPatient::new(subject);
        for id in TaskId::ALL {
            let task = Task::new(id, &patient);
            let mut expert = Expert::new(
                patient.clone(),
                task.clone(),
                1000 * si as u64 + id.number() as u64,
            );
            let (mut ok, mut n, mut ticks, mut fmax) = (0, 0, 0u64, 0f64);
            for start in task.start_poses(&patient) {
                for _ in 0..trials_per_start {
                    let r = run_episode(&patient, &task, &start, &mut expert, &config)
                        .expect("episode runs");
                    n += 1;
                    fmax = fmax.max(r.max_axial_force_n);
                    if r.success {
                        ok += 1;
                        ticks += r.ticks;
                    } else {
                        eprintln!(
                            "{} task {} failed: {:?} force {:.2}",
                            patient.subject.name,
                            id.number(),
                            r.final_error,
                            r.final_force_n
                        );
                    }
                    if r.max_axial_force_n >= 20.0 {
                        eprintln!(
                            "{} task {}: max force {:.1} N",
                            patient.subject.name,
                            id.number(),
                            r.max_axial_force_n
                        );
                    }
                    over_limit += usize::from(r.max_axial_force_n >= 20.0);
                }
            }
            table += &format!(
                "{:<14} | {}    | {:>2}/{:<2}   | {:>10.0} | {:>5.1}\n",
                patient.subject.name,
                id.number(),
                ok,
                n,
                ticks as f64 / ok.max(1) as f64,
                fmax
            );
            total += n;
            successes += ok;
        }
    }
    let rate = successes as f64 / total as f64;
    eprintln!("{table}overall {successes}/{total} = {:.1}%", 100.0 * rate);
    assert!(rate >= 0.95, "expert success {:.1}% < 95%", 100.0 * rate);
    assert_eq!(over_limit, 0, "the expert exceeded the 20 N hard limit");
}

#[test]
#[ignore = "diagnostic trace: cargo test --release -p sim --test expert trace -- --ignored --nocapture"]
fn trace() {
    let si: usize = std::env::var("SIM_SUBJECT")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let ti: u8 = std::env::var("SIM_TASK")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    let start_index: usize = std::env::var("SIM_START")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let patient = VirtualPatient::new(Subject::held_out()[si].clone());
    let task = Task::new(TaskId::from_number(ti).unwrap(), &patient);
    let mut expert = Expert::new(patient.clone(), task.clone(), 7);
    let mut rec = Vec::new();
    let start = task.start_poses(&patient)[start_index];
    let r = sim::run_episode_recorded(
        &patient,
        &task,
        &start,
        &mut expert,
        &LoopConfig::default(),
        Some(&mut rec),
    )
    .unwrap();
    for t in rec.iter().step_by(10) {
        let p = t.pose.translation.vector;
        eprintln!(
            "{:4} p=({:.3},{:.3},{:.3}) F={:6.2} off={:6.1}mm lat={:6.1}mm ang={:5.1}deg",
            t.tick,
            p.x,
            p.y,
            p.z,
            t.axial_force_n,
            t.error.out_of_plane_m * 1e3,
            t.error.lateral_m * 1e3,
            t.error.angle_rad.to_degrees()
        );
    }
    eprintln!("{r:?}");
}

#[test]
fn expert_demonstrates_on_training_subjects() {
    // Training subjects span BMI 17-33 and the full stiffness range (down to 0.2 N/mm).
    let config = LoopConfig::default();
    let (mut ok, mut n) = (0, 0);
    for seed in 0..8u64 {
        let patient = VirtualPatient::new(Subject::training(seed));
        for id in TaskId::ALL {
            let task = Task::new(id, &patient);
            let mut expert = Expert::new(patient.clone(), task.clone(), seed);
            for start in task.start_poses(&patient).iter().step_by(3) {
                let r = run_episode(&patient, &task, start, &mut expert, &config)
                    .expect("episode runs");
                n += 1;
                ok += usize::from(r.success);
                assert!(
                    r.max_axial_force_n < 20.0,
                    "{} task {}: {:.1} N",
                    patient.subject.name,
                    id.number(),
                    r.max_axial_force_n
                );
                if !r.success {
                    eprintln!(
                        "{} (BMI {:.1}, k {:.2} N/mm) task {} failed: {:?} force {:.2}",
                        patient.subject.name,
                        patient.subject.bmi,
                        patient.subject.stiffness_n_per_mm,
                        id.number(),
                        r.final_error,
                        r.final_force_n
                    );
                }
            }
        }
    }
    eprintln!("training subjects: {ok}/{n}");
    assert!(
        ok as f64 >= 0.9 * n as f64,
        "expert success on training subjects {ok}/{n}"
    );
}

/// Wraps the expert and checks what a policy is shown.
struct Inspecting {
    inner: Expert,
    seen: usize,
}

impl policy_api::Policy for Inspecting {
    fn info(&self) -> policy_api::PolicyInfo {
        self.inner.info()
    }
    fn reset(&mut self) -> Result<(), policy_api::PolicyError> {
        self.inner.reset()
    }
    fn infer(
        &mut self,
        obs: &policy_api::Observation,
    ) -> Result<policy_api::ActionChunk, policy_api::PolicyError> {
        let us = obs
            .ultrasound
            .as_ref()
            .expect("ultrasound in the observation");
        assert_eq!((us.height, us.width, us.channels), (480, 640, 1));
        for cam in [&obs.side_camera, &obs.wrist_camera] {
            let cam = cam.as_ref().expect("camera in the observation");
            assert_eq!((cam.height, cam.width, cam.channels), (224, 224, 3));
        }
        assert_eq!(obs.prompt, "Acquire the left kidney long-axis view");
        assert_eq!(obs.state.len(), 6);
        self.seen += 1;
        let chunk = self.inner.infer(obs)?;
        assert_eq!(chunk.actions.len(), 50);
        Ok(chunk)
    }
}

#[test]
fn closed_loop_with_images() {
    use policy_api::Policy;
    let patient = VirtualPatient::new(Subject::held_out()[0].clone());
    let task = Task::new(TaskId::LeftKidneyLongAxis, &patient);
    let mut policy = Inspecting {
        inner: Expert::new(patient.clone(), task.clone(), 3),
        seen: 0,
    };
    assert_eq!(policy.info().chunk_length, 50);
    let config = LoopConfig {
        render_images: true,
        ..LoopConfig::default()
    };
    let r = run_episode(
        &patient,
        &task,
        &task.start_poses(&patient)[5],
        &mut policy,
        &config,
    )
    .unwrap();
    assert!(r.success, "{r:?}");
    assert!(policy.seen > 10);
}
