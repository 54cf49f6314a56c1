//! The msgpack-numpy codec of the openpi wire protocol.
//!
//! Messages are msgpack maps. A numpy array travels as a map whose keys are msgpack *binary*
//! strings: `__ndarray__` (true), `data` (raw bytes in the array's memory order, C order),
//! `dtype` (numpy dtype string such as `<f4` or `|u1`) and `shape` (array of sizes). A numpy
//! scalar travels as `__npgeneric__` (true), `data` (the value), `dtype`.
//!
//! Decoding is defensive: [`unpack`] first walks the raw bytes ([`scan`]) and refuses oversized,
//! truncated, too deep or too wide input before anything is allocated per element.

use rmpv::Value;
use thiserror::Error;

/// Marker key of an array map.
pub const NDARRAY_KEY: &[u8] = b"__ndarray__";
/// Marker key of a numpy scalar map.
pub const NPGENERIC_KEY: &[u8] = b"__npgeneric__";

/// Size limits applied to every incoming message.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Largest message accepted, bytes.
    pub max_message_bytes: usize,
    /// Deepest nesting of maps and arrays accepted.
    pub max_depth: usize,
    /// Most msgpack values (nodes) accepted in one message.
    pub max_nodes: usize,
}

impl Default for Limits {
    /// 64 MiB, depth 32, 100,000 values: room for several native-size images, far below
    /// what would exhaust memory.
    fn default() -> Self {
        Self {
            max_message_bytes: 64 << 20,
            max_depth: 32,
            max_nodes: 100_000,
        }
    }
}

/// Why a message could not be decoded; each displays as one line.
#[derive(Clone, Debug, PartialEq, Eq, Error)]
pub enum CodecError {
    /// The message exceeds [`Limits::max_message_bytes`].
    #[error("message of {len} bytes exceeds the {max} byte limit")]
    TooLarge {
        /// Message length.
        len: usize,
        /// Limit.
        max: usize,
    },
    /// The message ends inside a value.
    #[error(
        "truncated msgpack: value at byte {offset} needs {needed} more bytes than the message has"
    )]
    Truncated {
        /// Where the incomplete value starts.
        offset: usize,
        /// Missing bytes.
        needed: u64,
    },
    /// A byte that msgpack never uses as a marker (0xc1).
    #[error("invalid msgpack marker 0x{marker:02x} at byte {offset}")]
    InvalidMarker {
        /// Offending byte.
        marker: u8,
        /// Where it is.
        offset: usize,
    },
    /// Bytes after the one top-level value.
    #[error("{count} trailing bytes after the msgpack value")]
    Trailing {
        /// How many.
        count: usize,
    },
    /// Nesting deeper than [`Limits::max_depth`].
    #[error("msgpack nesting deeper than {max}")]
    TooDeep {
        /// Limit.
        max: usize,
    },
    /// More values than [`Limits::max_nodes`].
    #[error("more than {max} msgpack values in one message")]
    TooManyNodes {
        /// Limit.
        max: usize,
    },
    /// The msgpack decoder refused the input.
    #[error("malformed msgpack: {0}")]
    Msgpack(String),
    /// An array map that is not a valid array.
    #[error("bad array `{key}`: {message}")]
    Array {
        /// Where in the message (the field's key).
        key: String,
        /// What is wrong.
        message: String,
    },
    /// A required field is absent.
    #[error("missing field `{0}`")]
    Missing(String),
    /// A field of the wrong kind.
    #[error("field `{key}`: {message}")]
    Field {
        /// The field's key.
        key: String,
        /// What is wrong.
        message: String,
    },
}

/// Element types that travel on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Dtype {
    /// `|b1`
    Bool,
    /// `|u1`
    U8,
    /// `|i1`
    I8,
    /// `<u2`
    U16,
    /// `<i2`
    I16,
    /// `<u4`
    U32,
    /// `<i4`
    I32,
    /// `<u8`
    U64,
    /// `<i8`
    I64,
    /// `<f4`
    F32,
    /// `<f8`
    F64,
}

impl Dtype {
    /// All supported types.
    pub const ALL: [Dtype; 11] = [
        Dtype::Bool,
        Dtype::U8,
        Dtype::I8,
        Dtype::U16,
        Dtype::I16,
        Dtype::U32,
        Dtype::I32,
        Dtype::U64,
        Dtype::I64,
        Dtype::F32,
        Dtype::F64,
    ];

    /// The numpy dtype string numpy itself writes (`dtype.str`).
    pub fn numpy_str(self) -> &'static str {
        match self {
            Dtype::Bool => "|b1",
            Dtype::U8 => "|u1",
            Dtype::I8 => "|i1",
            Dtype::U16 => "<u2",
            Dtype::I16 => "<i2",
            Dtype::U32 => "<u4",
            Dtype::I32 => "<i4",
            Dtype::U64 => "<u8",
            Dtype::I64 => "<i8",
            Dtype::F32 => "<f4",
            Dtype::F64 => "<f8",
        }
    }

    /// Parses a numpy dtype string; big-endian and other types are refused with the reason.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (order, code) = match s.as_bytes().first() {
            Some(b'<' | b'|' | b'=') => (s.as_bytes()[0], &s[1..]),
            Some(b'>') => return Err(format!("big-endian dtype {s:?} is not supported")),
            _ => (b'=', s),
        };
        let dtype = match code {
            "b1" | "?" | "bool" => Dtype::Bool,
            "u1" | "uint8" => Dtype::U8,
            "i1" | "int8" => Dtype::I8,
            "u2" => Dtype::U16,
            "i2" => Dtype::I16,
            "u4" => Dtype::U32,
            "i4" => Dtype::I32,
            "u8" => Dtype::U64,
            "i8" => Dtype::I64,
            "f4" | "float32" => Dtype::F32,
            "f8" | "float64" => Dtype::F64,
            _ => return Err(format!("unsupported dtype {s:?}")),
        };
        if order == b'|' && dtype.size() != 1 {
            return Err(format!("dtype {s:?} needs a byte order"));
        }
        Ok(dtype)
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::Bool | Dtype::U8 | Dtype::I8 => 1,
            Dtype::U16 | Dtype::I16 => 2,
            Dtype::U32 | Dtype::I32 | Dtype::F32 => 4,
            Dtype::U64 | Dtype::I64 | Dtype::F64 => 8,
        }
    }

    /// True for `<f4` and `<f8`.
    pub fn is_float(self) -> bool {
        matches!(self, Dtype::F32 | Dtype::F64)
    }
}

/// A numpy array as it travels: element type, shape and little-endian C-order bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    /// Element type.
    pub dtype: Dtype,
    /// Sizes, outermost first.
    pub shape: Vec<usize>,
    /// `product(shape) * dtype.size()` bytes.
    pub data: Vec<u8>,
}

impl NdArray {
    /// Builds an array, checking that the buffer fits the shape.
    pub fn new(dtype: Dtype, shape: Vec<usize>, data: Vec<u8>) -> Result<Self, String> {
        let expected = shape
            .iter()
            .try_fold(dtype.size(), |acc, &n| acc.checked_mul(n))
            .ok_or_else(|| format!("shape {shape:?} overflows"))?;
        if data.len() != expected {
            return Err(format!(
                "shape {shape:?} of {} needs {expected} bytes, data has {}",
                dtype.numpy_str(),
                data.len()
            ));
        }
        Ok(Self { dtype, shape, data })
    }

    /// A `<f8` array.
    pub fn from_f64(shape: Vec<usize>, values: &[f64]) -> Result<Self, String> {
        Self::new(
            Dtype::F64,
            shape,
            values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        )
    }

    /// A `<f4` array (values rounded to f32).
    pub fn from_f32(shape: Vec<usize>, values: &[f64]) -> Result<Self, String> {
        Self::new(
            Dtype::F32,
            shape,
            values
                .iter()
                .flat_map(|v| (*v as f32).to_le_bytes())
                .collect(),
        )
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.size()
    }

    /// True when the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The elements as f64 (exact for every type but 64-bit integers beyond 2^53).
    pub fn to_f64(&self) -> Vec<f64> {
        let size = self.dtype.size();
        self.data
            .chunks_exact(size)
            .map(|b| match self.dtype {
                Dtype::Bool => f64::from(u8::from(b[0] != 0)),
                Dtype::U8 => f64::from(b[0]),
                Dtype::I8 => f64::from(b[0] as i8),
                Dtype::U16 => f64::from(u16::from_le_bytes([b[0], b[1]])),
                Dtype::I16 => f64::from(i16::from_le_bytes([b[0], b[1]])),
                Dtype::U32 => f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                Dtype::I32 => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                Dtype::F32 => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                Dtype::U64 => u64::from_le_bytes(b.try_into().unwrap_or_default()) as f64,
                Dtype::I64 => i64::from_le_bytes(b.try_into().unwrap_or_default()) as f64,
                Dtype::F64 => f64::from_le_bytes(b.try_into().unwrap_or_default()),
            })
            .collect()
    }

    /// The msgpack map numpy's `msgpack_numpy` writes for this array.
    pub fn to_value(&self) -> Value {
        Value::Map(vec![
            (Value::Binary(NDARRAY_KEY.to_vec()), Value::Boolean(true)),
            (
                Value::Binary(b"data".to_vec()),
                Value::Binary(self.data.clone()),
            ),
            (
                Value::Binary(b"dtype".to_vec()),
                Value::String(self.dtype.numpy_str().into()),
            ),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(self.shape.iter().map(|&n| Value::from(n as u64)).collect()),
            ),
        ])
    }

    /// Reads an array map; `Ok(None)` when `value` is not an array map at all.
    pub fn from_value(value: &Value) -> Result<Option<Self>, String> {
        let Value::Map(entries) = value else {
            return Ok(None);
        };
        if !entries.iter().any(|(k, _)| is_key(k, NDARRAY_KEY)) {
            if entries
                .iter()
                .any(|(k, _)| k.as_str() == Some("__ndarray__"))
            {
                return Err(
                    "array marker keys must be msgpack binary strings, not text strings".into(),
                );
            }
            return Ok(None);
        }
        let get = |name: &[u8]| {
            entries
                .iter()
                .find(|(k, _)| is_key(k, name))
                .map(|(_, v)| v)
        };
        if get(NDARRAY_KEY).and_then(Value::as_bool) != Some(true) {
            return Err("`__ndarray__` must be true".into());
        }
        let dtype = match get(b"dtype") {
            Some(Value::String(s)) => s.as_str().ok_or("dtype is not valid UTF-8")?.to_string(),
            Some(Value::Binary(b)) => {
                String::from_utf8(b.clone()).map_err(|_| "dtype is not valid UTF-8")?
            }
            Some(_) => return Err("dtype must be a string".into()),
            None => return Err("no dtype".into()),
        };
        let dtype = Dtype::parse(&dtype)?;
        let shape = match get(b"shape") {
            Some(Value::Array(dims)) => dims
                .iter()
                .map(|d| {
                    d.as_u64()
                        .and_then(|n| usize::try_from(n).ok())
                        .ok_or("shape entries must be non-negative integers")
                })
                .collect::<Result<Vec<_>, _>>()?,
            Some(_) => return Err("shape must be an array".into()),
            None => return Err("no shape".into()),
        };
        let data = match get(b"data") {
            Some(Value::Binary(b)) => b.clone(),
            Some(_) => return Err("data must be a binary string".into()),
            None => return Err("no data".into()),
        };
        Self::new(dtype, shape, data).map(Some)
    }
}

fn is_key(key: &Value, name: &[u8]) -> bool {
    matches!(key, Value::Binary(b) if b == name)
}

/// Looks a field up by name in a message map; text and binary keys both match.
pub fn get<'a>(map: &'a Value, key: &str) -> Option<&'a Value> {
    let Value::Map(entries) = map else {
        return None;
    };
    entries
        .iter()
        .find(|(k, _)| match k {
            Value::String(s) => s.as_str() == Some(key),
            Value::Binary(b) => b == key.as_bytes(),
            _ => false,
        })
        .map(|(_, v)| v)
}

/// A field as numbers: an array map, a numpy scalar, a msgpack number or a list of numbers.
pub fn numbers(value: &Value, key: &str) -> Result<(Vec<usize>, Vec<f64>), CodecError> {
    let array_error = |message: String| CodecError::Array {
        key: key.to_string(),
        message,
    };
    if let Some(array) = NdArray::from_value(value).map_err(array_error)? {
        return Ok((array.shape.clone(), array.to_f64()));
    }
    if let Some(v) = get(value, "__npgeneric__").and(get(value, "data")) {
        return numbers(v, key).map(|(_, v)| (Vec::new(), v));
    }
    let scalar = |v: &Value| {
        v.as_f64()
            .or_else(|| v.as_i64().map(|i| i as f64))
            .or_else(|| v.as_u64().map(|u| u as f64))
    };
    if let Some(x) = scalar(value) {
        return Ok((Vec::new(), vec![x]));
    }
    if let Value::Array(items) = value {
        let flat: Option<Vec<f64>> = items.iter().map(scalar).collect();
        if let Some(flat) = flat {
            return Ok((vec![flat.len()], flat));
        }
        let rows: Option<Vec<Vec<f64>>> = items
            .iter()
            .map(|r| match r {
                Value::Array(cells) => cells.iter().map(scalar).collect(),
                _ => None,
            })
            .collect();
        if let Some(rows) = rows {
            let width = rows.first().map_or(0, Vec::len);
            if rows.iter().any(|r| r.len() != width) {
                return Err(array_error("ragged nested list".into()));
            }
            return Ok((vec![rows.len(), width], rows.concat()));
        }
    }
    Err(CodecError::Field {
        key: key.to_string(),
        message: format!("expected numbers, got {}", kind(value)),
    })
}

/// A short name of a value's msgpack type, for error messages.
pub fn kind(value: &Value) -> &'static str {
    match value {
        Value::Nil => "nil",
        Value::Boolean(_) => "a boolean",
        Value::Integer(_) => "an integer",
        Value::F32(_) | Value::F64(_) => "a float",
        Value::String(_) => "a text string",
        Value::Binary(_) => "a binary string",
        Value::Array(_) => "an array",
        Value::Map(_) => "a map",
        Value::Ext(..) => "an extension value",
    }
}

/// Encodes a value as msgpack.
pub fn pack(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, value);
    out
}

/// Decodes one msgpack value after checking it against `limits` ([`scan`]).
pub fn unpack(bytes: &[u8], limits: &Limits) -> Result<Value, CodecError> {
    scan(bytes, limits)?;
    let mut pos = 0;
    let value = parse(bytes, &mut pos)?;
    Ok(value)
}

/// Builds the value at `pos` from input that [`scan`] accepted (bounds are still checked, so
/// a bug here is an error, never a panic). Binary and text payloads are copied once.
fn parse(bytes: &[u8], pos: &mut usize) -> Result<Value, CodecError> {
    let start = *pos;
    let short = || CodecError::Truncated {
        offset: start,
        needed: 1,
    };
    let mut take = |n: usize| -> Result<&[u8], CodecError> {
        let end = pos
            .checked_add(n)
            .filter(|&e| e <= bytes.len())
            .ok_or_else(short)?;
        let slice = &bytes[*pos..end];
        *pos = end;
        Ok(slice)
    };
    let be = |b: &[u8]| b.iter().fold(0u64, |acc, x| (acc << 8) | u64::from(*x));
    let marker = take(1)?[0];
    let sized = |n: u64| usize::try_from(n).map_err(|_| short());
    Ok(match marker {
        0x00..=0x7f => Value::from(u64::from(marker)),
        0xe0..=0xff => Value::from(i64::from(marker as i8)),
        0xc0 => Value::Nil,
        0xc2 => Value::Boolean(false),
        0xc3 => Value::Boolean(true),
        0x80..=0x8f | 0xde | 0xdf => {
            let len = match marker {
                0xde => be(take(2)?),
                0xdf => be(take(4)?),
                _ => u64::from(marker & 0x0f),
            };
            let mut entries = Vec::with_capacity(sized(len)?.min(bytes.len()));
            for _ in 0..len {
                let k = parse(bytes, pos)?;
                let v = parse(bytes, pos)?;
                entries.push((k, v));
            }
            Value::Map(entries)
        }
        0x90..=0x9f | 0xdc | 0xdd => {
            let len = match marker {
                0xdc => be(take(2)?),
                0xdd => be(take(4)?),
                _ => u64::from(marker & 0x0f),
            };
            let mut items = Vec::with_capacity(sized(len)?.min(bytes.len()));
            for _ in 0..len {
                items.push(parse(bytes, pos)?);
            }
            Value::Array(items)
        }
        0xa0..=0xbf | 0xd9..=0xdb => {
            let len = match marker {
                0xd9 => be(take(1)?),
                0xda => be(take(2)?),
                0xdb => be(take(4)?),
                _ => u64::from(marker & 0x1f),
            };
            let data = take(sized(len)?)?;
            let text = std::str::from_utf8(data).map_err(|_| {
                CodecError::Msgpack(format!("text string at byte {start} is not valid UTF-8"))
            })?;
            Value::from(text)
        }
        0xc4..=0xc6 => {
            let len = be(take(1 << (marker - 0xc4))?);
            Value::Binary(take(sized(len)?)?.to_vec())
        }
        0xc7..=0xc9 => {
            let len = be(take(1 << (marker - 0xc7))?);
            let kind = take(1)?[0] as i8;
            Value::Ext(kind, take(sized(len)?)?.to_vec())
        }
        0xd4..=0xd8 => {
            let kind = take(1)?[0] as i8;
            Value::Ext(kind, take(1 << (marker - 0xd4))?.to_vec())
        }
        0xca => Value::F32(f32::from_bits(be(take(4)?) as u32)),
        0xcb => Value::F64(f64::from_bits(be(take(8)?))),
        0xcc..=0xcf => Value::from(be(take(1 << (marker - 0xcc))?)),
        0xd0 => Value::from(i64::from(take(1)?[0] as i8)),
        0xd1 => Value::from(i64::from(be(take(2)?) as u16 as i16)),
        0xd2 => Value::from(i64::from(be(take(4)?) as u32 as i32)),
        0xd3 => Value::from(be(take(8)?) as i64),
        0xc1 => {
            return Err(CodecError::InvalidMarker {
                marker,
                offset: start,
            });
        }
    })
}

/// Walks the msgpack structure without building it: exactly one complete value, within the
/// size, depth and node limits, and no reserved marker.
pub fn scan(bytes: &[u8], limits: &Limits) -> Result<(), CodecError> {
    if bytes.len() > limits.max_message_bytes {
        return Err(CodecError::TooLarge {
            len: bytes.len(),
            max: limits.max_message_bytes,
        });
    }
    // Stack of containers still expecting values.
    let mut pending: Vec<u64> = Vec::new();
    let mut pos = 0usize;
    let mut nodes = 0usize;
    let take = |pos: usize, n: u64, start: usize| -> Result<usize, CodecError> {
        let end = (pos as u64)
            .checked_add(n)
            .filter(|&e| e <= bytes.len() as u64);
        match end {
            Some(e) => Ok(e as usize),
            None => Err(CodecError::Truncated {
                offset: start,
                needed: (pos as u64).saturating_add(n) - bytes.len() as u64,
            }),
        }
    };
    let read_len = |pos: usize, width: usize, start: usize| -> Result<(u64, usize), CodecError> {
        let end = take(pos, width as u64, start)?;
        let len = bytes[pos..end]
            .iter()
            .fold(0u64, |acc, b| (acc << 8) | u64::from(*b));
        Ok((len, end))
    };
    loop {
        let start = pos;
        let marker = *bytes.get(pos).ok_or(CodecError::Truncated {
            offset: start,
            needed: 1,
        })?;
        pos += 1;
        nodes += 1;
        if nodes > limits.max_nodes {
            return Err(CodecError::TooManyNodes {
                max: limits.max_nodes,
            });
        }
        // Children this value opens (maps count keys and values).
        let mut children = 0u64;
        match marker {
            0x00..=0x7f | 0xe0..=0xff | 0xc0 | 0xc2 | 0xc3 => {}
            0x80..=0x8f => children = 2 * u64::from(marker & 0x0f),
            0x90..=0x9f => children = u64::from(marker & 0x0f),
            0xa0..=0xbf => pos = take(pos, u64::from(marker & 0x1f), start)?,
            0xc1 => {
                return Err(CodecError::InvalidMarker {
                    marker,
                    offset: start,
                });
            }
            0xc4..=0xc6 | 0xd9..=0xdb => {
                let width = match marker {
                    0xc4 | 0xd9 => 1,
                    0xc5 | 0xda => 2,
                    _ => 4,
                };
                let (len, p) = read_len(pos, width, start)?;
                pos = take(p, len, start)?;
            }
            0xc7..=0xc9 => {
                let width = 1usize << (marker - 0xc7);
                let (len, p) = read_len(pos, width, start)?;
                pos = take(p, len + 1, start)?;
            }
            0xca => pos = take(pos, 4, start)?,
            0xcb => pos = take(pos, 8, start)?,
            0xcc..=0xcf => pos = take(pos, 1 << (marker - 0xcc), start)?,
            0xd0..=0xd3 => pos = take(pos, 1 << (marker - 0xd0), start)?,
            0xd4..=0xd8 => pos = take(pos, 1 + (1 << (marker - 0xd4)), start)?,
            0xdc | 0xdd => {
                let (len, p) = read_len(pos, if marker == 0xdc { 2 } else { 4 }, start)?;
                pos = p;
                children = len;
            }
            0xde | 0xdf => {
                let (len, p) = read_len(pos, if marker == 0xde { 2 } else { 4 }, start)?;
                pos = p;
                children = 2 * len;
            }
        }
        // Every child takes at least one byte: refuse counts the message cannot hold.
        if children > (bytes.len() - pos) as u64 {
            return Err(CodecError::Truncated {
                offset: start,
                needed: children - (bytes.len() - pos) as u64,
            });
        }
        if let Some(top) = pending.last_mut() {
            *top -= 1;
        }
        if children > 0 {
            if pending.len() >= limits.max_depth {
                return Err(CodecError::TooDeep {
                    max: limits.max_depth,
                });
            }
            pending.push(children);
        }
        while pending.last() == Some(&0) {
            pending.pop();
        }
        if pending.is_empty() {
            break;
        }
    }
    if pos != bytes.len() {
        return Err(CodecError::Trailing {
            count: bytes.len() - pos,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn limits() -> Limits {
        Limits::default()
    }

    #[test]
    fn arrays_use_binary_marker_keys_and_numpy_dtype_strings() {
        let a = NdArray::from_f32(vec![2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        let bytes = pack(&a.to_value());
        // fixmap of 4, then bin8 "__ndarray__".
        assert_eq!(&bytes[..3], &[0x84, 0xc4, 11]);
        assert_eq!(&bytes[3..14], b"__ndarray__");
        let back = NdArray::from_value(&unpack(&bytes, &limits()).unwrap())
            .unwrap()
            .unwrap();
        assert_eq!(back, a);
        assert_eq!(back.to_f64(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        let text = pack(&Value::Map(vec![(
            Value::from("__ndarray__"),
            Value::Boolean(true),
        )]));
        let err = NdArray::from_value(&unpack(&text, &limits()).unwrap()).unwrap_err();
        assert!(err.contains("binary"), "{err}");
    }

    /// Bytes Python's `msgpack_numpy.packb(np.arange(3, dtype=np.uint8))` writes, built by hand
    /// from the msgpack spec: fixmap 4, bin keys, `True`, bin data, str dtype, array shape.
    #[test]
    fn decodes_the_bytes_python_writes() {
        let mut b = vec![0x84, 0xc4, 11];
        b.extend_from_slice(b"__ndarray__");
        b.push(0xc3);
        b.extend_from_slice(&[0xc4, 4]);
        b.extend_from_slice(b"data");
        b.extend_from_slice(&[0xc4, 3, 0, 1, 2]);
        b.extend_from_slice(&[0xc4, 5]);
        b.extend_from_slice(b"dtype");
        b.extend_from_slice(&[0xa3]);
        b.extend_from_slice(b"|u1");
        b.extend_from_slice(&[0xc4, 5]);
        b.extend_from_slice(b"shape");
        b.extend_from_slice(&[0x91, 0x03]);
        let a = NdArray::from_value(&unpack(&b, &limits()).unwrap())
            .unwrap()
            .unwrap();
        assert_eq!(
            (a.dtype, a.shape.clone(), a.data.clone()),
            (Dtype::U8, vec![3], vec![0, 1, 2])
        );
        assert_eq!(pack(&a.to_value()), b);
    }

    #[test]
    fn dtype_strings() {
        for d in Dtype::ALL {
            assert_eq!(Dtype::parse(d.numpy_str()), Ok(d));
        }
        assert!(Dtype::parse(">f4").unwrap_err().contains("big-endian"));
        assert!(Dtype::parse("<c16").is_err());
        assert!(Dtype::parse("|f4").is_err());
        assert!(Dtype::parse("").is_err());
    }

    #[test]
    fn malformed_messages_get_clear_errors() {
        let ok = pack(
            &NdArray::from_f64(vec![50, 6], &[0.5; 300])
                .unwrap()
                .to_value(),
        );
        assert!(matches!(
            unpack(&ok[..ok.len() - 1], &limits()),
            Err(CodecError::Truncated { .. })
        ));
        assert!(matches!(
            unpack(&[], &limits()),
            Err(CodecError::Truncated {
                offset: 0,
                needed: 1
            })
        ));
        assert_eq!(
            unpack(&[0xc1], &limits()),
            Err(CodecError::InvalidMarker {
                marker: 0xc1,
                offset: 0
            })
        );
        assert_eq!(
            unpack(&[0xc0, 0xc0], &limits()),
            Err(CodecError::Trailing { count: 1 })
        );
        // A 4 GiB binary header in a 6 byte message.
        assert!(matches!(
            unpack(&[0xc6, 0xff, 0xff, 0xff, 0xff, 0], &limits()),
            Err(CodecError::Truncated { .. })
        ));
        // An array claiming 2^32-1 elements.
        assert!(matches!(
            unpack(&[0xdd, 0xff, 0xff, 0xff, 0xff, 0xc0], &limits()),
            Err(CodecError::Truncated { .. })
        ));
        let small = Limits {
            max_message_bytes: 100,
            ..limits()
        };
        assert_eq!(
            unpack(&ok, &small),
            Err(CodecError::TooLarge {
                len: ok.len(),
                max: 100
            })
        );
        let deep = [vec![0x91; 40], vec![0xc0]].concat();
        assert_eq!(
            unpack(&deep, &limits()),
            Err(CodecError::TooDeep { max: 32 })
        );
        let wide = [vec![0xdc, 0x01, 0x00], vec![0xc0; 256]].concat();
        assert_eq!(
            unpack(
                &wide,
                &Limits {
                    max_nodes: 100,
                    ..limits()
                }
            ),
            Err(CodecError::TooManyNodes { max: 100 })
        );
        for e in [
            CodecError::Truncated {
                offset: 1,
                needed: 2,
            },
            CodecError::TooDeep { max: 3 },
        ] {
            assert!(!e.to_string().contains('\n'));
        }
    }

    #[test]
    fn bad_arrays_are_refused() {
        let good = NdArray::from_f32(vec![2], &[1.0, 2.0]).unwrap().to_value();
        let with = |name: &[u8], v: Value| {
            let Value::Map(mut entries) = good.clone() else {
                unreachable!()
            };
            for (k, val) in entries.iter_mut() {
                if is_key(k, name) {
                    *val = v.clone();
                }
            }
            Value::Map(entries)
        };
        let cases = [
            with(b"dtype", Value::from("<c8")),
            with(b"dtype", Value::from(">f4")),
            with(b"dtype", Value::from(3)),
            with(b"shape", Value::Array(vec![Value::from(3)])),
            with(b"shape", Value::Array(vec![Value::from(-1)])),
            with(b"shape", Value::from("2")),
            with(
                b"shape",
                Value::Array(vec![Value::from(u64::MAX), Value::from(u64::MAX)]),
            ),
            with(b"data", Value::from("text")),
            with(b"__ndarray__", Value::Boolean(false)),
        ];
        for v in cases {
            let e = NdArray::from_value(&v);
            assert!(e.is_err(), "{v:?} was accepted");
        }
        assert_eq!(NdArray::from_value(&Value::from(3)), Ok(None));
    }

    fn dtype() -> impl Strategy<Value = Dtype> {
        proptest::sample::select(Dtype::ALL.to_vec())
    }

    proptest! {
        #[test]
        fn every_dtype_and_shape_round_trips(dtype in dtype(), shape in proptest::collection::vec(0usize..5, 0..4), seed in any::<u64>()) {
            let n: usize = shape.iter().product::<usize>() * dtype.size();
            let data: Vec<u8> = (0..n).map(|i| (seed.rotate_left(i as u32 % 64) as u8) ^ (i as u8)).collect();
            let a = NdArray::new(dtype, shape, data).unwrap();
            let back = NdArray::from_value(&unpack(&pack(&a.to_value()), &limits()).unwrap()).unwrap().unwrap();
            prop_assert_eq!(back, a);
        }

        #[test]
        fn floats_survive_both_widths(values in proptest::collection::vec(-1e6..1e6f64, 0..40)) {
            let f8 = NdArray::from_f64(vec![values.len()], &values).unwrap();
            prop_assert_eq!(f8.to_f64(), values.clone());
            let f4 = NdArray::from_f32(vec![values.len()], &values).unwrap();
            for (a, b) in f4.to_f64().iter().zip(&values) {
                prop_assert!((a - b).abs() <= 1e-6 * b.abs().max(1.0));
            }
        }

        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
            if let Ok(v) = unpack(&bytes, &limits()) {
                let _ = NdArray::from_value(&v);
                let _ = numbers(&v, "x");
            }
        }

        #[test]
        fn scan_agrees_with_the_decoder(value in arb_value()) {
            let bytes = pack(&value);
            prop_assert_eq!(unpack(&bytes, &limits()), Ok(value));
            for cut in 0..bytes.len() {
                prop_assert!(unpack(&bytes[..cut], &limits()).is_err());
            }
        }

        #[test]
        fn the_parser_agrees_with_rmpv(value in arb_value(), junk in proptest::collection::vec(any::<u8>(), 0..64)) {
            let bytes = pack(&value);
            let mut reader = &bytes[..];
            prop_assert_eq!(unpack(&bytes, &limits()), Ok(rmpv::decode::read_value(&mut reader).unwrap()));
            if let Ok(ours) = unpack(&junk, &limits()) {
                let mut reader = &junk[..];
                prop_assert_eq!(Some(ours), rmpv::decode::read_value(&mut reader).ok());
            }
        }

        #[test]
        fn corrupted_arrays_never_panic(flip in 0usize..200, byte in any::<u8>()) {
            let mut bytes = pack(&NdArray::from_f32(vec![5, 6], &[0.25; 30]).unwrap().to_value());
            let at = flip % bytes.len();
            bytes[at] = byte;
            if let Ok(v) = unpack(&bytes, &limits()) {
                let _ = NdArray::from_value(&v);
            }
        }
    }

    fn arb_value() -> impl Strategy<Value = Value> {
        let leaf = prop_oneof![
            Just(Value::Nil),
            any::<bool>().prop_map(Value::Boolean),
            any::<i64>().prop_map(Value::from),
            any::<u64>().prop_map(Value::from),
            any::<f64>()
                .prop_filter("NaN breaks equality", |f| !f.is_nan())
                .prop_map(Value::F64),
            "\\PC{0,40}".prop_map(Value::from),
            proptest::collection::vec(any::<u8>(), 0..300).prop_map(Value::Binary),
        ];
        leaf.prop_recursive(4, 64, 8, |inner| {
            prop_oneof![
                proptest::collection::vec(inner.clone(), 0..20).prop_map(Value::Array),
                proptest::collection::vec((inner.clone(), inner), 0..20).prop_map(Value::Map),
            ]
        })
    }
}
