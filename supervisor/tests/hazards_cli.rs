//! `usvla safety hazards` as a safety engineer runs it on this workspace: the shipped hazard
//! file traces, and broken references, missing controls and tests that did not run or pass
//! in a test log are each a one-line problem.

use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn hazards(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_usvla"))
        .args(["safety", "hazards"])
        .args(args)
        .current_dir(workspace())
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

/// One hazard with two controls: a real item and test, and the references the cases change.
const ONE_HAZARD: &str = r#"
[risk_policy]
acceptable_max = 6

[[hazard]]
id = "H01"
title = "Excess force"
hazardous_situation = "The probe presses too hard."
causes = ["A policy pushes down."]
harm = "Bruising."
before = { severity = "serious", probability = "probable" }
after = { severity = "serious", probability = "improbable" }

[[hazard.control]]
measure = "The QP bounds the force."
implemented_by = ["safety-qp/src/path.rs::PathBuilder::add_barriers"]
limit = { field = "force.hard_max_n", default = 20.0, unit = "N" }
verified_by = [
    "safety-qp --test rows contact_force_binds_near_the_hard_maximum",
    "safety-qp --lib limits::tests::defaults_validate_and_hash_stably",
]
"#;

#[test]
fn the_shipped_hazard_file_traces_to_existing_code_and_tests() {
    let (code, table, stderr) = hazards(&["--check"]);
    assert_eq!(code, 0, "{stderr}");
    assert!(stderr.contains("every item and test resolves"), "{stderr}");
    for id in ["H01", "H07", "H11", "H13"] {
        assert!(
            table.contains(&format!("| {id} |")),
            "{id} missing from {table}"
        );
    }
    assert!(table.contains("`force.hard_max_n` = 20 N"), "{table}");
    let (code, json, stderr) = hazards(&["--json"]);
    assert_eq!(code, 0, "{stderr}");
    let json: serde_json::Value = serde_json::from_str(&json).unwrap();
    let listed = json["hazards"].as_array().unwrap();
    assert!(listed.len() >= 14);
    assert!(
        listed
            .iter()
            .all(|h| !h["controls"].as_array().unwrap().is_empty())
    );
    assert_eq!(
        listed[0]["controls"][0]["verified_by"][0]["status"],
        "not_checked"
    );
}

#[test]
fn broken_references_and_missing_controls_are_one_line_problems() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("hazards.toml");
    let broken = ONE_HAZARD
        .replace("add_barriers", "add_barrier")
        .replace("default = 20.0", "default = 25.0")
        .replace("near_the_hard_maximum", "near_the_soft_maximum")
        + "\n[[hazard]]\nid = \"H02\"\ntitle = \"t\"\nhazardous_situation = \"s\"\n\
           causes = [\"c\"]\nharm = \"h\"\n\
           before = { severity = \"minor\", probability = \"remote\" }\n\
           after = { severity = \"minor\", probability = \"remote\" }\n";
    std::fs::write(&file, broken).unwrap();
    let (code, _, stderr) = hazards(&["--check", "--file", file.to_str().unwrap()]);
    assert_eq!(code, 1, "{stderr}");
    for expected in [
        "hazard H02 has no risk control",
        "has no item PathBuilder::add_barrier",
        "limit force.hard_max_n defaults to 20 in the code, not the 25 N the file states",
        "has no test contact_force_binds_near_the_soft_maximum",
        "4 problems",
    ] {
        assert!(stderr.contains(expected), "{expected:?} not in {stderr}");
    }
    std::fs::write(&file, ONE_HAZARD.replace("harm =", "harms =")).unwrap();
    let (code, _, stderr) = hazards(&["--file", file.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(stderr.contains("unknown field `harms`"), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
}

#[test]
fn a_verifying_test_must_have_run_and_passed_in_the_test_log() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("hazards.toml");
    std::fs::write(&file, ONE_HAZARD).unwrap();
    let log = dir.path().join("test.log");
    let write_log = |rows_outcome: &str, with_lib: bool| {
        let mut text = format!(
            "     Running tests/rows.rs (/t/release/deps/rows-0123456789abcdef)\n\
             test contact_force_binds_near_the_hard_maximum ... {rows_outcome}\n"
        );
        if with_lib {
            text.push_str(
                "     Running unittests src/lib.rs (/t/release/deps/safety_qp-00ff)\n\
                 test limits::tests::defaults_validate_and_hash_stably ... ok\n",
            );
        }
        std::fs::write(&log, text).unwrap();
    };
    let run = || {
        hazards(&[
            "--check",
            "--file",
            file.to_str().unwrap(),
            "--test-log",
            log.to_str().unwrap(),
        ])
    };
    write_log("ok", true);
    let (code, table, stderr) = run();
    assert_eq!(code, 0, "{stderr}");
    assert!(stderr.contains("every test passed in the log"), "{stderr}");
    assert!(
        table
            .contains("`safety-qp --test rows contact_force_binds_near_the_hard_maximum` (passed)"),
        "{table}"
    );
    write_log("FAILED", false);
    let (code, table, stderr) = run();
    assert_eq!(code, 1, "{stderr}");
    assert!(stderr.contains("contact_force_binds_near_the_hard_maximum` failed in the log"));
    assert!(stderr.contains("defaults_validate_and_hash_stably` did not run in the log"));
    assert!(table.contains("(**not run**)"), "{table}");
    std::fs::write(&log, "   Compiling nothing\n").unwrap();
    let (code, _, stderr) = run();
    assert_eq!(code, 1);
    assert!(
        stderr.contains("the test log holds no test results"),
        "{stderr}"
    );
}
