//! Writes LeRobot dataset v3.0 directories that the Python `lerobot` 0.6.1
//! package loads offline, and checks them back.
//!
//! The layout is the image-in-parquet variant (no `videos/`): every image
//! frame is a PNG stored in a `struct<bytes: binary, path: string>` column of
//! `data/chunk-XXX/file-YYY.parquet`, next to the float32 vector features and
//! the five standard columns (`timestamp`, `frame_index`, `episode_index`,
//! `index`, `task_index`). `meta/` holds `info.json`, `stats.json`,
//! `tasks.parquet` (with the `pandas` index metadata lerobot needs to get the
//! task string back) and `meta/episodes/chunk-000/file-000.parquet`; a
//! `README.md` dataset card sits at the root.
//!
//! Use [`DatasetWriter`] to export (`create`, then `begin_episode` /
//! `push_frame` / `end_episode` or `discard_episode`, then `finish`) and
//! [`inspect`] to verify a directory, [`read_frames`] to read every frame back (training).
//!
//! What this crate must never do:
//! - leave a directory at `root` that looks complete after a failure: all
//!   writing happens in a sibling `<root>.partial` directory that is renamed
//!   to `root` only as the very last step of [`DatasetWriter::finish`];
//! - overwrite or delete an existing dataset, or a `<root>.partial` it did not
//!   create in this run;
//! - let rows of a discarded episode reach the data files;
//! - panic on caller input or on file contents, or allocate from sizes it has
//!   not checked (image sizes are validated against the spec before use; the
//!   counts in a dataset read by [`inspect`] never size an allocation);
//! - hold an unbounded number of encoded frames in memory: at most
//!   `max_rows_per_group` rows (and at most [`MAX_BATCH_BYTES`] of PNG data)
//!   are buffered before they are written out.

mod columns;
mod error;
mod inspect;
mod meta;
mod reader;
mod spec;
mod stats;
mod writer;

pub use error::DatasetError;
pub use inspect::inspect;
pub use reader::{Frame, read_frames};
pub use spec::{
    DatasetSpec, DatasetSummary, EpisodeSummary, FeatureKind, FeatureSpec, RgbImage, Value,
    WriterOptions,
};
pub use stats::{Summary, summarize};
pub use writer::DatasetWriter;

/// The LeRobot dataset format version written and accepted (`codebase_version`).
pub const CODEBASE_VERSION: &str = "v3.0";

/// Number of data files per `chunk-XXX` directory (`chunks_size` in `info.json`).
pub const CHUNKS_SIZE: u64 = 1000;

/// Upper bound on the PNG bytes buffered in one record batch / row group.
///
/// Arrow `Binary` arrays use 32-bit offsets (2 GiB per array) and the
/// `datasets` parquet reader loads a whole row group per batch, so a row group
/// is cut early when its images reach this size, whatever
/// [`WriterOptions::max_rows_per_group`] says.
pub const MAX_BATCH_BYTES: usize = 128 * 1024 * 1024;

/// Largest accepted image side, in pixels (16384 x 16384 x 3 is 768 MiB raw).
pub const MAX_IMAGE_SIDE: u32 = 16_384;

/// Names of the five standard columns the writer adds, in file order.
pub const STANDARD_COLUMNS: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];
