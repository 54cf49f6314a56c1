//! The data file schema, the bounded row buffer that turns frames into
//! Arrow record batches, PNG encoding and the parquet writer settings.

use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::BinaryBuilder;
use arrow_array::{
    ArrayRef, FixedSizeListArray, Float32Array, Int64Array, RecordBatch, StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use parquet::basic::Compression;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;

use crate::error::arrow_err;
use crate::{DatasetError, DatasetSpec, FeatureKind, RgbImage};

/// `fixed_size_list<item: float>[len]`, as lerobot writes vectors.
pub(crate) fn vector_type(len: i32) -> DataType {
    DataType::FixedSizeList(
        Arc::new(Field::new_list_field(DataType::Float32, true)),
        len,
    )
}

/// The child fields of an image column: `struct<bytes: binary, path: string>`.
pub(crate) fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

/// The Arrow type of a caller feature's column. A one-component vector has
/// shape `[1]` in `info.json`, which lerobot maps to a plain `float32`
/// column (`datasets.Value`), not to a list.
pub(crate) fn feature_type(kind: &FeatureKind) -> DataType {
    match kind {
        FeatureKind::Vector { names } if names.len() == 1 => DataType::Float32,
        // The length was checked to fit an i32 by `DatasetSpec::validate`.
        FeatureKind::Vector { names } => {
            vector_type(i32::try_from(names.len()).unwrap_or(i32::MAX))
        }
        FeatureKind::Image { .. } => DataType::Struct(image_fields()),
    }
}

/// The data file schema: the caller's features in spec order, then the five
/// standard columns.
pub(crate) fn data_schema(spec: &DatasetSpec) -> SchemaRef {
    let mut fields: Vec<Field> = spec
        .features
        .iter()
        .map(|f| Field::new(&f.name, feature_type(&f.kind), true))
        .collect();
    fields.push(Field::new("timestamp", DataType::Float32, true));
    for name in ["frame_index", "episode_index", "index", "task_index"] {
        fields.push(Field::new(name, DataType::Int64, true));
    }
    Arc::new(Schema::new(fields))
}

/// Writer settings for data files (`compress`) and for the private per-episode
/// spill file (no compression: it is read back once and deleted).
///
/// PNG bytes are already compressed, so their column gets neither dictionary
/// encoding, compression nor min/max statistics.
pub(crate) fn data_properties(
    spec: &DatasetSpec,
    max_rows: usize,
    compress: bool,
) -> WriterProperties {
    let mut b = WriterProperties::builder()
        .set_compression(if compress {
            Compression::SNAPPY
        } else {
            Compression::UNCOMPRESSED
        })
        .set_dictionary_enabled(compress)
        .set_max_row_group_row_count(Some(max_rows.max(1)))
        .set_max_row_group_bytes(Some(crate::MAX_BATCH_BYTES))
        .set_created_by(concat!("lerobot-dataset ", env!("CARGO_PKG_VERSION")).to_owned());
    for f in &spec.features {
        if let FeatureKind::Image { .. } = f.kind {
            let path = ColumnPath::new(vec![f.name.clone(), "bytes".to_owned()]);
            b = b
                .set_column_compression(path.clone(), Compression::UNCOMPRESSED)
                .set_column_dictionary_enabled(path.clone(), false)
                .set_column_statistics_enabled(path, EnabledStatistics::None);
        }
    }
    b.build()
}

/// Encodes one RGB8 image (already checked against the spec) as PNG.
pub(crate) fn encode_png(
    img: &RgbImage,
    feature: &str,
    frame: u64,
) -> Result<Vec<u8>, DatasetError> {
    let err = |source| DatasetError::Png {
        feature: feature.to_owned(),
        frame,
        source,
    };
    let mut out = Vec::with_capacity(img.data.len() / 4 + 256);
    let mut enc = png::Encoder::new(&mut out, img.width, img.height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut w = enc.write_header().map_err(err)?;
    w.write_image_data(&img.data).map_err(err)?;
    w.finish().map_err(err)?;
    Ok(out)
}

/// Per-feature buffered values.
enum ColumnBuf {
    /// Flattened components, `len` per row.
    Vector { len: usize, values: Vec<f32> },
    /// One PNG per row.
    Image { pngs: Vec<Vec<u8>> },
}

/// The values of the five standard columns for one row.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StandardRow {
    pub timestamp: f32,
    pub frame_index: i64,
    pub episode_index: i64,
    pub index: i64,
    pub task_index: i64,
}

/// Rows of the open episode not yet written to a file (bounded by the
/// caller: at most `max_rows_per_group` rows / [`crate::MAX_BATCH_BYTES`]).
pub(crate) struct RowBuffer {
    schema: SchemaRef,
    columns: Vec<ColumnBuf>,
    standard: Vec<StandardRow>,
    png_bytes: usize,
    /// Fixed bytes per row (vectors and standard columns), for size estimates.
    fixed_row_bytes: usize,
}

/// A validated frame value handed to [`RowBuffer::push`].
pub(crate) enum Cell<'a> {
    /// Vector components (length already checked).
    Vector(&'a [f32]),
    /// Encoded PNG.
    Png(Vec<u8>),
}

impl RowBuffer {
    /// An empty buffer for `spec`'s columns.
    pub(crate) fn new(spec: &DatasetSpec, schema: SchemaRef) -> Self {
        let mut fixed_row_bytes = 4 + 4 * 8;
        let columns = spec
            .features
            .iter()
            .map(|f| match &f.kind {
                FeatureKind::Vector { names } => {
                    fixed_row_bytes += 4 * names.len();
                    ColumnBuf::Vector {
                        len: names.len(),
                        values: Vec::new(),
                    }
                }
                FeatureKind::Image { .. } => ColumnBuf::Image { pngs: Vec::new() },
            })
            .collect();
        Self {
            schema,
            columns,
            standard: Vec::new(),
            png_bytes: 0,
            fixed_row_bytes,
        }
    }

    /// Buffered rows.
    pub(crate) fn rows(&self) -> usize {
        self.standard.len()
    }

    /// Buffered PNG bytes.
    pub(crate) fn png_bytes(&self) -> usize {
        self.png_bytes
    }

    /// Rough encoded size of the buffered rows.
    pub(crate) fn estimated_bytes(&self) -> u64 {
        let fixed = self.rows().saturating_mul(self.fixed_row_bytes);
        self.png_bytes.saturating_add(fixed) as u64
    }

    /// Appends one row; `cells` is in feature order and already validated.
    pub(crate) fn push(&mut self, cells: Vec<Cell<'_>>, standard: StandardRow) {
        for (col, cell) in self.columns.iter_mut().zip(cells) {
            match (col, cell) {
                (ColumnBuf::Vector { values, .. }, Cell::Vector(v)) => values.extend_from_slice(v),
                (ColumnBuf::Image { pngs }, Cell::Png(p)) => {
                    self.png_bytes = self.png_bytes.saturating_add(p.len());
                    pngs.push(p);
                }
                // Unreachable: the writer builds cells from the same spec.
                _ => {}
            }
        }
        self.standard.push(standard);
    }

    /// Drops every buffered row.
    pub(crate) fn clear(&mut self) {
        for col in &mut self.columns {
            match col {
                ColumnBuf::Vector { values, .. } => values.clear(),
                ColumnBuf::Image { pngs } => pngs.clear(),
            }
        }
        self.standard.clear();
        self.png_bytes = 0;
    }

    /// Moves the buffered rows into a record batch (the buffer is left empty).
    /// `path` names the file the batch is meant for, in errors.
    pub(crate) fn take_batch(&mut self, path: &Path) -> Result<RecordBatch, DatasetError> {
        let rows = self.rows();
        let mut arrays: Vec<ArrayRef> = Vec::with_capacity(self.columns.len() + 5);
        for col in &mut self.columns {
            match col {
                ColumnBuf::Vector { len: 1, values } => {
                    arrays.push(Arc::new(Float32Array::from(std::mem::take(values))));
                }
                ColumnBuf::Vector { len, values } => {
                    let size = i32::try_from(*len).map_err(|_| {
                        DatasetError::LimitExceeded("vector length exceeds i32".into())
                    })?;
                    let values = Arc::new(Float32Array::from(std::mem::take(values)));
                    let field = Arc::new(Field::new_list_field(DataType::Float32, true));
                    let list = FixedSizeListArray::try_new(field, size, values, None)
                        .map_err(arrow_err(path))?;
                    arrays.push(Arc::new(list));
                }
                ColumnBuf::Image { pngs } => {
                    let total: usize = pngs.iter().map(Vec::len).sum();
                    if i32::try_from(total).is_err() {
                        return Err(DatasetError::LimitExceeded(format!(
                            "{total} bytes of PNG in one batch exceed the Arrow binary limit"
                        )));
                    }
                    let mut bytes = BinaryBuilder::with_capacity(pngs.len(), total);
                    for p in pngs.drain(..) {
                        bytes.append_value(p);
                    }
                    let paths = StringArray::new_null(rows);
                    let s = StructArray::try_new(
                        image_fields(),
                        vec![
                            Arc::new(bytes.finish()) as ArrayRef,
                            Arc::new(paths) as ArrayRef,
                        ],
                        None,
                    )
                    .map_err(arrow_err(path))?;
                    arrays.push(Arc::new(s));
                }
            }
        }
        let std_rows = std::mem::take(&mut self.standard);
        self.png_bytes = 0;
        arrays.push(Arc::new(Float32Array::from_iter_values(
            std_rows.iter().map(|r| r.timestamp),
        )));
        let ints: [fn(&StandardRow) -> i64; 4] = [
            |r| r.frame_index,
            |r| r.episode_index,
            |r| r.index,
            |r| r.task_index,
        ];
        for get in ints {
            arrays.push(Arc::new(Int64Array::from_iter_values(
                std_rows.iter().map(get),
            )));
        }
        RecordBatch::try_new(self.schema.clone(), arrays).map_err(arrow_err(path))
    }
}
