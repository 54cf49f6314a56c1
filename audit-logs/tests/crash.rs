//! A writer killed with SIGKILL mid-session, and arbitrary mutations of a real file.

mod common;

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::Duration;

use audit_logs::synthetic::{self, Script};
use audit_logs::*;
use common::*;
use proptest::prelude::*;

const CHILD_ENV: &str = "AUDIT_LOGS_SIGKILL_CHILD_FILE";

/// Not a test on its own: the child process of `sigkill_mid_session_loses_nothing_synced`.
/// It writes a session until it is killed, printing the synced record count as it grows.
#[test]
#[ignore = "child process of sigkill_mid_session_loses_nothing_synced"]
fn sigkill_child_writer() {
    let Ok(path) = std::env::var(CHILD_ENV) else {
        return;
    };
    let opts = WriterOptions {
        flush_interval: Duration::from_millis(50),
        ..WriterOptions::default()
    };
    let w = SessionWriter::create(
        path.as_ref(),
        SessionInfo::new("killed", "subject-k"),
        session_key(),
        opts,
    )
    .unwrap();
    synthetic::attach_standard(&w).unwrap();
    let script = Script::small(u64::MAX);
    let mut last = 0;
    let stdout = std::io::stdout();
    for tick in 0.. {
        synthetic::log_tick(&w, &script, tick).unwrap();
        let synced = w.synced_records();
        if synced != last {
            last = synced;
            let mut out = stdout.lock();
            writeln!(out, "synced {synced}").unwrap();
            out.flush().unwrap();
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn sigkill_mid_session_loses_nothing_synced() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("killed.mcap");
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "sigkill_child_writer",
            "--ignored",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(CHILD_ENV, &file)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut synced_reports = Vec::new();
    while synced_reports.len() < 6 {
        let line = lines.next().expect("child ended early").unwrap();
        if let Some(n) = line.strip_prefix("synced ") {
            synced_reports.push(n.parse::<u64>().unwrap());
        }
    }
    // Child::kill sends SIGKILL on Unix: no destructor, no final flush.
    child.kill().unwrap();
    child.wait().unwrap();
    let synced = *synced_reports.last().unwrap();

    let original = check(&file);
    assert_eq!(original.status, VerifyStatus::Incomplete, "{original:#?}");
    assert!(
        original.truncated && original.problems.is_empty(),
        "{original:#?}"
    );
    assert!(
        original.message.contains("truncated after record"),
        "{}",
        original.message
    );
    assert!(
        original.signed_records >= synced,
        "{} signed < {synced} synced",
        original.signed_records
    );

    let out = dir.path().join("recovered.mcap");
    let rep = recover(&file, &out).unwrap();
    assert_eq!(rep.reason, "truncated");
    assert!(
        rep.records_kept >= synced,
        "kept {} < synced {synced}",
        rep.records_kept
    );
    assert_eq!(rep.attachments_kept, 5);
    let r = check_pinned(&out);
    assert_eq!(r.status, VerifyStatus::Incomplete, "{r:#?}");
    assert!(r.problems.is_empty(), "{:#?}", r.problems);
    assert_eq!(r.records, rep.records_kept);
    assert!(r.signed_records >= synced);
    assert!(r.message.contains("cut after record"), "{}", r.message);
    assert_eq!(r.recovered.as_ref().unwrap().fields["reason"], "truncated");
    // The summary of the recovered file reads to its end.
    assert!(summarise(&out).unwrap().complete_file);
}

fn sample_file() -> &'static [u8] {
    static BYTES: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    BYTES.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let p = write_small(dir.path(), "sample.mcap", 30);
        std::fs::read(p).unwrap()
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    /// Any mutation of a real file: every tool copes, and `verify` never passes it.
    #[test]
    fn mutated_real_files_never_panic_and_never_verify(
        flips in proptest::collection::vec((any::<prop::sample::Index>(), 1u8..=255), 0..4),
        cut in proptest::option::of(any::<prop::sample::Index>()),
        insert in proptest::option::of((any::<prop::sample::Index>(), proptest::collection::vec(any::<u8>(), 1..64))),
    ) {
        let mut bytes = sample_file().to_vec();
        for (at, mask) in &flips {
            let i = at.index(bytes.len());
            bytes[i] ^= mask;
        }
        if let Some((at, extra)) = &insert {
            let i = at.index(bytes.len());
            bytes.splice(i..i, extra.iter().copied());
        }
        if let Some(c) = cut {
            bytes.truncate(c.index(bytes.len()));
        }
        let changed = bytes != sample_file();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.mcap");
        std::fs::write(&p, &bytes).unwrap();
        let r = check(&p);
        if changed {
            prop_assert_ne!(r.status, VerifyStatus::Verified, "{:?}", r.message);
        }
        let _ = summarise(&p).unwrap();
        let out = dir.path().join("r.mcap");
        if recover(&p, &out).is_ok() {
            let rr = check(&out);
            // Recovery copies records, it never repairs them: what it kept is what was intact.
            prop_assert!(rr.records <= r.records);
        }
    }
}
