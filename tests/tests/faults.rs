//! Fault campaign (issue 8): each fault gets its documented response, and the session's audit
//! log verifies and holds every decision up to the fault.
//!
//! | fault | response |
//! |---|---|
//! | frozen ultrasound | sensor fault before the next chunk request: arm stopped, safe stop, retract after the acknowledgement |
//! | audit disk full | the writer refuses: arm stopped at once, session ends without moving again |
//! | protective stop | driver fault: safe stop; acknowledgement unlocks through the dashboard, re-arms, retracts |
//! | RTDE connection lost | driver fault: safe stop (the control program's watchdog stops the arm within 50 ms); the acknowledgement's re-arm reconnects, then retracts |
//! | F/T spike | a reflex on the reported force: the control program's (30 N, same cycle) or the driver's (25 N), whichever trips first; arm stopped, safe stop, retract after the acknowledgement |
//! | F/T bias drift | sensor fault (several newtons with the skin far away): arm stopped, safe stop |
//! | any fault but the driver's own, in contact | the driver lifts the probe along its axis to under 2 N before the operator is awaited |
//! | policy error or silence | policy fault: safe stop, retract after the acknowledgement |
//! | policy process killed | policy fault (the plugin reports its process gone): safe stop, retract after the acknowledgement |

use audit_logs::{VerifyOptions, VerifyStatus, verify};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use supervisor::setup::SetupOptions;
use system_tests::{
    FORCE_TOLERANCE_N, SinceMotion, assert_faulted_then_done, builtin, codes, run_monitored,
    run_monitored_with, scratch, sim_config,
};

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
    assert_faulted_then_done(&run, |c| c == "sensor/ultrasound_stale");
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
    assert_faulted_then_done(&run, |c| c == "driver/protective_stop");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_policy_that_stops_answering_is_a_clean_fault() {
    let dir = scratch("policy-silent");
    let mut config = sim_config(4, "heldout-26.0", "adversarial:9:late", &dir);
    // The late attack answers after 1.5 s of wall time; a lock-step run waits up to this long.
    config.policy.lock_step_wait_s = 1.0;
    let run = run_monitored(config, SetupOptions::default()).unwrap();
    assert_faulted_then_done(&run, |c| c.starts_with("policy/"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_lost_rtde_connection_is_reconnected_on_the_acknowledgement_and_the_arm_retracts() {
    let dir = scratch("rtde-lost");
    let config = sim_config(1, "heldout-22.9", "expert", &dir);
    // Cut the cable once, 3 s into the arm's motion.
    let moving = SinceMotion::default();
    let cut = AtomicBool::new(false);
    let inject = |twin: &ur7e_twin::Twin, t: f64| {
        if moving.seconds(twin, t).is_some_and(|s| s > 3.0) && !cut.swap(true, Ordering::Relaxed) {
            twin.cut_rtde_connections();
        }
    };
    let run = run_monitored_with(config, SetupOptions::default(), &builtin, &inject).unwrap();
    assert!(cut.load(Ordering::Relaxed), "the cable was never cut");
    assert_faulted_then_done(&run, |c| c.starts_with("driver/"));
    // The session did not give up on the lost link: the acknowledgement re-armed (and so
    // reconnected) the driver, and the session went on to the acknowledgement's own ending
    // (retract near the skin, done when already clear), as the log's transitions show.
    assert!(!run.report.end_reason.contains("lost"), "{:?}", run.report);
    let mut after_ack = Vec::new();
    audit_logs::decode::read_records(
        &run.audit_path,
        audit_logs::reader::DEFAULT_RECORD_LIMIT,
        |visit| {
            if let Ok(audit_logs::decode::StoredRecord::Entry(audit_logs::Entry::State(t))) =
                visit.record
                && t.reason.starts_with("acknowledged")
            {
                after_ack.push(t.to);
            }
            std::ops::ControlFlow::Continue(())
        },
        |_| std::ops::ControlFlow::Continue(()),
    )
    .expect("read the log");
    assert!(
        after_ack == ["retract"] || after_ack == ["done"],
        "{after_ack:?}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_ft_spike_trips_the_reflex_and_the_arm_retracts() {
    let dir = scratch("ft-spike");
    let config = sim_config(1, "heldout-26.0", "expert", &dir);
    // Once the probe touches the skin: 40 N that the contact does not have, for 10 ms.
    let spike_from = Mutex::new(None::<f64>);
    let inject = |twin: &ur7e_twin::Twin, t: f64| {
        let w = twin.snapshot().raw_wrench;
        let touching = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt() > 2.0;
        let mut from = spike_from.lock().unwrap();
        match *from {
            None if touching => {
                *from = Some(t);
                twin.set_ft_bias([0.0, 0.0, 40.0, 0.0, 0.0, 0.0]);
            }
            Some(t0) if t > t0 + 0.01 => twin.set_ft_bias([0.0; 6]),
            _ => {}
        }
    };
    let run = run_monitored_with(config, SetupOptions::default(), &builtin, &inject).unwrap();
    assert!(
        spike_from.lock().unwrap().is_some(),
        "the probe never touched"
    );
    assert_faulted_then_done(&run, |c| {
        c == "driver/force_reflex" || c == "driver/program_stop"
    });
    assert!(
        run.world.force_n < 20.0 + FORCE_TOLERANCE_N,
        "{}",
        run.world.force_n
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_ft_bias_drift_in_free_space_is_a_sensor_fault() {
    let dir = scratch("ft-drift");
    let config = sim_config(1, "heldout-18.1", "expert", &dir);
    // From the arm's first motion (after the preflight zeroed the sensor): 2 N/s along z.
    let moving = SinceMotion::default();
    let inject = |twin: &ur7e_twin::Twin, t: f64| {
        if let Some(s) = moving.seconds(twin, t) {
            twin.set_ft_bias([0.0, 0.0, 2.0 * s, 0.0, 0.0, 0.0]);
        }
    };
    let run = run_monitored_with(config, SetupOptions::default(), &builtin, &inject).unwrap();
    assert_faulted_then_done(&run, |c| c == "sensor/ft_bias");
    std::fs::remove_dir_all(&dir).ok();
}

/// The workspace's test server binary (built by `cargo test --workspace` beside this test).
fn echo_server() -> std::path::PathBuf {
    let exe = std::env::current_exe().expect("test executable");
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("target directory");
    let path = dir.join("openpi-echo-server");
    assert!(
        path.exists(),
        "{} is missing: run the workspace's tests (`cargo test --workspace --release`), which build it",
        path.display()
    );
    path
}

#[test]
fn a_killed_policy_process_is_a_policy_fault_and_the_arm_retracts() {
    let dir = scratch("policy-killed");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .unwrap()
        .port();
    let manifest = echo_manifest(&echo_server(), port);
    let pid = Mutex::new(None::<u32>);
    let factory = |spec: &str| -> Result<Box<dyn policy_api::Policy>, String> {
        if spec == "echo-process" {
            let plugin = openpi_wire::ProcessPlugin::spawn(&manifest).map_err(|e| e.to_string())?;
            *pid.lock().unwrap() = Some(plugin.pid());
            Ok(Box::new(plugin))
        } else {
            builtin(spec)
        }
    };
    let config = sim_config(1, "heldout-22.9", "echo-process", &dir);
    // SIGKILL the plugin's process 8 s after the arm starts moving (in the scan: the echo
    // server holds the pose, so the session would otherwise run to its scan time limit).
    let moving = SinceMotion::default();
    let killed = AtomicBool::new(false);
    let inject = |twin: &ur7e_twin::Twin, t: f64| {
        if moving.seconds(twin, t).is_some_and(|s| s > 8.0) && !killed.swap(true, Ordering::Relaxed)
        {
            let pid = pid.lock().unwrap().expect("plugin spawned");
            let status = std::process::Command::new("kill")
                .args(["-KILL", &pid.to_string()])
                .status()
                .expect("kill runs");
            assert!(status.success(), "kill -KILL {pid}: {status}");
        }
    };
    let run = run_monitored_with(config, SetupOptions::default(), &factory, &inject).unwrap();
    assert!(killed.load(Ordering::Relaxed), "never killed");
    assert_faulted_then_done(&run, |c| c.starts_with("policy/"));
    std::fs::remove_dir_all(&dir).ok();
}

/// A process-plugin manifest that runs the echo server on `port`.
fn echo_manifest(server: &std::path::Path, port: u16) -> policy_api::PluginManifest {
    let text = format!(
        "name = \"echo\"\nkind = \"process\"\nendpoint = \"ws://127.0.0.1:{port}\"\n\
         command = [{:?}, \"--port\", \"{port}\"]\n\
         chunk_length = 50\ndeadline_ms = 1000\nstartup_timeout_s = 20.0\n\
         action = {{ space = \"absolute_tcp_pose\", rotation = \"roll_pitch_yaw\" }}\n",
        server.display().to_string()
    );
    policy_api::PluginManifest::from_toml(&text).unwrap()
}
