//! [`read_frames`]: every frame of a checked dataset, decoded, in `index` order.

use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::Float32Type;
use arrow_array::{Array, RecordBatch};

use crate::error::layout;
use crate::inspect::{
    Kind, batches, int_col, nested_parquet_files, open_parquet, parse_info, read_json, read_tasks,
};
use crate::{DatasetError, DatasetSummary, RgbImage, STANDARD_COLUMNS, inspect};

/// One frame of a dataset: its place, its task and every feature's value.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame<'a> {
    /// `episode_index`.
    pub episode_index: u64,
    /// `frame_index` within the episode.
    pub frame_index: u64,
    /// The episode's task string.
    pub task: &'a str,
    /// Every vector feature but the standard columns, in `info.json` order: name and
    /// components.
    pub vectors: Vec<(&'a str, Vec<f32>)>,
    /// Every image feature, in `info.json` order: name and decoded pixels.
    pub images: Vec<(&'a str, RgbImage)>,
}

impl Frame<'_> {
    /// The vector feature called `name`.
    pub fn vector(&self, name: &str) -> Option<&[f32]> {
        self.vectors
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v.as_slice())
    }

    /// The image feature called `name`.
    pub fn image(&self, name: &str) -> Option<&RgbImage> {
        self.images.iter().find(|(n, _)| *n == name).map(|(_, i)| i)
    }
}

/// Checks the dataset with [`inspect`], then hands every frame to `visit` in `index` order,
/// images decoded. Stops at the first error `visit` returns. Only a dataset that passes every
/// check is read, so a frame's values are finite and its images are of the declared size.
pub fn read_frames<E: From<DatasetError>>(
    root: &Path,
    mut visit: impl FnMut(Frame<'_>) -> Result<(), E>,
) -> Result<DatasetSummary, E> {
    let summary = inspect(root)?;
    let info_path = root.join("meta/info.json");
    let info = parse_info(&info_path, &read_json(&info_path)?)?;
    let tasks = read_tasks(&root.join("meta/tasks.parquet"), info.total_tasks)?;
    for rel in nested_parquet_files(root, "data")? {
        let path = root.join(&rel);
        for batch in batches(&path, open_parquet(&path)?)? {
            let batch = batch?;
            let episodes = int_col(&path, &batch, "episode_index")?.values().to_vec();
            let frames = int_col(&path, &batch, "frame_index")?.values().to_vec();
            let task_rows = int_col(&path, &batch, "task_index")?.values().to_vec();
            let mut columns = Vec::with_capacity(info.features.len());
            for (name, kind) in &info.features {
                if STANDARD_COLUMNS.contains(&name.as_str()) {
                    continue;
                }
                columns.push((name.as_str(), column(&path, &batch, name, kind)?));
            }
            for row in 0..batch.num_rows() {
                let task = usize::try_from(task_rows[row])
                    .ok()
                    .and_then(|t| tasks.get(t))
                    .ok_or_else(|| layout(&path, format!("row {row}: task_index out of range")))?;
                let mut frame = Frame {
                    episode_index: episodes[row] as u64,
                    frame_index: frames[row] as u64,
                    task,
                    vectors: Vec::new(),
                    images: Vec::new(),
                };
                for (name, col) in &columns {
                    match col {
                        Column::Vector(values, width) => frame
                            .vectors
                            .push((name, values[row * width..(row + 1) * width].to_vec())),
                        Column::Image(pngs) => frame
                            .images
                            .push((name, decode_png(&path, name, pngs[row])?)),
                    }
                }
                visit(frame)?;
            }
        }
    }
    Ok(summary)
}

/// One feature's column of a batch, in a form rows can be taken from.
enum Column<'b> {
    /// Every row's components back to back, and the number per row.
    Vector(Vec<f32>, usize),
    /// Every row's PNG bytes.
    Image(Vec<&'b [u8]>),
}

fn column<'b>(
    path: &Path,
    batch: &'b RecordBatch,
    name: &str,
    kind: &Kind,
) -> Result<Column<'b>, DatasetError> {
    let col = batch
        .column_by_name(name)
        .ok_or_else(|| layout(path, format!("column {name:?} is missing")))?;
    match kind {
        Kind::Image { .. } => {
            let bytes = col
                .as_struct_opt()
                .and_then(|s| s.column_by_name("bytes"))
                .and_then(|b| b.as_binary_opt::<i32>())
                .ok_or_else(|| layout(path, format!("column {name:?} has no `bytes` field")))?;
            let rows = bytes
                .iter()
                .map(|b| b.ok_or_else(|| layout(path, format!("{name:?}: null image"))))
                .collect::<Result<_, _>>()?;
            Ok(Column::Image(rows))
        }
        Kind::Plain { .. } => {
            let (values, width) = match col.as_fixed_size_list_opt() {
                Some(list) => {
                    let width = list.value_length() as usize;
                    let rows = list
                        .values()
                        .slice(list.offset() * width, list.len() * width);
                    (rows, width)
                }
                None => (col.clone(), 1),
            };
            let floats = values
                .as_primitive_opt::<Float32Type>()
                .ok_or_else(|| layout(path, format!("column {name:?} is not float32")))?;
            Ok(Column::Vector(floats.values().to_vec(), width))
        }
    }
}

fn decode_png(path: &Path, name: &str, bytes: &[u8]) -> Result<RgbImage, DatasetError> {
    let bad = |why: String| layout(path, format!("{name:?}: {why}"));
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .map_err(|e| bad(e.to_string()))?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| bad("image too large".into()))?;
    let mut data = vec![0; size];
    let frame = reader
        .next_frame(&mut data)
        .map_err(|e| bad(e.to_string()))?;
    if frame.color_type != png::ColorType::Rgb || frame.bit_depth != png::BitDepth::Eight {
        return Err(bad("not an 8-bit RGB PNG".into()));
    }
    data.truncate(frame.buffer_size());
    Ok(RgbImage {
        width: frame.width,
        height: frame.height,
        data,
    })
}
