//! `usvla audit replay`: re-runs the safety filter on every logged tick and chunk request and
//! compares the result with the logged decision, bit for bit (every float by its exact
//! round-trip text; wall-clock solve times excluded), using `safety_wire::replay`.
//!
//! A logged decision is the `safety_wire::FilterResponse` JSON (`{"tick": {...}}` or
//! `{"chunk": {...}}`, as `usvla safety filter` prints it); a bare `Decision` or
//! `ChunkDecision` object is accepted too and wrapped according to the request's nominal kind.

use std::ops::ControlFlow;
use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::AuditError;
use crate::reader::{self, Item, ReadEnd};
use crate::records::topics;

/// One logged decision that replay did not reproduce, or could not replay.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayIssue {
    /// Chain position of the record.
    pub record: u64,
    /// `tick` or `chunk`.
    pub kind: String,
    /// Tick number (of the tick, or of the chunk's observation).
    pub tick: u64,
    /// JSON pointer of the first difference, or empty when the record could not be replayed.
    pub pointer: String,
    /// Logged value at the pointer (or the reason it could not be replayed).
    pub logged: Value,
    /// Replayed value at the pointer.
    pub replayed: Value,
}

/// Result of [`replay`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayReport {
    /// The file.
    pub file: String,
    /// Tick decisions replayed.
    pub ticks_replayed: u64,
    /// Chunk decisions replayed.
    pub chunks_replayed: u64,
    /// Replayed decisions identical to the logged ones.
    pub matched: u64,
    /// Records whose filter did not run (decision null), not replayed.
    pub not_run: u64,
    /// Decisions that differ from their replay.
    pub mismatches: Vec<ReplayIssue>,
    /// Records that could not be replayed (request unreadable, limits invalid).
    pub unreplayable: Vec<ReplayIssue>,
    /// Whether the whole file was readable.
    pub complete_file: bool,
    /// Why not, if not.
    pub read_problem: Option<String>,
}

impl ReplayReport {
    /// Exit code: 0 every decision reproduced, 3 a mismatch or an unreplayable record,
    /// 4 nothing to replay or the file could not be read to its end.
    pub fn exit_code(&self) -> i32 {
        if !self.mismatches.is_empty() || !self.unreplayable.is_empty() {
            3
        } else if self.matched == 0 || !self.complete_file {
            4
        } else {
            0
        }
    }
}

#[derive(Deserialize)]
struct Logged {
    #[serde(default)]
    tick: Option<u64>,
    #[serde(default)]
    obs_tick: Option<u64>,
    request: Value,
    decision: Value,
}

fn wrap(decision: Value, request: &safety_wire::FilterRequest) -> Value {
    let tag = match request.nominal {
        safety_wire::Nominal::Step(_) => "tick",
        safety_wire::Nominal::Chunk(_) => "chunk",
    };
    match &decision {
        Value::Object(m) if m.len() == 1 && (m.contains_key("tick") || m.contains_key("chunk")) => {
            decision
        }
        _ => serde_json::json!({ tag: decision }),
    }
}

/// Replays every tick and chunk decision of a session file. `Err` only when it cannot be read.
pub fn replay(path: &Path) -> Result<ReplayReport, AuditError> {
    let mut report = ReplayReport {
        file: path.display().to_string(),
        ticks_replayed: 0,
        chunks_replayed: 0,
        matched: 0,
        not_run: 0,
        mismatches: Vec::new(),
        unreplayable: Vec::new(),
        complete_file: false,
        read_problem: None,
    };
    let mut channels = std::collections::HashMap::new();
    let mut n: u64 = 0;
    let end = reader::read_file(path, reader::DEFAULT_RECORD_LIMIT, |item| {
        match item {
            Item::Channel { id, topic, .. } => {
                channels.insert(id, topic.to_string());
            }
            Item::Message { header, data } => {
                let record = n;
                n += 1;
                let kind = match channels.get(&header.channel_id).map(String::as_str) {
                    Some(topics::TICK) => "tick",
                    Some(topics::CHUNK) => "chunk",
                    _ => return ControlFlow::Continue(()),
                };
                let issue = |tick: u64, reason: String| ReplayIssue {
                    record,
                    kind: kind.to_string(),
                    tick,
                    pointer: String::new(),
                    logged: Value::String(reason),
                    replayed: Value::Null,
                };
                let logged: Logged = match serde_json::from_slice(data) {
                    Ok(l) => l,
                    Err(e) => {
                        report
                            .unreplayable
                            .push(issue(0, format!("record unreadable: {e}")));
                        return ControlFlow::Continue(());
                    }
                };
                let tick = logged.tick.or(logged.obs_tick).unwrap_or(0);
                if logged.decision.is_null() {
                    report.not_run += 1;
                    return ControlFlow::Continue(());
                }
                let request: safety_wire::FilterRequest =
                    match serde_json::from_value(logged.request) {
                        Ok(r) => r,
                        Err(e) => {
                            report.unreplayable.push(issue(
                                tick,
                                format!("request is not a safety filter request: {e}"),
                            ));
                            return ControlFlow::Continue(());
                        }
                    };
                if kind == "tick" {
                    report.ticks_replayed += 1;
                } else {
                    report.chunks_replayed += 1;
                }
                let logged_decision = wrap(logged.decision, &request);
                match safety_wire::replay(&request, &logged_decision) {
                    Ok(None) => report.matched += 1,
                    Ok(Some(m)) => report.mismatches.push(ReplayIssue {
                        record,
                        kind: kind.to_string(),
                        tick,
                        pointer: m.pointer,
                        logged: m.logged,
                        replayed: m.replayed,
                    }),
                    Err(e) => report
                        .unreplayable
                        .push(issue(tick, format!("limits refused: {e}"))),
                }
            }
            _ => {}
        }
        ControlFlow::Continue(())
    })?;
    match end {
        ReadEnd::Complete | ReadEnd::Stopped => report.complete_file = true,
        ReadEnd::Truncated { file_bytes } => {
            report.read_problem = Some(format!("truncated after {file_bytes} bytes"))
        }
        ReadEnd::Corrupt { at_byte, reason } => {
            report.read_problem = Some(format!("corrupt near byte {at_byte}: {reason}"))
        }
    }
    Ok(report)
}
