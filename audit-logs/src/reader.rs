//! A streaming MCAP reader that validates every CRC, caps record lengths and reports (never
//! panics on) corrupt or truncated input.
//!
//! It reads the file front to back with the `mcap` crate's sans-I/O linear reader, with chunk
//! CRCs checked before any record of a chunk is yielded, the data and summary section CRCs
//! checked, attachment CRCs checked here, and nothing allowed after the end magic.

use std::collections::BTreeMap;
use std::io::Read;
use std::ops::ControlFlow;
use std::path::Path;

use mcap::records::{MessageHeader, Record};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::AuditError;

/// Default cap on one record's length (and on a chunk's compressed and uncompressed length).
pub const DEFAULT_RECORD_LIMIT: usize = 64 << 20;

/// One record of the file, as the reader hands it to the visitor.
#[derive(Debug)]
pub enum Item<'a> {
    /// A schema record.
    Schema {
        /// Schema id.
        id: u16,
        /// Name.
        name: &'a str,
        /// Encoding.
        encoding: &'a str,
        /// Data.
        data: &'a [u8],
    },
    /// A channel record.
    Channel {
        /// Channel id.
        id: u16,
        /// Schema id.
        schema_id: u16,
        /// Topic.
        topic: &'a str,
        /// Message encoding.
        message_encoding: &'a str,
        /// Channel metadata.
        metadata: &'a BTreeMap<String, String>,
    },
    /// A message record.
    Message {
        /// Header (channel, sequence, times).
        header: MessageHeader,
        /// Data.
        data: &'a [u8],
    },
    /// An attachment record whose CRC has been checked.
    Attachment {
        /// Log time.
        log_time: u64,
        /// Create time.
        create_time: u64,
        /// Name.
        name: &'a str,
        /// Media type.
        media_type: &'a str,
        /// Content.
        data: &'a [u8],
    },
    /// A metadata record.
    Metadata {
        /// Name.
        name: &'a str,
        /// Key-value pairs.
        map: &'a BTreeMap<String, String>,
    },
    /// The data section ended (a `DataEnd` record with a valid CRC).
    DataEnd,
}

/// How reading ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ReadEnd {
    /// The whole file was read: every CRC held and it ends with the MCAP magic.
    Complete,
    /// The file ends in the middle of a record or before its footer.
    Truncated {
        /// Bytes in the file.
        file_bytes: u64,
    },
    /// The file is corrupt at or before `at_byte` (a CRC, a length, a record or the magic).
    Corrupt {
        /// Bytes consumed from the file when the problem was found.
        at_byte: u64,
        /// What was wrong.
        reason: String,
    },
    /// The visitor asked to stop.
    Stopped,
}

/// Reads `path`, calling `visit` for each record in file order.
pub fn read_file(
    path: &Path,
    record_limit: usize,
    visit: impl FnMut(Item<'_>) -> ControlFlow<()>,
) -> Result<ReadEnd, AuditError> {
    let file = std::fs::File::open(path).map_err(|e| AuditError::io(path, e))?;
    read_stream(file, record_limit, visit).map_err(|e| AuditError::io(path, e))
}

/// Reads an MCAP stream, calling `visit` for each record. Only I/O errors of `source` are
/// `Err`; anything wrong with the content is reported in the [`ReadEnd`].
pub fn read_stream(
    mut source: impl Read,
    record_limit: usize,
    mut visit: impl FnMut(Item<'_>) -> ControlFlow<()>,
) -> std::io::Result<ReadEnd> {
    let options = LinearReaderOptions::default()
        .with_prevalidate_chunk_crcs(true)
        .with_validate_data_section_crc(true)
        .with_validate_summary_section_crc(true)
        .with_check_finishes_after_end_magic(true)
        .with_record_length_limit(record_limit);
    let mut reader = LinearReader::new_with_options(options);
    let mut consumed: u64 = 0;
    let mut at_eof = false;
    let corrupt = |at_byte: u64, reason: String| Ok(ReadEnd::Corrupt { at_byte, reason });
    loop {
        let event = match reader.next_event() {
            None => return Ok(ReadEnd::Complete),
            Some(Err(mcap::McapError::UnexpectedEof)) if at_eof => {
                return Ok(ReadEnd::Truncated {
                    file_bytes: consumed,
                });
            }
            Some(Err(e)) => return corrupt(consumed, e.to_string()),
            Some(Ok(ev)) => ev,
        };
        match event {
            LinearReadEvent::ReadRequest(need) => {
                let want = need.clamp(1, 1 << 20);
                let buf = reader.insert(want);
                let n = loop {
                    match source.read(buf) {
                        Ok(n) => break n,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                        Err(e) => return Err(e),
                    }
                };
                if n == 0 {
                    at_eof = true;
                }
                consumed += n as u64;
                reader.notify_read(n);
            }
            LinearReadEvent::Record { opcode, data } => {
                let record = match mcap::parse_record(opcode, data) {
                    Ok(r) => r,
                    Err(e) => {
                        return corrupt(consumed, format!("record opcode {opcode:#04x}: {e}"));
                    }
                };
                let flow = match &record {
                    Record::Schema { header, data } => visit(Item::Schema {
                        id: header.id,
                        name: &header.name,
                        encoding: &header.encoding,
                        data,
                    }),
                    Record::Channel(c) => visit(Item::Channel {
                        id: c.id,
                        schema_id: c.schema_id,
                        topic: &c.topic,
                        message_encoding: &c.message_encoding,
                        metadata: &c.metadata,
                    }),
                    Record::Message { header, data } => visit(Item::Message {
                        header: *header,
                        data,
                    }),
                    Record::Attachment {
                        header,
                        data: content,
                        crc,
                    } => {
                        // The CRC covers the whole record body before the CRC field.
                        let body = &data[..data.len().saturating_sub(4)];
                        let calculated = crc32fast::hash(body);
                        if *crc == 0 {
                            return corrupt(
                                consumed,
                                format!("attachment {:?} has no CRC", header.name),
                            );
                        }
                        if calculated != *crc {
                            return corrupt(
                                consumed,
                                format!(
                                    "attachment {:?} CRC failed (expected {crc:08X}, got {calculated:08X})",
                                    header.name
                                ),
                            );
                        }
                        visit(Item::Attachment {
                            log_time: header.log_time,
                            create_time: header.create_time,
                            name: &header.name,
                            media_type: &header.media_type,
                            data: content,
                        })
                    }
                    Record::Metadata(m) => visit(Item::Metadata {
                        name: &m.name,
                        map: &m.metadata,
                    }),
                    Record::DataEnd(d) => {
                        if d.data_section_crc == 0 {
                            return corrupt(consumed, "data section has no CRC".into());
                        }
                        visit(Item::DataEnd)
                    }
                    Record::Footer(f) => {
                        if f.summary_crc == 0 {
                            return corrupt(consumed, "summary section has no CRC".into());
                        }
                        ControlFlow::Continue(())
                    }
                    _ => ControlFlow::Continue(()),
                };
                if flow.is_break() {
                    return Ok(ReadEnd::Stopped);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn count(bytes: &[u8]) -> ReadEnd {
        read_stream(bytes, 1 << 16, |_| ControlFlow::Continue(())).unwrap()
    }

    #[test]
    fn empty_and_magic_only_are_truncated() {
        assert!(matches!(
            count(b""),
            ReadEnd::Truncated { .. } | ReadEnd::Corrupt { .. }
        ));
        assert!(matches!(count(mcap::MAGIC), ReadEnd::Truncated { .. }));
        assert!(matches!(
            count(b"not an mcap file at all"),
            ReadEnd::Corrupt { .. }
        ));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]
        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..4096)) {
            let _ = count(&bytes);
        }

        #[test]
        fn arbitrary_bytes_after_magic_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..4096)) {
            let mut b = mcap::MAGIC.to_vec();
            b.extend_from_slice(&bytes);
            prop_assert_ne!(count(&b), ReadEnd::Complete);
        }
    }
}
