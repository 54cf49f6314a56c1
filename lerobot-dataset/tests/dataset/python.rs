//! Runs `tests/check_lerobot.py` (lerobot's read path with pyarrow, pandas
//! and datasets; the real `LeRobotDataset` if lerobot is installed) on a
//! dataset shaped like the usvla exports, when `LEROBOT_CHECK_PY` names a
//! Python interpreter. Without it, only `inspect` runs. With
//! `LEROBOT_CHECK_OUT=DIR` the dataset is written to `DIR/us_sessions` and
//! kept (DIR must not hold one already).

use std::path::Path;
use std::process::Command;

use lerobot_dataset::{DatasetSpec, DatasetWriter, FeatureSpec, Value, WriterOptions, inspect};

use crate::common::*;

#[test]
fn python_reader_loads_usvla_shaped_dataset() {
    let dir = tmp();
    let root = match std::env::var_os("LEROBOT_CHECK_OUT") {
        Some(out) => Path::new(&out).join("us_sessions"),
        None => dir.path().join("us_sessions"),
    };
    let cams = [
        ("observation.images.side", 224u32, 224u32),
        ("observation.images.wrist", 224, 224),
        ("observation.images.ultrasound", 480, 640),
    ];
    let mut features = vec![
        FeatureSpec::vector("observation.state", &POSE, "TCP pose"),
        FeatureSpec::vector("action", &POSE, "commanded TCP pose"),
        FeatureSpec::vector("observation.force", &["value"], "contact force"),
    ];
    for (name, h, w) in cams {
        features.push(FeatureSpec::image(name, h, w, name));
    }
    let spec = DatasetSpec {
        fps: 15,
        robot_type: "ur7e".into(),
        features,
    };
    let mut w = DatasetWriter::create(&root, spec, WriterOptions::default()).unwrap();
    let mut g = 0u64;
    for (task, len) in [("scan the left lobe", 6u64), ("scan the right lobe", 5)] {
        w.begin_episode(task).unwrap();
        for _ in 0..len {
            let s: Vec<f32> = (0..6).map(|d| g as f32 * 0.01 + d as f32).collect();
            let imgs: Vec<_> = cams.iter().map(|(_, h, wd)| image(*wd, *h, g)).collect();
            let force = [g as f32];
            let mut values = vec![Value::Vector(&s), Value::Vector(&s), Value::Vector(&force)];
            values.extend(imgs.iter().map(Value::Image));
            w.push_frame(&values).unwrap();
            g += 1;
        }
        w.end_episode().unwrap();
    }
    let summary = w.finish("Synthetic test export.").unwrap();
    assert_eq!(inspect(&root).unwrap(), summary);

    run_python_check(&root);
}

/// A dataset split over several data files, with a discarded episode and a
/// vector-only feature set.
#[test]
fn python_reader_loads_rolled_dataset() {
    let dir = tmp();
    let root = dir.path().join("rolled");
    let spec = DatasetSpec {
        fps: 10,
        robot_type: "sim".into(),
        features: vec![
            FeatureSpec::vector("observation.state", &POSE, "pose"),
            FeatureSpec::vector("action", &["a", "b"], "two-dim action"),
            FeatureSpec::image("observation.images.cam", 12, 16, "camera"),
        ],
    };
    let options = WriterOptions {
        max_rows_per_group: 3,
        max_file_bytes: 2048,
    };
    let mut w = DatasetWriter::create(&root, spec, options).unwrap();
    let mut g = 0u64;
    for (e, len) in [4u64, 7, 2, 5].into_iter().enumerate() {
        w.begin_episode(["push", "pull"][e % 2]).unwrap();
        for _ in 0..len {
            let s = [g as f32; 6];
            let a = [g as f32, -(g as f32)];
            let img = noise_image(16, 12, g);
            w.push_frame(&[Value::Vector(&s), Value::Vector(&a), Value::Image(&img)])
                .unwrap();
            g += 1;
        }
        if e == 1 {
            w.discard_episode();
        } else {
            w.end_episode().unwrap();
        }
    }
    let summary = w.finish("").unwrap();
    assert!(summary.data_files >= 2, "{summary:?}");
    assert_eq!(inspect(&root).unwrap(), summary);
    run_python_check(&root);
}

/// Runs `tests/check_lerobot.py` on `root` when `LEROBOT_CHECK_PY` is set.
fn run_python_check(root: &Path) {
    let Some(python) = std::env::var_os("LEROBOT_CHECK_PY") else {
        eprintln!("LEROBOT_CHECK_PY not set: skipping the Python reader check");
        return;
    };
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/check_lerobot.py");
    let hf_home = tmp();
    let out = Command::new(python)
        .arg(&script)
        .arg(root)
        .env("HF_HOME", hf_home.path())
        .env("HF_HUB_OFFLINE", "1")
        .env("HF_DATASETS_OFFLINE", "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "check_lerobot.py failed:\n{stdout}\n{stderr}"
    );
    assert!(
        stdout.lines().any(|l| l.starts_with("OK ")),
        "no OK line:\n{stdout}\n{stderr}"
    );
    eprintln!("{}", stdout.trim());
}
