//! The Rerun export (cargo feature `rerun`): a synthetic session and a session with real
//! safety-filter records become recordings with every kind of content.

#![cfg(feature = "rerun")]

mod common;

use std::collections::{BTreeMap, BTreeSet};

use audit_logs::rerun_export::{RerunSink, export_into, export_rrd, sdk};
use audit_logs::*;
use common::*;
use safety_qp::{Pose, SurfaceSpec};
use safety_wire::Nominal;

/// Entity paths and row counts of what reached a memory sink, read back from the Arrow
/// messages themselves (independently of the sink's own counters).
fn rows_in(storage: &sdk::sink::MemorySinkStorage) -> BTreeMap<String, u64> {
    let mut rows = BTreeMap::new();
    for msg in storage.take() {
        if let sdk::log::LogMsg::ArrowMsg(_, arrow) = msg {
            let chunk = sdk::log::Chunk::from_arrow_msg(&arrow).expect("a valid chunk");
            let path = chunk.entity_path().to_string();
            let path = path.trim_start_matches('/').to_string();
            *rows.entry(path).or_default() += chunk.num_rows() as u64;
        }
    }
    rows
}

fn memory_sink() -> (RerunSink, sdk::sink::MemorySinkStorage) {
    let (rec, storage) = sdk::RecordingStreamBuilder::new("usvla-test")
        .memory()
        .expect("memory stream");
    (RerunSink::new(rec), storage)
}

#[test]
fn a_synthetic_session_exports_to_a_non_trivial_rrd() {
    let dir = tempfile::tempdir().unwrap();
    let session = write_small(dir.path(), "s.mcap", 150);
    let out = dir.path().join("s.rrd");
    let report = export_rrd(&session, &out).unwrap();
    assert!(report.complete_file, "{report:?}");
    assert!(report.records_undecodable.is_empty(), "{report:?}");
    assert_eq!(report.records_read, summarise(&session).unwrap().records);
    assert!(report.records_exported > 1000, "{report:?}");
    assert_eq!(report.attachments_exported, 5);
    let bytes = std::fs::read(&out).unwrap();
    assert_eq!(bytes.len() as u64, report.rrd_bytes);
    // 150 ticks of three small images alone are 150 * (768 + 2 * 576) bytes.
    assert!(
        report.rrd_bytes > 150 * (768 + 2 * 576),
        "{}",
        report.rrd_bytes
    );
    for entity in [
        "world",
        "world/tcp",
        "world/tcp/probe",
        "world/tcp_force",
        "world/command",
        "world/command_path/00000",
        "world/chunk/nominal",
        "world/chunk/filtered",
        "world/frames/base/probe/pose",
        "world/tf/base/tcp",
        "camera/ultrasound",
        "camera/side",
        "camera/wrist",
        "robot/force_n",
        "robot/torque_n_m",
        "robot/q_rad",
        "robot/modes",
        "tick/force_n",
        "tick/tilt_deg",
        "tick/surface_distance_m",
        "supervisor/state",
        "supervisor/outcome",
        "supervisor/interventions",
        "supervisor/chunk",
        "log/supervisor",
        "log/operator",
        "log/faults",
        "log/chunks",
        "log/audit",
        "session",
        "attachments/limits.toml",
    ] {
        assert!(
            report.rows_per_entity.contains_key(entity),
            "{entity} missing from {:?}",
            report.rows_per_entity.keys().collect::<Vec<_>>()
        );
    }
    assert_eq!(report.rows_per_entity["camera/ultrasound"], 150);
    assert_eq!(report.rows_per_entity["tick/force_n"], 150);
    // Two transitions; the ticks' states agree with them, so they add no lane changes.
    assert_eq!(report.rows_per_entity["supervisor/state"], 2);
    // Refusing to overwrite, and a missing session, are one-line errors.
    for e in [
        export_rrd(&session, &out).unwrap_err(),
        export_rrd(&dir.path().join("none.mcap"), &dir.path().join("n.rrd")).unwrap_err(),
    ] {
        assert!(!e.to_string().contains('\n'), "{e}");
    }
}

#[test]
fn what_the_sink_counts_is_what_reaches_the_stream() {
    let dir = tempfile::tempdir().unwrap();
    let session = write_small(dir.path(), "s.mcap", 40);
    let (mut sink, storage) = memory_sink();
    let result = export_into(&session, &mut sink).unwrap();
    assert!(result.undecodable.is_empty());
    assert!(result.exported > 0 && result.exported <= result.read);
    let counted = sink.rows_per_entity().clone();
    sink.finish().unwrap();
    let received = rows_in(&storage);
    for (entity, n) in &counted {
        // The recording's own properties are extra; every entity we logged arrived in full.
        assert_eq!(received.get(entity), Some(n), "{entity}");
    }
    assert!(received["camera/ultrasound"] == 40);
}

#[test]
fn real_filter_records_show_margins_surface_and_both_chunk_trajectories() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("real.mcap");
    let w = SessionWriter::create(
        &path,
        SessionInfo::new("real", "subject-2"),
        session_key(),
        WriterOptions::default(),
    )
    .unwrap();
    let surface = SurfaceSpec::HeightMap {
        origin_m: [-0.2, -0.2],
        spacing_m: 0.05,
        nx: 9,
        ny: 9,
        heights_m: (0..81).map(|i| 0.1 + 0.001 * (i % 9) as f64).collect(),
    };
    for tick in 0..6u64 {
        let scale = if tick % 2 == 0 { 0.5 } else { 1e-4 };
        let req = request(
            tick,
            Nominal::Step(vec![scale, 0.0, 0.0, 0.0, 0.0, 0.0]),
            Some(surface.clone()),
        );
        let mut record = synthetic::tick_record(tick);
        record.request = serde_json::to_value(&req).unwrap();
        record.decision = serde_json::to_value(req.evaluate().unwrap()).unwrap();
        w.log(record).unwrap();
    }
    let poses: Vec<Pose> = (1..=5)
        .map(|k| Pose {
            position_m: [0.01 * k as f64, 0.0, 0.3],
            rotation_vector_rad: [std::f64::consts::PI, 0.0, 0.0],
        })
        .collect();
    let chunk_req = request(6, Nominal::Chunk(poses), None);
    let mut chunk = synthetic::chunk_record(0, 6);
    chunk.request = serde_json::to_value(&chunk_req).unwrap();
    chunk.decision = serde_json::to_value(chunk_req.evaluate().unwrap()).unwrap();
    w.log(chunk).unwrap();
    w.finish("end", 1_000_000_000).unwrap();

    let (mut sink, storage) = memory_sink();
    export_into(&path, &mut sink).unwrap();
    let counted = sink.rows_per_entity().clone();
    sink.finish().unwrap();
    let received = rows_in(&storage);
    let keys: BTreeSet<&str> = received.keys().map(String::as_str).collect();
    // The surface is logged once (it did not change), both trajectories once.
    assert_eq!(counted["world/body_surface"], 1);
    assert_eq!(counted["world/chunk/nominal"], 1);
    assert_eq!(counted["world/chunk/filtered"], 1);
    for family in ["speed", "workspace", "joints"] {
        assert!(
            keys.contains(format!("margins/qp/{family}").as_str()),
            "{keys:?}"
        );
        assert!(
            keys.contains(format!("margins/chunk/{family}").as_str()),
            "{keys:?}"
        );
    }
    assert!(
        keys.iter().any(|k| k.starts_with("margins/verifier/")),
        "{keys:?}"
    );
    assert_eq!(received["world/body_surface"], 1);
}
