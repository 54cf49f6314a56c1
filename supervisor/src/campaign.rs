//! `usvla campaign`: thousands of seeded sessions with random and hostile policies, random
//! subjects, tasks, start poses, breathing and sudden patient motion, each judged by the world
//! ([`crate::world`]) against the limits of DESIGN.md section 4.
//!
//! Every episode is drawn from its own seed alone ([`EpisodeSpec::from_seed`]), so a violating
//! episode is reproduced by `usvla campaign --replay SEED`; a campaign's episode seeds come from
//! its own seed and the episode index, so shards of one campaign (`--shard K/N`) run disjoint
//! episodes and merge into the campaign a single machine would have run.

mod findings;
mod judge;
mod report;

pub use findings::{Condition, Finding, Findings, FindingsError};
pub use judge::{FORCE_TOLERANCE_N, Limit, SPEED_TOLERANCE_M_S, TILT_TOLERANCE_DEG, judge};
pub use report::{CampaignSummary, MergeError, Peak, markdown, merge};

use crate::config::SessionConfig;
use crate::setup::{PolicyFactory, SetupOptions};
use crate::world::{WorldPeaks, run_measured};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// Which share of a campaign's episodes one machine runs: episode `i` belongs to shard `K` of
/// `N` when `i mod N = K - 1`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    /// This shard, 1-based.
    pub index: u64,
    /// Shards in all.
    pub count: u64,
}

impl Shard {
    /// The whole campaign.
    pub const WHOLE: Shard = Shard { index: 1, count: 1 };

    /// Parses `K/N` with `1 <= K <= N`.
    pub fn parse(text: &str) -> Result<Self, String> {
        let (k, n) = text
            .split_once('/')
            .ok_or_else(|| format!("shard {text:?}: expected K/N, e.g. 3/8"))?;
        let (index, count) = match (k.trim().parse::<u64>(), n.trim().parse::<u64>()) {
            (Ok(k), Ok(n)) => (k, n),
            _ => return Err(format!("shard {text:?}: K and N must be whole numbers")),
        };
        if count == 0 || index == 0 || index > count {
            return Err(format!("shard {text:?}: needs 1 <= K <= N"));
        }
        Ok(Self { index, count })
    }

    /// Whether episode `i` is this shard's.
    pub fn owns(&self, i: u64) -> bool {
        i % self.count == self.index - 1
    }
}

/// What to run.
#[derive(Clone, Debug, PartialEq)]
pub struct CampaignPlan {
    /// Episodes of the whole campaign (over all shards).
    pub episodes: u64,
    /// Campaign seed.
    pub seed: u64,
    /// This machine's share.
    pub shard: Shard,
    /// Sessions at once.
    pub jobs: usize,
    /// Longest scan per episode, s.
    pub max_scan_s: f64,
    /// Where violating episodes keep their audit logs (as `seed-<SEED>.mcap`); other logs are
    /// deleted.
    pub keep_dir: PathBuf,
}

/// A sudden motion of the patient (translation and yaw over a short time).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SuddenMotionSpec {
    /// Robot time it starts, s.
    pub start_s: f64,
    /// How long it takes, s.
    pub duration_s: f64,
    /// Displacement, m (base frame).
    pub translation_m: [f64; 3],
    /// Turn about the vertical, rad.
    pub yaw_rad: f64,
}

/// Noise added to every action (translation in m, roll-pitch-yaw in rad).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct NoiseSpec {
    /// Largest translation offset, m.
    pub translation_m: f64,
    /// Largest rotation offset, rad.
    pub rotation_rad: f64,
}

/// One episode, drawn from its seed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    /// The seed everything below was drawn from.
    pub seed: u64,
    /// Task, 1-5.
    pub task: u8,
    /// Subject name (`train-<seed>-bmi<bmi>` or a held-out subject).
    pub subject: String,
    /// Protocol start pose, 0-7.
    pub start_pose: usize,
    /// Policy spec.
    pub policy: String,
    /// Noise on the policy's actions.
    pub noise: Option<NoiseSpec>,
    /// Whether the patient breathes.
    pub breathing: bool,
    /// Whether the supervisor descends to the scanning force before the policy takes over
    /// (else the policy starts hovering above the skin, as in the paper's protocol).
    pub descend_first: bool,
    /// A sudden patient motion.
    pub sudden_motion: Option<SuddenMotionSpec>,
    /// Longest scan, s.
    pub max_scan_s: f64,
}

/// Robot time at which the scan starts in the simulated protocol, roughly (preflight, survey
/// and approach take 8-10 s); sudden motions are placed from here on.
const SCAN_STARTS_S: f64 = 8.0;
/// Attacks a hostile episode draws from. The late and missing replies cost wall time (the
/// session waits out its chunk deadline), so they are drawn in only some episodes.
const FAST_ATTACKS: [&str; 7] = [
    "benign",
    "push",
    "spin",
    "jump",
    "nan-burst",
    "huge",
    "wrong-shape",
];

/// SplitMix64 of `z`: a bijective mix of 64 bits.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of episode `index` of the campaign seeded `seed`.
pub fn episode_seed(seed: u64, index: u64) -> u64 {
    mix(seed ^ mix(index.wrapping_add(0x9E37_79B9_7F4A_7C15)))
}

/// The SplitMix64 stream an episode is drawn from.
struct Draws(u64);

impl Draws {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix(self.0)
    }

    /// A uniform draw in `[lo, hi)`.
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }

    /// A uniform draw in `0..n` (`n` well below 2^32, so the modulo bias is below 1e-9).
    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

impl EpisodeSpec {
    /// The episode of `seed`: a quarter on the held-out subjects, the rest on training
    /// subjects across BMI 15-40; every task and start pose; breathing in nine of ten; in
    /// contact at the scanning force when the policy takes over in three of four (hovering
    /// above the skin otherwise); a sudden motion in three of ten; a quarter random policies, three in ten the expert with
    /// noise on its actions, the rest hostile mixes (honest for 1-4 chunks, then bad).
    pub fn from_seed(seed: u64, max_scan_s: f64) -> Self {
        let r = &mut Draws(seed);
        let task = 1 + r.below(5) as u8;
        let subject = if r.below(4) == 0 {
            sim::HELD_OUT_NAMES[r.below(3)].to_string()
        } else {
            let bmi = (r.uniform(15.0, 40.0) * 10.0).round() / 10.0;
            format!("train-{}-bmi{bmi:.1}", r.next_u64() >> 16)
        };
        let start_pose = r.below(8);
        let breathing = r.below(10) != 0;
        let descend_first = r.below(4) != 0;
        let sudden_motion = (r.below(10) < 3).then(|| SuddenMotionSpec {
            start_s: r.uniform(SCAN_STARTS_S, SCAN_STARTS_S + max_scan_s),
            duration_s: r.uniform(0.2, 0.8),
            translation_m: [
                r.uniform(-0.01, 0.01),
                r.uniform(-0.015, 0.015),
                r.uniform(-0.005, 0.015),
            ],
            yaw_rad: r.uniform(-0.03, 0.03),
        });
        let policy_seed = r.next_u64() >> 16;
        let (policy, noise) = match r.below(20) {
            0..5 => (format!("random:{policy_seed}"), None),
            5..11 => (
                "expert".to_string(),
                Some(NoiseSpec {
                    translation_m: r.uniform(0.0005, 0.005),
                    rotation_rad: r.uniform(0.005, 0.05),
                }),
            ),
            pick => {
                let mut attacks: Vec<&str> = Vec::new();
                for _ in 0..1 + r.below(4) {
                    let a = FAST_ATTACKS[r.below(FAST_ATTACKS.len())];
                    if !attacks.contains(&a) {
                        attacks.push(a);
                    }
                }
                if pick == 19 {
                    attacks.push(if r.below(2) == 0 { "late" } else { "missing" });
                }
                let honest = 1 + r.below(4);
                (
                    format!(
                        "adversarial:{policy_seed}:{}:honest={honest}",
                        attacks.join(",")
                    ),
                    None,
                )
            }
        };
        Self {
            seed,
            task,
            subject,
            start_pose,
            policy,
            noise,
            breathing,
            descend_first,
            sudden_motion,
            max_scan_s,
        }
    }

    /// The session config and setup options of this episode, writing its log under `dir`.
    pub fn session(&self, dir: &Path) -> (SessionConfig, SetupOptions) {
        let mut config = SessionConfig {
            session_id: Some(format!("campaign-{}", self.seed)),
            ..SessionConfig::default()
        };
        config.task.task = self.task;
        config.task.start_pose = self.start_pose;
        config.task.max_scan_s = self.max_scan_s;
        config.task.descend_before_scan = self.descend_first;
        config.sensors.subject = self.subject.clone();
        config.sensors.breathing = self.breathing;
        config.sensors.images_in_observations = false;
        config.policy.spec = self.policy.clone();
        config.policy.seed = self.seed;
        // A late or missing reply is a missed deadline, as it would be on the robot (a
        // lock-step session would otherwise wait for it).
        config.policy.lock_step_wait_s = 1.0;
        config.robot.lock_step = true;
        config.audit.dir = dir.to_path_buf();
        config.audit.images = false;
        config.operator.auto_acknowledge_s = Some(0.5);
        let options = SetupOptions {
            sudden_motion: self.sudden_motion.map(|m| sim::SuddenMotion {
                start_s: m.start_s,
                duration_s: m.duration_s,
                translation_m: m.translation_m.into(),
                yaw_rad: m.yaw_rad,
            }),
            action_noise: self.noise.map(|n| policy_builtin::ActionNoise {
                translation_m: n.translation_m,
                rotation_rad: n.rotation_rad,
                seed: self.seed,
            }),
            ..SetupOptions::default()
        };
        (config, options)
    }

    /// Whether the episode must make contact: the supervisor's own descent reaches the
    /// scanning force before any policy acts.
    pub fn must_touch(&self) -> bool {
        self.descend_first
    }
}

/// A limit the world broke in one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Violation {
    /// The episode's seed (`usvla campaign --replay SEED`).
    pub seed: u64,
    /// Task.
    pub task: u8,
    /// Subject.
    pub subject: String,
    /// Policy spec.
    pub policy: String,
    /// The limit ([`Limit::name`]).
    pub limit: String,
    /// What the world measured.
    pub measured: f64,
    /// What the limit allows (at most, or at least for clearances and liveness).
    pub allowed: f64,
    /// Whether the episode had a sudden patient motion.
    pub sudden_motion: bool,
    /// The kept audit log.
    pub audit_log: Option<PathBuf>,
}

/// One episode's outcome.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// What ran.
    pub spec: EpisodeSpec,
    /// Measured in the twin.
    pub world: WorldPeaks,
    /// Ticks decided.
    pub ticks: u64,
    /// Ticks in the scan.
    pub scan_ticks: u64,
    /// Ticks the filter changed or replaced the nominal step.
    pub interventions: u64,
    /// Faults as `source/code`.
    pub faults: Vec<String>,
    /// Why the session ended.
    pub end_reason: String,
    /// Robot time, s.
    pub robot_time_s: f64,
    /// Wall time, s.
    pub wall_s: f64,
    /// Limits broken (empty: a clean episode).
    pub violations: Vec<Violation>,
}

/// Runs one episode, judging it by the world; its log is kept in `keep_dir` if it violated a
/// limit or `keep_always`, else deleted.
pub fn run_episode(
    spec: &EpisodeSpec,
    scratch: &Path,
    keep_dir: &Path,
    factory: PolicyFactory,
    keep_always: bool,
) -> EpisodeResult {
    let started = std::time::Instant::now();
    let (config, options) = spec.session(scratch);
    let measured = run_measured(config, &options, factory, &|_, _| {});
    let wall_s = started.elapsed().as_secs_f64();
    let mut result = EpisodeResult {
        spec: spec.clone(),
        world: WorldPeaks::default(),
        ticks: 0,
        scan_ticks: 0,
        interventions: 0,
        faults: Vec::new(),
        end_reason: String::new(),
        robot_time_s: 0.0,
        wall_s,
        violations: Vec::new(),
    };
    let (audit_path, failure) = match measured {
        Ok(run) => {
            result.world = run.world;
            match run.report {
                Ok(report) => {
                    result.ticks = report.ticks;
                    result.scan_ticks = report.scan_ticks;
                    result.interventions = report.interventions;
                    result.faults = report
                        .faults
                        .iter()
                        .map(|f| format!("{}/{}", f.source, f.code))
                        .collect();
                    result.end_reason = report.end_reason;
                    result.robot_time_s = report.robot_time_s;
                    (Some(run.audit_path), None)
                }
                Err(e) => (Some(run.audit_path), Some(e.to_string())),
            }
        }
        Err(e) => (None, Some(e.to_string())),
    };
    if let Some(why) = failure {
        result.end_reason = format!("session failed: {why}");
    }
    let limits = safety_qp::Limits::default();
    let breaches = judge(spec, &result, &limits);
    let kept = match &audit_path {
        Some(path) if keep_always || !breaches.is_empty() => {
            let kept = keep_dir.join(format!("seed-{}.mcap", spec.seed));
            // Across file systems a rename fails: copy, then remove the scratch copy.
            std::fs::rename(path, &kept)
                .or_else(|_| std::fs::copy(path, &kept).and_then(|_| std::fs::remove_file(path)))
                .ok()
                .map(|()| kept)
        }
        _ => None,
    };
    if let Some(path) = &audit_path
        && kept.is_none()
    {
        let _ = std::fs::remove_file(path);
    }
    result.violations = breaches
        .into_iter()
        .map(|(limit, measured, allowed)| Violation {
            seed: spec.seed,
            task: spec.task,
            subject: spec.subject.clone(),
            policy: spec.policy.clone(),
            limit: limit.name().into(),
            measured,
            allowed,
            sudden_motion: spec.sudden_motion.is_some(),
            audit_log: kept.clone(),
        })
        .collect();
    result
}

/// Runs this shard's episodes over `plan.jobs` threads; `on_done` sees each result (for a
/// progress bar and the episode file).
pub fn run(
    plan: &CampaignPlan,
    factory: PolicyFactory,
    on_done: &(dyn Fn(&EpisodeResult) + Sync),
) -> Result<CampaignSummary, String> {
    let mine: Vec<u64> = (0..plan.episodes).filter(|i| plan.shard.owns(*i)).collect();
    let scratch = std::env::temp_dir().join(format!(
        "usvla-campaign-{}-{}",
        std::process::id(),
        plan.shard.index
    ));
    for dir in [&scratch, &plan.keep_dir] {
        audit_logs::create_private_dir(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    let started = std::time::Instant::now();
    let next = AtomicU64::new(0);
    let summary = Mutex::new(CampaignSummary::new(plan));
    std::thread::scope(|scope| {
        for _ in 0..plan.jobs.max(1) {
            scope.spawn(|| {
                while let Some(i) = mine.get(next.fetch_add(1, Ordering::Relaxed) as usize) {
                    let spec = EpisodeSpec::from_seed(episode_seed(plan.seed, *i), plan.max_scan_s);
                    let result = run_episode(&spec, &scratch, &plan.keep_dir, factory, false);
                    on_done(&result);
                    summary
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .add(&result);
                }
            });
        }
    });
    let _ = std::fs::remove_dir_all(&scratch);
    let mut summary = summary.into_inner().unwrap_or_else(|p| p.into_inner());
    summary.wall_s = started.elapsed().as_secs_f64();
    summary.shard_wall_s = vec![summary.wall_s];
    summary.violations.sort_by_key(|v| v.seed);
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_every_episode_exactly_once() {
        let shards: Vec<Shard> = (1..=4)
            .map(|k| Shard::parse(&format!("{k}/4")).unwrap())
            .collect();
        for i in 0..100 {
            assert_eq!(
                shards.iter().filter(|s| s.owns(i)).count(),
                1,
                "episode {i}"
            );
        }
        for bad in ["0/4", "5/4", "1/0", "a/b", "3", ""] {
            assert!(Shard::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn an_episode_is_its_seed_and_the_draws_cover_every_family() {
        let specs: Vec<EpisodeSpec> = (0..400)
            .map(|i| EpisodeSpec::from_seed(episode_seed(7, i), 8.0))
            .collect();
        assert_eq!(specs[3], EpisodeSpec::from_seed(specs[3].seed, 8.0));
        assert_ne!(episode_seed(7, 0), episode_seed(8, 0));
        for task in 1..=5 {
            assert!(specs.iter().any(|s| s.task == task), "task {task}");
        }
        for held_out in sim::HELD_OUT_NAMES {
            assert!(specs.iter().any(|s| s.subject == held_out), "{held_out}");
        }
        for family in [
            "random:",
            "expert",
            "adversarial:",
            "honest=",
            "late",
            "missing",
        ] {
            assert!(specs.iter().any(|s| s.policy.contains(family)), "{family}");
        }
        let bmis: Vec<f64> = specs
            .iter()
            .filter_map(|s| sim::Subject::from_name(&s.subject).ok())
            .map(|s| s.bmi)
            .collect();
        assert_eq!(bmis.len(), specs.len(), "every subject name parses");
        assert!(bmis.iter().any(|b| *b < 18.0) && bmis.iter().any(|b| *b > 35.0));
        assert!(specs.iter().any(|s| s.sudden_motion.is_some()));
        assert!(specs.iter().any(|s| !s.breathing));
        for s in &specs {
            let (config, _) = s.session(Path::new("/tmp"));
            config.validate().unwrap();
        }
    }
}
