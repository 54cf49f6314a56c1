//! Property: whatever is written (random episode lengths, vector sizes and
//! values, row group sizes, discards), `inspect` reads back the same totals.

use lerobot_dataset::{DatasetSpec, DatasetWriter, FeatureSpec, Value, WriterOptions, inspect};
use proptest::prelude::*;

use crate::common::*;

/// One episode: its task, its frames' vectors, and whether it is discarded.
type Episode = (u8, Vec<Vec<f32>>, bool);

fn episodes(dims: usize) -> impl Strategy<Value = Vec<Episode>> {
    let frame = prop::collection::vec(-1.0e3f32..1.0e3, dims);
    prop::collection::vec(
        (
            0u8..3,
            prop::collection::vec(frame, 1..12),
            prop::bool::weighted(0.25),
        ),
        1..5,
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn inspect_agrees_with_what_was_written(
        (dims, eps) in (1usize..5).prop_flat_map(|d| (Just(d), episodes(d))),
        max_rows in 1usize..6,
        with_image in any::<bool>(),
        max_file_bytes in prop::sample::select(vec![200u64, 5_000, 100 << 20]),
    ) {
        let dir = tmp();
        let root = dir.path().join("p");
        let names: Vec<String> = (0..dims).map(|i| format!("j{i}")).collect();
        let name_refs: Vec<&str> = names.iter().map(String::as_str).collect();
        let mut features = vec![FeatureSpec::vector("observation.state", &name_refs, "state")];
        if with_image {
            features.push(FeatureSpec::image("observation.images.tiny", 2, 3, "tiny"));
        }
        let spec = DatasetSpec { fps: 10, robot_type: "sim".into(), features };
        let mut w = DatasetWriter::create(&root, spec, WriterOptions { max_rows_per_group: max_rows, max_file_bytes }).unwrap();
        let (mut kept, mut frames, mut tasks) = (0u64, 0u64, std::collections::BTreeSet::new());
        for (k, (task, rows, discard)) in eps.iter().enumerate() {
            w.begin_episode(&format!("task {task}")).unwrap();
            for (r, v) in rows.iter().enumerate() {
                let img = image(3, 2, (k * 100 + r) as u64);
                let mut values = vec![Value::Vector(v)];
                if with_image {
                    values.push(Value::Image(&img));
                }
                w.push_frame(&values).unwrap();
            }
            if *discard {
                w.discard_episode();
            } else {
                let s = w.end_episode().unwrap();
                prop_assert_eq!(s.episode_index, kept);
                prop_assert_eq!(s.length, rows.len() as u64);
                kept += 1;
                frames += rows.len() as u64;
                tasks.insert(*task);
            }
        }
        if kept == 0 {
            prop_assert!(matches!(w.finish(""), Err(lerobot_dataset::DatasetError::NoEpisodes)));
            prop_assert!(!root.exists());
        } else {
            let summary = w.finish("").unwrap();
            prop_assert_eq!((summary.episodes, summary.frames, summary.tasks), (kept, frames, tasks.len() as u64));
            let back = inspect(&root).unwrap();
            prop_assert_eq!(back, summary);
        }
    }
}
