//! `replay` re-runs the real safety filter on logged requests.

mod common;

use audit_logs::*;
use common::*;
use safety_qp::Pose;
use safety_wire::{FilterRequest, Nominal};

fn tick_for(tick: u64, req: &FilterRequest, decision: serde_json::Value) -> TickRecord {
    let mut r = synthetic::tick_record(tick);
    r.request = serde_json::to_value(req).unwrap();
    r.decision = decision;
    r.verifier = VerifierVerdict {
        passed: true,
        violations: vec![],
    };
    r
}

#[test]
fn logged_decisions_replay_identically_and_a_changed_one_is_listed() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("replay.mcap");
    let w = SessionWriter::create(
        &path,
        SessionInfo::new("r", "p"),
        session_key(),
        WriterOptions::default(),
    )
    .unwrap();
    let mut wrong_tick = None;
    for tick in 0..12u64 {
        // Safe steps, and steps far too fast that the filter must shorten.
        let scale = if tick % 3 == 0 { 0.5 } else { 1e-4 };
        let req = request(
            tick,
            Nominal::Step(vec![scale, -scale * 0.3, 0.0, 0.0, 0.0, 0.01 * tick as f64]),
            None,
        );
        let mut decision = serde_json::to_value(req.evaluate().unwrap()).unwrap();
        if tick == 7 {
            // A decision that does not follow from its inputs (a non-deterministic or buggy filter).
            decision["tick"]["limits_hash"] = serde_json::json!("0000");
            wrong_tick = Some(tick);
        }
        w.log(tick_for(tick, &req, decision)).unwrap();
    }
    let chunk_req = request(
        12,
        Nominal::Chunk(vec![
            Pose {
                position_m: [0.001, 0.0, 0.3],
                rotation_vector_rad: [std::f64::consts::PI, 0.0, 0.0],
            },
            Pose {
                position_m: [0.002, 0.0, 0.3],
                rotation_vector_rad: [std::f64::consts::PI, 0.0, 0.0],
            },
        ]),
        None,
    );
    let mut chunk = synthetic::chunk_record(0, 12);
    chunk.request = serde_json::to_value(&chunk_req).unwrap();
    // A bare ChunkDecision (without the response wrapper) is accepted.
    chunk.decision = serde_json::to_value(chunk_req.evaluate().unwrap()).unwrap()["chunk"].clone();
    w.log(chunk).unwrap();
    w.finish("end", 2_000_000_000).unwrap();

    assert_eq!(check(&path).status, VerifyStatus::Verified);
    let r = replay(&path).unwrap();
    assert_eq!(r.ticks_replayed, 12);
    assert_eq!(r.chunks_replayed, 1);
    assert_eq!(r.matched, 12, "{r:#?}");
    assert!(r.unreplayable.is_empty(), "{:#?}", r.unreplayable);
    assert_eq!(r.mismatches.len(), 1);
    assert_eq!(Some(r.mismatches[0].tick), wrong_tick);
    assert_eq!(r.mismatches[0].pointer, "/tick/limits_hash");
    assert_eq!(r.exit_code(), 3);
}

#[test]
fn records_without_a_filter_request_are_reported_unreplayable() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_small(dir.path(), "s.mcap", 20);
    let r = replay(&path).unwrap();
    // The scripted records carry illustrative, not real, filter requests.
    assert!(!r.unreplayable.is_empty());
    assert_eq!(r.matched, 0);
    assert_eq!(r.exit_code(), 3);
}
