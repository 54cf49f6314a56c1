//! `usvla audit report` as an auditor runs it, on one demo session: the page shows the figures
//! of `usvla audit summary` and the fingerprint and verdict of `usvla audit verify`; a tampered
//! copy, a truncated copy and a wrong pinned key get a page that says so first and never says
//! verified; a missing log and an existing `--out` are one-line errors.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

fn usvla(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_usvla"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("usvla-report-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn json(text: &str) -> serde_json::Value {
    serde_json::from_str(text).unwrap_or_else(|e| panic!("{e}: {text}"))
}

struct Demo {
    log: PathBuf,
    /// What `usvla demo` printed as its timesteps.
    timesteps: String,
}

/// One demo session for every test of this file.
fn demo() -> &'static Demo {
    static DEMO: OnceLock<Demo> = OnceLock::new();
    DEMO.get_or_init(|| {
        let out = scratch("demo").join("logs");
        let (code, stdout, stderr) = usvla(&["demo", "--out", out.to_str().unwrap()]);
        assert_eq!(code, 0, "{stdout}{stderr}");
        let timesteps = stdout
            .lines()
            .find_map(|l| l.trim().strip_prefix("timesteps (15 Hz)"))
            .expect("the demo prints its timesteps")
            .trim()
            .to_string();
        let log = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.extension().is_some_and(|e| e == "mcap"))
            .expect("an MCAP file");
        Demo { log, timesteps }
    })
}

/// Runs `usvla audit report LOG --out DIR/NAME.html [extra]`: exit code, page, stderr.
fn report(log: &Path, dir: &Path, name: &str, extra: &[&str]) -> (i32, String, String) {
    let out = dir.join(format!("{name}.html"));
    let mut args = vec![
        "audit",
        "report",
        log.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let (code, stdout, stderr) = usvla(&args);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    let written = json(&stdout);
    assert_eq!(written["report"], out.to_str().unwrap());
    let html = std::fs::read_to_string(&out).unwrap();
    assert_eq!(written["bytes"], html.len());
    (code, html, stderr)
}

/// The text of the element carrying `attribute="key"`.
fn shown<'a>(html: &'a str, attribute: &str, key: &str) -> &'a str {
    let marker = format!(r#"{attribute}="{key}""#);
    let at = html
        .find(&marker)
        .unwrap_or_else(|| panic!("{marker} not in the page"));
    let rest = &html[at..];
    let start = rest.find('>').unwrap() + 1;
    let end = rest[start..].find('<').unwrap();
    &rest[start..start + end]
}

/// A page whose verdict is not `verified` must never claim it anywhere.
fn assert_never_verified(html: &str, status: &str) {
    assert!(
        html.contains(&format!(r#"data-status="{status}""#)),
        "banner {status}"
    );
    assert!(!html.contains(r#"class="banner verified""#));
    assert_eq!(shown(html, "data-verify", "status"), status);
    let claims = html
        .match_indices("VERIFIED")
        .filter(|(at, _)| !html[..*at].ends_with("NOT "));
    assert_eq!(claims.count(), 0, "an unqualified VERIFIED in the page");
    // The banner comes before any other content.
    let banner = html.find(r#"id="verification""#).unwrap();
    assert!(banner < html.find("<h1>").unwrap());
}

#[test]
fn the_page_shows_the_summary_and_the_verification_of_the_session() {
    let demo = demo();
    let dir = scratch("verified");
    let log = demo.log.to_str().unwrap();
    let (code, html, stderr) = report(&demo.log, &dir, "report", &[]);
    assert_eq!(code, 0, "{stderr}");
    let (_, summary, _) = usvla(&["audit", "summary", log]);
    let summary = json(&summary);
    let (_, verified, _) = usvla(&["audit", "verify", log]);
    let verified = json(&verified);

    let int = |key: &str| summary[key].as_u64().unwrap().to_string();
    for key in [
        "records",
        "ticks",
        "chunks",
        "chunks_rejected",
        "interventions",
        "fallbacks",
        "verifier_rejections",
        "state_transitions",
        "operator_actions",
        "checkpoints",
        "rejected_records",
    ] {
        assert_eq!(shown(&html, "data-summary", key), int(key), "{key}");
    }
    let float = |key: &str, scale: f64, decimals: usize| {
        format!("{:.decimals$}", summary[key].as_f64().unwrap() * scale)
    };
    assert_eq!(
        shown(&html, "data-summary", "duration_s"),
        float("duration_s", 1.0, 1)
    );
    assert_eq!(
        shown(&html, "data-summary", "max_force_n"),
        float("max_force_n", 1.0, 2)
    );
    assert_eq!(
        shown(&html, "data-summary", "max_tilt_deg"),
        float("max_tilt_deg", 1.0, 1)
    );
    assert_eq!(
        shown(&html, "data-summary", "min_surface_distance_m"),
        float("min_surface_distance_m", 1e3, 2)
    );
    assert_eq!(
        shown(&html, "data-summary", "faults"),
        summary["faults"].as_array().unwrap().len().to_string()
    );
    let per_constraint = summary["interventions_per_constraint"].as_object().unwrap();
    assert!(!per_constraint.is_empty());
    for (name, count) in per_constraint {
        let key = format!("interventions_per_constraint.{name}");
        assert_eq!(
            shown(&html, "data-summary", &key),
            count.to_string(),
            "{key}"
        );
    }
    for (state, seconds) in summary["time_per_state_s"].as_object().unwrap() {
        let key = format!("time_per_state_s.{state}");
        let want = format!("{:.1}", seconds.as_f64().unwrap());
        assert_eq!(shown(&html, "data-summary", &key), want, "{key}");
    }

    // The verdict and the key, as `verify` reports them.
    assert_eq!(verified["status"], "verified");
    assert!(html.contains(r#"class="banner verified""#));
    assert!(html.starts_with("<!DOCTYPE html>") && html.contains("<title>VERIFIED — "));
    assert_eq!(shown(&html, "data-verify", "status"), "verified");
    let fingerprint = verified["public_key_fingerprint"].as_str().unwrap();
    assert_eq!(
        shown(&html, "data-verify", "public_key_fingerprint"),
        fingerprint
    );
    assert!(
        html.contains("not pinned"),
        "an unpinned key is said to be one"
    );

    // Who, what, when; success and timesteps as the demo printed them.
    assert!(html.contains("<td>heldout-22.9</td>"), "subject pseudonym");
    assert!(html.contains("<td>task 4</td>"));
    assert!(html.contains("Acquire the left kidney long-axis view"));
    let utc = summary["utc_start"].as_str().unwrap();
    assert!(html.contains(&format!("<td>{utc}</td>")), "UTC start");
    let steps = shown(&html, "data-report", "timesteps");
    assert!(
        steps.starts_with(&format!("{} ", demo.timesteps)),
        "{steps} vs {}",
        demo.timesteps
    );
    assert!(html.contains("<td>yes, at "), "success");

    // Figures with titles, axes and limits; frames inline; nothing from the network.
    for wanted in [
        ">Supervisor state</text>",
        ">Contact force</text>",
        ">force along the probe axis (N)</text>",
        ">hard limit 20 N</text>",
        ">Probe tilt</text>",
        ">tilt limit 45°</text>",
        ">TCP speed</text>",
        ">speed (mm/s)</text>",
        ">robot time since session start (s)</text>",
        "<strong>contact</strong> at ",
        "<strong>end</strong> at ",
        "@media print",
    ] {
        assert!(html.contains(wanted), "{wanted} missing");
    }
    assert!(html.matches(r#"src="data:image/png;base64,"#).count() >= 2);
    for external in [
        r#"src="http"#,
        r#"href="http"#,
        "http://",
        "https://",
        "<link",
        "<script",
    ] {
        assert!(!html.contains(external), "{external} in the page");
    }

    // Pinned with the session's own key (as a site would with its own): said so.
    let public = dir.join("session.pub");
    std::fs::write(&public, verified["public_key"].as_str().unwrap()).unwrap();
    let pinned = ["--public-key", public.to_str().unwrap()];
    let (code, html, _) = report(&demo.log, &dir, "pinned", &pinned);
    assert_eq!(code, 0);
    assert!(html.contains("pinned with --public-key") && !html.contains("not pinned"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn tampered_truncated_and_wrongly_signed_logs_get_a_page_that_says_so() {
    let demo = demo();
    let dir = scratch("bad");
    let bytes = std::fs::read(&demo.log).unwrap();

    let mut flipped = bytes.clone();
    flipped[bytes.len() / 2] ^= 0x20;
    let tampered = dir.join("tampered.mcap");
    std::fs::write(&tampered, &flipped).unwrap();
    let (code, html, stderr) = report(&tampered, &dir, "tampered", &[]);
    assert_eq!(code, 3, "{stderr}");
    assert!(html.contains("<strong>NOT VERIFIED — TAMPERED OR CORRUPT</strong>"));
    assert!(html.contains("<title>NOT VERIFIED — "));
    assert_never_verified(&html, "failed");

    let truncated = dir.join("truncated.mcap");
    std::fs::write(&truncated, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let (code, html, stderr) = report(&truncated, &dir, "truncated", &[]);
    assert_eq!(code, 4, "{stderr}");
    assert!(html.contains("<strong>INCOMPLETE — NOT VERIFIED TO ITS END</strong>"));
    assert!(html.contains("Read only in part:"));
    assert_never_verified(&html, "incomplete");

    // Another site's key: the signatures do not match it.
    let (code, _, stderr) = usvla(&[
        "audit",
        "keygen",
        "--out",
        dir.join("keys").to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    let other = dir.join("keys/audit-signing.pub");
    let (code, html, _) = report(
        &demo.log,
        &dir,
        "other-key",
        &["--public-key", other.to_str().unwrap()],
    );
    assert_eq!(code, 3);
    assert_never_verified(&html, "failed");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_missing_log_and_an_existing_out_are_one_line_errors() {
    let demo = demo();
    let dir = scratch("errors");
    let out = dir.join("report.html");
    let missing = dir.join("no-such-session.mcap");
    let args = [
        "audit",
        "report",
        missing.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    let (code, _, stderr) = usvla(&args);
    assert_eq!(code, 2, "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("no-such-session.mcap"), "{stderr}");
    assert!(!out.exists(), "no page for a log that is not there");

    std::fs::write(&out, "kept").unwrap();
    let args = [
        "audit",
        "report",
        demo.log.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    let (code, _, stderr) = usvla(&args);
    assert_eq!(code, 2, "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("never overwrites"), "{stderr}");
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "kept");
    std::fs::remove_dir_all(&dir).ok();
}
