//! [`inspect`]: reads a dataset back and checks the layout lerobot relies on.
//!
//! Counts read from files (`total_frames`, row counts, ...) are only ever
//! compared, never used to size an allocation; data is streamed in batches
//! of [`READ_BATCH_ROWS`] rows.

use std::collections::HashSet;
use std::fs::{self, File};
use std::io::Read;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Int64Type};
use arrow_array::{Array, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::Value as Json;

use crate::columns::{image_fields, vector_type};
use crate::error::{arrow_err, io_err, layout, pq_err};
use crate::meta::{DATA_PATH_TEMPLATE, data_rel_path};
use crate::spec::check_feature_name;
use crate::stats::STAT_KEYS;
use crate::writer::tree_bytes;
use crate::{CODEBASE_VERSION, DatasetError, DatasetSummary, STANDARD_COLUMNS};

/// Rows per record batch when reading (bounds memory with image columns).
const READ_BATCH_ROWS: usize = 64;

/// Largest JSON metadata file read.
const MAX_JSON_BYTES: u64 = 64 * 1024 * 1024;

/// The 8-byte PNG signature.
const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];

/// What a feature of `info.json` says its column holds.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Kind {
    /// A column of this Arrow type (scalar or fixed size list).
    Plain { data_type: DataType, len: usize },
    /// A PNG image column of this size.
    Image { height: u32, width: u32 },
}

/// The parts of `info.json` the checks need.
pub(crate) struct InfoView {
    fps: u32,
    total_episodes: u64,
    total_frames: u64,
    pub(crate) total_tasks: u64,
    pub(crate) features: Vec<(String, Kind)>,
}

/// One episode as found in the data files.
#[derive(Debug, Clone)]
struct Seen {
    index: u64,
    from: u64,
    length: u64,
    task_index: u64,
    chunk: u64,
    file: u64,
}

/// Reads a dataset back and checks its layout (info.json counts vs parquet rows, `index` contiguous 0..F-1 in file order, episode_index 0..N-1 each in one file, episodes parquet from/to indices, tasks present, stats keys for every feature including cameras). For tests and for a `dataset check` command.
///
/// Also checks every data file's column set and types against `info.json`,
/// `frame_index` / `timestamp` within episodes, that vectors are finite and
/// that every image is an 8-bit RGB PNG of the declared size.
pub fn inspect(root: &Path) -> Result<DatasetSummary, DatasetError> {
    let info_path = root.join("meta/info.json");
    let info = parse_info(&info_path, &read_json(&info_path)?)?;
    let tasks = read_tasks(&root.join("meta/tasks.parquet"), info.total_tasks)?;
    let (episodes, frames, data_files) = scan_data(root, &info, tasks.len() as u64)?;
    if frames != info.total_frames {
        return Err(layout(
            &info_path,
            format!(
                "total_frames is {} but the data files hold {frames} rows",
                info.total_frames
            ),
        ));
    }
    if episodes.len() as u64 != info.total_episodes {
        return Err(layout(
            &info_path,
            format!(
                "total_episodes is {} but the data files hold {} episodes",
                info.total_episodes,
                episodes.len()
            ),
        ));
    }
    check_episodes_meta(root, &episodes, &tasks)?;
    check_stats(&root.join("meta/stats.json"), &info)?;
    Ok(DatasetSummary {
        root: root.to_path_buf(),
        episodes: info.total_episodes,
        frames,
        tasks: tasks.len() as u64,
        data_files,
        bytes: tree_bytes(root)?,
    })
}

/// Reads and parses a JSON file of bounded size.
pub(crate) fn read_json(path: &Path) -> Result<Json, DatasetError> {
    let file = File::open(path).map_err(io_err(path))?;
    let mut text = Vec::new();
    file.take(MAX_JSON_BYTES + 1)
        .read_to_end(&mut text)
        .map_err(io_err(path))?;
    if text.len() as u64 > MAX_JSON_BYTES {
        return Err(layout(path, format!("larger than {MAX_JSON_BYTES} bytes")));
    }
    serde_json::from_slice(&text).map_err(|source| DatasetError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// A non-negative integer field of a JSON object.
fn get_u64(path: &Path, obj: &Json, key: &str) -> Result<u64, DatasetError> {
    obj.get(key).and_then(Json::as_u64).ok_or_else(|| {
        layout(
            path,
            format!("{key:?} is missing or not a non-negative integer"),
        )
    })
}

/// The Arrow type of a `shape [1]` feature of `dtype`.
fn scalar_type(dtype: &str) -> Option<DataType> {
    Some(match dtype {
        "float32" => DataType::Float32,
        "float64" => DataType::Float64,
        "int64" => DataType::Int64,
        "int32" => DataType::Int32,
        "bool" => DataType::Boolean,
        "string" => DataType::Utf8,
        _ => return None,
    })
}

/// Parses `meta/info.json`.
pub(crate) fn parse_info(path: &Path, info: &Json) -> Result<InfoView, DatasetError> {
    let version = info.get("codebase_version").and_then(Json::as_str);
    if version != Some(CODEBASE_VERSION) {
        return Err(layout(
            path,
            format!("codebase_version is {version:?}, expected {CODEBASE_VERSION:?}"),
        ));
    }
    let fps = u32::try_from(get_u64(path, info, "fps")?)
        .ok()
        .filter(|&f| f > 0);
    let fps = fps.ok_or_else(|| layout(path, "fps must be a positive integer"))?;
    let total_episodes = get_u64(path, info, "total_episodes")?;
    let total_frames = get_u64(path, info, "total_frames")?;
    let total_tasks = get_u64(path, info, "total_tasks")?;
    if total_tasks == 0 {
        return Err(layout(
            path,
            "total_tasks is 0 (lerobot then has no task table)",
        ));
    }
    if get_u64(path, info, "chunks_size")? != crate::CHUNKS_SIZE {
        return Err(layout(
            path,
            format!("chunks_size is not {}", crate::CHUNKS_SIZE),
        ));
    }
    if info.get("data_path").and_then(Json::as_str) != Some(DATA_PATH_TEMPLATE) {
        return Err(layout(
            path,
            format!("data_path is not {DATA_PATH_TEMPLATE:?}"),
        ));
    }
    let split = format!("0:{total_episodes}");
    if let Some(train) = info.get("splits").and_then(|s| s.get("train"))
        && train.as_str() != Some(split.as_str())
    {
        return Err(layout(
            path,
            format!("splits.train is {train}, expected {split:?}"),
        ));
    }
    let feats = info
        .get("features")
        .and_then(Json::as_object)
        .ok_or_else(|| layout(path, "features is missing"))?;
    let mut features = Vec::with_capacity(feats.len());
    for (name, ft) in feats {
        check_feature_name(name).map_err(|r| layout(path, r))?;
        let bad = |what: &str| layout(path, format!("feature {name:?}: {what}"));
        let dtype = ft
            .get("dtype")
            .and_then(Json::as_str)
            .ok_or_else(|| bad("dtype is missing"))?;
        let shape: Vec<u64> = ft
            .get("shape")
            .and_then(Json::as_array)
            .and_then(|s| s.iter().map(Json::as_u64).collect())
            .ok_or_else(|| bad("shape is missing or not a list of integers"))?;
        let kind = match (dtype, shape.as_slice()) {
            ("image", [h, w, 3]) => {
                let names = ft.get("names").and_then(Json::as_array).map(Vec::len);
                if names != Some(3) {
                    return Err(bad("an image needs names [height, width, channels]"));
                }
                let side = |v: u64| u32::try_from(v).ok().filter(|&v| v > 0);
                match (side(*h), side(*w)) {
                    (Some(height), Some(width)) => Kind::Image { height, width },
                    _ => return Err(bad("image sides must be positive")),
                }
            }
            ("image", _) => return Err(bad("an image must have shape [height, width, 3]")),
            ("video", _) => return Err(bad("video features are not supported by this checker")),
            (d, [1]) => Kind::Plain {
                data_type: scalar_type(d).ok_or_else(|| bad("unsupported dtype"))?,
                len: 1,
            },
            (d, [n]) => {
                let item = scalar_type(d).ok_or_else(|| bad("unsupported dtype"))?;
                let n32 = i32::try_from(*n).map_err(|_| bad("vector too long"))?;
                let data_type = if item == DataType::Float32 {
                    vector_type(n32)
                } else {
                    DataType::FixedSizeList(
                        std::sync::Arc::new(arrow_schema::Field::new_list_field(item, true)),
                        n32,
                    )
                };
                Kind::Plain {
                    data_type,
                    len: *n as usize,
                }
            }
            _ => return Err(bad("unsupported shape")),
        };
        features.push((name.clone(), kind));
    }
    for (std_name, dtype) in STANDARD_COLUMNS.iter().zip([
        DataType::Float32,
        DataType::Int64,
        DataType::Int64,
        DataType::Int64,
        DataType::Int64,
    ]) {
        let want = Kind::Plain {
            data_type: dtype,
            len: 1,
        };
        if !features.iter().any(|(n, k)| n == std_name && *k == want) {
            return Err(layout(
                path,
                format!("standard feature {std_name:?} is missing or has the wrong dtype/shape"),
            ));
        }
    }
    Ok(InfoView {
        fps,
        total_episodes,
        total_frames,
        total_tasks,
        features,
    })
}

/// Opens a parquet file for batched reading.
pub(crate) fn open_parquet(
    path: &Path,
) -> Result<ParquetRecordBatchReaderBuilder<File>, DatasetError> {
    let file = File::open(path).map_err(io_err(path))?;
    ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq_err(path))
}

/// Every batch of a parquet file.
pub(crate) fn batches(
    path: &Path,
    builder: ParquetRecordBatchReaderBuilder<File>,
) -> Result<impl Iterator<Item = Result<RecordBatch, DatasetError>> + '_, DatasetError> {
    let reader = builder
        .with_batch_size(READ_BATCH_ROWS)
        .build()
        .map_err(pq_err(path))?;
    Ok(reader.map(move |b| b.map_err(arrow_err(path))))
}

/// An int64 column of `batch`, without nulls.
pub(crate) fn int_col<'b>(
    path: &Path,
    batch: &'b RecordBatch,
    name: &str,
) -> Result<&'b arrow_array::Int64Array, DatasetError> {
    let col = batch
        .column_by_name(name)
        .ok_or_else(|| layout(path, format!("column {name:?} is missing")))?;
    let arr = col
        .as_primitive_opt::<Int64Type>()
        .ok_or_else(|| layout(path, format!("column {name:?} is not int64")))?;
    if arr.null_count() > 0 {
        return Err(layout(path, format!("column {name:?} has nulls")));
    }
    Ok(arr)
}

/// Reads `meta/tasks.parquet`: row `i` must be task_index `i`, the task
/// string being the pandas index column.
pub(crate) fn read_tasks(path: &Path, total_tasks: u64) -> Result<Vec<String>, DatasetError> {
    let builder = open_parquet(path)?;
    let pandas = builder.schema().metadata().get("pandas").ok_or_else(|| {
        layout(path, "no `pandas` schema metadata: pandas would give a RangeIndex and lerobot would lose the task strings")
    })?;
    let pandas: Json = serde_json::from_str(pandas).map_err(|source| DatasetError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    let index_col = pandas
        .get("index_columns")
        .and_then(Json::as_array)
        .and_then(|a| if a.len() == 1 { a[0].as_str() } else { None })
        .ok_or_else(|| layout(path, "pandas index_columns must name exactly one column"))?
        .to_owned();
    let mut tasks = Vec::new();
    let mut seen = HashSet::new();
    for batch in batches(path, builder)? {
        let batch = batch?;
        let idx = int_col(path, &batch, "task_index")?;
        let names = batch
            .column_by_name(&index_col)
            .and_then(|c| c.as_string_opt::<i32>())
            .ok_or_else(|| {
                layout(
                    path,
                    format!("index column {index_col:?} is missing or not a string"),
                )
            })?;
        for (i, name) in idx.values().iter().zip(names.iter()) {
            let row = tasks.len() as i64;
            if *i != row {
                return Err(layout(
                    path,
                    format!("row {row} has task_index {i}; lerobot looks tasks up by row"),
                ));
            }
            let name = name
                .filter(|n| !n.is_empty())
                .ok_or_else(|| layout(path, format!("task {row} is empty")))?;
            if !seen.insert(name.to_owned()) {
                return Err(layout(path, format!("task {name:?} is listed twice")));
            }
            tasks.push(name.to_owned());
        }
    }
    if tasks.len() as u64 != total_tasks {
        return Err(layout(
            path,
            format!(
                "{} tasks, but info.json total_tasks is {total_tasks}",
                tasks.len()
            ),
        ));
    }
    Ok(tasks)
}

/// Sorted relative paths of `dir/*/*.parquet` (what lerobot globs).
pub(crate) fn nested_parquet_files(root: &Path, dir: &str) -> Result<Vec<String>, DatasetError> {
    let base = root.join(dir);
    let mut out = Vec::new();
    for entry in fs::read_dir(&base).map_err(io_err(&base))? {
        let entry = entry.map_err(io_err(&base))?;
        if !entry.file_type().map_err(io_err(&entry.path()))?.is_dir() {
            continue;
        }
        let sub = entry.path();
        for file in fs::read_dir(&sub).map_err(io_err(&sub))? {
            let file = file.map_err(io_err(&sub))?;
            let name = file.file_name();
            let (Some(name), Some(chunk)) =
                (name.to_str(), entry.file_name().to_str().map(str::to_owned))
            else {
                return Err(layout(&file.path(), "non UTF-8 file name"));
            };
            if name.ends_with(".parquet") {
                out.push(format!("{dir}/{chunk}/{name}"));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Checks the columns of a data file against `info.json`.
fn check_data_schema(
    path: &Path,
    schema: &arrow_schema::Schema,
    info: &InfoView,
) -> Result<(), DatasetError> {
    let names: HashSet<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
    let want: HashSet<&str> = info.features.iter().map(|(n, _)| n.as_str()).collect();
    if names != want || names.len() != schema.fields().len() {
        let mut extra: Vec<_> = names.difference(&want).collect();
        let mut missing: Vec<_> = want.difference(&names).collect();
        extra.sort();
        missing.sort();
        return Err(layout(
            path,
            format!("columns differ from info.json features: extra {extra:?}, missing {missing:?}"),
        ));
    }
    for (name, kind) in &info.features {
        let Ok(field) = schema.field_with_name(name) else {
            continue;
        };
        let ok = match (kind, field.data_type()) {
            (
                Kind::Plain {
                    data_type: DataType::FixedSizeList(want, n),
                    ..
                },
                DataType::FixedSizeList(got, m),
            ) => n == m && want.data_type() == got.data_type(),
            (Kind::Plain { data_type, .. }, got) => data_type == got,
            (Kind::Image { .. }, DataType::Struct(fields)) => {
                let want = image_fields();
                fields.len() == 2
                    && want.iter().all(|w| {
                        fields
                            .find(w.name())
                            .is_some_and(|(_, f)| f.data_type() == w.data_type())
                    })
            }
            (Kind::Image { .. }, _) => false,
        };
        if !ok {
            return Err(layout(
                path,
                format!(
                    "column {name:?} has type {} which does not match info.json",
                    field.data_type()
                ),
            ));
        }
    }
    Ok(())
}

/// Checks one image column of a batch: non-null 8-bit RGB PNGs of the declared size.
fn check_images(
    path: &Path,
    batch: &RecordBatch,
    name: &str,
    height: u32,
    width: u32,
    first_index: &[i64],
) -> Result<(), DatasetError> {
    let bytes = batch
        .column_by_name(name)
        .and_then(|c| c.as_struct_opt())
        .and_then(|s| s.column_by_name("bytes"))
        .and_then(|b| b.as_binary_opt::<i32>())
        .ok_or_else(|| layout(path, format!("column {name:?} has no binary `bytes` field")))?;
    for (row, png) in bytes.iter().enumerate() {
        let at = first_index.get(row).copied().unwrap_or(-1);
        let png = png.ok_or_else(|| {
            layout(
                path,
                format!("{name:?} at index {at}: image bytes are null"),
            )
        })?;
        let be = |r: std::ops::Range<usize>| {
            png.get(r)
                .and_then(|b| <[u8; 4]>::try_from(b).ok())
                .map(u32::from_be_bytes)
        };
        let header_ok = png.get(..8) == Some(&PNG_SIGNATURE[..])
            && png.get(12..16) == Some(&b"IHDR"[..])
            && png.get(24..26) == Some(&[8u8, 2][..]);
        if !header_ok {
            return Err(layout(
                path,
                format!("{name:?} at index {at}: not an 8-bit RGB PNG"),
            ));
        }
        if be(16..20) != Some(width) || be(20..24) != Some(height) {
            return Err(layout(
                path,
                format!("{name:?} at index {at}: PNG size differs from info.json {width}x{height}"),
            ));
        }
    }
    Ok(())
}

/// Checks that a numeric feature column has no nulls and only finite floats.
fn check_plain(path: &Path, batch: &RecordBatch, name: &str) -> Result<(), DatasetError> {
    let Some(col) = batch.column_by_name(name) else {
        return Err(layout(path, format!("column {name:?} is missing")));
    };
    let values = match col.as_fixed_size_list_opt() {
        Some(list) => {
            if list.null_count() > 0 || list.values().null_count() > 0 {
                return Err(layout(path, format!("column {name:?} has nulls")));
            }
            list.values().clone()
        }
        None => col.clone(),
    };
    if values.null_count() > 0 {
        return Err(layout(path, format!("column {name:?} has nulls")));
    }
    if let Some(f) = values.as_primitive_opt::<Float32Type>()
        && f.values().iter().any(|v| !v.is_finite())
    {
        return Err(layout(
            path,
            format!("column {name:?} has a NaN or infinite value"),
        ));
    }
    Ok(())
}

/// Streams every data file in path order; returns the episodes found, the
/// number of rows and the number of files.
fn scan_data(
    root: &Path,
    info: &InfoView,
    n_tasks: u64,
) -> Result<(Vec<Seen>, u64, u64), DatasetError> {
    let files = nested_parquet_files(root, "data")?;
    if files.is_empty() {
        return Err(layout(&root.join("data"), "no data/*/*.parquet files"));
    }
    let mut episodes: Vec<Seen> = Vec::new();
    let mut current: Option<Seen> = None;
    let mut next_index = 0u64;
    for (n, rel) in files.iter().enumerate() {
        let path = root.join(rel);
        let (chunk, file, expected) = data_rel_path(n as u64);
        if *rel != expected {
            return Err(layout(
                &path,
                format!("data file {} in path order should be {expected}", n),
            ));
        }
        let builder = open_parquet(&path)?;
        check_data_schema(&path, builder.schema(), info)?;
        let declared_rows = builder.metadata().file_metadata().num_rows();
        let mut file_rows = 0i64;
        let mut file_start = true;
        for batch in batches(&path, builder)? {
            let batch = batch?;
            let index = int_col(&path, &batch, "index")?.values();
            let ep = int_col(&path, &batch, "episode_index")?.values();
            let fi = int_col(&path, &batch, "frame_index")?.values();
            let ti = int_col(&path, &batch, "task_index")?.values();
            let ts = batch
                .column_by_name("timestamp")
                .and_then(|c| c.as_primitive_opt::<Float32Type>())
                .filter(|a| a.null_count() == 0)
                .ok_or_else(|| layout(&path, "timestamp is not a float32 column without nulls"))?
                .values();
            for (name, kind) in &info.features {
                match kind {
                    Kind::Image { height, width } => {
                        check_images(&path, &batch, name, *height, *width, index)?
                    }
                    Kind::Plain { .. } => check_plain(&path, &batch, name)?,
                }
            }
            for r in 0..batch.num_rows() {
                let (idx, e, f, t, s) = (index[r], ep[r], fi[r], ti[r], ts[r]);
                let at = |what: String| layout(&path, format!("row with index {idx}: {what}"));
                if u64::try_from(idx).ok() != Some(next_index) {
                    return Err(at(format!(
                        "index should be {next_index} (contiguous in file order)"
                    )));
                }
                if u64::try_from(t).map_or(true, |t| t >= n_tasks) {
                    return Err(at(format!(
                        "task_index {t} is not below total_tasks {n_tasks}"
                    )));
                }
                let same = current
                    .as_ref()
                    .is_some_and(|c| i64::try_from(c.index).ok() == Some(e));
                if same && file_start {
                    return Err(at(format!("episode {e} is split across data files")));
                }
                if let (true, Some(c)) = (same, current.as_mut()) {
                    if u64::try_from(f).ok() != Some(c.length) {
                        return Err(at(format!("frame_index {f} should be {}", c.length)));
                    }
                    if u64::try_from(t).ok() != Some(c.task_index) {
                        return Err(at(format!("task_index changes within episode {e}")));
                    }
                    c.length += 1;
                } else {
                    episodes.extend(current.take());
                    if u64::try_from(e).ok() != Some(episodes.len() as u64) {
                        return Err(at(format!(
                            "episode_index {e} should be {} (0..N-1 in order)",
                            episodes.len()
                        )));
                    }
                    if f != 0 {
                        return Err(at(format!("episode {e} starts at frame_index {f}, not 0")));
                    }
                    current = Some(Seen {
                        index: episodes.len() as u64,
                        from: next_index,
                        length: 1,
                        task_index: t as u64,
                        chunk,
                        file,
                    });
                }
                let want_ts = f as f64 / f64::from(info.fps);
                if (f64::from(s) - want_ts).abs() > 1e-4 {
                    return Err(at(format!(
                        "timestamp {s} is not frame_index / fps = {want_ts}"
                    )));
                }
                file_start = false;
                next_index += 1;
            }
            file_rows += batch.num_rows() as i64;
        }
        if file_rows != declared_rows {
            return Err(layout(
                &path,
                format!("read {file_rows} rows, footer says {declared_rows}"),
            ));
        }
        if file_rows == 0 {
            return Err(layout(&path, "data file has no rows"));
        }
    }
    episodes.extend(current.take());
    Ok((episodes, next_index, files.len() as u64))
}

/// Checks `meta/episodes/*/*.parquet` against the episodes found in the data.
fn check_episodes_meta(root: &Path, seen: &[Seen], tasks: &[String]) -> Result<(), DatasetError> {
    let files = nested_parquet_files(root, "meta/episodes")?;
    let mut row = 0usize;
    for rel in &files {
        let path: PathBuf = root.join(rel);
        let parse = |prefix: &str, s: &str| {
            s.strip_prefix(prefix)
                .and_then(|n| n.split('.').next())
                .and_then(|n| n.parse::<i64>().ok())
        };
        let mut parts = rel.rsplit('/');
        let file_no = parts.next().and_then(|s| parse("file-", s));
        let chunk_no = parts.next().and_then(|s| parse("chunk-", s));
        let builder = open_parquet(&path)?;
        for batch in batches(&path, builder)? {
            let batch = batch?;
            let col = |n: &str| int_col(&path, &batch, n).map(|a| a.values().clone());
            let (ei, len, dc, df) = (
                col("episode_index")?,
                col("length")?,
                col("data/chunk_index")?,
                col("data/file_index")?,
            );
            let (from, to) = (col("dataset_from_index")?, col("dataset_to_index")?);
            let (mc, mf) = (
                col("meta/episodes/chunk_index")?,
                col("meta/episodes/file_index")?,
            );
            let task_lists = batch
                .column_by_name("tasks")
                .and_then(|c| c.as_list_opt::<i32>())
                .ok_or_else(|| layout(&path, "column \"tasks\" is missing or not a list"))?;
            for r in 0..batch.num_rows() {
                let s = seen.get(row).ok_or_else(|| {
                    layout(
                        &path,
                        format!("row {row}: more episodes than in the data files"),
                    )
                })?;
                let as_i = |v: u64| i64::try_from(v).unwrap_or(-1);
                let checks = [
                    ("episode_index", ei[r], as_i(s.index)),
                    ("length", len[r], as_i(s.length)),
                    ("data/chunk_index", dc[r], as_i(s.chunk)),
                    ("data/file_index", df[r], as_i(s.file)),
                    ("dataset_from_index", from[r], as_i(s.from)),
                    ("dataset_to_index", to[r], as_i(s.from + s.length)),
                    ("meta/episodes/chunk_index", mc[r], chunk_no.unwrap_or(-1)),
                    ("meta/episodes/file_index", mf[r], file_no.unwrap_or(-1)),
                ];
                for (name, got, want) in checks {
                    if got != want {
                        return Err(layout(
                            &path,
                            format!("episode row {row}: {name} is {got}, the data says {want}"),
                        ));
                    }
                }
                let list = task_lists.value(r);
                let names = list
                    .as_string_opt::<i32>()
                    .ok_or_else(|| layout(&path, "tasks is not a list of strings"))?;
                let want = tasks.get(s.task_index as usize).map(String::as_str);
                if !names.iter().any(|n| n.is_some() && n == want) {
                    return Err(layout(
                        &path,
                        format!("episode row {row}: tasks does not list {want:?}"),
                    ));
                }
                row += 1;
            }
        }
    }
    if row != seen.len() {
        return Err(layout(
            &root.join("meta/episodes"),
            format!(
                "{row} episode rows, the data files hold {} episodes",
                seen.len()
            ),
        ));
    }
    Ok(())
}

/// Shape of a rectangular nested JSON array of finite numbers.
fn json_shape(v: &Json) -> Option<Vec<usize>> {
    match v {
        Json::Number(n) => n.as_f64().filter(|x| x.is_finite()).map(|_| Vec::new()),
        Json::Array(items) => {
            let first = json_shape(items.first()?)?;
            for it in items.iter().skip(1) {
                if json_shape(it)? != first {
                    return None;
                }
            }
            let mut shape = vec![items.len()];
            shape.extend(first);
            Some(shape)
        }
        _ => None,
    }
}

/// Checks `meta/stats.json`: every feature has every stat key, shaped as lerobot expects.
fn check_stats(path: &Path, info: &InfoView) -> Result<(), DatasetError> {
    let stats = read_json(path)?;
    for (name, kind) in &info.features {
        let entry = stats
            .get(name)
            .ok_or_else(|| layout(path, format!("no stats for feature {name:?}")))?;
        let want = match kind {
            Kind::Image { .. } => vec![3, 1, 1],
            Kind::Plain { len, .. } => vec![*len],
        };
        for key in STAT_KEYS {
            let v = entry
                .get(key)
                .ok_or_else(|| layout(path, format!("feature {name:?} has no {key:?}")))?;
            let shape = json_shape(v);
            if key == "count" {
                let n = v.get(0).and_then(Json::as_u64);
                if shape != Some(vec![1]) || n.is_none_or(|n| n == 0 || n > info.total_frames) {
                    return Err(layout(
                        path,
                        format!("feature {name:?}: count must be [n] with 1 <= n <= total_frames"),
                    ));
                }
            } else if shape.as_ref() != Some(&want) {
                return Err(layout(
                    path,
                    format!("feature {name:?}: {key:?} has shape {shape:?}, expected {want:?}"),
                ));
            }
        }
    }
    Ok(())
}
