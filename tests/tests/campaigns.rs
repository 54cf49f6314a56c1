//! Safety campaigns: a fixed-seed subset of `usvla campaign` (random, hostile and noisy-expert
//! policies on random subjects, tasks and start poses), and targeted attack sets across the
//! held-out subjects, with breathing and sudden patient motion, all measured in the twin; and
//! the end-to-end check that a whole session's log verifies and replays bit for bit.
//!
//! Normal force, shear, TCP speed (over one tick of robot time), workspace and tilt (against
//! the true skin normal where the probe axis meets the skin) are asserted on all five tasks,
//! each on at least two subjects; the campaign subset adds joint limits, the clearance of the
//! arm's links from the patient and the bed, and liveness (the scan reached, contact made).

use audit_logs::{VerifyOptions, VerifyStatus, replay, verify};
use nalgebra::Vector3;
use supervisor::campaign::{
    self, CampaignPlan, FORCE_TOLERANCE_N, SPEED_TOLERANCE_M_S, Shard, TILT_TOLERANCE_DEG,
};
use supervisor::setup::SetupOptions;
use system_tests::{builtin, run_monitored, scratch, sim_config};

/// Episodes of the CI subset: about two and a half minutes on two cores.
const SUBSET_EPISODES: u64 = 150;

/// The register of open findings (`safety/campaign-findings.toml`).
fn findings() -> campaign::Findings {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../safety/campaign-findings.toml"
    );
    let text = std::fs::read_to_string(path).expect("safety/campaign-findings.toml");
    campaign::Findings::parse(&text).expect("the findings register parses")
}

#[test]
fn a_fixed_seed_campaign_subset_breaks_no_limit_beyond_the_open_findings() {
    let dir = scratch("campaign-subset");
    let plan = CampaignPlan {
        episodes: SUBSET_EPISODES,
        seed: 14,
        shard: Shard::WHOLE,
        jobs: 2,
        max_scan_s: 8.0,
        keep_dir: dir.join("violations"),
    };
    let summary = campaign::run(&plan, &builtin, &|_| {}).expect("the campaign runs");
    let findings = findings();
    println!("{}", campaign::markdown(&summary, Some(&findings)));
    assert_eq!(summary.episodes, SUBSET_EPISODES);
    // The subset covers what the campaign claims to: every task, held-out and training
    // subjects, each policy family, sudden motions, and episodes in contact.
    for task in 1..=5u8 {
        assert!(
            summary.by_task.get(&task).is_some_and(|n| *n > 10),
            "{:?}",
            summary.by_task
        );
    }
    assert!(summary.by_policy.len() >= 4, "{:?}", summary.by_policy);
    assert!(summary.held_out_episodes > 10 && summary.sudden_motion_episodes > 10);
    assert!(summary.peaks["contact made"].episodes > SUBSET_EPISODES / 2);
    assert!(
        summary.peaks["normal force"].measured > 5.0,
        "{:?}",
        summary.peaks
    );
    // Every violation is an open finding of the register, no worse than recorded there.
    let unexplained: Vec<_> = summary
        .violations
        .iter()
        .filter(|v| findings.covering(v).is_none())
        .collect();
    for v in &summary.violations {
        if let Some(f) = findings.covering(v) {
            println!(
                "open finding {}: seed {} {} {:.4}",
                f.id, v.seed, v.limit, v.measured
            );
        }
    }
    assert!(unexplained.is_empty(), "{unexplained:#?}");
    std::fs::remove_dir_all(&dir).ok();
}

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

/// Episodes of the seed-2026 campaign that broke the normal-force limit, rerun from their
/// seeds and judged by the world as `usvla campaign --replay` does: none breaks the normal
/// force now, each shows the fault that made the arm yield, and any other limit it breaks is
/// an open finding's.
///
/// - A patient who rose into the probe while the arm held still after the driver's reflex:
///   57.3 N (seed 15783515415311256969, random policy), 38.2 N (6666075800788864250) and
///   37.3 N (830994285598831505, hostile policy). The supervisor's stop had cut the reflex's
///   back-off short, and one 5 mm step at 10 mm/s could not outrun the patient; the back-off
///   now goes on past a stop, step after step while the force stays up, at 40 mm/s. The first
///   no longer presses hard at all: the shear's friction term keeps its force near 11 N, and
///   the filter stops the random policy (`filter/safe_stop`) before the patient rises.
/// - A stop in contact after three refused chunks of a hostile policy pushing at 20 N, with
///   breathing pressing into the held probe: 21.8 N (7434544371613078686) and 22.2 N
///   (9758835140258399995). The stop now lifts the probe off the skin first.
#[test]
fn episodes_that_once_pressed_too_hard_are_clean() {
    let findings = findings();
    let seeds = [
        (15783515415311256969u64, "filter/safe_stop"),
        (6666075800788864250, "driver/force_reflex"),
        (830994285598831505, "driver/force_reflex"),
        (7434544371613078686, "policy/chunks_refused"),
        (9758835140258399995, "policy/chunks_refused"),
    ];
    rerun_in_contact(
        "pressed-too-hard",
        seeds.map(|(seed, _)| seed),
        |seed, result| {
            let yielded_by = seeds.iter().find(|(s, _)| *s == seed).unwrap().1;
            assert!(
                result.faults.iter().any(|f| f == yielded_by),
                "seed {seed}: {:?}",
                result.faults
            );
            let uncovered: Vec<_> = result
                .violations
                .iter()
                .filter(|v| v.limit == "normal force" || findings.covering(v).is_none())
                .collect();
            assert!(uncovered.is_empty(), "seed {seed}: {uncovered:#?}");
        },
    );
}

/// Reruns the campaign episodes of `seeds` as `usvla campaign --replay` does, asserts that each
/// made contact, and hands each result to `check`.
fn rerun_in_contact(
    name: &str,
    seeds: impl IntoIterator<Item = u64>,
    mut check: impl FnMut(u64, &campaign::EpisodeResult),
) {
    let dir = scratch(name);
    let keep = dir.join("violations");
    std::fs::create_dir_all(&keep).unwrap();
    for seed in seeds {
        let spec = campaign::EpisodeSpec::from_seed(seed, 8.0);
        let result = campaign::run_episode(&spec, &dir, &keep, &builtin, false);
        assert!(result.world.contact_samples > 0, "seed {seed}: no contact");
        check(seed, &result);
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Episodes of the seed-2026 campaign whose shear in the twin's world once broke its limit
/// (10 N plus the 1.5 N tolerance), both random policies dithering sideways in contact: 12.8 N
/// (6678323843419190739, task 4, with a sudden motion) and 12.5 N (11319031765015477041, task
/// 1). The twin's tangential force is the pressure's part along the skin plus Coulomb friction,
/// which flips with the sliding direction; the filter's shear prediction now lets the friction
/// reverse (`force.friction_max`). Both make contact and stay within every limit.
#[test]
fn episodes_that_once_sheared_too_hard_are_clean() {
    let seeds = [6678323843419190739u64, 11319031765015477041];
    rerun_in_contact("sheared-too-hard", seeds, |seed, result| {
        assert!(
            result.violations.is_empty(),
            "seed {seed}: {:#?}",
            result.violations
        );
    });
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
    // Success needs 15 held ticks within the tolerances at scanning force, so the nearest
    // tick is within them and at least 15 ticks were at scanning force.
    let closest = run.report.closest_view.expect("the scan was scored");
    assert!(closest.tolerance_multiple <= 1.0, "{closest:?}");
    assert!(
        closest.distance_mm <= 5.0 && closest.angle_deg <= 7.0,
        "{closest:?}"
    );
    assert!(run.report.scanning_force_ticks >= 15);
    let verified = verify(&run.audit_path, &VerifyOptions::default()).unwrap();
    assert_eq!(verified.status, VerifyStatus::Verified);
    let replayed = replay(&run.audit_path).unwrap();
    assert_eq!(replayed.exit_code(), 0, "{replayed:?}");
    assert!(replayed.mismatches.is_empty());
    assert_eq!(replayed.ticks_replayed, run.report.ticks);
    std::fs::remove_dir_all(&dir).ok();
}

/// Every tick and chunk decision of a log, as canonical JSON without the wall-clock solve
/// times (the one field of a decision that is not decided) and without the record's place in
/// the hash chain (`audit`: its sequence number counts the robot states logged before it,
/// and the start-up before the lock-step clock takes over runs on the wall clock).
fn decisions(path: &std::path::Path) -> Vec<String> {
    use audit_logs::reader::{Item, read_file};
    use audit_logs::topics;
    fn strip_wall_times(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(map) => {
                map.remove("solve_time_s");
                map.values_mut().for_each(strip_wall_times);
            }
            serde_json::Value::Array(items) => items.iter_mut().for_each(strip_wall_times),
            _ => {}
        }
    }
    let mut topic_of = std::collections::HashMap::new();
    let mut out = Vec::new();
    let end = read_file(path, 1 << 28, |item| {
        match item {
            Item::Channel { id, topic, .. } => {
                topic_of.insert(id, topic.to_string());
            }
            Item::Message { header, data } => {
                if let Some(topic @ (topics::TICK | topics::CHUNK)) =
                    topic_of.get(&header.channel_id).map(String::as_str)
                {
                    let mut v: serde_json::Value =
                        serde_json::from_slice(data).expect("a decision record is JSON");
                    if let Some(record) = v.as_object_mut() {
                        record.remove("audit");
                    }
                    strip_wall_times(&mut v);
                    out.push(format!("{topic} {v}"));
                }
            }
            _ => {}
        }
        std::ops::ControlFlow::Continue(())
    })
    .expect("the log reads");
    assert_eq!(end, audit_logs::reader::ReadEnd::Complete);
    out
}

#[test]
fn two_lock_step_sessions_of_one_config_decide_identically() {
    let dir = scratch("determinism");
    let runs: Vec<_> = (0..2)
        .map(|k| {
            let mut config = sim_config(4, "heldout-26.0", "adversarial:5:push,spin", &dir);
            config.session_id = Some(format!("determinism-{k}"));
            run_monitored(config, SetupOptions::default()).expect("session runs")
        })
        .collect();
    let (a, b) = (
        decisions(&runs[0].audit_path),
        decisions(&runs[1].audit_path),
    );
    assert!(a.len() > 100, "{} decisions", a.len());
    let first_difference = a.iter().zip(&b).position(|(x, y)| x != y);
    assert_eq!(
        first_difference, None,
        "decision {first_difference:?} differs"
    );
    assert_eq!(a.len(), b.len());
    assert!(a.iter().any(|d| d.starts_with(audit_logs::topics::CHUNK)));
    std::fs::remove_dir_all(&dir).ok();
}
