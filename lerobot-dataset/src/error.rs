//! The crate's error type.

use std::path::{Path, PathBuf};

/// Everything that can go wrong while writing or inspecting a dataset.
///
/// Messages are one line and name the path, feature or frame concerned.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatasetError {
    /// The dataset root already exists; nothing is ever overwritten.
    #[error("dataset root {} already exists; refusing to overwrite it", path.display())]
    RootExists {
        /// The existing root.
        path: PathBuf,
    },
    /// The staging directory `<root>.partial` already exists.
    #[error(
        "staging directory {} already exists (left by an earlier failed or still running export); remove it and retry",
        path.display()
    )]
    PartialExists {
        /// The existing staging directory.
        path: PathBuf,
    },
    /// The root path cannot be used (e.g. it has no final component).
    #[error("invalid dataset root {}: {reason}", path.display())]
    InvalidRoot {
        /// The rejected root.
        path: PathBuf,
        /// Why it was rejected.
        reason: String,
    },
    /// The [`crate::DatasetSpec`] is unusable.
    #[error("invalid dataset spec: {0}")]
    InvalidSpec(String),
    /// The [`crate::WriterOptions`] are unusable.
    #[error("invalid writer options: {0}")]
    InvalidOptions(String),
    /// `begin_episode` or `finish` was called while an episode is open.
    #[error("episode {episode_index} is still open; end or discard it first")]
    EpisodeOpen {
        /// The open episode.
        episode_index: u64,
    },
    /// `push_frame` or `end_episode` was called with no episode open.
    #[error("no episode is open; call begin_episode first")]
    NoEpisodeOpen,
    /// The task string is empty or contains control characters.
    #[error("invalid task {task:?}: {reason}")]
    InvalidTask {
        /// The rejected task.
        task: String,
        /// Why it was rejected.
        reason: &'static str,
    },
    /// `push_frame` got a different number of values than the spec has features.
    #[error("frame {frame}: expected {expected} values (one per feature), got {got}")]
    ValueCount {
        /// Frame index within the episode.
        frame: u64,
        /// Number of features in the spec.
        expected: usize,
        /// Number of values given.
        got: usize,
    },
    /// A value of the wrong kind (vector vs image) was given for a feature.
    #[error("feature {feature:?} frame {frame}: expected {expected} value, got {got} value")]
    WrongKind {
        /// The feature.
        feature: String,
        /// Frame index within the episode.
        frame: u64,
        /// The kind the spec declares.
        expected: &'static str,
        /// The kind given.
        got: &'static str,
    },
    /// A vector value has the wrong length.
    #[error("feature {feature:?} frame {frame}: expected a vector of length {expected}, got {got}")]
    VectorLength {
        /// The feature.
        feature: String,
        /// Frame index within the episode.
        frame: u64,
        /// Length the spec declares.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// An image has other dimensions than the spec declares.
    #[error(
        "feature {feature:?} frame {frame}: expected a {expected_width}x{expected_height} image, got {width}x{height}"
    )]
    ImageSize {
        /// The feature.
        feature: String,
        /// Frame index within the episode.
        frame: u64,
        /// Width the spec declares.
        expected_width: u32,
        /// Height the spec declares.
        expected_height: u32,
        /// Width given.
        width: u32,
        /// Height given.
        height: u32,
    },
    /// An image's pixel buffer is not `width * height * 3` bytes long.
    #[error(
        "feature {feature:?} frame {frame}: image data has {got} bytes, expected {expected} (width*height*3)"
    )]
    ImageData {
        /// The feature.
        feature: String,
        /// Frame index within the episode.
        frame: u64,
        /// Expected length.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// A vector component is NaN or infinite.
    #[error("feature {feature:?} frame {frame}: component {component} is not finite ({value})")]
    NonFinite {
        /// The feature.
        feature: String,
        /// Frame index within the episode.
        frame: u64,
        /// Index of the offending component.
        component: usize,
        /// The offending value.
        value: f32,
    },
    /// `end_episode` was called on an episode with no frames (it stays open).
    #[error("episode {episode_index} has no frames; push frames or discard it")]
    EmptyEpisode {
        /// The empty episode.
        episode_index: u64,
    },
    /// `finish` was called before any episode was written.
    #[error("no episode was written; a dataset needs at least one")]
    NoEpisodes,
    /// A counter or size would overflow its type.
    #[error("limit exceeded: {0}")]
    LimitExceeded(String),
    /// PNG encoding of an image failed.
    #[error("feature {feature:?} frame {frame}: PNG encoding failed: {source}")]
    Png {
        /// The feature.
        feature: String,
        /// Frame index within the episode.
        frame: u64,
        /// The encoder's error.
        source: png::EncodingError,
    },
    /// A file system operation failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory concerned.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// Reading or writing a parquet file failed.
    #[error("{}: parquet: {source}", path.display())]
    Parquet {
        /// The parquet file.
        path: PathBuf,
        /// The underlying error.
        source: parquet::errors::ParquetError,
    },
    /// Building or reading an Arrow array failed.
    #[error("{}: arrow: {source}", path.display())]
    Arrow {
        /// The parquet file the array belongs to.
        path: PathBuf,
        /// The underlying error.
        source: arrow_schema::ArrowError,
    },
    /// A JSON file could not be written or parsed.
    #[error("{}: json: {source}", path.display())]
    Json {
        /// The JSON file.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// [`crate::inspect`] found a file that does not have the expected layout.
    #[error("{}: {reason}", path.display())]
    Layout {
        /// The offending file or directory.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// An earlier IO or encoding failure left the writer unusable.
    #[error(
        "the writer failed earlier and cannot continue (first error: {0}); the staging directory was left in place"
    )]
    Failed(String),
}

impl DatasetError {
    /// True for failures after which the writer's files may be inconsistent,
    /// so that the writer refuses further work.
    pub(crate) fn is_fatal(&self) -> bool {
        matches!(
            self,
            Self::Io { .. }
                | Self::Parquet { .. }
                | Self::Arrow { .. }
                | Self::Json { .. }
                | Self::LimitExceeded(_)
                | Self::Failed(_)
        )
    }
}

/// `map_err` helper: an IO error about `path`.
pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// `map_err` helper: a parquet error about `path`.
pub(crate) fn pq_err(
    path: &Path,
) -> impl FnOnce(parquet::errors::ParquetError) -> DatasetError + '_ {
    move |source| DatasetError::Parquet {
        path: path.to_path_buf(),
        source,
    }
}

/// `map_err` helper: an Arrow error about `path`.
pub(crate) fn arrow_err(path: &Path) -> impl FnOnce(arrow_schema::ArrowError) -> DatasetError + '_ {
    move |source| DatasetError::Arrow {
        path: path.to_path_buf(),
        source,
    }
}

/// A layout error about `path`.
pub(crate) fn layout(path: &Path, reason: impl Into<String>) -> DatasetError {
    DatasetError::Layout {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}
