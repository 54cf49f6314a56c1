//! Write a small dataset, then check every file against what was written.

use std::collections::HashMap;
use std::fs::File;
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::Float32Type;
use arrow_schema::{DataType, Field, Fields};
use lerobot_dataset::{
    DatasetError, DatasetWriter, EpisodeSummary, RgbImage, Value, WriterOptions, inspect,
    read_frames,
};
use parquet::file::reader::{FileReader, SerializedFileReader};
use serde_json::{Value as Json, json};

use crate::common::*;

const EPISODES: [(&str, u64); 3] = [("scan left", 5), ("scan right", 7), ("scan left", 4)];

/// The values of global frame `g` (episode `e`, frame `f`).
fn frame_values(g: u64, e: u64, f: u64) -> (Vec<f32>, Vec<f32>, RgbImage, f32) {
    let state = (0..6).map(|d| g as f32 * 0.5 + d as f32).collect();
    let mut action: Vec<f32> = (0..6)
        .map(|d| (e * 100 + f) as f32 + d as f32 * 0.25)
        .collect();
    action[0] = g as f32;
    (state, action, image(8, 6, g), (g % 5) as f32 - 2.0)
}

#[test]
fn round_trip_small_dataset() {
    let dir = tmp();
    let root = dir.path().join("out").join("us_sessions");
    let mut w = DatasetWriter::create(
        &root,
        small_spec(),
        WriterOptions {
            max_rows_per_group: 3,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(partial(&root).is_dir() && !root.exists());
    let mut g = 0u64;
    for (e, (task, len)) in EPISODES.iter().enumerate() {
        w.begin_episode(task).unwrap();
        for f in 0..*len {
            let (s, a, img, force) = frame_values(g, e as u64, f);
            w.push_frame(&[
                Value::Vector(&s),
                Value::Vector(&a),
                Value::Image(&img),
                Value::Vector(&[force]),
            ])
            .unwrap();
            g += 1;
        }
        assert_eq!(
            w.end_episode().unwrap(),
            EpisodeSummary {
                episode_index: e as u64,
                length: *len
            }
        );
    }
    let n = g;
    let summary = w
        .finish("## Provenance\n\nRecorded on the bench | twin.")
        .unwrap();
    assert_eq!(
        (
            summary.episodes,
            summary.frames,
            summary.tasks,
            summary.data_files
        ),
        (3, n, 2, 1)
    );
    assert!(root.is_dir() && !partial(&root).exists());
    assert!(!root.join(".open-episode.parquet").exists());
    assert_eq!(inspect(&root).unwrap(), summary);

    check_data(&root, n);
    check_read_back(&root, n);
    check_info(&root, n);
    check_tasks(&root);
    check_episodes(&root);
    check_stats(&root, n);
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    for needle in [
        "TCP pose in the base frame",
        "commanded TCP pose \\| absolute",
        "side camera",
        "contact force (N)",
    ] {
        assert!(
            readme.contains(needle),
            "README lacks {needle:?}:\n{readme}"
        );
    }
    assert!(
        readme.ends_with("## Provenance\n\nRecorded on the bench | twin.\n"),
        "{readme}"
    );
}

/// `read_frames` gives back every frame as written, in order, with its task.
fn check_read_back(root: &std::path::Path, n: u64) {
    let mut g = 0u64;
    let mut episode_starts = vec![0u64];
    for (_, len) in EPISODES {
        episode_starts.push(episode_starts.last().unwrap() + len);
    }
    let summary = read_frames::<DatasetError>(root, |frame| {
        let e = frame.episode_index;
        let f = frame.frame_index;
        assert_eq!(episode_starts[e as usize] + f, g);
        assert_eq!(frame.task, EPISODES[e as usize].0);
        let (state, action, img, force) = frame_values(g, e, f);
        assert_eq!(frame.vector("observation.state"), Some(state.as_slice()));
        assert_eq!(frame.vector("action"), Some(action.as_slice()));
        assert_eq!(frame.vector("observation.force"), Some(&[force][..]));
        assert_eq!(frame.image("observation.images.cam"), Some(&img));
        g += 1;
        Ok(())
    })
    .unwrap();
    assert_eq!((g, summary.frames), (n, n));
    // A visitor's error stops the read and comes back as it was.
    let stopped = read_frames(root, |_| {
        Err::<(), _>(DatasetError::InvalidSpec("stop".into()))
    });
    assert!(stopped.unwrap_err().to_string().contains("stop"));
}

fn check_data(root: &std::path::Path, n: u64) {
    let files = data_files(root);
    assert_eq!(files, vec![root.join("data/chunk-000/file-000.parquet")]);
    let (schema, batches) = read_parquet(&files[0]);
    let mut cols: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
    cols.sort_unstable();
    assert_eq!(
        cols,
        [
            "action",
            "episode_index",
            "frame_index",
            "index",
            "observation.force",
            "observation.images.cam",
            "observation.state",
            "task_index",
            "timestamp"
        ]
    );
    let vec6 = DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, true)), 6);
    let img = DataType::Struct(Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]));
    let ty = |n: &str| schema.field_with_name(n).unwrap().data_type().clone();
    assert_eq!(ty("observation.state"), vec6);
    assert_eq!(ty("action"), vec6);
    assert_eq!(ty("observation.images.cam"), img);
    assert_eq!(ty("observation.force"), DataType::Float32);
    assert_eq!(ty("timestamp"), DataType::Float32);
    for c in ["frame_index", "episode_index", "index", "task_index"] {
        assert_eq!(ty(c), DataType::Int64, "{c}");
    }
    // Row groups are capped at max_rows_per_group = 3.
    let reader = SerializedFileReader::new(File::open(&files[0]).unwrap()).unwrap();
    assert!(
        reader
            .metadata()
            .row_groups()
            .iter()
            .all(|rg| rg.num_rows() <= 3)
    );

    assert_eq!(ints(&batches, "index"), (0..n as i64).collect::<Vec<_>>());
    let mut expect_ep = Vec::new();
    let mut expect_fi = Vec::new();
    let mut expect_task = Vec::new();
    for (e, (task, len)) in EPISODES.iter().enumerate() {
        for f in 0..*len as i64 {
            expect_ep.push(e as i64);
            expect_fi.push(f);
            expect_task.push(if *task == "scan left" { 0 } else { 1 });
        }
    }
    assert_eq!(ints(&batches, "episode_index"), expect_ep);
    assert_eq!(ints(&batches, "frame_index"), expect_fi);
    assert_eq!(ints(&batches, "task_index"), expect_task);

    let mut g = 0usize;
    for b in &batches {
        let ts = b
            .column_by_name("timestamp")
            .unwrap()
            .as_primitive::<Float32Type>();
        let state = b
            .column_by_name("observation.state")
            .unwrap()
            .as_fixed_size_list();
        let action = b.column_by_name("action").unwrap().as_fixed_size_list();
        let force = b
            .column_by_name("observation.force")
            .unwrap()
            .as_primitive::<Float32Type>();
        let cam = b
            .column_by_name("observation.images.cam")
            .unwrap()
            .as_struct();
        let bytes = cam.column_by_name("bytes").unwrap().as_binary::<i32>();
        let paths = cam.column_by_name("path").unwrap();
        assert_eq!(paths.null_count(), b.num_rows());
        for r in 0..b.num_rows() {
            let (e, f) = (expect_ep[g] as u64, expect_fi[g] as u64);
            let (s, a, want_img, want_force) = frame_values(g as u64, e, f);
            assert_eq!(ts.value(r), (f as f64 / 15.0) as f32);
            assert_eq!(
                state
                    .value(r)
                    .as_primitive::<Float32Type>()
                    .values()
                    .to_vec(),
                s
            );
            assert_eq!(
                action
                    .value(r)
                    .as_primitive::<Float32Type>()
                    .values()
                    .to_vec(),
                a
            );
            assert_eq!(force.value(r), want_force);
            let mut dec = png::Decoder::new(std::io::Cursor::new(bytes.value(r)))
                .read_info()
                .unwrap();
            let mut buf = vec![0; dec.output_buffer_size().unwrap()];
            let info = dec.next_frame(&mut buf).unwrap();
            assert_eq!(
                (info.width, info.height, info.color_type),
                (8, 6, png::ColorType::Rgb)
            );
            assert_eq!(
                &buf[..info.buffer_size()],
                &want_img.data[..],
                "pixels of frame {g}"
            );
            g += 1;
        }
    }
    assert_eq!(g as u64, n);
}

fn read_json(path: std::path::PathBuf) -> Json {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn check_info(root: &std::path::Path, n: u64) {
    let info = read_json(root.join("meta/info.json"));
    let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
    let expected = json!({
        "codebase_version": "v3.0", "robot_type": "ur7e", "fps": 15,
        "total_episodes": 3, "total_frames": n, "total_tasks": 2,
        "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": null, "splits": {"train": "0:3"},
        "features": {
            "observation.state": {"dtype": "float32", "shape": [6], "names": POSE},
            "action": {"dtype": "float32", "shape": [6], "names": POSE},
            "observation.images.cam": {"dtype": "image", "shape": [6, 8, 3], "names": ["height", "width", "channels"]},
            "observation.force": {"dtype": "float32", "shape": [1], "names": ["value"]},
            "timestamp": scalar("float32"),
            "frame_index": scalar("int64"),
            "episode_index": scalar("int64"),
            "index": scalar("int64"),
            "task_index": scalar("int64"),
        }
    });
    assert_eq!(info, expected);
    // Features keep the spec order, standard columns last.
    let text = std::fs::read_to_string(root.join("meta/info.json")).unwrap();
    let pos = |k: &str| text.find(&format!("\"{k}\": {{")).unwrap();
    assert!(
        pos("observation.state") < pos("action") && pos("observation.force") < pos("timestamp")
    );
}

fn check_tasks(root: &std::path::Path) {
    let path = root.join("meta/tasks.parquet");
    let (schema, batches) = read_parquet(&path);
    let pandas: Json = serde_json::from_str(schema.metadata().get("pandas").unwrap()).unwrap();
    assert_eq!(pandas["index_columns"], json!(["__index_level_0__"]));
    assert_eq!(
        pandas["columns"][1]["field_name"],
        json!("__index_level_0__")
    );
    // Also in the parquet key/value metadata.
    let reader = SerializedFileReader::new(File::open(&path).unwrap()).unwrap();
    let kv = reader
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .unwrap();
    assert!(kv.iter().any(|k| k.key == "pandas"));
    let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
    assert_eq!(names, ["task_index", "__index_level_0__"]);
    assert_eq!(ints(&batches, "task_index"), [0, 1]);
    let tasks: Vec<String> = batches
        .iter()
        .flat_map(|b| {
            let s = b
                .column_by_name("__index_level_0__")
                .unwrap()
                .as_string::<i32>();
            s.iter().map(|v| v.unwrap().to_owned()).collect::<Vec<_>>()
        })
        .collect();
    assert_eq!(tasks, ["scan left", "scan right"]);
}

fn check_episodes(root: &std::path::Path) {
    let (schema, batches) = read_parquet(&root.join("meta/episodes/chunk-000/file-000.parquet"));
    let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
    assert_eq!(
        names,
        [
            "episode_index",
            "tasks",
            "length",
            "data/chunk_index",
            "data/file_index",
            "dataset_from_index",
            "dataset_to_index",
            "meta/episodes/chunk_index",
            "meta/episodes/file_index"
        ]
    );
    assert_eq!(ints(&batches, "episode_index"), [0, 1, 2]);
    assert_eq!(ints(&batches, "length"), [5, 7, 4]);
    assert_eq!(ints(&batches, "dataset_from_index"), [0, 5, 12]);
    assert_eq!(ints(&batches, "dataset_to_index"), [5, 12, 16]);
    assert_eq!(ints(&batches, "data/file_index"), [0, 0, 0]);
    let lists = batches[0].column_by_name("tasks").unwrap().as_list::<i32>();
    let second = lists.value(1);
    let first: Vec<Option<&str>> = second.as_string::<i32>().iter().collect();
    assert_eq!(first, [Some("scan right")]);
}

/// `[[[r]],[[g]],[[b]]]` -> [r, g, b].
fn channels(v: &Json) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|c| c[0][0].as_f64().unwrap())
        .collect()
}

fn check_stats(root: &std::path::Path, n: u64) {
    let stats = read_json(root.join("meta/stats.json"));
    let keys = [
        "min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99",
    ];
    let qs = [
        ("q01", 0.01),
        ("q10", 0.10),
        ("q50", 0.5),
        ("q90", 0.9),
        ("q99", 0.99),
    ];
    for feature in [
        "observation.state",
        "action",
        "observation.images.cam",
        "observation.force",
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ] {
        let got: Vec<&String> = stats[feature].as_object().unwrap().keys().collect();
        assert_eq!(got.len(), keys.len(), "{feature}");
        assert!(
            keys.iter().all(|k| stats[feature].get(k).is_some()),
            "{feature}"
        );
        assert_eq!(stats[feature]["count"], json!([n]), "{feature}");
    }
    // action[0] is 0..n-1: closed forms.
    let a = &stats["action"];
    let nf = n as f64;
    close(a["min"][0].as_f64().unwrap(), 0.0, "min");
    close(a["max"][0].as_f64().unwrap(), nf - 1.0, "max");
    close(a["mean"][0].as_f64().unwrap(), (nf - 1.0) / 2.0, "mean");
    close(
        a["std"][0].as_f64().unwrap(),
        ((nf * nf - 1.0) / 12.0).sqrt(),
        "std",
    );
    for (k, q) in qs {
        close(a[k][0].as_f64().unwrap(), (nf - 1.0) * q, k);
    }
    assert_eq!(a["mean"].as_array().unwrap().len(), 6);
    // `index` is also 0..n-1.
    close(
        stats["index"]["q90"][0].as_f64().unwrap(),
        (nf - 1.0) * 0.9,
        "index q90",
    );
    assert_eq!(stats["observation.force"]["min"], json!([-2.0]));

    // Images: independent per-channel computation over all pixels.
    let mut per_channel: Vec<Vec<f64>> = vec![Vec::new(); 3];
    for g in 0..n {
        for (i, v) in image(8, 6, g).data.iter().enumerate() {
            per_channel[i % 3].push(f64::from(*v) / 255.0);
        }
    }
    let cam = &stats["observation.images.cam"];
    assert_eq!(cam["mean"].as_array().unwrap().len(), 3);
    let mut want: HashMap<&str, Vec<f64>> = HashMap::new();
    for ch in &per_channel {
        let m = ch.iter().sum::<f64>() / ch.len() as f64;
        let sd = (ch.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / ch.len() as f64).sqrt();
        want.entry("mean").or_default().push(m);
        want.entry("std").or_default().push(sd);
        want.entry("min")
            .or_default()
            .push(ch.iter().copied().fold(f64::INFINITY, f64::min));
        want.entry("max")
            .or_default()
            .push(ch.iter().copied().fold(f64::NEG_INFINITY, f64::max));
        for (k, q) in qs {
            want.entry(k).or_default().push(np_quantile(ch, q));
        }
    }
    for (k, w) in want {
        for (c, (got, want)) in channels(&cam[k]).into_iter().zip(w).enumerate() {
            close(got, want, &format!("image {k} channel {c}"));
        }
    }
}
