//! Data files roll at `max_file_bytes` without ever splitting an episode.

use std::collections::HashMap;
use std::fs::File;

use lerobot_dataset::{DatasetSpec, DatasetWriter, FeatureSpec, Value, WriterOptions, inspect};
use parquet::file::reader::{FileReader, SerializedFileReader};

use crate::common::*;

#[test]
fn rolling_data_files_keep_episodes_whole() {
    let dir = tmp();
    let root = dir.path().join("rolled");
    let spec = DatasetSpec {
        fps: 30,
        robot_type: "ur7e".into(),
        features: vec![
            FeatureSpec::vector("observation.state", &POSE, "pose"),
            FeatureSpec::image(
                "observation.images.noise",
                24,
                32,
                "noise camera (~2.3 kB PNG per frame)",
            ),
        ],
    };
    let options = WriterOptions {
        max_rows_per_group: 4,
        max_file_bytes: 12 * 1024,
    };
    let mut w = DatasetWriter::create(&root, spec, options).unwrap();
    // The 20-frame episode alone is larger than max_file_bytes.
    let lengths = [3u64, 8, 5, 20, 1, 6, 2, 9];
    let mut g = 0u64;
    for (e, len) in lengths.iter().enumerate() {
        w.begin_episode(&format!("task {}", e % 3)).unwrap();
        for _ in 0..*len {
            let s = [g as f32; 6];
            w.push_frame(&[Value::Vector(&s), Value::Image(&noise_image(32, 24, g))])
                .unwrap();
            g += 1;
        }
        w.end_episode().unwrap();
    }
    let summary = w.finish("").unwrap();
    assert!(summary.data_files >= 3, "{summary:?}");
    assert_eq!(inspect(&root).unwrap(), summary);

    let files = data_files(&root);
    assert_eq!(files.len() as u64, summary.data_files);
    let mut file_of_episode: HashMap<i64, usize> = HashMap::new();
    let mut all_index = Vec::new();
    for (i, f) in files.iter().enumerate() {
        assert_eq!(*f, root.join(format!("data/chunk-000/file-{i:03}.parquet")));
        let reader = SerializedFileReader::new(File::open(f).unwrap()).unwrap();
        assert!(
            reader
                .metadata()
                .row_groups()
                .iter()
                .all(|rg| rg.num_rows() <= 4)
        );
        let (_, batches) = read_parquet(f);
        for e in ints(&batches, "episode_index") {
            assert_eq!(
                *file_of_episode.entry(e).or_insert(i),
                i,
                "episode {e} split across files"
            );
        }
        all_index.extend(ints(&batches, "index"));
        // A file holds more than one episode only while under the limit.
        let size = std::fs::metadata(f).unwrap().len();
        let episodes_here = file_of_episode.values().filter(|&&v| v == i).count();
        assert!(
            episodes_here == 1 || size <= options.max_file_bytes + 4096,
            "file {i}: {size} bytes"
        );
    }
    assert_eq!(all_index, (0..g as i64).collect::<Vec<_>>());
    assert_eq!(file_of_episode.len(), lengths.len());

    // The episodes parquet points at the right files.
    let (_, eps) = read_parquet(&root.join("meta/episodes/chunk-000/file-000.parquet"));
    let file_index = ints(&eps, "data/file_index");
    for (e, fi) in file_index.iter().enumerate() {
        assert_eq!(*fi as usize, file_of_episode[&(e as i64)]);
    }
    assert_eq!(
        ints(&eps, "length"),
        lengths.iter().map(|&l| l as i64).collect::<Vec<_>>()
    );
}

/// Every file of the dataset, relative path -> bytes.
fn contents(root: &std::path::Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    fn walk(
        root: &std::path::Path,
        dir: &std::path::Path,
        out: &mut std::collections::BTreeMap<String, Vec<u8>>,
    ) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    let mut out = std::collections::BTreeMap::new();
    walk(root, root, &mut out);
    out
}

#[test]
fn same_input_gives_byte_identical_datasets() {
    let dir = tmp();
    let write = |name: &str| {
        let root = dir.path().join(name);
        let options = WriterOptions {
            max_rows_per_group: 3,
            max_file_bytes: 6 * 1024,
        };
        let mut w = DatasetWriter::create(&root, small_spec(), options).unwrap();
        let mut g = 0u64;
        for (e, len) in [5u64, 2, 7, 4].into_iter().enumerate() {
            w.begin_episode(["a", "b", "c"][e % 3]).unwrap();
            for _ in 0..len {
                let s = [g as f32 * 0.1; 6];
                let img = noise_image(8, 6, g);
                w.push_frame(&[
                    Value::Vector(&s),
                    Value::Vector(&s),
                    Value::Image(&img),
                    Value::Vector(&[1.5]),
                ])
                .unwrap();
                g += 1;
            }
            if e == 2 {
                w.discard_episode();
            } else {
                w.end_episode().unwrap();
            }
        }
        w.finish("card").unwrap();
        root
    };
    let (a, b) = (write("a"), write("b"));
    let (ca, cb) = (contents(&a), contents(&b));
    assert!(
        ca.len() > 6 && ca.keys().any(|k| k.ends_with("file-001.parquet")),
        "{:?}",
        ca.keys()
    );
    assert!(ca == cb, "same input, different bytes");
}
