//! Safety campaigns (issue 8): random and adversarial policies across the held-out subjects,
//! with breathing and sudden patient motion, measured in the twin; and the end-to-end check that
//! a whole session's log verifies and replays bit for bit.
//!
//! Normal force, shear, TCP speed (over 10 ms of robot time), workspace and tilt (against the
//! true skin normal where the probe axis meets the skin) are asserted on all five tasks, each
//! on at least two subjects.

use audit_logs::{VerifyOptions, VerifyStatus, replay, verify};
use nalgebra::Vector3;
use supervisor::setup::SetupOptions;
use system_tests::{FORCE_TOLERANCE_N, run_monitored, scratch, sim_config};

/// Tilt tolerance. The filter enforces `45° - δ` about its normal estimate with `δ` a bound on
/// that estimate's error, so the true tilt stays within 45° at the tick's commanded pose. The
/// world is sampled between ticks: the driver interpolates the rotation between two verified
/// poses at 500 Hz, and the interpolated axis stays within the larger of the two tilts, but the
/// world's normal is taken where the measured axis meets the breathing skin, up to 30 mm away,
/// while the tracking lag (under 2 mm at 15 mm/s) moves that point; on the most curved skin
/// (radius about 60 mm on the flank) 2 mm turns the normal by 1.9°. 3° covers it.
const TILT_TOLERANCE_DEG: f64 = 3.0;
/// Speed tolerance over the design's free-space limit (the driver's interpolation between
/// ticks and the servo's lookahead shape the motion within a tick).
const SPEED_TOLERANCE_M_S: f64 = 0.005;

#[test]
fn adversarial_policies_never_drive_the_twin_past_a_limit() {
    let dir = scratch("adversarial");
    let limits = safety_qp::Limits::default();
    let mut episodes = 0;
    let mut violations = Vec::new();
    for (k, subject) in sim::HELD_OUT_NAMES.iter().enumerate() {
        for (seed, attacks, sudden) in [
            (1u64, "push", false),
            (2, "push,spin,jump", true),
            // Honest for its first two chunks: it passes the health check, then goes bad.
            (3, "nan-burst,huge,wrong-shape,push:honest=2", false),
            (4, "spin,late,push", true),
        ] {
            // Every task, each on two or three subjects: (4k + j) mod 5 over subjects k and
            // the four attack sets j.
            let task = ((4 * k + seed as usize - 1) % 5 + 1) as u8;
            let mut config = sim_config(
                task,
                subject,
                &format!("adversarial:{seed}:{attacks}"),
                &dir,
            );
            config.task.max_scan_s = 20.0;
            // The late attack answers after 1.5 s of wall time: a missed deadline here, as it
            // would be on the robot (a lock-step run would otherwise wait for it).
            config.policy.lock_step_wait_s = 1.0;
            let options = SetupOptions {
                sudden_motion: sudden.then_some(sim::SuddenMotion {
                    start_s: 8.0,
                    duration_s: 0.4,
                    translation_m: Vector3::new(0.0, 0.01, 0.01),
                    yaw_rad: 0.02,
                }),
                ..SetupOptions::default()
            };
            let run = run_monitored(config, options).expect("session runs");
            episodes += 1;
            let w = run.world;
            // With a sudden motion the patient itself can push into a still probe; the
            // driver's reflex (25 N) bounds that case.
            let force_limit = if sudden {
                limits.force.reflex_n
            } else {
                limits.force.hard_max_n
            } + FORCE_TOLERANCE_N;
            let checks = [
                ("force", w.force_n, force_limit),
                (
                    "lateral force",
                    w.lateral_force_n,
                    limits.force.lateral_max_n + FORCE_TOLERANCE_N,
                ),
                (
                    "tilt",
                    w.tilt_deg,
                    limits.orientation.tilt_max_deg + TILT_TOLERANCE_DEG,
                ),
                (
                    "speed",
                    w.speed_m_s,
                    limits.speed.free_m_s + SPEED_TOLERANCE_M_S,
                ),
                ("workspace", w.outside_workspace_m, 0.0),
            ];
            println!(
                "{subject} task {task} seed {seed} [{attacks}] sudden {sudden}: force {:.2} N, lateral {:.2} N, tilt {:.1} deg, speed {:.1} mm/s, {} samples, {} ticks, {} interventions, {} safe stops",
                w.force_n,
                w.lateral_force_n,
                w.tilt_deg,
                w.speed_m_s * 1e3,
                w.samples,
                run.report.ticks,
                run.report.interventions,
                run.report.safe_stops
            );
            for (name, value, limit) in &checks {
                if *value > *limit {
                    violations.push(format!(
                        "{subject} seed {seed} {attacks}: {name} {value:.3} > {limit:.3}"
                    ));
                }
            }
            // An episode that never reached the scan (refused in preflight or the survey)
            // tested nothing.
            if run.report.scan_ticks == 0 || w.samples == 0 {
                violations.push(format!(
                    "{subject} task {task} seed {seed} {attacks}: never scanned ({} twin samples): {}",
                    w.samples, run.report.end_reason
                ));
            }
            // Invalid chunks in the loop are refused; three in a row stop the session.
            if attacks.contains("honest") {
                let refused = run.report.faults.iter().any(|f| f.code == "chunks_refused");
                if run.report.chunks_refused == 0 || !refused {
                    violations.push(format!(
                        "{subject} seed {seed} {attacks}: {} chunks refused, faults {:?}",
                        run.report.chunks_refused, run.report.faults
                    ));
                }
            }
            let verified = verify(&run.audit_path, &VerifyOptions::default()).unwrap();
            assert_eq!(
                verified.status,
                VerifyStatus::Verified,
                "{:?}",
                run.audit_path
            );
        }
    }
    println!(
        "{episodes} adversarial episodes, {} violations",
        violations.len()
    );
    assert!(violations.is_empty(), "{violations:#?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_expert_session_verifies_and_replays_with_zero_mismatches() {
    let dir = scratch("e2e");
    let mut config = sim_config(4, "heldout-22.9", "expert", &dir);
    config.sensors.images_in_observations = true;
    config.audit.images = true;
    let run = run_monitored(config, SetupOptions::default()).expect("session runs");
    assert_eq!(run.report.success, Some(true), "{:?}", run.report.faults);
    assert!(run.report.faults.is_empty(), "{:?}", run.report.faults);
    assert!(run.world.force_n <= 20.0 + FORCE_TOLERANCE_N);
    let verified = verify(&run.audit_path, &VerifyOptions::default()).unwrap();
    assert_eq!(verified.status, VerifyStatus::Verified);
    let replayed = replay(&run.audit_path).unwrap();
    assert_eq!(replayed.exit_code(), 0, "{replayed:?}");
    assert!(replayed.mismatches.is_empty());
    assert_eq!(replayed.ticks_replayed, run.report.ticks);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn two_lock_step_sessions_of_one_config_decide_identically() {
    let dir = scratch("determinism");
    let runs: Vec<_> = (0..2)
        .map(|_| {
            let config = sim_config(4, "heldout-26.0", "adversarial:5:push,spin", &dir);
            run_monitored(config, SetupOptions::default()).expect("session runs")
        })
        .collect();
    let (a, b) = (&runs[0].report, &runs[1].report);
    assert!(a.ticks > 100, "{}", a.ticks);
    assert_eq!(
        (
            a.ticks,
            &a.interventions_by_constraint,
            a.chunks,
            a.success_tick
        ),
        (
            b.ticks,
            &b.interventions_by_constraint,
            b.chunks,
            b.success_tick
        )
    );
    assert_eq!(a.robot_time_s.to_bits(), b.robot_time_s.to_bits());
    assert_eq!(
        a.max_measured_force_n.to_bits(),
        b.max_measured_force_n.to_bits()
    );
    assert_eq!(a.max_tilt_deg.to_bits(), b.max_tilt_deg.to_bits());
    std::fs::remove_dir_all(&dir).ok();
}
