//! The `meta/` files (`info.json`, `stats.json`, `tasks.parquet`, the
//! episodes parquet) and the `README.md` dataset card.

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{ArrayRef, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use serde::{Serialize, Serializer};
use serde_json::{Value as Json, json};

use crate::error::{arrow_err, io_err, pq_err};
use crate::stats::{StatsAccumulator, Summary, summarize, vector_json};
use crate::{CHUNKS_SIZE, CODEBASE_VERSION, DatasetError, DatasetSpec, FeatureKind, WriterOptions};

/// `data_path` template of `info.json` (Python format syntax).
pub(crate) const DATA_PATH_TEMPLATE: &str =
    "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";

/// Relative path of the only episodes metadata file.
pub(crate) const EPISODES_FILE: &str = "meta/episodes/chunk-000/file-000.parquet";

/// Name of the string index column of `tasks.parquet`.
pub(crate) const TASK_INDEX_COLUMN: &str = "__index_level_0__";

/// Relative path of data file number `n` (0-based, over the whole dataset).
pub(crate) fn data_rel_path(n: u64) -> (u64, u64, String) {
    let (chunk, file) = (n / CHUNKS_SIZE, n % CHUNKS_SIZE);
    (
        chunk,
        file,
        format!("data/chunk-{chunk:03}/file-{file:03}.parquet"),
    )
}

/// One committed episode.
#[derive(Debug, Clone)]
pub(crate) struct EpisodeRecord {
    pub task_index: u64,
    pub length: u64,
    /// Global index of its first frame.
    pub from: u64,
    pub chunk: u64,
    pub file: u64,
}

/// Creates `path` (which must not exist), writes `bytes` and syncs it.
pub(crate) fn write_new_file(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    let mut f = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(io_err(path))?;
    f.write_all(bytes).map_err(io_err(path))?;
    f.sync_all().map_err(io_err(path))
}

/// Writes one record batch to a new parquet file at `path` and syncs it.
fn write_parquet(
    path: &Path,
    batch: &RecordBatch,
    props: WriterProperties,
) -> Result<(), DatasetError> {
    let file = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(io_err(path))?;
    let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props)).map_err(pq_err(path))?;
    w.write(batch).map_err(pq_err(path))?;
    let file = w.into_inner().map_err(pq_err(path))?;
    file.sync_all().map_err(io_err(path))
}

/// A JSON object whose keys keep the given order.
struct Ordered<'a, V>(&'a [(String, V)]);

impl<V: Serialize> Serialize for Ordered<'_, V> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_map(self.0.iter().map(|(k, v)| (k, v)))
    }
}

/// One entry of `info.json` `features`.
#[derive(Serialize)]
struct FeatureInfo {
    dtype: &'static str,
    shape: Vec<u64>,
    names: Option<Vec<String>>,
}

/// `meta/info.json`, fields in lerobot's `DatasetInfo` order.
#[derive(Serialize)]
struct Info<'a> {
    codebase_version: &'a str,
    robot_type: &'a str,
    fps: u32,
    total_episodes: u64,
    total_frames: u64,
    total_tasks: u64,
    chunks_size: u64,
    data_files_size_in_mb: Json,
    video_files_size_in_mb: u64,
    data_path: &'a str,
    video_path: Option<&'a str>,
    splits: HashMap<&'a str, String>,
    features: Ordered<'a, FeatureInfo>,
}

/// `info.json` `features`: the caller's, then the standard five.
fn feature_infos(spec: &DatasetSpec) -> Vec<(String, FeatureInfo)> {
    let mut out: Vec<(String, FeatureInfo)> = spec
        .features
        .iter()
        .map(|f| {
            let info = match &f.kind {
                FeatureKind::Vector { names } => FeatureInfo {
                    dtype: "float32",
                    shape: vec![names.len() as u64],
                    names: Some(names.clone()),
                },
                FeatureKind::Image { height, width } => FeatureInfo {
                    dtype: "image",
                    shape: vec![u64::from(*height), u64::from(*width), 3],
                    names: Some(vec!["height".into(), "width".into(), "channels".into()]),
                },
            };
            (f.name.clone(), info)
        })
        .collect();
    for (name, dtype) in [
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ] {
        out.push((
            name.to_owned(),
            FeatureInfo {
                dtype,
                shape: vec![1],
                names: None,
            },
        ));
    }
    out
}

/// `data_files_size_in_mb`: an integer when `bytes` is a whole number of MiB.
fn size_in_mb(bytes: u64) -> Json {
    const MIB: u64 = 1024 * 1024;
    if bytes.is_multiple_of(MIB) {
        json!(bytes / MIB)
    } else {
        json!(bytes as f64 / MIB as f64)
    }
}

/// Writes `meta/info.json`.
pub(crate) fn write_info(
    root: &Path,
    spec: &DatasetSpec,
    options: &WriterOptions,
    episodes: u64,
    frames: u64,
    tasks: u64,
) -> Result<(), DatasetError> {
    let path = root.join("meta/info.json");
    let features = feature_infos(spec);
    let info = Info {
        codebase_version: CODEBASE_VERSION,
        robot_type: &spec.robot_type,
        fps: spec.fps,
        total_episodes: episodes,
        total_frames: frames,
        total_tasks: tasks,
        chunks_size: CHUNKS_SIZE,
        data_files_size_in_mb: size_in_mb(options.max_file_bytes),
        video_files_size_in_mb: 200,
        data_path: DATA_PATH_TEMPLATE,
        video_path: None,
        splits: HashMap::from([("train", format!("0:{episodes}"))]),
        features: Ordered(&features),
    };
    let text = serde_json::to_vec_pretty(&info).map_err(|source| DatasetError::Json {
        path: path.clone(),
        source,
    })?;
    write_new_file(&path, &text)
}

/// Summary of a series of integers (as f64, exact below 2^53).
fn int_series(values: impl Iterator<Item = u64>) -> Option<Summary> {
    let mut v: Vec<f64> = values.map(|x| x as f64).collect();
    summarize(&mut v)
}

/// Writes `meta/stats.json`: the caller's features, then the standard five.
pub(crate) fn write_stats(
    root: &Path,
    spec: &DatasetSpec,
    fps: u32,
    acc: &StatsAccumulator,
    episodes: &[EpisodeRecord],
    frames: u64,
) -> Result<(), DatasetError> {
    let path = root.join("meta/stats.json");
    let mut out: Vec<(String, Json)> = Vec::with_capacity(spec.features.len() + 5);
    for (i, f) in spec.features.iter().enumerate() {
        out.push((f.name.clone(), acc.feature_json(i, frames)));
    }
    let frame_idx = || episodes.iter().flat_map(|e| 0..e.length);
    let one = |s: Option<Summary>| vector_json(&s.into_iter().collect::<Vec<_>>(), frames);
    // timestamp is stored as f32, so summarise the stored values.
    let mut ts: Vec<f64> = frame_idx()
        .map(|i| f64::from((i as f64 / f64::from(fps)) as f32))
        .collect();
    out.push(("timestamp".into(), one(summarize(&mut ts))));
    drop(ts);
    out.push(("frame_index".into(), one(int_series(frame_idx()))));
    let ep_idx = episodes
        .iter()
        .enumerate()
        .flat_map(|(i, e)| std::iter::repeat_n(i as u64, e.length as usize));
    out.push(("episode_index".into(), one(int_series(ep_idx))));
    out.push(("index".into(), one(int_series(0..frames))));
    let task_idx = episodes
        .iter()
        .flat_map(|e| std::iter::repeat_n(e.task_index, e.length as usize));
    out.push(("task_index".into(), one(int_series(task_idx))));
    let text = serde_json::to_vec_pretty(&Ordered(&out)).map_err(|source| DatasetError::Json {
        path: path.clone(),
        source,
    })?;
    write_new_file(&path, &text)
}

/// The `pandas` schema metadata that makes `pd.read_parquet` rebuild the
/// task strings as the index (lerobot reads `tasks.iloc[i].name`).
pub(crate) fn pandas_metadata() -> String {
    json!({
        "index_columns": [TASK_INDEX_COLUMN],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": TASK_INDEX_COLUMN, "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "pyarrow", "version": "21.0.0"},
        "pandas_version": "2.2.3"
    })
    .to_string()
}

/// Writes `meta/tasks.parquet`: row `i` is task `i`.
pub(crate) fn write_tasks(root: &Path, tasks: &[String]) -> Result<(), DatasetError> {
    let path = root.join("meta/tasks.parquet");
    let pandas = pandas_metadata();
    let schema = Arc::new(Schema::new_with_metadata(
        vec![
            Field::new("task_index", DataType::Int64, true),
            Field::new(TASK_INDEX_COLUMN, DataType::Utf8, true),
        ],
        HashMap::from([("pandas".to_owned(), pandas.clone())]),
    ));
    let batch = RecordBatch::try_new(
        schema,
        vec![
            Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)) as ArrayRef,
            Arc::new(StringArray::from_iter_values(tasks)) as ArrayRef,
        ],
    )
    .map_err(arrow_err(&path))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_key_value_metadata(Some(vec![KeyValue::new("pandas".to_owned(), pandas)]))
        .build();
    write_parquet(&path, &batch, props)
}

/// Writes `meta/episodes/chunk-000/file-000.parquet`, one row per episode.
pub(crate) fn write_episodes(
    root: &Path,
    episodes: &[EpisodeRecord],
    tasks: &[String],
) -> Result<(), DatasetError> {
    let path = root.join(EPISODES_FILE);
    let int = |f: &dyn Fn(usize, &EpisodeRecord) -> u64| -> ArrayRef {
        Arc::new(Int64Array::from_iter_values(
            episodes.iter().enumerate().map(|(i, e)| f(i, e) as i64),
        ))
    };
    let mut task_lists = ListBuilder::new(StringBuilder::new());
    for e in episodes {
        let task = tasks.get(e.task_index as usize).map_or("", String::as_str);
        task_lists.values().append_value(task);
        task_lists.append(true);
    }
    let task_lists = task_lists.finish();
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("episode_index", int(&|i, _| i as u64)),
        ("tasks", Arc::new(task_lists)),
        ("length", int(&|_, e| e.length)),
        ("data/chunk_index", int(&|_, e| e.chunk)),
        ("data/file_index", int(&|_, e| e.file)),
        ("dataset_from_index", int(&|_, e| e.from)),
        ("dataset_to_index", int(&|_, e| e.from + e.length)),
        ("meta/episodes/chunk_index", int(&|_, _| 0)),
        ("meta/episodes/file_index", int(&|_, _| 0)),
    ];
    let schema = Arc::new(Schema::new(
        columns
            .iter()
            .map(|(n, a)| Field::new(*n, a.data_type().clone(), true))
            .collect::<Vec<_>>(),
    ));
    let batch = RecordBatch::try_new(schema, columns.into_iter().map(|(_, a)| a).collect())
        .map_err(arrow_err(&path))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    write_parquet(&path, &batch, props)
}

/// Markdown table cell: one line, `|` escaped.
fn cell(s: &str) -> String {
    s.replace('|', "\\|").replace(['\r', '\n'], " ")
}

/// Writes `README.md`: front matter, a summary, the features table and
/// `card_extra` verbatim.
pub(crate) fn write_readme(
    root: &Path,
    spec: &DatasetSpec,
    episodes: u64,
    frames: u64,
    tasks: u64,
    card_extra: &str,
) -> Result<(), DatasetError> {
    let path = root.join("README.md");
    let mut s = String::new();
    s.push_str("---\ntags:\n- LeRobot\nconfigs:\n- config_name: default\n  data_files: data/*/*.parquet\n---\n\n");
    s.push_str("# Dataset card\n\n");
    s.push_str(&format!(
        "LeRobot dataset, format {CODEBASE_VERSION} (images stored as PNG inside parquet, no video), \
         written by the `lerobot-dataset` crate.\n\n\
         - robot type: `{}`\n- fps: {}\n- episodes: {episodes}\n- frames: {frames}\n- tasks: {tasks}\n\n",
        cell(&spec.robot_type),
        spec.fps
    ));
    s.push_str("## Features\n\n| Feature | Type | Shape | Description |\n|---|---|---|---|\n");
    for f in &spec.features {
        let (dtype, shape) = match &f.kind {
            FeatureKind::Vector { names } => (
                "float32".to_owned(),
                format!("[{}] ({})", names.len(), names.join(", ")),
            ),
            FeatureKind::Image { height, width } => {
                ("image (PNG)".to_owned(), format!("[{height}, {width}, 3]"))
            }
        };
        s.push_str(&format!(
            "| `{}` | {} | {} | {} |\n",
            cell(&f.name),
            dtype,
            cell(&shape),
            cell(&f.description)
        ));
    }
    for (name, dtype, what) in [
        (
            "timestamp",
            "float32",
            "seconds since the episode start (frame_index / fps)",
        ),
        ("frame_index", "int64", "frame number within the episode"),
        ("episode_index", "int64", "episode number"),
        ("index", "int64", "frame number within the dataset"),
        ("task_index", "int64", "row of meta/tasks.parquet"),
    ] {
        s.push_str(&format!("| `{name}` | {dtype} | [1] | {what} |\n"));
    }
    if !card_extra.is_empty() {
        s.push('\n');
        s.push_str(card_extra);
        if !card_extra.ends_with('\n') {
            s.push('\n');
        }
    }
    write_new_file(&path, s.as_bytes())
}

/// Syncs a directory's entries to disk (no-op where unsupported).
pub(crate) fn sync_dir(dir: &Path) -> Result<(), DatasetError> {
    #[cfg(unix)]
    {
        File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(io_err(dir))?;
    }
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::data_rel_path;

    #[test]
    fn data_paths_roll_to_a_new_chunk_after_1000_files() {
        assert_eq!(data_rel_path(0).2, "data/chunk-000/file-000.parquet");
        assert_eq!(
            data_rel_path(999),
            (0, 999, "data/chunk-000/file-999.parquet".into())
        );
        assert_eq!(
            data_rel_path(1000),
            (1, 0, "data/chunk-001/file-000.parquet".into())
        );
        assert_eq!(data_rel_path(2001).2, "data/chunk-002/file-001.parquet");
    }
}
