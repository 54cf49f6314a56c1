//! Timing faults in real time (the twin on its own 500 Hz clock, as the robot runs): the slow
//! work is off the tick thread, and a state that is really stale gets the documented response.
//!
//! | fault | response |
//! |---|---|
//! | chunk QP slower than the driver's command deadline (0.2 s) | none: the tick never waits for it; the chunk is merged when it comes |
//! | chunk QP past the chunk deadline (1 s) | filter fault `chunk_qp_deadline`: arm stopped, safe stop, retract after the acknowledgement |
//! | RTDE stream silent for 50 ms, connection open | driver fault `stale_state` (no state package within 10 ms): arm stopped, safe stop, retract |
//!
//! The sessions here run one at a time: each needs the machine's cores in real time.

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use supervisor::setup::SetupOptions;
use system_tests::{
    SinceMotion, assert_faulted_then_done, builtin, codes, run_monitored, run_monitored_with,
    scratch, sim_config,
};

/// One real-time session at a time.
static REAL_TIME: Mutex<()> = Mutex::new(());

fn real_time_config(name: &str) -> (std::path::PathBuf, supervisor::config::SessionConfig) {
    let dir = scratch(name);
    let mut config = sim_config(1, "heldout-22.9", "expert", &dir);
    config.robot.lock_step = false;
    (dir, config)
}

#[test]
fn a_chunk_qp_slower_than_the_command_deadline_never_delays_a_command() {
    let _one = REAL_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let (dir, config) = real_time_config("slow-chunk-qp");
    // 0.3 s: one and a half times the driver's command deadline, so a tick that waited for
    // the chunk QP would trip it; well inside the chunk deadline of 1 s.
    let options = SetupOptions {
        slow_chunk_qp_s: Some(0.3),
        ..SetupOptions::default()
    };
    let run = run_monitored(config, options).unwrap();
    let r = &run.report;
    assert!(codes(&run).is_empty(), "{:?}", codes(&run));
    assert!(
        r.latency.chunk_filter.median_ms >= 300.0,
        "the injection did not slow the chunk QP: {:?}",
        r.latency.chunk_filter
    );
    assert!(
        r.chunks >= 2 && r.chunks_refused == 0,
        "{} chunks",
        r.chunks
    );
    assert_eq!(
        r.success,
        Some(true),
        "the scan did not reach the view: {r:?}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_chunk_qp_past_the_chunk_deadline_is_a_fault_and_the_arm_retracts() {
    let _one = REAL_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let (dir, config) = real_time_config("late-chunk-qp");
    let options = SetupOptions {
        slow_chunk_qp_s: Some(1.5),
        ..SetupOptions::default()
    };
    let run = run_monitored(config, options).unwrap();
    assert_faulted_then_done(&run, |c| c == "filter/chunk_qp_deadline");
    // The tick loop ran on while the chunk QP hung: no command deadline, no stale state.
    let faults = codes(&run);
    assert!(
        !faults.iter().any(|c| c.starts_with("driver/")),
        "{faults:?}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_silent_rtde_stream_is_a_stale_state_and_the_arm_stops() {
    let _one = REAL_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let (dir, config) = real_time_config("silent-rtde");
    // 50 ms without a state package, 2 s into the arm's motion: five times the 10 ms freshness
    // limit, far shorter than the 2 s after which the session calls the state lost.
    let moving = SinceMotion::default();
    let silenced = AtomicBool::new(false);
    let inject = |twin: &ur7e_twin::Twin, t: f64| {
        if moving.seconds(twin, t).is_some_and(|s| s > 2.0)
            && !silenced.swap(true, Ordering::Relaxed)
        {
            twin.silence_rtde_output(Duration::from_millis(50));
        }
    };
    let run = run_monitored_with(config, SetupOptions::default(), &builtin, &inject).unwrap();
    assert!(
        silenced.load(Ordering::Relaxed),
        "the stream was never silenced"
    );
    assert_faulted_then_done(&run, |c| c == "driver/stale_state");
    std::fs::remove_dir_all(&dir).ok();
}
