//! [`DatasetWriter`]: streams episodes into a staging directory and publishes
//! it atomically.
//!
//! Discard design: the open episode's rows never go to a data file before
//! `end_episode`. Up to one row group of them sits in memory (the
//! [`RowBuffer`]); once that fills, the episode's row groups are written to a
//! private spill file `<root>.partial/.open-episode.parquet`. `end_episode`
//! copies the spill file's row groups (one at a time, so memory stays at one
//! row group) and the buffered tail into the current data file and deletes
//! the spill file; `discard_episode` just deletes it. So a discarded episode
//! never reaches `data/`, memory is bounded by one row group, and short
//! episodes (at most `max_rows_per_group` frames) skip the spill file.

use std::collections::HashMap;
use std::fmt;
use std::fs::{self, File};
use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use arrow_schema::SchemaRef;
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder,
};

use crate::columns::{Cell, RowBuffer, StandardRow, data_properties, data_schema, encode_png};
use crate::error::{arrow_err, io_err, pq_err};
use crate::meta::{self, EpisodeRecord, data_rel_path};
use crate::spec::rgb_len;
use crate::stats::StatsAccumulator;
use crate::{
    DatasetError, DatasetSpec, DatasetSummary, EpisodeSummary, FeatureKind, MAX_BATCH_BYTES, Value,
    WriterOptions,
};

/// Name of the spill file of the open episode, inside the staging directory.
const SPILL_FILE: &str = ".open-episode.parquet";

/// The episode being recorded.
struct OpenEpisode {
    index: u64,
    task: String,
    task_index: u64,
    /// Frames pushed so far.
    length: u64,
    /// Global index of its first frame.
    from: u64,
}

/// The data file being filled.
struct DataFile {
    writer: ArrowWriter<File>,
    path: PathBuf,
    chunk: u64,
    file: u64,
    episodes: u64,
}

/// Writes one LeRobot v3.0 dataset. See the crate docs for the guarantees.
pub struct DatasetWriter {
    root: PathBuf,
    partial: PathBuf,
    spec: DatasetSpec,
    options: WriterOptions,
    schema: SchemaRef,
    tasks: Vec<String>,
    task_lookup: HashMap<String, u64>,
    episodes: Vec<EpisodeRecord>,
    frames: u64,
    open: Option<OpenEpisode>,
    buffer: RowBuffer,
    spill: Option<ArrowWriter<File>>,
    data: Option<DataFile>,
    data_files: u64,
    stats: StatsAccumulator,
    /// First fatal error; once set, every call fails.
    failed: Option<String>,
}

// The writer may be moved to a recording thread.
const _: () = {
    const fn assert_send<T: Send>() {}
    assert_send::<DatasetWriter>();
};

impl fmt::Debug for DatasetWriter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("DatasetWriter")
            .field("root", &self.root)
            .field("episodes", &self.episodes.len())
            .field("frames", &self.frames)
            .field("tasks", &self.tasks.len())
            .field("open_episode", &self.open.as_ref().map(|e| e.index))
            .field("failed", &self.failed)
            .finish_non_exhaustive()
    }
}

/// `<root>.partial`, next to `root`.
fn partial_path(root: &Path) -> Result<PathBuf, DatasetError> {
    let name = root.file_name().ok_or_else(|| DatasetError::InvalidRoot {
        path: root.to_path_buf(),
        reason: "it has no final path component".into(),
    })?;
    let mut partial = name.to_os_string();
    partial.push(".partial");
    Ok(root.with_file_name(partial))
}

/// Whether anything (even a dangling symlink) exists at `path`.
fn exists(path: &Path) -> Result<bool, DatasetError> {
    match fs::symlink_metadata(path) {
        Ok(_) => Ok(true),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
        Err(e) => Err(DatasetError::Io {
            path: path.to_path_buf(),
            source: e,
        }),
    }
}

/// Total size of the regular files under `dir`.
pub(crate) fn tree_bytes(dir: &Path) -> Result<u64, DatasetError> {
    let mut total = 0u64;
    for entry in fs::read_dir(dir).map_err(io_err(dir))? {
        let entry = entry.map_err(io_err(dir))?;
        let path = entry.path();
        let ty = entry.file_type().map_err(io_err(&path))?;
        if ty.is_dir() {
            total = total.saturating_add(tree_bytes(&path)?);
        } else if ty.is_file() {
            total = total.saturating_add(entry.metadata().map_err(io_err(&path))?.len());
        }
    }
    Ok(total)
}

impl DatasetWriter {
    /// Starts a dataset at `root`, which must not exist. Everything is written into a sibling
    /// `<root>.partial` directory (which must not exist either: the error says to remove it),
    /// renamed to `root` only by [`Self::finish`].
    ///
    /// Missing parent directories of `root` are created.
    pub fn create(
        root: &Path,
        spec: DatasetSpec,
        options: WriterOptions,
    ) -> Result<Self, DatasetError> {
        spec.validate()?;
        options.validate()?;
        let partial = partial_path(root)?;
        if exists(root)? {
            return Err(DatasetError::RootExists {
                path: root.to_path_buf(),
            });
        }
        if exists(&partial)? {
            return Err(DatasetError::PartialExists { path: partial });
        }
        if let Some(parent) = root.parent().filter(|p| !p.as_os_str().is_empty()) {
            fs::create_dir_all(parent).map_err(io_err(parent))?;
        }
        match fs::create_dir(&partial) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                return Err(DatasetError::PartialExists { path: partial });
            }
            Err(e) => {
                return Err(DatasetError::Io {
                    path: partial,
                    source: e,
                });
            }
        }
        for sub in ["data", "meta/episodes/chunk-000"] {
            let dir = partial.join(sub);
            fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        }
        let schema = data_schema(&spec);
        Ok(Self {
            root: root.to_path_buf(),
            partial,
            buffer: RowBuffer::new(&spec, schema.clone()),
            stats: StatsAccumulator::new(&spec),
            spec,
            options,
            schema,
            tasks: Vec::new(),
            task_lookup: HashMap::new(),
            episodes: Vec::new(),
            frames: 0,
            open: None,
            spill: None,
            data: None,
            data_files: 0,
            failed: None,
        })
    }

    /// Fails if an earlier fatal error poisoned the writer.
    fn check_usable(&self) -> Result<(), DatasetError> {
        match &self.failed {
            Some(first) => Err(DatasetError::Failed(first.clone())),
            None => Ok(()),
        }
    }

    /// Records `r`'s error as the writer's first fatal one if it is fatal.
    fn poison_on_fatal<T>(&mut self, r: Result<T, DatasetError>) -> Result<T, DatasetError> {
        if let Err(e) = &r
            && e.is_fatal()
            && self.failed.is_none()
        {
            self.failed = Some(e.to_string());
        }
        r
    }

    /// Starts an episode of `task` (a non-empty instruction string); error if an episode is open.
    pub fn begin_episode(&mut self, task: &str) -> Result<(), DatasetError> {
        self.check_usable()?;
        if let Some(open) = &self.open {
            return Err(DatasetError::EpisodeOpen {
                episode_index: open.index,
            });
        }
        if task.trim().is_empty() {
            return Err(DatasetError::InvalidTask {
                task: task.to_owned(),
                reason: "it is empty",
            });
        }
        // A new task only enters the table when the episode ends.
        let task_index = self
            .task_lookup
            .get(task)
            .copied()
            .unwrap_or(self.tasks.len() as u64);
        self.open = Some(OpenEpisode {
            index: self.episodes.len() as u64,
            task: task.to_owned(),
            task_index,
            length: 0,
            from: self.frames,
        });
        Ok(())
    }

    /// Adds one frame to the open episode: `values` in the order of `spec.features`, checked
    /// for count, kind, vector length, image size and data length, and finiteness (a NaN or
    /// infinity is an error naming the feature and frame). Images are PNG-encoded at once; at
    /// most `max_rows_per_group` rows are buffered before a row group is written.
    ///
    /// A rejected frame changes nothing: the episode stays open without it.
    pub fn push_frame(&mut self, values: &[Value]) -> Result<(), DatasetError> {
        self.check_usable()?;
        let Some(open) = &self.open else {
            return Err(DatasetError::NoEpisodeOpen);
        };
        let frame = open.length;
        let features = &self.spec.features;
        if values.len() != features.len() {
            return Err(DatasetError::ValueCount {
                frame,
                expected: features.len(),
                got: values.len(),
            });
        }
        let mut cells = Vec::with_capacity(values.len());
        for (f, v) in features.iter().zip(values) {
            let feature = || f.name.clone();
            match (&f.kind, v) {
                (FeatureKind::Vector { names }, Value::Vector(x)) => {
                    if x.len() != names.len() {
                        return Err(DatasetError::VectorLength {
                            feature: feature(),
                            frame,
                            expected: names.len(),
                            got: x.len(),
                        });
                    }
                    if let Some((component, value)) =
                        x.iter().enumerate().find(|(_, c)| !c.is_finite())
                    {
                        return Err(DatasetError::NonFinite {
                            feature: feature(),
                            frame,
                            component,
                            value: *value,
                        });
                    }
                    cells.push(Cell::Vector(x));
                }
                (FeatureKind::Image { height, width }, Value::Image(img)) => {
                    if img.width != *width || img.height != *height {
                        return Err(DatasetError::ImageSize {
                            feature: feature(),
                            frame,
                            expected_width: *width,
                            expected_height: *height,
                            width: img.width,
                            height: img.height,
                        });
                    }
                    let expected = rgb_len(*width, *height);
                    if img.data.len() != expected {
                        return Err(DatasetError::ImageData {
                            feature: feature(),
                            frame,
                            expected,
                            got: img.data.len(),
                        });
                    }
                    // Placeholder; encoded below once every value is known good.
                    cells.push(Cell::Png(Vec::new()));
                }
                (kind, v) => {
                    return Err(DatasetError::WrongKind {
                        feature: feature(),
                        frame,
                        expected: kind.label(),
                        got: v.label(),
                    });
                }
            }
        }
        let mut png_bytes = 0usize;
        for ((f, v), cell) in features.iter().zip(values).zip(cells.iter_mut()) {
            if let (Value::Image(img), Cell::Png(slot)) = (v, cell) {
                *slot = encode_png(img, &f.name, frame)?;
                png_bytes = png_bytes.saturating_add(slot.len());
            }
        }
        // Make room first, so the buffer never exceeds its caps.
        let full = self.buffer.rows() >= self.options.max_rows_per_group
            || (self.buffer.rows() > 0
                && self.buffer.png_bytes().saturating_add(png_bytes) > MAX_BATCH_BYTES);
        if full {
            let r = self.spill_buffer();
            self.poison_on_fatal(r)?;
        }
        let Some(open) = self.open.as_mut() else {
            return Err(DatasetError::NoEpisodeOpen);
        };
        let row = StandardRow {
            timestamp: (open.length as f64 / f64::from(self.spec.fps)) as f32,
            frame_index: open.length as i64,
            episode_index: open.index as i64,
            index: (open.from + open.length) as i64,
            task_index: open.task_index as i64,
        };
        open.length += 1;
        for (i, v) in values.iter().enumerate() {
            match v {
                Value::Vector(x) => self.stats.add_vector(i, x),
                Value::Image(img) => self.stats.add_image(i, &img.data),
            }
        }
        self.buffer.push(cells, row);
        Ok(())
    }

    /// Writes the buffered rows of the open episode to its spill file.
    fn spill_buffer(&mut self) -> Result<(), DatasetError> {
        if self.buffer.rows() == 0 {
            return Ok(());
        }
        let path = self.partial.join(SPILL_FILE);
        let batch = self.buffer.take_batch(&path)?;
        if self.spill.is_none() {
            let file = File::create(&path).map_err(io_err(&path))?;
            let props = data_properties(&self.spec, self.options.max_rows_per_group, false);
            self.spill = Some(
                ArrowWriter::try_new(file, self.schema.clone(), Some(props))
                    .map_err(pq_err(&path))?,
            );
        }
        if let Some(w) = self.spill.as_mut() {
            w.write(&batch).map_err(pq_err(&path))?;
            w.flush().map_err(pq_err(&path))?;
        }
        Ok(())
    }

    /// Closes the episode; an episode with zero frames is an error. Returns its index and length.
    ///
    /// An empty episode stays open (push frames or discard it).
    pub fn end_episode(&mut self) -> Result<EpisodeSummary, DatasetError> {
        self.check_usable()?;
        let Some(open) = &self.open else {
            return Err(DatasetError::NoEpisodeOpen);
        };
        if open.length == 0 {
            return Err(DatasetError::EmptyEpisode {
                episode_index: open.index,
            });
        }
        let r = self.commit_open();
        self.poison_on_fatal(r)
    }

    /// Moves the open episode's rows into the current data file and records it.
    fn commit_open(&mut self) -> Result<EpisodeSummary, DatasetError> {
        let spill_path = self.partial.join(SPILL_FILE);
        let spill_bytes = match self.spill.take() {
            Some(w) => {
                // Rows buffered after the last spill go to the spill file too,
                // so the whole episode is copied in file order.
                self.spill = Some(w);
                self.spill_buffer()?;
                let w = self
                    .spill
                    .take()
                    .ok_or_else(|| DatasetError::Failed("spill writer vanished".into()))?;
                let file = w.into_inner().map_err(pq_err(&spill_path))?;
                drop(file);
                Some(
                    fs::metadata(&spill_path)
                        .map_err(io_err(&spill_path))?
                        .len(),
                )
            }
            None => None,
        };
        let estimate = spill_bytes.unwrap_or_else(|| self.buffer.estimated_bytes());
        if let Some(d) = &self.data
            && d.episodes > 0
            && (d.writer.bytes_written() as u64).saturating_add(estimate)
                > self.options.max_file_bytes
        {
            self.close_data_file()?;
        }
        if self.data.is_none() {
            self.open_data_file()?;
        }
        let Some(data) = self.data.as_mut() else {
            return Err(DatasetError::Failed("data file vanished".into()));
        };
        if spill_bytes.is_some() {
            copy_row_groups(&spill_path, &self.schema, data)?;
            fs::remove_file(&spill_path).map_err(io_err(&spill_path))?;
        } else {
            let batch = self.buffer.take_batch(&data.path)?;
            data.writer.write(&batch).map_err(pq_err(&data.path))?;
            data.writer.flush().map_err(pq_err(&data.path))?;
        }
        data.episodes += 1;
        let (chunk, file) = (data.chunk, data.file);
        let Some(open) = self.open.take() else {
            return Err(DatasetError::NoEpisodeOpen);
        };
        if open.task_index == self.tasks.len() as u64 {
            self.task_lookup.insert(open.task.clone(), open.task_index);
            self.tasks.push(open.task);
        }
        self.stats.commit();
        self.frames = open.from + open.length;
        self.episodes.push(EpisodeRecord {
            task_index: open.task_index,
            length: open.length,
            from: open.from,
            chunk,
            file,
        });
        Ok(EpisodeSummary {
            episode_index: open.index,
            length: open.length,
        })
    }

    /// Starts the next data file.
    fn open_data_file(&mut self) -> Result<(), DatasetError> {
        let (chunk, file, rel) = data_rel_path(self.data_files);
        let path = self.partial.join(rel);
        if let Some(dir) = path.parent() {
            fs::create_dir_all(dir).map_err(io_err(dir))?;
        }
        let f = fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(io_err(&path))?;
        let props = data_properties(&self.spec, self.options.max_rows_per_group, true);
        let writer =
            ArrowWriter::try_new(f, self.schema.clone(), Some(props)).map_err(pq_err(&path))?;
        self.data_files += 1;
        self.data = Some(DataFile {
            writer,
            path,
            chunk,
            file,
            episodes: 0,
        });
        Ok(())
    }

    /// Finishes and syncs the current data file, if any.
    fn close_data_file(&mut self) -> Result<(), DatasetError> {
        if let Some(d) = self.data.take() {
            let file = d.writer.into_inner().map_err(pq_err(&d.path))?;
            file.sync_all().map_err(io_err(&d.path))?;
        }
        Ok(())
    }

    /// Drops the open episode's frames (none of its rows reach the data
    /// files: see the module docs for the spill-file design). No-op when no
    /// episode is open.
    pub fn discard_episode(&mut self) {
        if self.open.take().is_none() {
            return;
        }
        self.buffer.clear();
        self.stats.discard();
        if self.spill.take().is_some() {
            // A leftover spill file is truncated by the next episode and
            // removed (with error checking) by `finish`.
            let _ = fs::remove_file(self.partial.join(SPILL_FILE));
        }
    }

    /// Gives up: removes `<root>.partial` and everything written into it (this writer created
    /// it). `root` is never created.
    pub fn abort(self) -> Result<(), DatasetError> {
        let partial = self.partial.clone();
        drop(self);
        fs::remove_dir_all(&partial).map_err(io_err(&partial))
    }

    /// Writes `meta/info.json`, `meta/stats.json`, `meta/tasks.parquet`,
    /// `meta/episodes/chunk-000/file-000.parquet` and `README.md` (the dataset card: the
    /// features with their descriptions, then `card_extra` verbatim), then renames
    /// `<root>.partial` to `root`. An error if an episode is still open or none was written.
    ///
    /// On any error `root` is not created and `<root>.partial` is left for
    /// inspection (remove it before retrying).
    pub fn finish(mut self, card_extra: &str) -> Result<DatasetSummary, DatasetError> {
        self.check_usable()?;
        if let Some(open) = &self.open {
            return Err(DatasetError::EpisodeOpen {
                episode_index: open.index,
            });
        }
        if self.episodes.is_empty() {
            return Err(DatasetError::NoEpisodes);
        }
        self.close_data_file()?;
        let spill = self.partial.join(SPILL_FILE);
        if exists(&spill)? {
            fs::remove_file(&spill).map_err(io_err(&spill))?;
        }
        let (n, f, t) = (
            self.episodes.len() as u64,
            self.frames,
            self.tasks.len() as u64,
        );
        let p = &self.partial;
        meta::write_tasks(p, &self.tasks)?;
        meta::write_episodes(p, &self.episodes, &self.tasks)?;
        meta::write_stats(p, &self.spec, self.spec.fps, &self.stats, &self.episodes, f)?;
        meta::write_readme(p, &self.spec, n, f, t, card_extra)?;
        // info.json last: a staging directory without it is obviously incomplete.
        meta::write_info(p, &self.spec, &self.options, n, f, t)?;
        for i in 0..self.data_files.div_ceil(crate::CHUNKS_SIZE) {
            meta::sync_dir(&p.join(format!("data/chunk-{i:03}")))?;
        }
        for dir in [
            "data",
            "meta/episodes/chunk-000",
            "meta/episodes",
            "meta",
            "",
        ] {
            meta::sync_dir(&p.join(dir))?;
        }
        let bytes = tree_bytes(p)?;
        if exists(&self.root)? {
            return Err(DatasetError::RootExists {
                path: self.root.clone(),
            });
        }
        fs::rename(p, &self.root).map_err(io_err(&self.root))?;
        if let Some(parent) = self.root.parent().filter(|p| !p.as_os_str().is_empty()) {
            meta::sync_dir(parent)?;
        }
        Ok(DatasetSummary {
            root: self.root.clone(),
            episodes: n,
            frames: f,
            tasks: t,
            data_files: self.data_files,
            bytes,
        })
    }
}

/// Appends every row group of the spill file at `path` to `data`, one row
/// group in memory at a time.
fn copy_row_groups(
    path: &Path,
    schema: &SchemaRef,
    data: &mut DataFile,
) -> Result<(), DatasetError> {
    let file = File::open(path).map_err(io_err(path))?;
    let meta = ArrowReaderMetadata::load(&file, ArrowReaderOptions::new()).map_err(pq_err(path))?;
    let groups = meta.metadata().num_row_groups();
    for g in 0..groups {
        let rows = meta.metadata().row_group(g).num_rows().max(1) as usize;
        let input = file.try_clone().map_err(io_err(path))?;
        let reader = ParquetRecordBatchReaderBuilder::new_with_metadata(input, meta.clone())
            .with_row_groups(vec![g])
            .with_batch_size(rows)
            .build()
            .map_err(pq_err(path))?;
        for batch in reader {
            let batch = batch.map_err(arrow_err(path))?;
            let batch = RecordBatch::try_new(schema.clone(), batch.columns().to_vec())
                .map_err(arrow_err(path))?;
            data.writer.write(&batch).map_err(pq_err(&data.path))?;
        }
        data.writer.flush().map_err(pq_err(&data.path))?;
    }
    Ok(())
}
