//! Round trip, tamper matrix, truncation and recovery of session files.

mod common;

use std::collections::BTreeMap;

use audit_logs::reader::ReadEnd;
use audit_logs::synthetic::{self, Script};
use audit_logs::*;
use common::*;

#[test]
fn clean_session_verifies_and_every_record_type_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let ticks = 120;
    let path = write_small(dir.path(), "s.mcap", ticks);
    let r = check_pinned(&path);
    assert_eq!(r.status, VerifyStatus::Verified, "{r:#?}");
    assert_eq!(r.status.exit_code(), 0);
    assert!(r.key_pinned && r.session_end && !r.truncated);
    assert_eq!(r.ticks, ticks);
    assert_eq!((r.first_tick, r.last_tick), (Some(0), Some(ticks - 1)));
    assert_eq!(r.attachments, 5);
    assert_eq!(r.signed_records, r.records);
    // 8 s of robot time: at least one checkpoint per second.
    assert!(r.checkpoints >= 8, "{} checkpoints", r.checkpoints);

    let (c, end) = read_all(&path);
    assert_eq!(end, ReadEnd::Complete);
    let script = Script::small(ticks);
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    for m in &c.messages {
        *seen.entry(m.topic.clone()).or_default() += 1;
        let n = seen[&m.topic] - 1;
        match m.topic.as_str() {
            topics::TICK => {
                let e: Envelope<TickRecord> = serde_json::from_slice(&m.data).unwrap();
                assert_eq!(e.body, synthetic::tick_record(n as u64));
            }
            topics::CHUNK => {
                let e: Envelope<ChunkRecord> = serde_json::from_slice(&m.data).unwrap();
                assert_eq!(e.body, synthetic::chunk_record(n as u64, n as u64 * 10));
            }
            topics::ROBOT_STATE => {
                let e: Envelope<RobotStateRecord> = serde_json::from_slice(&m.data).unwrap();
                let tick = n as u64 / script.states_per_tick;
                let k = n as u64 % script.states_per_tick;
                let t = synthetic::tick_time_ns(tick)
                    + k * synthetic::tick_time_ns(1) / script.states_per_tick;
                assert_eq!(e.body, synthetic::robot_state(t));
            }
            "/camera/ultrasound" => {
                let e: Envelope<RawImage> = serde_json::from_slice(&m.data).unwrap();
                let t = synthetic::tick_time_ns(n as u64);
                assert_eq!(e.body, synthetic::image(32, 24, 1, t, "ultrasound", 1));
            }
            "/camera/side" => drop(serde_json::from_slice::<Envelope<RawImage>>(&m.data).unwrap()),
            "/probe/pose" => {
                drop(serde_json::from_slice::<Envelope<PoseInFrame>>(&m.data).unwrap())
            }
            "/tf" => drop(serde_json::from_slice::<Envelope<FrameTransform>>(&m.data).unwrap()),
            topics::LOG => drop(serde_json::from_slice::<Envelope<LogLine>>(&m.data).unwrap()),
            topics::STATE => {
                drop(serde_json::from_slice::<Envelope<StateTransition>>(&m.data).unwrap())
            }
            topics::OPERATOR => {
                drop(serde_json::from_slice::<Envelope<OperatorAction>>(&m.data).unwrap())
            }
            topics::FAULT => {
                drop(serde_json::from_slice::<Envelope<FaultRecord>>(&m.data).unwrap())
            }
            topics::SESSION => {
                let e: Envelope<SessionStart> = serde_json::from_slice(&m.data).unwrap();
                assert_eq!(e.body.subject_pseudonym, "subject-0001");
                assert_eq!(
                    e.body.public_key,
                    chain::to_hex(&session_key().verifying_key().to_bytes())
                );
            }
            _ => {}
        }
    }
    assert_eq!(seen[topics::TICK], ticks as usize);
    assert_eq!(seen["/camera/wrist"], ticks as usize);
    assert_eq!(seen[topics::END], 1);
    assert_eq!(c.attachments.len(), 5);
    let names: Vec<&str> = c.attachments.iter().map(|a| a.2.as_str()).collect();
    assert_eq!(
        names,
        [
            "config.toml",
            "policy-manifest.toml",
            "ur7e.urdf",
            "control.script",
            "limits.toml"
        ]
    );
    let meta = &c
        .metadata
        .iter()
        .find(|m| m.0 == SESSION_METADATA)
        .unwrap()
        .1;
    assert_eq!(meta["subject_pseudonym"], "subject-0001");
    assert!(meta["utc_start"].ends_with('Z'));
    // Every channel has a JSON schema.
    assert!(
        c.schemas
            .iter()
            .all(|s| s.2 == "jsonschema"
                && serde_json::from_slice::<serde_json::Value>(&s.3).is_ok())
    );
    let raw = c
        .schemas
        .iter()
        .find(|s| s.1 == "foxglove.RawImage")
        .unwrap();
    let raw: serde_json::Value = serde_json::from_slice(&raw.3).unwrap();
    assert_eq!(
        raw["properties"]["data"]["contentEncoding"], "base64",
        "{raw}"
    );
    assert_eq!(
        raw["properties"]["audit"]["$ref"], "#/$defs/ChainLink",
        "{raw}"
    );
}

#[test]
fn summary_reports_what_happened() {
    let dir = tempfile::tempdir().unwrap();
    let ticks = 120;
    let path = write_small(dir.path(), "s.mcap", ticks);
    let s = summarise(&path).unwrap();
    let recs: Vec<TickRecord> = (0..ticks).map(synthetic::tick_record).collect();
    assert!(s.complete_file);
    assert_eq!(s.ticks, ticks);
    assert_eq!(s.chunks, 12);
    assert_eq!(s.chunks_rejected, 1);
    assert_eq!(
        s.fallbacks,
        recs.iter()
            .filter(|r| matches!(r.outcome, TickOutcome::Fallback { .. }))
            .count() as u64
    );
    assert_eq!(s.fallbacks_per_reason["qp_timeout"], s.fallbacks);
    assert_eq!(
        s.interventions,
        recs.iter().filter(|r| !r.interventions.is_empty()).count() as u64
    );
    let speed = recs
        .iter()
        .filter(|r| r.interventions.iter().any(|c| c == "speed"))
        .count() as u64;
    assert_eq!(s.interventions_per_constraint["speed"], speed);
    let fmax = recs
        .iter()
        .map(|r| r.measured.force_n)
        .fold(f64::MIN, f64::max);
    assert_eq!(s.max_force_n, Some(fmax));
    let dmin = recs
        .iter()
        .filter_map(|r| r.measured.surface_distance_m)
        .fold(f64::MAX, f64::min);
    assert_eq!(s.min_surface_distance_m, Some(dmin));
    assert!(s.max_tilt_deg.unwrap() > 11.0 && s.max_tilt_deg.unwrap() < 17.3);
    assert_eq!(s.faults.len(), 1);
    assert_eq!(s.policy.as_ref().unwrap().name, "expert");
    assert!(s.limits_sha256.is_some());
    assert_eq!(s.end_reason.as_deref(), Some("scripted end"));
    // approach from tick 0 to tick 30 (2 s), scanning after.
    assert!(
        (s.time_per_state_s["approach"] - 2.0).abs() < 1e-9,
        "{:?}",
        s.time_per_state_s
    );
    assert!(s.time_per_state_s["scanning"] > 5.0);
    assert!((s.duration_s - 8.0).abs() < 0.01, "{}", s.duration_s);
}

fn flipped(bytes: &[u8], at: usize, mask: u8) -> Vec<u8> {
    let mut b = bytes.to_vec();
    b[at] ^= mask;
    b
}

#[test]
fn a_flipped_byte_anywhere_is_detected() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_small(dir.path(), "s.mcap", 45);
    let bytes = std::fs::read(&path).unwrap();
    let len = bytes.len();
    let stride = (len / 1500).max(1);
    let mut offsets: Vec<usize> = (0..len).step_by(stride).collect();
    offsets.extend(0..64.min(len));
    offsets.extend(len.saturating_sub(400)..len);
    offsets.sort_unstable();
    offsets.dedup();
    let target = dir.path().join("t.mcap");
    let mut missed = Vec::new();
    for (i, &at) in offsets.iter().enumerate() {
        let mask = [0x01u8, 0x80, 0xff, 0x10][i % 4];
        std::fs::write(&target, flipped(&bytes, at, mask)).unwrap();
        let r = check(&target);
        if r.status == VerifyStatus::Verified {
            missed.push(at);
        }
        // The other tools must cope with the same file.
        let _ = summarise(&target).unwrap();
    }
    assert!(
        missed.is_empty(),
        "flips not detected at offsets {missed:?} (file {len} bytes)"
    );
}

/// Messages in chunks that end before `cut`, and in chunks that start before it.
fn chunk_messages_before(bytes: &[u8], cut: usize) -> (u64, u64) {
    let summary = mcap::Summary::read(bytes).unwrap().unwrap();
    let (mut complete, mut started) = (0, 0);
    for ci in &summary.chunk_indexes {
        let n = summary.stream_chunk(bytes, ci).unwrap().count() as u64;
        if (ci.chunk_start_offset + ci.chunk_length) as usize <= cut {
            complete += n;
        }
        if (ci.chunk_start_offset as usize) < cut {
            started += n;
        }
    }
    (complete, started)
}

#[test]
fn truncation_anywhere_is_reported_and_recover_keeps_every_complete_record() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_small(dir.path(), "s.mcap", 60);
    let bytes = std::fs::read(&path).unwrap();
    let full = check(&path);
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let mut cuts: Vec<usize> = (1..bytes.len())
        .step_by((bytes.len() / 150).max(1))
        .collect();
    for ci in &summary.chunk_indexes {
        let end = (ci.chunk_start_offset + ci.chunk_length) as usize;
        cuts.extend([end - 1, end, end + 1]);
    }
    cuts.retain(|&c| c > 0 && c < bytes.len());
    cuts.sort_unstable();
    cuts.dedup();
    let cut_file = dir.path().join("cut.mcap");
    for (i, &cut) in cuts.iter().enumerate() {
        std::fs::write(&cut_file, &bytes[..cut]).unwrap();
        let r = check(&cut_file);
        assert_ne!(r.status, VerifyStatus::Verified, "cut at {cut} verified");
        if r.status == VerifyStatus::Incomplete {
            assert!(r.truncated, "cut at {cut}: {}", r.message);
            assert!(
                r.message.contains("truncated after record"),
                "{}",
                r.message
            );
        }
        let out = dir.path().join(format!("rec{i}.mcap"));
        let rep = recover(&cut_file, &out).unwrap();
        let (complete, started) = chunk_messages_before(&bytes, cut);
        if cut
            < summary
                .chunk_indexes
                .last()
                .map_or(0, |c| (c.chunk_start_offset + c.chunk_length) as usize)
        {
            // Every record of every complete chunk; at most those of the chunk that was cut
            // (LZ4 may have yielded all of them before the frame's end mark).
            assert!(
                rep.records_kept >= complete && rep.records_kept <= started,
                "cut at {cut}: {} not in {complete}..={started}",
                rep.records_kept
            );
        } else {
            assert_eq!(rep.records_kept, full.records, "cut at {cut}");
        }
        let rr = check(&out);
        if rep.records_kept == 0 {
            assert_ne!(rr.status, VerifyStatus::Verified);
            continue;
        }
        if rr.session_end {
            // Cut only inside the summary section: the whole chain survived.
            assert_eq!(rr.status, VerifyStatus::Verified, "cut at {cut}: {rr:#?}");
        } else {
            assert_eq!(
                rr.status,
                VerifyStatus::Incomplete,
                "cut at {cut}: {:#?}",
                rr.problems
            );
            assert!(rr.problems.is_empty(), "cut at {cut}: {:#?}", rr.problems);
            assert!(rr.message.contains("cut after record"), "{}", rr.message);
            assert_eq!(rr.records, rep.records_kept);
        }
        std::fs::remove_file(&out).unwrap();
    }
}

fn rewritten(
    dir: &std::path::Path,
    name: &str,
    edit: impl FnOnce(&mut Contents),
    reseal_after: bool,
    resign: Option<&ed25519_dalek::SigningKey>,
) -> std::path::PathBuf {
    let src = write_small(dir, &format!("{name}.src.mcap"), 40);
    let (mut c, end) = read_all(&src);
    assert_eq!(end, ReadEnd::Complete);
    edit(&mut c);
    if reseal_after {
        reseal(&mut c, resign);
    }
    let out = dir.join(format!("{name}.mcap"));
    write_all(&c, &out);
    out
}

#[test]
fn identity_rewrite_still_verifies() {
    // The rewrite helper itself must not break anything, or the tamper cases prove nothing.
    let dir = tempfile::tempdir().unwrap();
    let p = rewritten(dir.path(), "same", |_| {}, false, None);
    assert_eq!(
        check_pinned(&p).status,
        VerifyStatus::Verified,
        "{:#?}",
        check_pinned(&p)
    );
    let p = rewritten(dir.path(), "resealed", |_| {}, true, None);
    assert_eq!(
        check_pinned(&p).status,
        VerifyStatus::Verified,
        "{:#?}",
        check_pinned(&p)
    );
    let p = rewritten(dir.path(), "resigned", |_| {}, true, Some(&session_key()));
    assert_eq!(
        check_pinned(&p).status,
        VerifyStatus::Verified,
        "{:#?}",
        check_pinned(&p)
    );
}

#[test]
fn edited_deleted_duplicated_reordered_records_are_detected_even_with_valid_crcs() {
    let dir = tempfile::tempdir().unwrap();
    type Edit = Box<dyn Fn(&mut Contents)>;
    let cases: Vec<(&str, Edit)> = vec![
        (
            "edit-force",
            Box::new(|c| {
                let i = index_of(c, topics::TICK, 20);
                let text = String::from_utf8(c.messages[i].data.clone()).unwrap();
                let at = text.find("\"force_n\":").unwrap() + 10;
                let mut b = c.messages[i].data.clone();
                b[at] = if b[at] == b'1' { b'2' } else { b'1' };
                c.messages[i].data = b;
            }),
        ),
        (
            "delete-tick",
            Box::new(|c| drop(c.messages.remove(index_of(c, topics::TICK, 10)))),
        ),
        (
            "delete-checkpoint",
            Box::new(|c| drop(c.messages.remove(index_of(c, topics::CHECKPOINT, 1)))),
        ),
        (
            "duplicate-tick",
            Box::new(|c| {
                let i = index_of(c, topics::TICK, 10);
                let m = c.messages[i].clone();
                c.messages.insert(i + 1, m);
            }),
        ),
        (
            "swap-ticks",
            Box::new(|c| {
                let a = index_of(c, topics::TICK, 10);
                let b = index_of(c, topics::TICK, 11);
                c.messages.swap(a, b);
            }),
        ),
        ("swap-adjacent", Box::new(|c| c.messages.swap(40, 41))),
        ("drop-end", Box::new(|c| drop(c.messages.pop()))),
        (
            "drop-attachment",
            Box::new(|c| drop(c.attachments.remove(2))),
        ),
        ("edit-attachment", Box::new(|c| c.attachments[4].4[0] ^= 1)),
        (
            "edit-schema",
            Box::new(|c| {
                let s = c
                    .schemas
                    .iter_mut()
                    .find(|s| s.1 == "usvla.supervisor.Tick")
                    .unwrap();
                s.3.extend_from_slice(b" ");
            }),
        ),
        (
            "rename-topic",
            Box::new(|c| {
                let ch = c
                    .channels
                    .iter_mut()
                    .find(|ch| ch.2 == "/camera/side")
                    .unwrap();
                ch.2 = "/camera/wrist2".into();
            }),
        ),
        (
            "edit-metadata",
            Box::new(|c| {
                let m = c
                    .metadata
                    .iter_mut()
                    .find(|m| m.0 == SESSION_METADATA)
                    .unwrap();
                m.1.insert("subject_pseudonym".into(), "someone-else".into());
            }),
        ),
    ];
    for (name, edit) in &cases {
        for reseal_after in [false, true] {
            let p = rewritten(
                dir.path(),
                &format!("{name}-{reseal_after}"),
                edit,
                reseal_after,
                None,
            );
            let r = check(&p);
            assert_ne!(
                r.status,
                VerifyStatus::Verified,
                "{name} (resealed: {reseal_after}) passed: {r:#?}"
            );
            if *name != "drop-end" {
                assert_eq!(
                    r.status,
                    VerifyStatus::Failed,
                    "{name} (resealed: {reseal_after}): {r:#?}"
                );
            }
        }
    }
}

#[test]
fn forged_signatures_are_detected() {
    let dir = tempfile::tempdir().unwrap();
    // Checkpoint signed by someone else's key.
    let forged = rewritten(
        dir.path(),
        "forged-cp",
        |c| {
            let i = index_of(c, topics::CHECKPOINT, 1);
            let mut v: serde_json::Value = serde_json::from_slice(&c.messages[i].data).unwrap();
            v["signature"] = serde_json::json!(chain::sign_hex(&attacker_key(), b"anything"));
            c.messages[i].data = serde_json::to_vec(&v).unwrap();
        },
        true,
        None,
    );
    let r = check(&forged);
    assert_eq!(r.status, VerifyStatus::Failed);
    assert!(
        r.problems.iter().any(|p| p.kind == "signature"),
        "{:#?}",
        r.problems
    );
    assert_eq!(r.last_checkpoint, Some(0));

    // Edited tick, chain rebuilt, but the signatures are the old ones.
    let edited = rewritten(
        dir.path(),
        "edited",
        |c| {
            let i = index_of(c, topics::TICK, 3);
            let mut v: serde_json::Value = serde_json::from_slice(&c.messages[i].data).unwrap();
            v["measured"]["force_n"] = serde_json::json!(1.0);
            c.messages[i].data = serde_json::to_vec(&v).unwrap();
        },
        true,
        None,
    );
    let r = check(&edited);
    assert_eq!(r.status, VerifyStatus::Failed);
    assert!(
        r.problems.iter().all(|p| p.kind == "signature"),
        "{:#?}",
        r.problems
    );

    // Everything re-signed with another key: only a pinned key reveals it.
    let resigned = rewritten(dir.path(), "resigned", |_| {}, true, Some(&attacker_key()));
    assert_eq!(check(&resigned).status, VerifyStatus::Verified);
    assert!(!check(&resigned).key_pinned);
    let r = check_pinned(&resigned);
    assert_eq!(r.status, VerifyStatus::Failed);
    assert!(r.problems.iter().any(|p| p.kind == "signature"));
}

#[test]
fn completeness_gaps_are_detected() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, ticks: &[u64], null_decision_at: Option<u64>| {
        let path = dir.path().join(name);
        let w = SessionWriter::create(
            &path,
            SessionInfo::new("s", "p"),
            session_key(),
            WriterOptions::default(),
        )
        .unwrap();
        for &t in ticks {
            let mut r = synthetic::tick_record(t);
            if Some(t) == null_decision_at {
                r.decision = serde_json::Value::Null;
                r.outcome = TickOutcome::Command {
                    target_pose: [0.0; 6],
                };
            }
            w.log(r).unwrap();
        }
        w.finish("end", synthetic::tick_time_ns(ticks.len() as u64))
            .unwrap();
        path
    };
    let ok = write("ok.mcap", &[0, 1, 2, 3], None);
    assert_eq!(check(&ok).status, VerifyStatus::Verified);
    let gap = write("gap.mcap", &[0, 1, 3, 4], None);
    let r = check(&gap);
    assert_eq!(r.status, VerifyStatus::Failed);
    assert!(
        r.problems
            .iter()
            .any(|p| p.kind == "completeness" && p.detail.contains("tick 3 follows tick 1")),
        "{:#?}",
        r.problems
    );
    let undecided = write("undecided.mcap", &[0, 1, 2], Some(1));
    let r = check(&undecided);
    assert_eq!(r.status, VerifyStatus::Failed);
    assert!(r.problems.iter().any(|p| {
        p.detail
            .contains("without a verified safety-filter decision")
    }));
}

#[test]
fn a_full_queue_refuses_records_and_the_log_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("q.mcap");
    let opts = WriterOptions {
        queue_records: 2,
        ..WriterOptions::default()
    };
    let w = SessionWriter::create(&path, SessionInfo::new("q", "p"), session_key(), opts).unwrap();
    let mut refused = 0u64;
    for i in 0..20_000u64 {
        match w.log(synthetic::robot_state(i * 2_000_000)) {
            Ok(()) => {}
            Err(LogError::QueueFull(_)) => refused += 1,
            Err(e) => panic!("{e}"),
        }
    }
    assert!(
        refused > 0,
        "the writer kept up with 20000 records in a 2-record queue"
    );
    assert_eq!(w.rejected(), refused);
    w.finish("end", 40_000_000_000).unwrap();
    let r = check(&path);
    assert_eq!(r.status, VerifyStatus::Incomplete, "{r:#?}");
    assert_eq!(r.rejected_records, refused);
    assert!(r.problems.is_empty());
    assert_eq!(summarise(&path).unwrap().rejected_records, refused);
}

#[test]
fn a_disk_failure_is_an_error_not_a_silent_loss() {
    let Ok(full) = std::fs::OpenOptions::new().write(true).open("/dev/full") else {
        eprintln!("no /dev/full here");
        return;
    };
    let r = SessionWriter::from_file(
        full,
        std::path::Path::new("/dev/full"),
        SessionInfo::new("d", "p"),
        session_key(),
        WriterOptions::default(),
    );
    assert!(r.is_err());
}

#[test]
fn the_writer_seals_a_session_dropped_without_finish_as_incomplete() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("drop.mcap");
    {
        let w = SessionWriter::create(
            &path,
            SessionInfo::new("d", "p"),
            session_key(),
            WriterOptions::default(),
        )
        .unwrap();
        for t in 0..5 {
            w.log(synthetic::tick_record(t)).unwrap();
        }
    }
    let r = check(&path);
    assert_eq!(r.status, VerifyStatus::Incomplete);
    assert!(r.problems.is_empty() && !r.session_end && !r.truncated);
    assert_eq!(r.ticks, 5);
}

#[test]
fn keygen_keys_sign_sessions_that_verify_pinned() {
    let dir = tempfile::tempdir().unwrap();
    let files = generate_keypair(dir.path()).unwrap();
    let key = load_signing_key(&files.secret).unwrap();
    let path = dir.path().join("k.mcap");
    synthetic::write_session(&path, key, &Script::small(20), WriterOptions::default()).unwrap();
    let opts = VerifyOptions {
        public_key: Some(load_public_key(&files.public).unwrap()),
        ..Default::default()
    };
    assert_eq!(
        audit_logs::verify(&path, &opts).unwrap().status,
        VerifyStatus::Verified
    );
    let other = VerifyOptions {
        public_key: Some(attacker_key().verifying_key()),
        ..Default::default()
    };
    assert_eq!(
        audit_logs::verify(&path, &other).unwrap().status,
        VerifyStatus::Failed
    );
}

#[test]
fn non_finite_values_are_logged_and_still_verify() {
    // A policy that returns NaN, a force sensor that reports infinity: exactly what an audit log
    // must record without becoming unverifiable.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nan.mcap");
    let w = SessionWriter::create(
        &path,
        SessionInfo::new("n", "p"),
        session_key(),
        WriterOptions::default(),
    )
    .unwrap();
    let mut chunk = synthetic::chunk_record(0, 0);
    chunk.raw_actions[3] = vec![f64::NAN, f64::INFINITY, 0.0, 0.0, 0.0, f64::NEG_INFINITY];
    chunk.accepted = false;
    w.log(chunk).unwrap();
    let mut tick = synthetic::tick_record(0);
    tick.measured.force_n = f64::INFINITY;
    tick.measured.tilt_rad = f64::NAN;
    w.log(tick).unwrap();
    let mut state = synthetic::robot_state(1_000);
    state.tcp_wrench[2] = f64::NAN;
    w.log(state).unwrap();
    w.finish("end", 2_000).unwrap();
    let r = check(&path);
    assert_eq!(r.status, VerifyStatus::Verified, "{:#?}", r.problems);
    let (c, _) = read_all(&path);
    let m = c
        .messages
        .iter()
        .find(|m| m.topic == topics::CHUNK)
        .unwrap();
    let back: Envelope<ChunkRecord> = serde_json::from_slice(&m.data).unwrap();
    assert!(back.body.raw_actions[3][0].is_nan() && back.body.raw_actions[3][1].is_nan());
    assert_eq!(back.body.raw_actions[3][2], 0.0);
    let s = summarise(&path).unwrap();
    assert_eq!(s.max_force_n, None);
    assert_eq!(s.chunks_rejected, 1);
}

#[test]
fn many_threads_log_into_one_chain() {
    fn send_sync<T: Send + Sync>(_: &T) {}
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("threads.mcap");
    let w = SessionWriter::create(
        &path,
        SessionInfo::new("t", "p"),
        session_key(),
        WriterOptions::default(),
    )
    .unwrap();
    send_sync(&w);
    std::thread::scope(|s| {
        for k in 0..4u64 {
            let w = &w;
            s.spawn(move || {
                for i in 0..500u64 {
                    w.log_wait(synthetic::robot_state(k * 1_000 + i * 2_000_000))
                        .unwrap();
                }
            });
        }
    });
    w.finish("end", 1_000_000_000).unwrap();
    let r = check_pinned(&path);
    assert_eq!(r.status, VerifyStatus::Verified, "{:#?}", r.problems);
    assert_eq!(
        summarise(&path).unwrap().records_per_topic[topics::ROBOT_STATE],
        2000
    );
}

#[test]
fn a_write_failure_mid_session_fails_every_later_call_and_keeps_the_prefix() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("full.mcap");
    let opts = WriterOptions {
        max_file_bytes: Some(200_000),
        flush_interval: std::time::Duration::from_millis(20),
        chunk_size: 8 << 10,
        ..WriterOptions::default()
    };
    let w = SessionWriter::create(&path, SessionInfo::new("f", "p"), session_key(), opts).unwrap();
    let script = Script::small(u64::MAX);
    let mut failure = None;
    for tick in 0..100_000u64 {
        if let Err(e) = synthetic::log_tick(&w, &script, tick) {
            failure = Some(e);
            break;
        }
    }
    let failure = failure.expect("the writer never failed");
    // The writer records its reason before its queue closes, so every caller sees it.
    assert!(
        matches!(failure, LogError::WriterFailed(ref m) if m.contains("limit")),
        "{failure}"
    );
    assert!(matches!(w.health(), Err(LogError::WriterFailed(_))));
    assert!(matches!(
        w.log(synthetic::tick_record(0)),
        Err(LogError::WriterFailed(_))
    ));
    let synced = w.synced_records();
    assert!(w.finish("end", 0).is_err());
    assert!(std::fs::metadata(&path).unwrap().len() <= 200_000);
    let out = dir.path().join("rec.mcap");
    let rep = recover(&path, &out).unwrap();
    assert!(
        rep.records_kept >= synced,
        "{} < {synced}",
        rep.records_kept
    );
    let r = check_pinned(&out);
    assert_eq!(r.status, VerifyStatus::Incomplete, "{:#?}", r.problems);
    assert!(r.problems.is_empty());
}
