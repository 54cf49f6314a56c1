//! Helpers shared by the integration tests: write a scripted session, read it back, and
//! rewrite it the way an attacker with MCAP tools (but without the session key) would.

#![allow(dead_code, missing_docs, clippy::type_complexity)]

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use audit_logs::chain::{self, GENESIS};
use audit_logs::reader::{self, Item, ReadEnd};
use audit_logs::synthetic::{self, Script};
use audit_logs::{VerifyOptions, VerifyReport, WriterOptions, topics};
use ed25519_dalek::SigningKey;
use mcap::records::MessageHeader;

pub fn session_key() -> SigningKey {
    SigningKey::from_bytes(&[11u8; 32])
}

pub fn attacker_key() -> SigningKey {
    SigningKey::from_bytes(&[66u8; 32])
}

pub fn write_small(dir: &Path, name: &str, ticks: u64) -> PathBuf {
    let path = dir.join(name);
    let opts = WriterOptions {
        chunk_size: 16 << 10,
        ..WriterOptions::default()
    };
    synthetic::write_session(&path, session_key(), &Script::small(ticks), opts)
        .expect("write session");
    path
}

pub fn check(path: &Path) -> VerifyReport {
    audit_logs::verify(path, &VerifyOptions::default()).expect("verify runs")
}

pub fn check_pinned(path: &Path) -> VerifyReport {
    let opts = VerifyOptions {
        public_key: Some(session_key().verifying_key()),
        ..VerifyOptions::default()
    };
    audit_logs::verify(path, &opts).expect("verify runs")
}

#[derive(Clone, Debug)]
pub struct Msg {
    pub header: MessageHeader,
    pub data: Vec<u8>,
    pub topic: String,
}

/// Everything in a file, for rewriting.
#[derive(Default, Clone)]
pub struct Contents {
    pub schemas: Vec<(u16, String, String, Vec<u8>)>,
    pub channels: Vec<(u16, u16, String, String, BTreeMap<String, String>)>,
    pub messages: Vec<Msg>,
    pub attachments: Vec<(u64, u64, String, String, Vec<u8>)>,
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
}

pub fn read_all(path: &Path) -> (Contents, ReadEnd) {
    let mut c = Contents::default();
    let mut topics_by_id = BTreeMap::new();
    let end = reader::read_file(path, reader::DEFAULT_RECORD_LIMIT, |item| {
        match item {
            Item::Schema {
                id,
                name,
                encoding,
                data,
            } => {
                if !c.schemas.iter().any(|s| s.0 == id) {
                    c.schemas
                        .push((id, name.into(), encoding.into(), data.to_vec()));
                }
            }
            Item::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                metadata,
            } => {
                if !c.channels.iter().any(|s| s.0 == id) {
                    topics_by_id.insert(id, topic.to_string());
                    c.channels.push((
                        id,
                        schema_id,
                        topic.into(),
                        message_encoding.into(),
                        metadata.clone(),
                    ));
                }
            }
            Item::Message { header, data } => c.messages.push(Msg {
                header,
                data: data.to_vec(),
                topic: topics_by_id
                    .get(&header.channel_id)
                    .cloned()
                    .unwrap_or_default(),
            }),
            Item::Attachment {
                log_time,
                create_time,
                name,
                media_type,
                data,
            } => c.attachments.push((
                log_time,
                create_time,
                name.into(),
                media_type.into(),
                data.to_vec(),
            )),
            Item::Metadata { name, map } => c.metadata.push((name.into(), map.clone())),
            Item::DataEnd => {}
        }
        ControlFlow::Continue(())
    })
    .expect("read");
    (c, end)
}

/// Writes `c` as a fresh, CRC-valid MCAP file (ids, sequences and times as given).
pub fn write_all(c: &Contents, path: &Path) {
    let f = std::fs::File::create(path).unwrap();
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .create(BufWriter::new(f))
        .unwrap();
    for (id, name, enc, data) in &c.schemas {
        w.add_schema_with_id(*id, name, enc, data).unwrap();
    }
    for (id, sid, topic, enc, meta) in &c.channels {
        w.add_channel_with_id(*id, *sid, topic, enc, meta).unwrap();
    }
    for (name, map) in &c.metadata {
        w.write_metadata(&mcap::records::Metadata {
            name: name.clone(),
            metadata: map.clone(),
        })
        .unwrap();
    }
    for (lt, ct, name, mt, data) in &c.attachments {
        w.attach(&mcap::Attachment {
            log_time: *lt,
            create_time: *ct,
            name: name.clone(),
            media_type: mt.clone(),
            data: std::borrow::Cow::Borrowed(data),
        })
        .unwrap();
    }
    for m in &c.messages {
        w.write_to_known_channel(&m.header, &m.data).unwrap();
    }
    w.finish().unwrap();
}

/// Recomputes every chain link (and sequence number) in message order, as an attacker would
/// after editing records. With `resign`, also replaces the public key and re-signs every
/// checkpoint and the end with that key (an attacker with a key of their own).
pub fn reseal(c: &mut Contents, resign: Option<&SigningKey>) {
    let mut head = GENESIS;
    let mut session_id = String::new();
    for (i, m) in c.messages.iter_mut().enumerate() {
        if resign.is_none()
            || ![topics::SESSION, topics::CHECKPOINT, topics::END].contains(&m.topic.as_str())
        {
            // Keep the record's bytes, replace only its link (as the writer lays it out).
            if let Some(data) = relink(&m.data, i as u64, &head) {
                m.data = data;
                m.header.sequence = i as u32;
                head = chain::record_digest(
                    m.header.channel_id,
                    m.header.sequence,
                    m.header.log_time,
                    m.header.publish_time,
                    &m.data,
                );
                continue;
            }
        }
        let mut v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        v["audit"]["seq"] = serde_json::json!(i as u64);
        v["audit"]["prev"] = serde_json::json!(chain::to_hex(&head));
        if let Some(key) = resign {
            match m.topic.as_str() {
                topics::SESSION => {
                    v["public_key"] =
                        serde_json::json!(chain::to_hex(&key.verifying_key().to_bytes()));
                }
                topics::CHECKPOINT => {
                    let msg = chain::checkpoint_message(
                        &session_id,
                        v["index"].as_u64().unwrap(),
                        i as u64,
                        v["robot_time_ns"].as_u64().unwrap(),
                        &head,
                    );
                    v["signature"] = serde_json::json!(chain::sign_hex(key, &msg));
                }
                topics::END => {
                    let msg = chain::end_message(
                        &session_id,
                        i as u64,
                        v["checkpoints"].as_u64().unwrap(),
                        v["rejected_total"].as_u64().unwrap(),
                        v["robot_time_ns"].as_u64().unwrap(),
                        v["reason"].as_str().unwrap(),
                        &head,
                    );
                    v["signature"] = serde_json::json!(chain::sign_hex(key, &msg));
                }
                _ => {}
            }
        }
        if m.topic == topics::SESSION {
            session_id = v["session_id"].as_str().unwrap().to_string();
        }
        m.data = serde_json::to_vec(&v).unwrap();
        m.header.sequence = i as u32;
        head = chain::record_digest(
            m.header.channel_id,
            m.header.sequence,
            m.header.log_time,
            m.header.publish_time,
            &m.data,
        );
    }
    if let Some(key) = resign {
        for (name, map) in &mut c.metadata {
            if name == audit_logs::SESSION_METADATA {
                map.insert(
                    "public_key".into(),
                    chain::to_hex(&key.verifying_key().to_bytes()),
                );
            }
        }
    }
}

/// Replaces the leading `{"audit":{"seq":N,"prev":"..."}` of a record, keeping the rest.
fn relink(data: &[u8], seq: u64, head: &[u8; 32]) -> Option<Vec<u8>> {
    const START: &[u8] = b"{\"audit\":{\"seq\":";
    if !data.starts_with(START) {
        return None;
    }
    let text = std::str::from_utf8(data).ok()?;
    let prev_at = text.find(",\"prev\":\"")? + 9;
    let end = prev_at + 64 + 2;
    if text.get(prev_at + 64..end)? != "\"}" {
        return None;
    }
    let mut out = format!(
        "{{\"audit\":{{\"seq\":{seq},\"prev\":\"{}\"}}",
        chain::to_hex(head)
    )
    .into_bytes();
    out.extend_from_slice(&data[end..]);
    Some(out)
}

pub fn index_of(c: &Contents, topic: &str, nth: usize) -> usize {
    c.messages
        .iter()
        .enumerate()
        .filter(|(_, m)| m.topic == topic)
        .nth(nth)
        .map(|(i, _)| i)
        .unwrap_or_else(|| panic!("no {nth}th record on {topic}"))
}

/// A filter request for `nominal` at `tick`: the probe 0.3 m up, pointing down, at rest, with
/// an identity Jacobian and the default limits.
pub fn request(
    tick: u64,
    nominal: safety_wire::Nominal,
    surface: Option<safety_qp::SurfaceSpec>,
) -> safety_wire::FilterRequest {
    let pose = safety_qp::Pose {
        position_m: [0.0, 0.0, 0.3],
        rotation_vector_rad: [std::f64::consts::PI, 0.0, 0.0],
    };
    let mut jacobian = [[0.0; 6]; 6];
    for (i, row) in jacobian.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    safety_wire::FilterRequest {
        state: safety_qp::FilterState {
            tick,
            tick_period_s: 1.0 / 15.0,
            commanded_pose: pose,
            previous_step: safety_qp::Step::default(),
            measured_pose: pose,
            measured_wrench: safety_qp::Wrench::default(),
            measurement_age_s: 0.002,
            joints: safety_qp::JointState {
                positions_rad: safety_qp::MID_BAND_JOINTS_RAD,
                jacobian,
                lower_rad: [-3.0; 6],
                upper_rad: [3.0; 6],
            },
            contact_normal: None,
            normal_bound: safety_qp::NormalBound::Exact,
            stiffness: safety_qp::StiffnessBounds::default(),
            surface,
            scanning: false,
        },
        limits: safety_qp::Limits::default(),
        settings: Default::default(),
        nominal,
    }
}
