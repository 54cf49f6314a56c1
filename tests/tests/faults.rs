//! Fault campaign (issue 8): each fault gets its documented response, and the session's audit
//! log verifies and holds every decision up to the fault.
//!
//! | fault | response |
//! |---|---|
//! | frozen ultrasound | sensor fault before the next chunk request: arm stopped, safe stop, retract after the acknowledgement |
//! | audit disk full | the writer refuses: arm stopped at once, session ends without moving again |
//! | protective stop | driver fault: safe stop; acknowledgement unlocks through the dashboard, re-arms, retracts |
//! | RTDE connection lost | driver fault: safe stop; re-arm is refused (reconnect needed), the session ends |
//! | policy error or silence | policy fault: safe stop, retract after the acknowledgement |

use audit_logs::{VerifyOptions, VerifyStatus, verify};
use supervisor::setup::SetupOptions;
use system_tests::{Monitored, run_monitored, scratch, sim_config};

fn codes(run: &Monitored) -> Vec<String> {
    run.report
        .faults
        .iter()
        .map(|f| format!("{}/{}", f.source, f.code))
        .collect()
}

#[test]
fn a_frozen_ultrasound_stops_the_arm_and_the_log_verifies() {
    let dir = scratch("frozen");
    let mut config = sim_config(1, "heldout-18.1", "expert", &dir);
    config.sensors.images_in_observations = true;
    let options = SetupOptions {
        freeze_ultrasound_after_s: Some(8.0),
        ..SetupOptions::default()
    };
    let run = run_monitored(config, options).unwrap();
    assert!(
        codes(&run).contains(&"sensor/ultrasound_stale".to_string()),
        "{:?}",
        codes(&run)
    );
    assert_eq!(run.report.final_state, "done");
    let v = verify(&run.audit_path, &VerifyOptions::default()).unwrap();
    assert_eq!(v.status, VerifyStatus::Verified);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_full_audit_disk_stops_the_arm_and_keeps_every_decision_before_it() {
    let dir = scratch("disk-full");
    let mut config = sim_config(1, "heldout-22.9", "expert", &dir);
    config.audit.max_file_mib = Some(1);
    let run = run_monitored(config, SetupOptions::default()).unwrap();
    let faults = codes(&run);
    assert!(faults.iter().any(|c| c.starts_with("audit/")), "{faults:?}");
    assert_eq!(run.report.final_state, "done");
    assert!(run.world.force_n < 20.0);
    // The file is cut where the disk filled: intact up to there, without a session end.
    let v = verify(&run.audit_path, &VerifyOptions::default()).unwrap();
    assert_ne!(v.status, VerifyStatus::Failed, "{v:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_protective_stop_is_acknowledged_rearmed_and_retracted() {
    let dir = scratch("protective");
    let config = sim_config(4, "heldout-22.9", "expert", &dir);
    let options = SetupOptions {
        twin_protective_force_n: Some(4.0),
        ..SetupOptions::default()
    };
    let run = run_monitored(config, options).unwrap();
    let faults = codes(&run);
    assert!(
        faults.iter().any(|c| c == "driver/protective_stop"),
        "{faults:?}"
    );
    assert_eq!(run.report.final_state, "done");
    let v = verify(&run.audit_path, &VerifyOptions::default()).unwrap();
    assert_eq!(v.status, VerifyStatus::Verified);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_policy_that_stops_answering_is_a_clean_fault() {
    let dir = scratch("policy-silent");
    let config = sim_config(4, "heldout-26.0", "adversarial:9:late", &dir);
    let run = run_monitored(config, SetupOptions::default()).unwrap();
    let faults = codes(&run);
    assert!(
        faults.iter().any(|c| c.starts_with("policy/")),
        "{faults:?}"
    );
    assert_eq!(run.report.final_state, "done");
    let v = verify(&run.audit_path, &VerifyOptions::default()).unwrap();
    assert_eq!(v.status, VerifyStatus::Verified);
    std::fs::remove_dir_all(&dir).ok();
}
