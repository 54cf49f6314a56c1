//! Bad input gets a specific error, and `root` is never created by a
//! failed or unfinished export.

use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::Float32Type;
use lerobot_dataset::{
    DatasetError, DatasetSpec, DatasetWriter, FeatureSpec, RgbImage, Value, WriterOptions, inspect,
};

use crate::common::*;

fn setup() -> (tempfile::TempDir, PathBuf) {
    let dir = tmp();
    let root = dir.path().join("ds");
    (dir, root)
}

fn writer(root: &Path) -> DatasetWriter {
    DatasetWriter::create(root, small_spec(), WriterOptions::default()).unwrap()
}

fn good(w: &mut DatasetWriter, seed: u64) -> Result<(), DatasetError> {
    let s = [seed as f32; 6];
    let img = image(8, 6, seed);
    w.push_frame(&[
        Value::Vector(&s),
        Value::Vector(&s),
        Value::Image(&img),
        Value::Vector(&[1.0]),
    ])
}

#[test]
fn existing_root_is_refused_and_untouched() {
    let (_d, root) = setup();
    std::fs::create_dir_all(&root).unwrap();
    std::fs::write(root.join("keep.txt"), "x").unwrap();
    let err = DatasetWriter::create(&root, small_spec(), WriterOptions::default()).unwrap_err();
    assert!(
        matches!(&err, DatasetError::RootExists { path } if *path == root),
        "{err}"
    );
    assert!(err.to_string().contains(&root.display().to_string()));
    assert_eq!(std::fs::read_to_string(root.join("keep.txt")).unwrap(), "x");
    assert!(!partial(&root).exists());
}

#[test]
fn existing_partial_is_refused() {
    let (_d, root) = setup();
    std::fs::create_dir_all(partial(&root)).unwrap();
    let err = DatasetWriter::create(&root, small_spec(), WriterOptions::default()).unwrap_err();
    assert!(
        matches!(&err, DatasetError::PartialExists { path } if *path == partial(&root)),
        "{err}"
    );
    assert!(err.to_string().contains("remove it"), "{err}");
    assert!(!root.exists());
}

#[test]
fn invalid_spec_and_options_are_refused() {
    let (_d, root) = setup();
    let with = |f: &dyn Fn(&mut DatasetSpec)| {
        let mut s = small_spec();
        f(&mut s);
        DatasetWriter::create(&root, s, WriterOptions::default()).unwrap_err()
    };
    assert!(matches!(with(&|s| s.fps = 0), DatasetError::InvalidSpec(m) if m.contains("fps")));
    assert!(
        matches!(with(&|s| s.features[0].name = "a/b".into()), DatasetError::InvalidSpec(m) if m.contains("'/'"))
    );
    assert!(
        matches!(with(&|s| s.features[1].name = "observation.state".into()), DatasetError::InvalidSpec(m) if m.contains("twice"))
    );
    assert!(
        matches!(with(&|s| s.features[0].name = "index".into()), DatasetError::InvalidSpec(m) if m.contains("reserved"))
    );
    assert!(matches!(
        with(&|s| s.features.clear()),
        DatasetError::InvalidSpec(_)
    ));
    assert!(matches!(
        with(&|s| s.features[2] = FeatureSpec::image("cam", 0, 8, "")),
        DatasetError::InvalidSpec(_)
    ));
    let err = DatasetWriter::create(
        &root,
        small_spec(),
        WriterOptions {
            max_rows_per_group: 0,
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(matches!(err, DatasetError::InvalidOptions(_)));
    assert!(!root.exists() && !partial(&root).exists());
}

#[test]
fn bad_frames_get_specific_errors_and_change_nothing() {
    let (_d, root) = setup();
    let mut w = writer(&root);
    assert!(matches!(good(&mut w, 0), Err(DatasetError::NoEpisodeOpen)));
    assert!(matches!(w.end_episode(), Err(DatasetError::NoEpisodeOpen)));
    w.begin_episode("probe").unwrap();
    assert!(matches!(
        w.begin_episode("again"),
        Err(DatasetError::EpisodeOpen { episode_index: 0 })
    ));
    assert!(matches!(
        w.end_episode(),
        Err(DatasetError::EmptyEpisode { episode_index: 0 })
    ));
    good(&mut w, 1).unwrap();

    let s6 = [0.0f32; 6];
    let s5 = [0.0f32; 5];
    let img = image(8, 6, 0);
    let small = image(4, 6, 0);
    let short = RgbImage {
        width: 8,
        height: 6,
        data: vec![0; 8 * 6 * 3 - 1],
    };
    let f1 = [1.0f32];

    let e = w
        .push_frame(&[Value::Vector(&s6), Value::Vector(&s6), Value::Image(&img)])
        .unwrap_err();
    assert!(
        matches!(
            e,
            DatasetError::ValueCount {
                frame: 1,
                expected: 4,
                got: 3
            }
        ),
        "{e}"
    );

    let e = w
        .push_frame(&[
            Value::Vector(&s6),
            Value::Vector(&s5),
            Value::Image(&img),
            Value::Vector(&f1),
        ])
        .unwrap_err();
    assert!(
        matches!(&e, DatasetError::VectorLength { feature, expected: 6, got: 5, .. } if feature == "action"),
        "{e}"
    );

    let e = w
        .push_frame(&[
            Value::Vector(&s6),
            Value::Vector(&s6),
            Value::Image(&small),
            Value::Vector(&f1),
        ])
        .unwrap_err();
    assert!(
        matches!(&e, DatasetError::ImageSize { feature, width: 4, .. } if feature == "observation.images.cam"),
        "{e}"
    );

    let e = w
        .push_frame(&[
            Value::Vector(&s6),
            Value::Vector(&s6),
            Value::Image(&short),
            Value::Vector(&f1),
        ])
        .unwrap_err();
    assert!(
        matches!(
            &e,
            DatasetError::ImageData {
                got: 143,
                expected: 144,
                ..
            }
        ),
        "{e}"
    );

    let e = w
        .push_frame(&[
            Value::Image(&img),
            Value::Vector(&s6),
            Value::Image(&img),
            Value::Vector(&f1),
        ])
        .unwrap_err();
    assert!(
        matches!(&e, DatasetError::WrongKind { feature, .. } if feature == "observation.state"),
        "{e}"
    );

    let mut nan = s6;
    nan[3] = f32::NAN;
    let e = w
        .push_frame(&[
            Value::Vector(&s6),
            Value::Vector(&nan),
            Value::Image(&img),
            Value::Vector(&f1),
        ])
        .unwrap_err();
    assert!(
        matches!(&e, DatasetError::NonFinite { feature, frame: 1, component: 3, .. } if feature == "action"),
        "{e}"
    );
    assert!(
        e.to_string().contains("\"action\"") && e.to_string().contains("frame 1"),
        "{e}"
    );

    let inf = [f32::INFINITY];
    let e = w
        .push_frame(&[
            Value::Vector(&s6),
            Value::Vector(&s6),
            Value::Image(&img),
            Value::Vector(&inf),
        ])
        .unwrap_err();
    assert!(
        matches!(&e, DatasetError::NonFinite { feature, .. } if feature == "observation.force"),
        "{e}"
    );

    assert!(matches!(
        w.begin_episode("x"),
        Err(DatasetError::EpisodeOpen { .. })
    ));
    good(&mut w, 2).unwrap();
    assert_eq!(w.end_episode().unwrap().length, 2);
    assert!(matches!(
        w.begin_episode("  "),
        Err(DatasetError::InvalidTask { .. })
    ));
    let summary = w.finish("").unwrap();
    assert_eq!(summary.frames, 2);
    assert_eq!(inspect(&root).unwrap().frames, 2);
}

#[test]
fn finish_with_open_episode_is_refused() {
    let (_d, root) = setup();
    let mut w = writer(&root);
    w.begin_episode("a").unwrap();
    good(&mut w, 0).unwrap();
    w.end_episode().unwrap();
    w.begin_episode("b").unwrap();
    good(&mut w, 1).unwrap();
    let e = w.finish("").unwrap_err();
    assert!(
        matches!(e, DatasetError::EpisodeOpen { episode_index: 1 }),
        "{e}"
    );
    assert!(!root.exists() && partial(&root).is_dir());
}

#[test]
fn finish_with_zero_episodes_is_refused() {
    let (_d, root) = setup();
    let mut w = writer(&root);
    w.begin_episode("a").unwrap();
    good(&mut w, 0).unwrap();
    w.discard_episode();
    let e = w.finish("").unwrap_err();
    assert!(matches!(e, DatasetError::NoEpisodes), "{e}");
    assert!(!root.exists());
}

#[test]
fn dropped_writer_never_creates_root() {
    let (_d, root) = setup();
    let mut w = writer(&root);
    w.begin_episode("a").unwrap();
    good(&mut w, 0).unwrap();
    w.end_episode().unwrap();
    drop(w);
    assert!(!root.exists() && partial(&root).is_dir());
    // A second attempt is refused until the staging directory is removed.
    assert!(matches!(
        DatasetWriter::create(&root, small_spec(), WriterOptions::default()),
        Err(DatasetError::PartialExists { .. })
    ));
}

#[test]
fn an_aborted_writer_leaves_nothing_and_the_root_can_be_written_again() {
    let (_d, root) = setup();
    let mut w = writer(&root);
    w.begin_episode("a").unwrap();
    good(&mut w, 0).unwrap();
    w.end_episode().unwrap();
    w.begin_episode("b").unwrap();
    good(&mut w, 1).unwrap();
    w.abort().unwrap();
    assert!(!root.exists() && !partial(&root).exists());
    let mut again = writer(&root);
    again.begin_episode("a").unwrap();
    good(&mut again, 0).unwrap();
    again.end_episode().unwrap();
    again.finish("").unwrap();
    assert!(root.is_dir());
}

#[test]
fn io_failure_poisons_the_writer_and_never_creates_root() {
    let (_d, root) = setup();
    let mut w = DatasetWriter::create(
        &root,
        small_spec(),
        WriterOptions {
            max_rows_per_group: 2,
            ..Default::default()
        },
    )
    .unwrap();
    w.begin_episode("a").unwrap();
    good(&mut w, 0).unwrap();
    // The staging directory disappears under the writer (as on a lost disk).
    std::fs::remove_dir_all(partial(&root)).unwrap();
    good(&mut w, 1).unwrap();
    let e = good(&mut w, 2).unwrap_err(); // spills: the directory is gone
    assert!(
        matches!(&e, DatasetError::Io { path, .. } if path.starts_with(partial(&root))),
        "{e}"
    );
    assert!(matches!(good(&mut w, 3), Err(DatasetError::Failed(_))));
    w.discard_episode();
    assert!(matches!(w.finish(""), Err(DatasetError::Failed(_))));
    assert!(!root.exists());
}

#[test]
fn discarded_episode_leaves_no_rows() {
    let (_d, root) = setup();
    let mut w = DatasetWriter::create(
        &root,
        small_spec(),
        WriterOptions {
            max_rows_per_group: 2,
            ..Default::default()
        },
    )
    .unwrap();
    let frame = |w: &mut DatasetWriter, v: f32| {
        let s = [v; 6];
        w.push_frame(&[
            Value::Vector(&s),
            Value::Vector(&s),
            Value::Image(&image(8, 6, 7)),
            Value::Vector(&[v]),
        ])
    };
    w.begin_episode("kept").unwrap();
    for _ in 0..3 {
        frame(&mut w, 1.0).unwrap();
    }
    w.end_episode().unwrap();
    // Long enough to spill to disk (7 > 2 rows per group), with a new task.
    w.begin_episode("discarded task").unwrap();
    for _ in 0..7 {
        frame(&mut w, 999.0).unwrap();
    }
    w.discard_episode();
    w.discard_episode(); // no-op
    w.begin_episode("kept").unwrap();
    for _ in 0..4 {
        frame(&mut w, 2.0).unwrap();
    }
    assert_eq!(w.end_episode().unwrap().episode_index, 1);
    let summary = w.finish("").unwrap();
    assert_eq!((summary.episodes, summary.frames, summary.tasks), (2, 7, 1));
    assert_eq!(inspect(&root).unwrap(), summary);
    let (_, batches) = read_parquet(&data_files(&root)[0]);
    for b in &batches {
        let force = b
            .column_by_name("observation.force")
            .unwrap()
            .as_primitive::<Float32Type>();
        assert!(force.values().iter().all(|&v| v != 999.0));
    }
    let stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join("meta/stats.json")).unwrap()).unwrap();
    assert_eq!(stats["observation.state"]["max"][0], serde_json::json!(2.0));
    assert_eq!(stats["observation.state"]["count"], serde_json::json!([7]));
    assert!(!root.join(".open-episode.parquet").exists());
}

#[test]
fn inspect_rejects_tampered_metadata() {
    let (_d, root) = setup();
    let mut w = writer(&root);
    w.begin_episode("a").unwrap();
    good(&mut w, 0).unwrap();
    good(&mut w, 1).unwrap();
    w.end_episode().unwrap();
    w.finish("").unwrap();
    inspect(&root).unwrap();

    let info_path = root.join("meta/info.json");
    let original = std::fs::read_to_string(&info_path).unwrap();
    std::fs::write(
        &info_path,
        original.replace("\"total_frames\": 2", "\"total_frames\": 3"),
    )
    .unwrap();
    let e = inspect(&root).unwrap_err();
    assert!(
        matches!(&e, DatasetError::Layout { reason, .. } if reason.contains("total_frames")),
        "{e}"
    );
    std::fs::write(&info_path, &original).unwrap();

    let stats_path = root.join("meta/stats.json");
    let mut stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&stats_path).unwrap()).unwrap();
    stats
        .as_object_mut()
        .unwrap()
        .remove("observation.images.cam");
    std::fs::write(&stats_path, serde_json::to_vec(&stats).unwrap()).unwrap();
    let e = inspect(&root).unwrap_err();
    assert!(e.to_string().contains("observation.images.cam"), "{e}");
}
