//! Demonstrations as LeRobot datasets: `usvla record`'s path (expert sessions through the full
//! stack, images logged every scan tick, exported episode by episode) and `usvla audit export
//! --lerobot` on the logs it kept. Each episode asserts what it names: the expert reached the
//! view, and the dataset holds one frame per scan tick of the session's own log. A recorded
//! dataset also trains the network (`usvla train`'s engine) into a checkpoint that loads as a
//! policy, and a resumed run is the unbroken one.

use policy_api::{Image, Observation, Policy};
use std::path::{Path, PathBuf};
use supervisor::dataset::{ExportError, ExportOptions, export_log, spec};
use supervisor::recording::{RecordPlan, record};
use supervisor::training::{TrainPlan, Variant, train};
use system_tests::{builtin, scratch};
use usvla_net::candle_core::{DType, Device};
use usvla_net::config::ActionFrame;
use usvla_net::{NetConfig, UsvlaPolicy};

fn plan(out: PathBuf, keep_logs: Option<PathBuf>) -> RecordPlan {
    RecordPlan {
        policy: "expert".into(),
        tasks: vec![1],
        subjects: vec!["train-3".into()],
        start_poses: vec![0],
        episodes_per_cell: 1,
        seed: 11,
        jobs: 1,
        max_scan_s: 40.0,
        out,
        keep_logs,
        keep_failed: false,
        perturbation: None,
    }
}

/// Scan ticks the filter passed unchanged, and those of them whose target sent lies more than
/// 1 mm (horizontally) from the plan's target. Without perturbation a passed step reaches the
/// plan's target exactly (to rounding), so any such tick carries a bump.
fn displaced_ticks(log: &Path) -> (u64, u64) {
    let (mut ticks, mut displaced) = (0u64, 0u64);
    audit_logs::decode::read_records(
        log,
        audit_logs::reader::DEFAULT_RECORD_LIMIT,
        |visit| {
            if let Ok(audit_logs::decode::StoredRecord::Entry(audit_logs::Entry::Tick(t))) =
                visit.record
                && t.supervisor_state == "scan"
                && t.interventions.is_empty()
                && let (Some(plan), audit_logs::TickOutcome::Command { target_pose }) =
                    (t.plan_target, &t.outcome)
            {
                ticks += 1;
                let off = (plan[0] - target_pose[0]).hypot(plan[1] - target_pose[1]);
                if off > 1e-3 {
                    displaced += 1;
                }
            }
            std::ops::ControlFlow::Continue(())
        },
        |_| std::ops::ControlFlow::Continue(()),
    )
    .expect("read the log");
    (ticks, displaced)
}

/// The one audit log a recording kept in `logs`.
fn kept_log(logs: &Path) -> PathBuf {
    std::fs::read_dir(logs)
        .expect("logs kept")
        .map(|e| e.expect("entry").path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .expect("one log")
}

/// Every file under `root` with its bytes, by relative path.
fn contents(root: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).expect("read dir") {
            let path = entry.expect("entry").path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let bytes = std::fs::read(&path).expect("read file");
                out.push((
                    path.strip_prefix(root).expect("prefix").to_path_buf(),
                    bytes,
                ));
            }
        }
    }
    out.sort();
    out
}

/// Scan ticks and side-camera images in the log, counted from its records.
fn scan_ticks_and_images(log: &Path) -> (u64, u64) {
    let (mut ticks, mut images) = (0, 0);
    audit_logs::decode::read_records(
        log,
        audit_logs::reader::DEFAULT_RECORD_LIMIT,
        |visit| {
            match visit.record {
                Ok(audit_logs::decode::StoredRecord::Entry(audit_logs::Entry::Tick(t)))
                    if t.supervisor_state == "scan" =>
                {
                    ticks += 1
                }
                Ok(audit_logs::decode::StoredRecord::Entry(audit_logs::Entry::Image {
                    topic,
                    ..
                })) if topic == audit_logs::topics::SIDE_CAMERA => images += 1,
                _ => {}
            }
            std::ops::ControlFlow::Continue(())
        },
        |_| std::ops::ControlFlow::Continue(()),
    )
    .expect("read the log");
    (ticks, images)
}

#[test]
fn a_recorded_demonstration_is_a_dataset_with_one_frame_per_scan_tick_and_replays_byte_identically()
{
    let dir = scratch("datasets-record");
    let logs = dir.join("logs");
    let first = dir.join("first");
    let report = record(
        &plan(first.clone(), Some(logs.clone())),
        &builtin,
        &|_, _| {},
    )
    .expect("record");
    assert_eq!(report.sessions, 1);
    assert_eq!(
        report.episodes, 1,
        "the expert reaches the task-1 view: {:?}",
        report.dropped
    );
    let inspected = lerobot_dataset::inspect(&first).expect("the dataset reads back");
    assert_eq!((inspected.episodes, inspected.frames), (1, report.frames));
    let log = kept_log(&logs);
    let (ticks, images) = scan_ticks_and_images(&log);
    assert!(ticks > 0);
    assert_eq!(report.frames, ticks, "one frame per scan tick");
    assert!(
        images >= ticks,
        "images every scan tick: {images} for {ticks} ticks"
    );

    // The same seed again: the same bytes, every file.
    let second = dir.join("second");
    record(&plan(second.clone(), None), &builtin, &|_, _| {}).expect("record again");
    assert!(
        contents(&first) == contents(&second),
        "same seed, different dataset bytes"
    );
    assert!(
        !dir.join(".second.logs").exists(),
        "scratch logs are removed"
    );

    // `usvla audit export --lerobot` of the kept log gives the same frames.
    let exported = dir.join("exported");
    let mut writer =
        lerobot_dataset::DatasetWriter::create(&exported, spec(), Default::default()).unwrap();
    let episode = export_log(&mut writer, &log, &ExportOptions::default()).expect("export");
    assert_eq!(episode.frames, report.frames);
    assert_eq!(
        episode.task,
        sim::TaskId::from_number(1).unwrap().instruction()
    );
    assert_eq!(episode.verify_status, "verified");
    writer.finish("").expect("finish");
    let data = |root: &Path| {
        contents(root)
            .into_iter()
            .filter(|(p, _)| p.starts_with("data"))
            .collect::<Vec<_>>()
    };
    assert!(
        data(&exported) == data(&first),
        "export and record write the same frames"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn logs_that_cannot_become_episodes_are_refused_with_a_reason_and_leave_no_dataset() {
    let dir = scratch("datasets-refused");
    std::fs::create_dir_all(&dir).unwrap();
    // A session that logged no images every tick (the default): no scan frames.
    let mut config = system_tests::sim_config(1, "train-3", "expert", &dir);
    config.task.max_scan_s = 5.0;
    config.audit.images = false;
    let run = system_tests::run_monitored(config, Default::default()).expect("session");
    let log = run.audit_path.clone();
    let out = dir.join("ds");
    let mut writer =
        lerobot_dataset::DatasetWriter::create(&out, spec(), Default::default()).unwrap();
    let error = export_log(&mut writer, &log, &ExportOptions::default()).unwrap_err();
    assert!(matches!(error, ExportError::NoScan { .. }), "{error}");
    assert!(error.to_string().contains("frames_every_tick"), "{error}");

    // A corrupt log is refused as not verified, unless allowed (then it still has no scan).
    let corrupt = dir.join("corrupt.mcap");
    let mut bytes = std::fs::read(&log).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0xff;
    std::fs::write(&corrupt, &bytes).unwrap();
    let error = export_log(&mut writer, &corrupt, &ExportOptions::default()).unwrap_err();
    assert!(matches!(error, ExportError::NotVerified { .. }), "{error}");
    assert!(!error.to_string().contains('\n'), "one line: {error}");
    // A missing log.
    let error = export_log(
        &mut writer,
        &dir.join("missing.mcap"),
        &ExportOptions::default(),
    )
    .unwrap_err();
    assert!(error.to_string().contains("missing.mcap"), "{error}");
    // Nothing was exported: the dataset cannot be finished, and no directory looks complete.
    assert!(writer.finish("").is_err());
    assert!(!out.exists());
    // A held-out subject is refused before anything runs.
    let mut held_out = plan(dir.join("held-out"), None);
    held_out.subjects = vec!["heldout-22.9".into()];
    let error = record(&held_out, &builtin, &|_, _| {}).unwrap_err();
    assert!(error.to_string().contains("held-out"), "{error}");
    assert!(!dir.join("held-out").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_perturbed_demonstration_still_reaches_the_view_and_records_the_experts_own_targets() {
    let dir = scratch("datasets-perturbed");
    let logs = dir.join("logs");
    let mut perturbed = plan(dir.join("ds"), Some(logs.clone()));
    perturbed.perturbation = Some(supervisor::config::PerturbationConfig {
        translation_mm: 5.0,
        rotation_deg: 2.0,
    });
    let report = record(&perturbed, &builtin, &|_, _| {}).expect("record");
    assert_eq!(
        report.episodes, 1,
        "the expert recovers: {:?}",
        report.dropped
    );
    let log = kept_log(&logs);
    // Where a bump is on, the target sent (the plan's target plus the bump) is off the plan's
    // own target, which the dataset records as the action. A 5 mm bump is above 1 mm while
    // sin² > 0.2, 70% of its 1.5 s (16 ticks), and one starts every 3.5-5.5 s: a scan of
    // 15 s or more holds at least two, 30 ticks, of which more than 5 must pass the filter
    // unchanged.
    let (ticks, displaced) = displaced_ticks(&log);
    assert!(
        ticks > 0 && displaced > 5,
        "{displaced} of {ticks} scan ticks displaced by a bump"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The smallest network, seeing the force and measuring its actions from the state as the
/// `small` one does.
fn force_seeing_micro() -> NetConfig {
    let mut config = NetConfig::micro();
    config.force_in_state = true;
    config.action_frame = ActionFrame::RelativeToState;
    config
}

fn train_plan(datasets: &[&Path], out: PathBuf, steps: u64, resume: bool) -> TrainPlan {
    TrainPlan {
        datasets: datasets.iter().map(|d| d.to_path_buf()).collect(),
        config: force_seeing_micro(),
        variant: Variant::Full,
        out,
        steps,
        schedule_steps: 4,
        batch: 4,
        seed: 3,
        frame_stride: 5,
        checkpoint_every: 2,
        resume,
        peak_lr: 1e-3,
        workers: 2,
        shift_px: 2,
        command: "system test".into(),
    }
}

#[test]
fn a_recorded_demonstration_trains_a_policy_that_loads_and_a_resumed_run_is_the_unbroken_one() {
    let dir = scratch("datasets-train");
    let demos = dir.join("demos");
    let recorded = record(&plan(demos.clone(), None), &builtin, &|_, _| {}).expect("record");
    assert_eq!(recorded.episodes, 1, "{:?}", recorded.dropped);

    let unbroken = dir.join("unbroken");
    let report = train(
        &train_plan(&[&demos], unbroken.clone(), 4, false),
        &mut |_| {},
    )
    .unwrap();
    assert_eq!(report.steps_run, 4);
    assert_eq!(report.samples as u64, recorded.frames.div_ceil(5));
    // Two datasets are read one after the other (here the same one twice).
    let twice = train(
        &train_plan(&[&demos, &demos], dir.join("twice"), 1, false),
        &mut |_| {},
    )
    .unwrap();
    assert_eq!(twice.samples, 2 * report.samples);
    assert_eq!(twice.datasets.len(), 2);
    assert_eq!(twice.datasets[0], twice.datasets[1]);
    let (first, last) = report.first_and_last_loss.unwrap();
    assert!(first.is_finite() && last.is_finite());

    // Two steps, then two more from the checkpoint: the same weights and loss log, bit for bit.
    let broken = dir.join("broken");
    train(
        &train_plan(&[&demos], broken.clone(), 2, false),
        &mut |_| {},
    )
    .unwrap();
    let refused = train(
        &train_plan(&[&demos], broken.clone(), 4, false),
        &mut |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(refused.contains("--resume"), "{refused}");
    let resumed = train(&train_plan(&[&demos], broken.clone(), 4, true), &mut |_| {}).unwrap();
    assert_eq!(resumed.steps_run, 2);
    for file in ["model.safetensors", "optimizer.safetensors", "loss.csv"] {
        assert!(
            std::fs::read(unbroken.join(file)).unwrap()
                == std::fs::read(broken.join(file)).unwrap(),
            "{file} differs between the unbroken and the resumed run"
        );
    }
    assert!(unbroken.join("loss.png").is_file());
    let provenance: serde_json::Value =
        serde_json::from_slice(&std::fs::read(unbroken.join("training.json")).unwrap()).unwrap();
    assert_eq!(
        provenance["datasets"][0]["sha256"],
        report.datasets[0].sha256.as_str()
    );
    assert_eq!(provenance["steps_taken"], 4);

    // The probe points down, so the roll sits near +-pi: its quantiles span the
    // demonstration's few degrees (centring across the wrap itself is pinned by the unit test
    // `training::tests::quantiles_interpolate_and_angles_are_centred_on_their_circular_mean`).
    let stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(unbroken.join("norm_stats.json")).unwrap()).unwrap();
    let state = &stats["norm_stats"]["state"];
    let span = state["q99"][3].as_f64().unwrap() - state["q01"][3].as_f64().unwrap();
    assert!(
        (0.0..1.0).contains(&span),
        "the state's roll spans {span} rad"
    );
    // The actions are measured from the state: their roll differences stay within the few
    // degrees a chunk turns, around zero, and never near a whole turn.
    let actions = &stats["norm_stats"]["actions"];
    for q in ["q01", "q99"] {
        let roll = actions[q][3].as_f64().unwrap();
        assert!(roll.abs() < 0.5, "the actions' roll {q} is {roll} rad");
    }
    // The seventh state value is the recorded axial force; the episode succeeded, so it held
    // scanning force (5-10 N) for at least a second, more than 1 % of its frames.
    let force_q99 = state["q99"][6].as_f64().unwrap();
    assert!((5.0..=25.0).contains(&force_q99), "force q99 {force_q99} N");

    // The checkpoint is a policy: the first recorded observation gives a finite chunk.
    let mut policy = UsvlaPolicy::load(&unbroken, &Device::Cpu, DType::F32).unwrap();
    let mut observation = None;
    lerobot_dataset::read_frames::<lerobot_dataset::DatasetError>(&demos, |frame| {
        if observation.is_none() {
            observation = Some(observation_of(&frame));
        }
        Ok(())
    })
    .unwrap();
    let chunk = policy.infer(&observation.unwrap()).unwrap();
    assert_eq!(chunk.actions.len(), NetConfig::micro().chunk_length);
    assert!(chunk.actions.iter().flatten().all(|v| v.is_finite()));
}

/// A policy observation from a dataset frame (pose as recorded: position and rotation vector,
/// converted to roll-pitch-yaw).
fn observation_of(frame: &lerobot_dataset::Frame<'_>) -> Observation {
    let image = |name: &str| {
        frame
            .image(name)
            .map(|i| Image::new(i.height as usize, i.width as usize, 3, i.data.clone()).unwrap())
    };
    let pose: Vec<f64> = frame
        .vector("observation.state")
        .unwrap()
        .iter()
        .map(|&v| f64::from(v))
        .collect();
    let rpy = policy_api::rotation::convert(
        policy_api::RotationConvention::RotationVector,
        policy_api::RotationConvention::RollPitchYaw,
        &pose[3..],
    )
    .unwrap();
    Observation {
        tick: frame.frame_index,
        robot_time_s: 0.0,
        prompt: frame.task.to_string(),
        state: [&pose[..3], &rpy[..]].concat(),
        side_camera: image("observation.images.side"),
        wrist_camera: image("observation.images.wrist"),
        ultrasound: image("observation.images.ultrasound"),
        wrench: [0.0; 6],
    }
}
