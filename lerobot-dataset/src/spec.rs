//! What the caller describes: the dataset's features, frame values, options,
//! and the summaries handed back.

use std::collections::HashSet;
use std::path::PathBuf;

use crate::{DatasetError, MAX_IMAGE_SIDE, STANDARD_COLUMNS};

/// The shape of a dataset: frame rate, robot and the caller's features.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DatasetSpec {
    /// Frames per second (> 0); `timestamp = frame_index / fps`.
    pub fps: u32,
    /// `robot_type` in `info.json`, e.g. `"ur7e"`.
    pub robot_type: String,
    /// The features in column order; every frame gives one value per feature.
    pub features: Vec<FeatureSpec>,
}

/// One caller-defined feature (a data column).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FeatureSpec {
    /// Column name, e.g. `observation.state`; must not contain `/`.
    pub name: String,
    /// What the column holds.
    pub kind: FeatureKind,
    /// Human description, shown in the README features table.
    pub description: String,
}

impl FeatureSpec {
    /// A float32 vector feature with one name per component.
    pub fn vector(name: &str, names: &[&str], description: &str) -> Self {
        Self {
            name: name.to_owned(),
            kind: FeatureKind::Vector {
                names: names.iter().map(|n| (*n).to_owned()).collect(),
            },
            description: description.to_owned(),
        }
    }

    /// An RGB8 image feature of the given size.
    pub fn image(name: &str, height: u32, width: u32, description: &str) -> Self {
        Self {
            name: name.to_owned(),
            kind: FeatureKind::Image { height, width },
            description: description.to_owned(),
        }
    }
}

/// The kind of a feature.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FeatureKind {
    /// A float32 vector of `names.len()` components (`["x", "y", "z", "rx", "ry", "rz"]`; a
    /// single name is a scalar of shape `[1]`, stored as a plain float32 column).
    Vector {
        /// One name per component (`names` in `info.json`).
        names: Vec<String>,
    },
    /// An RGB8 image of shape `[height, width, 3]` (names `height`, `width`, `channels`),
    /// stored as PNG bytes in a `struct<bytes: binary, path: string>` column.
    Image {
        /// Image height in pixels.
        height: u32,
        /// Image width in pixels.
        width: u32,
    },
}

impl FeatureKind {
    /// `"vector"` or `"image"`, for error messages.
    pub(crate) fn label(&self) -> &'static str {
        match self {
            Self::Vector { .. } => "a vector",
            Self::Image { .. } => "an image",
        }
    }
}

/// An 8-bit RGB image, row-major, `data.len() == width * height * 3`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Pixels, row-major, 3 bytes (R, G, B) each.
    pub data: Vec<u8>,
}

/// One feature's value in a frame, borrowed from the caller.
#[derive(Debug, Clone, Copy)]
pub enum Value<'a> {
    /// Components of a [`FeatureKind::Vector`] feature.
    Vector(&'a [f32]),
    /// Pixels of a [`FeatureKind::Image`] feature.
    Image(&'a RgbImage),
}

impl Value<'_> {
    /// Kind label, for error messages.
    pub(crate) fn label(&self) -> &'static str {
        match self {
            Self::Vector(_) => "a vector",
            Self::Image(_) => "an image",
        }
    }
}

/// Tuning of the writer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriterOptions {
    /// Most rows per parquet row group (and per buffered record batch); >= 1.
    pub max_rows_per_group: usize,
    /// Target data file size: a new data file is started before an episode
    /// that would push the current one past this. Episodes are never split,
    /// so one episode larger than this gets a file of its own.
    pub max_file_bytes: u64,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            max_rows_per_group: 64,
            max_file_bytes: 100 * 1024 * 1024,
        }
    }
}

/// What [`crate::DatasetWriter::end_episode`] committed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeSummary {
    /// The episode's `episode_index`.
    pub episode_index: u64,
    /// Its number of frames.
    pub length: u64,
}

/// Totals of a finished (or inspected) dataset.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DatasetSummary {
    /// The dataset directory.
    pub root: PathBuf,
    /// Number of episodes.
    pub episodes: u64,
    /// Number of frames over all episodes.
    pub frames: u64,
    /// Number of distinct tasks.
    pub tasks: u64,
    /// Number of `data/chunk-*/file-*.parquet` files.
    pub data_files: u64,
    /// Total size of all files under the root, in bytes.
    pub bytes: u64,
}

/// Checks a feature or column name the way lerobot will later.
pub(crate) fn check_feature_name(name: &str) -> Result<(), String> {
    if name.is_empty() {
        return Err("a feature name is empty".into());
    }
    if name.trim() != name {
        return Err(format!(
            "feature name {name:?} has leading or trailing whitespace"
        ));
    }
    if name.contains('/') {
        return Err(format!(
            "feature name {name:?} contains '/' (lerobot rejects it)"
        ));
    }
    if name.chars().any(char::is_control) {
        return Err(format!(
            "feature name {name:?} contains a control character"
        ));
    }
    Ok(())
}

impl DatasetSpec {
    /// Rejects specs lerobot would not load or this writer cannot write.
    pub(crate) fn validate(&self) -> Result<(), DatasetError> {
        let bad = DatasetError::InvalidSpec;
        if self.fps == 0 {
            return Err(bad("fps must be > 0".into()));
        }
        if self.features.is_empty() {
            return Err(bad("there are no features".into()));
        }
        let mut seen = HashSet::new();
        for f in &self.features {
            check_feature_name(&f.name).map_err(bad)?;
            if STANDARD_COLUMNS.contains(&f.name.as_str()) || f.name == "task" {
                return Err(bad(format!(
                    "feature name {:?} is reserved (the writer adds the standard columns itself)",
                    f.name
                )));
            }
            if !seen.insert(f.name.as_str()) {
                return Err(bad(format!("feature {:?} is listed twice", f.name)));
            }
            match &f.kind {
                FeatureKind::Vector { names } => {
                    if names.is_empty() {
                        return Err(bad(format!(
                            "vector feature {:?} has no component names",
                            f.name
                        )));
                    }
                    if i32::try_from(names.len()).is_err() {
                        return Err(bad(format!("vector feature {:?} is too long", f.name)));
                    }
                    if names.iter().any(String::is_empty) {
                        return Err(bad(format!(
                            "vector feature {:?} has an empty component name",
                            f.name
                        )));
                    }
                }
                FeatureKind::Image { height, width } => {
                    if *height == 0
                        || *width == 0
                        || *height > MAX_IMAGE_SIDE
                        || *width > MAX_IMAGE_SIDE
                    {
                        return Err(bad(format!(
                            "image feature {:?} is {width}x{height}; each side must be 1..={MAX_IMAGE_SIDE}",
                            f.name
                        )));
                    }
                }
            }
        }
        Ok(())
    }
}

impl WriterOptions {
    /// Rejects zero sizes.
    pub(crate) fn validate(&self) -> Result<(), DatasetError> {
        if self.max_rows_per_group == 0 {
            return Err(DatasetError::InvalidOptions(
                "max_rows_per_group must be >= 1".into(),
            ));
        }
        if self.max_file_bytes == 0 {
            return Err(DatasetError::InvalidOptions(
                "max_file_bytes must be >= 1".into(),
            ));
        }
        Ok(())
    }
}

/// Byte length of a `width x height` RGB8 buffer, for sizes already bounded
/// by [`MAX_IMAGE_SIDE`] (so this cannot overflow on 64-bit targets; on
/// smaller ones it saturates and the length check then fails).
pub(crate) fn rgb_len(width: u32, height: u32) -> usize {
    (width as usize)
        .saturating_mul(height as usize)
        .saturating_mul(3)
}
