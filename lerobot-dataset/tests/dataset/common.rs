//! Helpers shared by the tests.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use arrow_schema::SchemaRef;
use lerobot_dataset::{DatasetSpec, FeatureSpec, RgbImage};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

/// A fresh temporary directory (removed on drop).
pub fn tmp() -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix("lerobot-dataset-test")
        .tempdir()
        .unwrap()
}

/// `<root>.partial`.
pub fn partial(root: &Path) -> PathBuf {
    let mut name = root.file_name().unwrap().to_os_string();
    name.push(".partial");
    root.with_file_name(name)
}

pub const POSE: [&str; 6] = ["x", "y", "z", "rx", "ry", "rz"];

/// state (6), action (6), one 8x6 camera, one scalar.
pub fn small_spec() -> DatasetSpec {
    DatasetSpec {
        fps: 15,
        robot_type: "ur7e".into(),
        features: vec![
            FeatureSpec::vector("observation.state", &POSE, "TCP pose in the base frame"),
            FeatureSpec::vector("action", &POSE, "commanded TCP pose | absolute"),
            FeatureSpec::image("observation.images.cam", 6, 8, "side camera"),
            FeatureSpec::vector("observation.force", &["value"], "contact force (N)"),
        ],
    }
}

/// A deterministic image whose pixels depend on `seed`.
pub fn image(width: u32, height: u32, seed: u64) -> RgbImage {
    let mut data = Vec::with_capacity((width * height * 3) as usize);
    for y in 0..height {
        for x in 0..width {
            for c in 0..3u64 {
                let v = seed
                    .wrapping_mul(31)
                    .wrapping_add(u64::from(x) * 7 + u64::from(y) * 13 + c * 101);
                data.push((v % 256) as u8);
            }
        }
    }
    RgbImage {
        width,
        height,
        data,
    }
}

/// A pseudo-random (poorly compressible) image.
pub fn noise_image(width: u32, height: u32, seed: u64) -> RgbImage {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let data = (0..width * height * 3)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 24) as u8
        })
        .collect();
    RgbImage {
        width,
        height,
        data,
    }
}

/// Schema and all batches of a parquet file.
pub fn read_parquet(path: &Path) -> (SchemaRef, Vec<RecordBatch>) {
    let builder = ParquetRecordBatchReaderBuilder::try_new(File::open(path).unwrap()).unwrap();
    let schema = builder.schema().clone();
    let batches = builder.build().unwrap().map(|b| b.unwrap()).collect();
    (schema, batches)
}

/// Sorted data file paths of a dataset.
pub fn data_files(root: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for chunk in std::fs::read_dir(root.join("data")).unwrap() {
        for f in std::fs::read_dir(chunk.unwrap().path()).unwrap() {
            out.push(f.unwrap().path());
        }
    }
    out.sort();
    out
}

/// An int64 column of all batches, concatenated.
pub fn ints(batches: &[RecordBatch], name: &str) -> Vec<i64> {
    use arrow_array::cast::AsArray;
    batches
        .iter()
        .flat_map(|b| {
            b.column_by_name(name)
                .unwrap()
                .as_primitive::<arrow_array::types::Int64Type>()
                .values()
                .to_vec()
        })
        .collect()
}

/// numpy `quantile(method="linear")`, written independently of the crate.
pub fn np_quantile(values: &[f64], q: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let h = (v.len() - 1) as f64 * q;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(v.len() - 1);
    v[lo] + (h - lo as f64) * (v[hi] - v[lo])
}

/// Asserts two floats agree to a relative/absolute 1e-9.
pub fn close(got: f64, want: f64, what: &str) {
    assert!(
        (got - want).abs() <= 1e-9 * want.abs().max(1.0),
        "{what}: got {got}, want {want}"
    );
}
