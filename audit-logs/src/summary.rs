//! `usvla audit summary`: what happened in a session, as JSON.
//!
//! The summary reads the records as they are; it does not judge integrity (that is `verify`).
//! It reads as far as the file is readable and says whether it got to the end.

use std::collections::{BTreeMap, HashMap};
use std::ops::ControlFlow;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::AuditError;
use crate::reader::{self, Item, ReadEnd};
use crate::records::*;

/// A fault as listed in the summary.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FaultSummary {
    /// Robot time, ns.
    pub robot_time_ns: u64,
    /// Source component.
    pub source: String,
    /// Code.
    pub code: String,
    /// Message.
    pub message: String,
}

/// An attachment as listed in the summary.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AttachmentSummary {
    /// Name.
    pub name: String,
    /// Media type.
    pub media_type: String,
    /// Size.
    pub size_bytes: u64,
    /// Hex SHA-256.
    pub sha256: String,
}

/// Result of [`summarise`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionSummary {
    /// Session id.
    pub session_id: Option<String>,
    /// Subject pseudonym.
    pub subject_pseudonym: Option<String>,
    /// UTC start.
    pub utc_start: Option<String>,
    /// Software version.
    pub software_version: Option<String>,
    /// Policy identity.
    pub policy: Option<PolicyIdentity>,
    /// Limits hash from the session start.
    pub limits_sha256: Option<String>,
    /// Robot time of the first and last record, ns.
    pub robot_time_first_ns: Option<u64>,
    /// Robot time of the last record, ns.
    pub robot_time_last_ns: Option<u64>,
    /// Duration in robot time, s.
    pub duration_s: f64,
    /// Records read.
    pub records: u64,
    /// Records per topic.
    pub records_per_topic: BTreeMap<String, u64>,
    /// Ticks.
    pub ticks: u64,
    /// Chunks received.
    pub chunks: u64,
    /// Chunks rejected.
    pub chunks_rejected: u64,
    /// Ticks on which the safety filter changed the nominal step.
    pub interventions: u64,
    /// Interventions by constraint.
    pub interventions_per_constraint: BTreeMap<String, u64>,
    /// Ticks that sent a fallback.
    pub fallbacks: u64,
    /// Fallbacks by reason.
    pub fallbacks_per_reason: BTreeMap<String, u64>,
    /// Ticks whose verifier verdict failed.
    pub verifier_rejections: u64,
    /// Largest contact force along the probe axis, N.
    pub max_force_n: Option<f64>,
    /// Smallest probe-to-surface distance, m.
    pub min_surface_distance_m: Option<f64>,
    /// Largest tilt, degrees.
    pub max_tilt_deg: Option<f64>,
    /// Robot time spent in each supervisor state, s.
    pub time_per_state_s: BTreeMap<String, f64>,
    /// State transitions.
    pub state_transitions: u64,
    /// Operator actions.
    pub operator_actions: u64,
    /// Faults.
    pub faults: Vec<FaultSummary>,
    /// Attachments.
    pub attachments: Vec<AttachmentSummary>,
    /// Checkpoints.
    pub checkpoints: u64,
    /// Records refused by the writer.
    pub rejected_records: u64,
    /// Session end reason, if the session end was read.
    pub end_reason: Option<String>,
    /// Whether the whole file was readable.
    pub complete_file: bool,
    /// Why not, if not.
    pub read_problem: Option<String>,
}

fn fmax(a: Option<f64>, b: f64) -> Option<f64> {
    if !b.is_finite() {
        return a;
    }
    Some(a.map_or(b, |a| a.max(b)))
}

fn fmin(a: Option<f64>, b: f64) -> Option<f64> {
    if !b.is_finite() {
        return a;
    }
    Some(a.map_or(b, |a| a.min(b)))
}

/// Summarises a session file. `Err` only when it cannot be opened or read.
pub fn summarise(path: &Path) -> Result<SessionSummary, AuditError> {
    let mut s = SessionSummary {
        session_id: None,
        subject_pseudonym: None,
        utc_start: None,
        software_version: None,
        policy: None,
        limits_sha256: None,
        robot_time_first_ns: None,
        robot_time_last_ns: None,
        duration_s: 0.0,
        records: 0,
        records_per_topic: BTreeMap::new(),
        ticks: 0,
        chunks: 0,
        chunks_rejected: 0,
        interventions: 0,
        interventions_per_constraint: BTreeMap::new(),
        fallbacks: 0,
        fallbacks_per_reason: BTreeMap::new(),
        verifier_rejections: 0,
        max_force_n: None,
        min_surface_distance_m: None,
        max_tilt_deg: None,
        time_per_state_s: BTreeMap::new(),
        state_transitions: 0,
        operator_actions: 0,
        faults: Vec::new(),
        attachments: Vec::new(),
        checkpoints: 0,
        rejected_records: 0,
        end_reason: None,
        complete_file: false,
        read_problem: None,
    };
    let mut channels: HashMap<u16, String> = HashMap::new();
    let mut transitions: Vec<StateTransition> = Vec::new();
    let mut first_tick_state: Option<(u64, String)> = None;
    let end = reader::read_file(path, reader::DEFAULT_RECORD_LIMIT, |item| {
        match item {
            Item::Channel { id, topic, .. } => {
                channels.insert(id, topic.to_string());
            }
            Item::Message { header, data } => {
                let topic = channels
                    .get(&header.channel_id)
                    .cloned()
                    .unwrap_or_default();
                s.records += 1;
                *s.records_per_topic.entry(topic.clone()).or_insert(0) += 1;
                let t = header.log_time;
                s.robot_time_first_ns = Some(s.robot_time_first_ns.map_or(t, |f| f.min(t)));
                s.robot_time_last_ns = Some(s.robot_time_last_ns.map_or(t, |l| l.max(t)));
                match topic.as_str() {
                    topics::SESSION => {
                        if let Ok(st) = serde_json::from_slice::<SessionStart>(data) {
                            s.session_id = Some(st.session_id);
                            s.subject_pseudonym = Some(st.subject_pseudonym);
                            s.utc_start = Some(st.utc_start);
                            s.software_version = Some(st.software_version);
                            s.policy = st.policy;
                            s.limits_sha256 = st.limits_sha256;
                        }
                    }
                    topics::TICK => {
                        if let Ok(tk) = serde_json::from_slice::<TickRecord>(data) {
                            s.ticks += 1;
                            if first_tick_state.is_none() {
                                first_tick_state =
                                    Some((tk.robot_time_ns, tk.supervisor_state.clone()));
                            }
                            if !tk.interventions.is_empty() {
                                s.interventions += 1;
                                for c in &tk.interventions {
                                    *s.interventions_per_constraint
                                        .entry(c.clone())
                                        .or_insert(0) += 1;
                                }
                            }
                            if let TickOutcome::Fallback { reason, .. } = &tk.outcome {
                                s.fallbacks += 1;
                                *s.fallbacks_per_reason.entry(reason.clone()).or_insert(0) += 1;
                            }
                            if !tk.verifier.passed {
                                s.verifier_rejections += 1;
                            }
                            s.max_force_n = fmax(s.max_force_n, tk.measured.force_n);
                            if let Some(d) = tk.measured.surface_distance_m {
                                s.min_surface_distance_m = fmin(s.min_surface_distance_m, d);
                            }
                            s.max_tilt_deg =
                                fmax(s.max_tilt_deg, tk.measured.tilt_rad.to_degrees());
                        }
                    }
                    topics::CHUNK => {
                        if let Ok(c) = serde_json::from_slice::<ChunkRecord>(data) {
                            s.chunks += 1;
                            if !c.accepted {
                                s.chunks_rejected += 1;
                            }
                        }
                    }
                    topics::STATE => {
                        if let Ok(st) = serde_json::from_slice::<StateTransition>(data) {
                            s.state_transitions += 1;
                            transitions.push(st);
                        }
                    }
                    topics::OPERATOR => s.operator_actions += 1,
                    topics::FAULT => {
                        if let Ok(f) = serde_json::from_slice::<FaultRecord>(data) {
                            s.faults.push(FaultSummary {
                                robot_time_ns: f.robot_time_ns,
                                source: f.source,
                                code: f.code,
                                message: f.message,
                            });
                        }
                    }
                    topics::ATTACHMENT => {
                        if let Ok(a) = serde_json::from_slice::<AttachmentInfo>(data) {
                            s.attachments.push(AttachmentSummary {
                                name: a.name,
                                media_type: a.media_type,
                                size_bytes: a.size_bytes,
                                sha256: a.sha256,
                            });
                        }
                    }
                    topics::CHECKPOINT => s.checkpoints += 1,
                    topics::GAP => {
                        if let Ok(g) = serde_json::from_slice::<Gap>(data) {
                            s.rejected_records = g.rejected_total;
                        }
                    }
                    topics::END => {
                        if let Ok(e) = serde_json::from_slice::<SessionEnd>(data) {
                            s.end_reason = Some(e.reason);
                        }
                    }
                    _ => {}
                }
            }
            _ => {}
        }
        ControlFlow::Continue(())
    })?;
    match end {
        ReadEnd::Complete | ReadEnd::Stopped => s.complete_file = true,
        ReadEnd::Truncated { file_bytes } => {
            s.read_problem = Some(format!("truncated after {file_bytes} bytes"))
        }
        ReadEnd::Corrupt { at_byte, reason } => {
            s.read_problem = Some(format!("corrupt near byte {at_byte}: {reason}"))
        }
    }
    if let (Some(a), Some(b)) = (s.robot_time_first_ns, s.robot_time_last_ns) {
        s.duration_s = (b - a) as f64 * 1e-9;
    }
    // Time per state: from each transition to the next; before the first, the state it left
    // (or the first tick's state); after the last, until the last record.
    transitions.sort_by_key(|t| t.robot_time_ns);
    let start = s.robot_time_first_ns.unwrap_or(0);
    let stop = s.robot_time_last_ns.unwrap_or(start);
    let mut cursor = (
        start,
        transitions
            .first()
            .map(|t| t.from.clone())
            .or(first_tick_state.map(|f| f.1)),
    );
    for t in &transitions {
        if let Some(state) = &cursor.1 {
            let dt = t.robot_time_ns.saturating_sub(cursor.0) as f64 * 1e-9;
            *s.time_per_state_s.entry(state.clone()).or_insert(0.0) += dt;
        }
        cursor = (t.robot_time_ns.max(cursor.0), Some(t.to.clone()));
    }
    if let Some(state) = cursor.1 {
        *s.time_per_state_s.entry(state).or_insert(0.0) +=
            stop.saturating_sub(cursor.0) as f64 * 1e-9;
    }
    Ok(s)
}
