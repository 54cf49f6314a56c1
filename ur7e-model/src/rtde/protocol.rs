//! RTDE wire format, both directions, protocol versions 1 and 2.
//!
//! A packet is a big-endian `u16` size (of the whole packet, header included), a `u8` type and a
//! payload. Coverage (client and server side both encode and decode every one):
//!
//! | type | byte | client to robot | robot to client |
//! |---|---|---|---|
//! | request protocol version | `V` 86 | `u16` version | `u8` accepted |
//! | controller version | `v` 118 | empty | `u32` major, minor, bugfix, build |
//! | text message | `M` 77 | v2: `u8` len + message, `u8` len + source, `u8` level | same; v1: `u8` level + message |
//! | setup outputs | `O` 79 | v2: `f64` frequency + names; v1: names | v2: `u8` recipe id + types; v1: types |
//! | setup inputs | `I` 73 | names | `u8` recipe id + types |
//! | start | `S` 83 | empty | `u8` accepted |
//! | pause | `P` 80 | empty | `u8` accepted |
//! | data package | `U` 85 | v2: `u8` recipe id + fields; v1: fields | same |
//!
//! Names and types are comma-separated ASCII; a setup answer carries `NOT_FOUND` for an unknown
//! name and `IN_USE` for an input another client holds. Field types: BOOL, UINT8, INT32, UINT32,
//! UINT64, DOUBLE, VECTOR3D, VECTOR6D, VECTOR6INT32, VECTOR6UINT32, all big-endian.
//!
//! Parsing is strict: every byte of a payload must be accounted for, and every failure is a
//! [`RtdeError`] with a one-line reason, never a panic.

use std::io::{ErrorKind, Read, Write};

/// Size of the packet header (u16 size + u8 type).
pub const HEADER_LEN: usize = 3;

/// Errors of the RTDE protocol layer.
#[derive(Debug, thiserror::Error)]
pub enum RtdeError {
    /// Socket error.
    #[error("RTDE I/O: {0}")]
    Io(#[from] std::io::Error),
    /// No complete packet arrived within the read timeout.
    #[error("RTDE peer stalled: no complete packet within {0:?}")]
    Timeout(std::time::Duration),
    /// The peer closed the connection.
    #[error("RTDE connection closed by peer")]
    Closed,
    /// A header announced fewer than three bytes.
    #[error("RTDE packet size {0} is smaller than its 3-byte header")]
    BadSize(u16),
    /// A packet type this implementation does not know.
    #[error("unknown RTDE packet type {0} ({ch:?})", ch = char::from(*.0))]
    UnknownType(u8),
    /// A payload shorter than its fields need.
    #[error("truncated RTDE {what}: need {need} bytes, got {got}")]
    Truncated {
        /// What was being parsed.
        what: &'static str,
        /// Bytes needed.
        need: usize,
        /// Bytes present.
        got: usize,
    },
    /// A payload longer than its fields.
    #[error("RTDE {what}: {extra} unexpected trailing bytes")]
    Trailing {
        /// What was being parsed.
        what: &'static str,
        /// Bytes left over.
        extra: usize,
    },
    /// A data package whose length does not match its recipe.
    #[error("RTDE data package for recipe {recipe}: {got} bytes, recipe needs {need}")]
    SizeMismatch {
        /// Recipe id.
        recipe: u8,
        /// Bytes the recipe needs.
        need: usize,
        /// Bytes received.
        got: usize,
    },
    /// The robot does not know these variable names.
    #[error("RTDE variables not found: {0}")]
    NotFound(String),
    /// Another client holds these input registers.
    #[error("RTDE inputs in use by another client: {0}")]
    InUse(String),
    /// A field type name that is not an RTDE type.
    #[error("unknown RTDE field type `{0}`")]
    UnknownFieldType(String),
    /// Text that is not ASCII / UTF-8.
    #[error("RTDE {0}: text is not valid UTF-8")]
    BadText(&'static str),
    /// A packet that was valid but not expected here.
    #[error("unexpected RTDE packet: {0}")]
    Unexpected(String),
    /// The robot refused a request.
    #[error("RTDE request refused: {0}")]
    Refused(String),
    /// A value does not match the recipe's field type, or a packet is too large to send.
    #[error("RTDE encode: {0}")]
    Encode(String),
}

/// Packet type bytes.
pub mod kind {
    /// Request protocol version, `V`.
    pub const REQUEST_PROTOCOL_VERSION: u8 = b'V';
    /// Get controller version, `v`.
    pub const GET_URCONTROL_VERSION: u8 = b'v';
    /// Text message, `M`.
    pub const TEXT_MESSAGE: u8 = b'M';
    /// Data package, `U`.
    pub const DATA_PACKAGE: u8 = b'U';
    /// Setup outputs, `O`.
    pub const SETUP_OUTPUTS: u8 = b'O';
    /// Setup inputs, `I`.
    pub const SETUP_INPUTS: u8 = b'I';
    /// Start, `S`.
    pub const START: u8 = b'S';
    /// Pause, `P`.
    pub const PAUSE: u8 = b'P';
}

/// An RTDE field type.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FieldType {
    /// `BOOL`, one byte 0 or 1.
    Bool,
    /// `UINT8`.
    Uint8,
    /// `INT32`.
    Int32,
    /// `UINT32`.
    Uint32,
    /// `UINT64`.
    Uint64,
    /// `DOUBLE`.
    Double,
    /// `VECTOR3D`: three doubles.
    Vector3d,
    /// `VECTOR6D`: six doubles.
    Vector6d,
    /// `VECTOR6INT32`.
    Vector6Int32,
    /// `VECTOR6UINT32`.
    Vector6Uint32,
}

impl FieldType {
    /// Every type.
    pub const ALL: [FieldType; 10] = [
        FieldType::Bool,
        FieldType::Uint8,
        FieldType::Int32,
        FieldType::Uint32,
        FieldType::Uint64,
        FieldType::Double,
        FieldType::Vector3d,
        FieldType::Vector6d,
        FieldType::Vector6Int32,
        FieldType::Vector6Uint32,
    ];

    /// Wire name.
    pub fn name(self) -> &'static str {
        match self {
            FieldType::Bool => "BOOL",
            FieldType::Uint8 => "UINT8",
            FieldType::Int32 => "INT32",
            FieldType::Uint32 => "UINT32",
            FieldType::Uint64 => "UINT64",
            FieldType::Double => "DOUBLE",
            FieldType::Vector3d => "VECTOR3D",
            FieldType::Vector6d => "VECTOR6D",
            FieldType::Vector6Int32 => "VECTOR6INT32",
            FieldType::Vector6Uint32 => "VECTOR6UINT32",
        }
    }

    /// Parse a wire name.
    pub fn parse(name: &str) -> Option<FieldType> {
        FieldType::ALL.into_iter().find(|t| t.name() == name)
    }

    /// Encoded size in bytes.
    pub fn size(self) -> usize {
        match self {
            FieldType::Bool | FieldType::Uint8 => 1,
            FieldType::Int32 | FieldType::Uint32 => 4,
            FieldType::Uint64 | FieldType::Double => 8,
            FieldType::Vector3d => 24,
            FieldType::Vector6d => 48,
            FieldType::Vector6Int32 | FieldType::Vector6Uint32 => 24,
        }
    }
}

/// One field value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Value {
    /// `BOOL`.
    Bool(bool),
    /// `UINT8`.
    Uint8(u8),
    /// `INT32`.
    Int32(i32),
    /// `UINT32`.
    Uint32(u32),
    /// `UINT64`.
    Uint64(u64),
    /// `DOUBLE`.
    Double(f64),
    /// `VECTOR3D`.
    Vector3d([f64; 3]),
    /// `VECTOR6D`.
    Vector6d([f64; 6]),
    /// `VECTOR6INT32`.
    Vector6Int32([i32; 6]),
    /// `VECTOR6UINT32`.
    Vector6Uint32([u32; 6]),
}

impl Value {
    /// The value's type.
    pub fn field_type(&self) -> FieldType {
        match self {
            Value::Bool(_) => FieldType::Bool,
            Value::Uint8(_) => FieldType::Uint8,
            Value::Int32(_) => FieldType::Int32,
            Value::Uint32(_) => FieldType::Uint32,
            Value::Uint64(_) => FieldType::Uint64,
            Value::Double(_) => FieldType::Double,
            Value::Vector3d(_) => FieldType::Vector3d,
            Value::Vector6d(_) => FieldType::Vector6d,
            Value::Vector6Int32(_) => FieldType::Vector6Int32,
            Value::Vector6Uint32(_) => FieldType::Vector6Uint32,
        }
    }

    /// Append the big-endian encoding.
    pub fn encode(&self, out: &mut Vec<u8>) {
        match self {
            Value::Bool(b) => out.push(u8::from(*b)),
            Value::Uint8(v) => out.push(*v),
            Value::Int32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Uint32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Uint64(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Double(v) => out.extend_from_slice(&v.to_be_bytes()),
            Value::Vector3d(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Value::Vector6d(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Value::Vector6Int32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Value::Vector6Uint32(v) => v
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
        }
    }

    /// As `f64` where the value is a scalar number.
    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::Double(v) => Some(v),
            Value::Int32(v) => Some(f64::from(v)),
            Value::Uint32(v) => Some(f64::from(v)),
            Value::Uint8(v) => Some(f64::from(v)),
            _ => None,
        }
    }
}

/// A cursor that reads big-endian fields and reports truncation as errors.
pub struct Cursor<'a> {
    buf: &'a [u8],
    pos: usize,
    what: &'static str,
}

impl<'a> Cursor<'a> {
    /// A cursor over `buf`, naming `what` in errors.
    pub fn new(buf: &'a [u8], what: &'static str) -> Self {
        Self { buf, pos: 0, what }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], RtdeError> {
        let rest = &self.buf[self.pos..];
        if rest.len() < n {
            return Err(RtdeError::Truncated {
                what: self.what,
                need: self.pos + n,
                got: self.buf.len(),
            });
        }
        self.pos += n;
        Ok(&rest[..n])
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], RtdeError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    /// Read a `u8`.
    pub fn u8(&mut self) -> Result<u8, RtdeError> {
        Ok(self.take(1)?[0])
    }
    /// Read a `u16`.
    pub fn u16(&mut self) -> Result<u16, RtdeError> {
        Ok(u16::from_be_bytes(self.array()?))
    }
    /// Read a `u32`.
    pub fn u32(&mut self) -> Result<u32, RtdeError> {
        Ok(u32::from_be_bytes(self.array()?))
    }
    /// Read an `i32`.
    pub fn i32(&mut self) -> Result<i32, RtdeError> {
        Ok(i32::from_be_bytes(self.array()?))
    }
    /// Read a `u64`.
    pub fn u64(&mut self) -> Result<u64, RtdeError> {
        Ok(u64::from_be_bytes(self.array()?))
    }
    /// Read an `f64`.
    pub fn f64(&mut self) -> Result<f64, RtdeError> {
        Ok(f64::from_be_bytes(self.array()?))
    }
    /// Read a string of `n` bytes.
    pub fn string(&mut self, n: usize) -> Result<String, RtdeError> {
        let what = self.what;
        String::from_utf8(self.take(n)?.to_vec()).map_err(|_| RtdeError::BadText(what))
    }
    /// Read the rest as a string.
    pub fn rest_string(&mut self) -> Result<String, RtdeError> {
        let n = self.buf.len() - self.pos;
        self.string(n)
    }
    /// Bytes left.
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }
    /// Fail if bytes are left.
    pub fn finish(&self) -> Result<(), RtdeError> {
        match self.remaining() {
            0 => Ok(()),
            extra => Err(RtdeError::Trailing {
                what: self.what,
                extra,
            }),
        }
    }

    /// Read one value of type `t`.
    pub fn value(&mut self, t: FieldType) -> Result<Value, RtdeError> {
        Ok(match t {
            FieldType::Bool => match self.u8()? {
                0 => Value::Bool(false),
                1 => Value::Bool(true),
                other => {
                    return Err(RtdeError::Unexpected(format!(
                        "BOOL byte {other} in {}",
                        self.what
                    )));
                }
            },
            FieldType::Uint8 => Value::Uint8(self.u8()?),
            FieldType::Int32 => Value::Int32(self.i32()?),
            FieldType::Uint32 => Value::Uint32(self.u32()?),
            FieldType::Uint64 => Value::Uint64(self.u64()?),
            FieldType::Double => Value::Double(self.f64()?),
            FieldType::Vector3d => Value::Vector3d([self.f64()?, self.f64()?, self.f64()?]),
            FieldType::Vector6d => {
                let mut v = [0.0; 6];
                for x in &mut v {
                    *x = self.f64()?;
                }
                Value::Vector6d(v)
            }
            FieldType::Vector6Int32 => {
                let mut v = [0; 6];
                for x in &mut v {
                    *x = self.i32()?;
                }
                Value::Vector6Int32(v)
            }
            FieldType::Vector6Uint32 => {
                let mut v = [0; 6];
                for x in &mut v {
                    *x = self.u32()?;
                }
                Value::Vector6Uint32(v)
            }
        })
    }
}

/// Decode the fields of a data package payload (after any recipe id) with the recipe's types.
pub fn decode_values(
    recipe: u8,
    types: &[FieldType],
    bytes: &[u8],
) -> Result<Vec<Value>, RtdeError> {
    let need: usize = types.iter().map(|t| t.size()).sum();
    if need != bytes.len() {
        return Err(RtdeError::SizeMismatch {
            recipe,
            need,
            got: bytes.len(),
        });
    }
    let mut c = Cursor::new(bytes, "data package");
    types.iter().map(|t| c.value(*t)).collect()
}

/// Encode values, checking them against the recipe's types.
pub fn encode_values(
    types: &[FieldType],
    values: &[Value],
    out: &mut Vec<u8>,
) -> Result<(), RtdeError> {
    if types.len() != values.len() {
        return Err(RtdeError::Encode(format!(
            "recipe has {} fields, got {} values",
            types.len(),
            values.len()
        )));
    }
    for (i, (t, v)) in types.iter().zip(values).enumerate() {
        if v.field_type() != *t {
            return Err(RtdeError::Encode(format!(
                "field {i}: recipe type {}, value {:?}",
                t.name(),
                v
            )));
        }
        v.encode(out);
    }
    Ok(())
}

/// Severity of a text message.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MessageLevel {
    /// 0: exception.
    Exception,
    /// 1: error.
    Error,
    /// 2: warning.
    Warning,
    /// 3: info.
    Info,
}

impl MessageLevel {
    fn from_u8(v: u8) -> Result<Self, RtdeError> {
        Ok(match v {
            0 => MessageLevel::Exception,
            1 => MessageLevel::Error,
            2 => MessageLevel::Warning,
            3 => MessageLevel::Info,
            other => return Err(RtdeError::Unexpected(format!("text message level {other}"))),
        })
    }
    fn to_u8(self) -> u8 {
        match self {
            MessageLevel::Exception => 0,
            MessageLevel::Error => 1,
            MessageLevel::Warning => 2,
            MessageLevel::Info => 3,
        }
    }
}

/// A text message.
#[derive(Clone, Debug, PartialEq)]
pub struct TextMessage {
    /// Severity.
    pub level: MessageLevel,
    /// The message.
    pub message: String,
    /// Its source (v2 only; empty in v1).
    pub source: String,
}

/// An entry of a setup answer: a type, or the reason the name cannot be served.
#[derive(Clone, Debug, PartialEq)]
pub enum SetupEntry {
    /// The variable's type.
    Type(FieldType),
    /// `NOT_FOUND`.
    NotFound,
    /// `IN_USE`.
    InUse,
}

/// A packet from client to robot.
#[derive(Clone, Debug, PartialEq)]
pub enum ClientMessage {
    /// `V`: ask for a protocol version.
    RequestProtocolVersion(u16),
    /// `v`.
    GetControllerVersion,
    /// `M`.
    Text(TextMessage),
    /// `O`: frequency (v2 only) and names.
    SetupOutputs {
        /// Output frequency, Hz (v2).
        frequency_hz: Option<f64>,
        /// Variable names.
        names: Vec<String>,
    },
    /// `I`: names.
    SetupInputs(Vec<String>),
    /// `S`.
    Start,
    /// `P`.
    Pause,
    /// `U`: recipe id (v2) and raw field bytes.
    Data {
        /// Input recipe id (v2; v1 has none).
        recipe_id: Option<u8>,
        /// Encoded fields.
        payload: Vec<u8>,
    },
}

/// A packet from robot to client.
#[derive(Clone, Debug, PartialEq)]
pub enum ServerMessage {
    /// `V` answer.
    ProtocolVersionAccepted(bool),
    /// `v` answer.
    ControllerVersion {
        /// Major.
        major: u32,
        /// Minor.
        minor: u32,
        /// Bugfix.
        bugfix: u32,
        /// Build.
        build: u32,
    },
    /// `M`.
    Text(TextMessage),
    /// `O` answer: recipe id (v2) and entries.
    OutputsSetup {
        /// Recipe id (v2; v1 has none).
        recipe_id: Option<u8>,
        /// One entry per requested name.
        entries: Vec<SetupEntry>,
    },
    /// `I` answer.
    InputsSetup {
        /// Recipe id (0 when refused).
        recipe_id: u8,
        /// One entry per requested name.
        entries: Vec<SetupEntry>,
    },
    /// `S` answer.
    StartAccepted(bool),
    /// `P` answer.
    PauseAccepted(bool),
    /// `U`.
    Data {
        /// Output recipe id (v2; v1 has none).
        recipe_id: Option<u8>,
        /// Encoded fields.
        payload: Vec<u8>,
    },
}

/// Split a comma-separated list. One trailing comma is tolerated (the `ur_rtde` client sends
/// one, and controllers accept it); any other empty name is kept, so that it is reported.
fn split_names(s: &str) -> Vec<String> {
    let s = s.strip_suffix(',').unwrap_or(s);
    if s.is_empty() {
        Vec::new()
    } else {
        s.split(',').map(|n| n.trim().to_string()).collect()
    }
}

fn parse_entries(s: &str) -> Result<Vec<SetupEntry>, RtdeError> {
    split_names(s)
        .into_iter()
        .map(|t| match t.as_str() {
            "NOT_FOUND" => Ok(SetupEntry::NotFound),
            "IN_USE" => Ok(SetupEntry::InUse),
            other => FieldType::parse(other)
                .map(SetupEntry::Type)
                .ok_or(RtdeError::UnknownFieldType(other.into())),
        })
        .collect()
}

fn entries_text(entries: &[SetupEntry]) -> String {
    entries
        .iter()
        .map(|e| match e {
            SetupEntry::Type(t) => t.name(),
            SetupEntry::NotFound => "NOT_FOUND",
            SetupEntry::InUse => "IN_USE",
        })
        .collect::<Vec<_>>()
        .join(",")
}

fn accepted(payload: &[u8], what: &'static str) -> Result<bool, RtdeError> {
    let mut c = Cursor::new(payload, what);
    let v = c.u8()?;
    c.finish()?;
    Ok(v != 0)
}

fn decode_text(payload: &[u8], version: u16) -> Result<TextMessage, RtdeError> {
    let mut c = Cursor::new(payload, "text message");
    if version >= 2 {
        let n = usize::from(c.u8()?);
        let message = c.string(n)?;
        let n = usize::from(c.u8()?);
        let source = c.string(n)?;
        let level = MessageLevel::from_u8(c.u8()?)?;
        c.finish()?;
        Ok(TextMessage {
            level,
            message,
            source,
        })
    } else {
        let level = MessageLevel::from_u8(c.u8()?)?;
        let message = c.rest_string()?;
        Ok(TextMessage {
            level,
            message,
            source: String::new(),
        })
    }
}

fn encode_text(t: &TextMessage, version: u16, out: &mut Vec<u8>) {
    if version >= 2 {
        let m = &t.message.as_bytes()[..t.message.len().min(255)];
        let s = &t.source.as_bytes()[..t.source.len().min(255)];
        out.push(m.len() as u8);
        out.extend_from_slice(m);
        out.push(s.len() as u8);
        out.extend_from_slice(s);
        out.push(t.level.to_u8());
    } else {
        out.push(t.level.to_u8());
        out.extend_from_slice(t.message.as_bytes());
    }
}

fn data_parts(payload: &[u8], version: u16) -> Result<(Option<u8>, Vec<u8>), RtdeError> {
    if version >= 2 {
        let (&id, rest) = payload.split_first().ok_or(RtdeError::Truncated {
            what: "data package",
            need: 1,
            got: 0,
        })?;
        Ok((Some(id), rest.to_vec()))
    } else {
        Ok((None, payload.to_vec()))
    }
}

impl ClientMessage {
    /// Decode a packet body sent by a client speaking `version`.
    pub fn decode(kind: u8, payload: &[u8], version: u16) -> Result<Self, RtdeError> {
        Ok(match kind {
            kind::REQUEST_PROTOCOL_VERSION => {
                let mut c = Cursor::new(payload, "protocol version request");
                let v = c.u16()?;
                c.finish()?;
                ClientMessage::RequestProtocolVersion(v)
            }
            kind::GET_URCONTROL_VERSION => {
                Cursor::new(payload, "controller version request").finish()?;
                ClientMessage::GetControllerVersion
            }
            kind::TEXT_MESSAGE => ClientMessage::Text(decode_text(payload, version)?),
            kind::SETUP_OUTPUTS => {
                let mut c = Cursor::new(payload, "setup outputs");
                let frequency_hz = if version >= 2 { Some(c.f64()?) } else { None };
                ClientMessage::SetupOutputs {
                    frequency_hz,
                    names: split_names(&c.rest_string()?),
                }
            }
            kind::SETUP_INPUTS => {
                let mut c = Cursor::new(payload, "setup inputs");
                ClientMessage::SetupInputs(split_names(&c.rest_string()?))
            }
            kind::START => {
                Cursor::new(payload, "start").finish()?;
                ClientMessage::Start
            }
            kind::PAUSE => {
                Cursor::new(payload, "pause").finish()?;
                ClientMessage::Pause
            }
            kind::DATA_PACKAGE => {
                let (recipe_id, payload) = data_parts(payload, version)?;
                ClientMessage::Data { recipe_id, payload }
            }
            other => return Err(RtdeError::UnknownType(other)),
        })
    }

    /// Packet type and payload for `version`.
    pub fn encode(&self, version: u16) -> (u8, Vec<u8>) {
        let mut out = Vec::new();
        let k = match self {
            ClientMessage::RequestProtocolVersion(v) => {
                out.extend_from_slice(&v.to_be_bytes());
                kind::REQUEST_PROTOCOL_VERSION
            }
            ClientMessage::GetControllerVersion => kind::GET_URCONTROL_VERSION,
            ClientMessage::Text(t) => {
                encode_text(t, version, &mut out);
                kind::TEXT_MESSAGE
            }
            ClientMessage::SetupOutputs {
                frequency_hz,
                names,
            } => {
                if version >= 2 {
                    out.extend_from_slice(&frequency_hz.unwrap_or(125.0).to_be_bytes());
                }
                out.extend_from_slice(names.join(",").as_bytes());
                kind::SETUP_OUTPUTS
            }
            ClientMessage::SetupInputs(names) => {
                out.extend_from_slice(names.join(",").as_bytes());
                kind::SETUP_INPUTS
            }
            ClientMessage::Start => kind::START,
            ClientMessage::Pause => kind::PAUSE,
            ClientMessage::Data { recipe_id, payload } => {
                if version >= 2 {
                    out.push(recipe_id.unwrap_or(0));
                }
                out.extend_from_slice(payload);
                kind::DATA_PACKAGE
            }
        };
        (k, out)
    }
}

impl ServerMessage {
    /// Decode a packet body sent by a robot speaking `version`.
    pub fn decode(kind: u8, payload: &[u8], version: u16) -> Result<Self, RtdeError> {
        Ok(match kind {
            kind::REQUEST_PROTOCOL_VERSION => ServerMessage::ProtocolVersionAccepted(accepted(
                payload,
                "protocol version answer",
            )?),
            kind::GET_URCONTROL_VERSION => {
                let mut c = Cursor::new(payload, "controller version");
                let v = ServerMessage::ControllerVersion {
                    major: c.u32()?,
                    minor: c.u32()?,
                    bugfix: c.u32()?,
                    build: c.u32()?,
                };
                c.finish()?;
                v
            }
            kind::TEXT_MESSAGE => ServerMessage::Text(decode_text(payload, version)?),
            kind::SETUP_OUTPUTS => {
                let mut c = Cursor::new(payload, "setup outputs answer");
                let recipe_id = if version >= 2 { Some(c.u8()?) } else { None };
                ServerMessage::OutputsSetup {
                    recipe_id,
                    entries: parse_entries(&c.rest_string()?)?,
                }
            }
            kind::SETUP_INPUTS => {
                let mut c = Cursor::new(payload, "setup inputs answer");
                let recipe_id = c.u8()?;
                ServerMessage::InputsSetup {
                    recipe_id,
                    entries: parse_entries(&c.rest_string()?)?,
                }
            }
            kind::START => ServerMessage::StartAccepted(accepted(payload, "start answer")?),
            kind::PAUSE => ServerMessage::PauseAccepted(accepted(payload, "pause answer")?),
            kind::DATA_PACKAGE => {
                let (recipe_id, payload) = data_parts(payload, version)?;
                ServerMessage::Data { recipe_id, payload }
            }
            other => return Err(RtdeError::UnknownType(other)),
        })
    }

    /// Packet type and payload for `version`.
    pub fn encode(&self, version: u16) -> (u8, Vec<u8>) {
        let mut out = Vec::new();
        let k = match self {
            ServerMessage::ProtocolVersionAccepted(a) => {
                out.push(u8::from(*a));
                kind::REQUEST_PROTOCOL_VERSION
            }
            ServerMessage::ControllerVersion {
                major,
                minor,
                bugfix,
                build,
            } => {
                for v in [major, minor, bugfix, build] {
                    out.extend_from_slice(&v.to_be_bytes());
                }
                kind::GET_URCONTROL_VERSION
            }
            ServerMessage::Text(t) => {
                encode_text(t, version, &mut out);
                kind::TEXT_MESSAGE
            }
            ServerMessage::OutputsSetup { recipe_id, entries } => {
                if version >= 2 {
                    out.push(recipe_id.unwrap_or(0));
                }
                out.extend_from_slice(entries_text(entries).as_bytes());
                kind::SETUP_OUTPUTS
            }
            ServerMessage::InputsSetup { recipe_id, entries } => {
                out.push(*recipe_id);
                out.extend_from_slice(entries_text(entries).as_bytes());
                kind::SETUP_INPUTS
            }
            ServerMessage::StartAccepted(a) => {
                out.push(u8::from(*a));
                kind::START
            }
            ServerMessage::PauseAccepted(a) => {
                out.push(u8::from(*a));
                kind::PAUSE
            }
            ServerMessage::Data { recipe_id, payload } => {
                if version >= 2 {
                    out.push(recipe_id.unwrap_or(0));
                }
                out.extend_from_slice(payload);
                kind::DATA_PACKAGE
            }
        };
        (k, out)
    }
}

/// Frame a packet. Fails when the payload does not fit the u16 size field.
pub fn frame(kind: u8, payload: &[u8]) -> Result<Vec<u8>, RtdeError> {
    let size = payload.len() + HEADER_LEN;
    let size16 = u16::try_from(size)
        .map_err(|_| RtdeError::Encode(format!("packet of {size} bytes exceeds 65535")))?;
    let mut out = Vec::with_capacity(size);
    out.extend_from_slice(&size16.to_be_bytes());
    out.push(kind);
    out.extend_from_slice(payload);
    Ok(out)
}

/// Write one framed packet.
pub fn write_packet<W: Write>(w: &mut W, kind: u8, payload: &[u8]) -> Result<(), RtdeError> {
    w.write_all(&frame(kind, payload)?)?;
    Ok(())
}

/// Reads framed packets from a stream. Partial packets survive read timeouts, so a stall never
/// desynchronises the stream.
pub struct PacketReader<R> {
    inner: R,
    buf: Vec<u8>,
    start: usize,
}

impl<R: Read> PacketReader<R> {
    /// Wrap a stream.
    pub fn new(inner: R) -> Self {
        Self {
            inner,
            buf: Vec::with_capacity(8192),
            start: 0,
        }
    }

    /// The wrapped stream.
    pub fn get_ref(&self) -> &R {
        &self.inner
    }

    /// Split a complete packet off the buffer if there is one.
    pub fn try_parse(&mut self) -> Result<Option<(u8, Vec<u8>)>, RtdeError> {
        let avail = &self.buf[self.start..];
        if avail.len() < HEADER_LEN {
            return Ok(None);
        }
        let size = u16::from_be_bytes([avail[0], avail[1]]);
        if usize::from(size) < HEADER_LEN {
            return Err(RtdeError::BadSize(size));
        }
        let size = usize::from(size);
        if avail.len() < size {
            return Ok(None);
        }
        let kind = avail[2];
        let payload = avail[HEADER_LEN..size].to_vec();
        self.start += size;
        if self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        } else if self.start > 4096 {
            self.buf.drain(..self.start);
            self.start = 0;
        }
        Ok(Some((kind, payload)))
    }

    /// Read one packet: `(type, payload)`. A read timeout on the socket gives
    /// [`RtdeError::Timeout`] with `timeout` as the reported duration.
    pub fn read_packet(
        &mut self,
        timeout: std::time::Duration,
    ) -> Result<(u8, Vec<u8>), RtdeError> {
        let mut tmp = [0u8; 4096];
        loop {
            if let Some(p) = self.try_parse()? {
                return Ok(p);
            }
            match self.inner.read(&mut tmp) {
                Ok(0) => return Err(RtdeError::Closed),
                Ok(n) => self.buf.extend_from_slice(&tmp[..n]),
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                    return Err(RtdeError::Timeout(timeout));
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(RtdeError::Io(e)),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn all_values() -> Vec<Value> {
        vec![
            Value::Bool(true),
            Value::Uint8(200),
            Value::Int32(-7),
            Value::Uint32(4_000_000_000),
            Value::Uint64(u64::MAX - 3),
            Value::Double(-1.25),
            Value::Vector3d([1.0, -2.0, 3.5]),
            Value::Vector6d([0.1, 0.2, 0.3, 0.4, 0.5, 0.6]),
            Value::Vector6Int32([-1, 2, -3, 4, -5, 6]),
            Value::Vector6Uint32([1, 2, 3, 4, 5, u32::MAX]),
        ]
    }

    #[test]
    fn every_field_type_round_trips() {
        let values = all_values();
        let types: Vec<_> = values.iter().map(Value::field_type).collect();
        assert_eq!(types, FieldType::ALL.to_vec());
        let mut bytes = Vec::new();
        encode_values(&types, &values, &mut bytes).unwrap();
        assert_eq!(bytes.len(), types.iter().map(|t| t.size()).sum::<usize>());
        assert_eq!(decode_values(1, &types, &bytes).unwrap(), values);
        for t in FieldType::ALL {
            assert_eq!(FieldType::parse(t.name()), Some(t));
        }
    }

    #[test]
    fn size_mismatch_and_bad_bool_are_errors() {
        let types = [FieldType::Double, FieldType::Bool];
        assert!(matches!(
            decode_values(3, &types, &[0; 8]),
            Err(RtdeError::SizeMismatch {
                recipe: 3,
                need: 9,
                got: 8
            })
        ));
        assert!(matches!(
            decode_values(3, &types, &[0; 10]),
            Err(RtdeError::SizeMismatch { .. })
        ));
        let mut bad = vec![0u8; 8];
        bad.push(2);
        assert!(matches!(
            decode_values(3, &types, &bad),
            Err(RtdeError::Unexpected(_))
        ));
        let mut out = Vec::new();
        assert!(encode_values(&types, &[Value::Double(1.0)], &mut out).is_err());
        assert!(encode_values(&types, &[Value::Double(1.0), Value::Uint8(1)], &mut out).is_err());
    }

    #[test]
    fn messages_round_trip_in_both_versions() {
        let text = TextMessage {
            level: MessageLevel::Warning,
            message: "hello".into(),
            source: "twin".into(),
        };
        for version in [1u16, 2] {
            let client = vec![
                ClientMessage::RequestProtocolVersion(2),
                ClientMessage::GetControllerVersion,
                ClientMessage::Text(TextMessage {
                    source: if version >= 2 {
                        "twin".into()
                    } else {
                        String::new()
                    },
                    ..text.clone()
                }),
                ClientMessage::SetupOutputs {
                    frequency_hz: (version >= 2).then_some(500.0),
                    names: vec!["timestamp".into(), "actual_q".into()],
                },
                ClientMessage::SetupInputs(vec!["input_int_register_24".into()]),
                ClientMessage::Start,
                ClientMessage::Pause,
                ClientMessage::Data {
                    recipe_id: (version >= 2).then_some(1),
                    payload: vec![0, 0, 0, 5],
                },
            ];
            for m in client {
                let (k, p) = m.encode(version);
                assert_eq!(ClientMessage::decode(k, &p, version).unwrap(), m);
            }
            let server = vec![
                ServerMessage::ProtocolVersionAccepted(true),
                ServerMessage::ControllerVersion {
                    major: 5,
                    minor: 21,
                    bugfix: 0,
                    build: 1234,
                },
                ServerMessage::OutputsSetup {
                    recipe_id: (version >= 2).then_some(1),
                    entries: vec![SetupEntry::Type(FieldType::Double), SetupEntry::NotFound],
                },
                ServerMessage::InputsSetup {
                    recipe_id: 2,
                    entries: vec![SetupEntry::InUse, SetupEntry::Type(FieldType::Int32)],
                },
                ServerMessage::StartAccepted(true),
                ServerMessage::PauseAccepted(false),
                ServerMessage::Data {
                    recipe_id: (version >= 2).then_some(1),
                    payload: vec![1, 2, 3],
                },
            ];
            for m in server {
                let (k, p) = m.encode(version);
                assert_eq!(ServerMessage::decode(k, &p, version).unwrap(), m);
            }
        }
    }

    #[test]
    fn strict_parsing_errors() {
        assert!(matches!(
            ServerMessage::decode(b'X', &[], 2),
            Err(RtdeError::UnknownType(b'X'))
        ));
        assert!(matches!(
            ServerMessage::decode(b'v', &[0; 15], 2),
            Err(RtdeError::Truncated { .. })
        ));
        assert!(matches!(
            ServerMessage::decode(b'v', &[0; 17], 2),
            Err(RtdeError::Trailing { extra: 1, .. })
        ));
        assert!(matches!(
            ServerMessage::decode(b'S', &[], 2),
            Err(RtdeError::Truncated { .. })
        ));
        assert!(matches!(
            ServerMessage::decode(b'O', b"\x01DOUBLE,FLOAT", 2),
            Err(RtdeError::UnknownFieldType(_))
        ));
        assert!(matches!(
            ServerMessage::decode(b'U', &[], 2),
            Err(RtdeError::Truncated { .. })
        ));
        assert!(matches!(
            ClientMessage::decode(b'V', &[0, 2, 0], 2),
            Err(RtdeError::Trailing { .. })
        ));
        let mut r = PacketReader::new(&[0u8, 2, b'V'][..]);
        assert!(matches!(
            r.read_packet(std::time::Duration::ZERO),
            Err(RtdeError::BadSize(2))
        ));
        let mut r = PacketReader::new(&[0u8, 10, b'V', 1][..]);
        assert!(matches!(
            r.read_packet(std::time::Duration::ZERO),
            Err(RtdeError::Closed)
        ));
        assert!(frame(b'U', &vec![0; 70_000]).is_err());
    }

    #[test]
    fn trailing_comma_is_tolerated_other_empty_names_are_not() {
        let m = ClientMessage::decode(b'I', b"input_int_register_24,", 2).unwrap();
        assert_eq!(
            m,
            ClientMessage::SetupInputs(vec!["input_int_register_24".into()])
        );
        let m = ClientMessage::decode(b'I', b"a,,b", 2).unwrap();
        assert_eq!(
            m,
            ClientMessage::SetupInputs(vec!["a".into(), String::new(), "b".into()])
        );
    }

    #[test]
    fn reader_splits_concatenated_packets() {
        let mut bytes = frame(b'S', &[1]).unwrap();
        bytes.extend(frame(b'P', &[0]).unwrap());
        let mut r = PacketReader::new(&bytes[..]);
        assert_eq!(
            r.read_packet(std::time::Duration::ZERO).unwrap(),
            (b'S', vec![1])
        );
        assert_eq!(
            r.read_packet(std::time::Duration::ZERO).unwrap(),
            (b'P', vec![0])
        );
        assert!(matches!(
            r.read_packet(std::time::Duration::ZERO),
            Err(RtdeError::Closed)
        ));
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 10_000, ..ProptestConfig::default() })]

        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..300), version in 1u16..=2) {
            let mut r = PacketReader::new(&bytes[..]);
            while let Ok((k, p)) = r.read_packet(std::time::Duration::ZERO) {
                let _ = ServerMessage::decode(k, &p, version);
                let _ = ClientMessage::decode(k, &p, version);
                let _ = decode_values(0, &FieldType::ALL, &p);
            }
        }

        #[test]
        fn arbitrary_payloads_of_every_type_never_panic(k in prop::sample::select(b"VvMUOISPX".to_vec()), p in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = ServerMessage::decode(k, &p, 2);
            let _ = ServerMessage::decode(k, &p, 1);
            let _ = ClientMessage::decode(k, &p, 2);
            let _ = ClientMessage::decode(k, &p, 1);
        }
    }
}
