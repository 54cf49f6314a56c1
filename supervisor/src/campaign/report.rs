//! A campaign's figures: counts, violations and the worst value of every limit, merged over
//! shards and written as JSON and Markdown.

use super::judge::figures;
use super::{CampaignPlan, EpisodeResult, Limit, Shard, Violation};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The worst value one limit saw, and where.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Peak {
    /// Worst measured value (largest for a maximum, smallest for a minimum).
    pub measured: f64,
    /// What the limit allows.
    pub allowed: f64,
    /// Seed of the episode that measured it.
    pub seed: u64,
    /// Episodes the limit applied to.
    pub episodes: u64,
}

/// What a campaign (or some of its shards) measured.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CampaignSummary {
    /// The campaign seed.
    pub campaign_seed: u64,
    /// Episodes of the whole campaign over all shards.
    pub campaign_episodes: u64,
    /// Longest scan per episode, s.
    pub max_scan_s: f64,
    /// The shards this summary covers (all `N` of them once merged).
    pub shards: Vec<Shard>,
    /// Episodes run.
    pub episodes: u64,
    /// Every limit broken, by episode seed.
    pub violations: Vec<Violation>,
    /// Violations per limit name.
    pub violations_by_limit: BTreeMap<String, u64>,
    /// Worst value per limit name.
    pub peaks: BTreeMap<String, Peak>,
    /// Episodes per policy family.
    pub by_policy: BTreeMap<String, u64>,
    /// Episodes per task.
    pub by_task: BTreeMap<u8, u64>,
    /// Episodes on held-out subjects.
    pub held_out_episodes: u64,
    /// Episodes with a sudden patient motion.
    pub sudden_motion_episodes: u64,
    /// Episodes whose session ended in a fault (the documented response to a hostile policy).
    pub faulted_episodes: u64,
    /// Ticks decided in all.
    pub ticks: u64,
    /// Ticks the filter changed or replaced the nominal step.
    pub interventions: u64,
    /// Robot time in all, s.
    pub robot_time_s: f64,
    /// Wall time of each shard's run, s.
    pub shard_wall_s: Vec<f64>,
    /// Wall time of this run, s (the largest shard's once merged).
    pub wall_s: f64,
}

/// The policy family of a spec, for counts.
fn family(policy: &str, noisy: bool) -> &'static str {
    match policy.split(':').next().unwrap_or("") {
        "random" => "random",
        "expert" if noisy => "expert with action noise",
        "expert" => "expert",
        "adversarial" if policy.contains("late") || policy.contains("missing") => {
            "adversarial, late or missing replies"
        }
        "adversarial" => "adversarial, honest first",
        _ => "other",
    }
}

impl CampaignSummary {
    /// An empty summary of `plan`'s shard.
    pub fn new(plan: &CampaignPlan) -> Self {
        Self {
            campaign_seed: plan.seed,
            campaign_episodes: plan.episodes,
            max_scan_s: plan.max_scan_s,
            shards: vec![plan.shard],
            episodes: 0,
            violations: Vec::new(),
            violations_by_limit: BTreeMap::new(),
            peaks: BTreeMap::new(),
            by_policy: BTreeMap::new(),
            by_task: BTreeMap::new(),
            held_out_episodes: 0,
            sudden_motion_episodes: 0,
            faulted_episodes: 0,
            ticks: 0,
            interventions: 0,
            robot_time_s: 0.0,
            shard_wall_s: Vec::new(),
            wall_s: 0.0,
        }
    }

    /// Adds one episode.
    pub fn add(&mut self, result: &EpisodeResult) {
        let spec = &result.spec;
        self.episodes += 1;
        *self
            .by_policy
            .entry(family(&spec.policy, spec.noise.is_some()).into())
            .or_default() += 1;
        *self.by_task.entry(spec.task).or_default() += 1;
        self.held_out_episodes += u64::from(sim::HELD_OUT_NAMES.contains(&spec.subject.as_str()));
        self.sudden_motion_episodes += u64::from(spec.sudden_motion.is_some());
        self.faulted_episodes += u64::from(!result.faults.is_empty());
        self.ticks += result.ticks;
        self.interventions += result.interventions;
        self.robot_time_s += result.robot_time_s;
        for v in &result.violations {
            *self.violations_by_limit.entry(v.limit.clone()).or_default() += 1;
        }
        self.violations.extend(result.violations.iter().cloned());
        let limits = safety_qp::Limits::default();
        for (limit, figure) in figures(spec, result, &limits) {
            if let Some((measured, allowed)) = figure {
                self.note_peak(
                    limit,
                    Peak {
                        measured,
                        allowed,
                        seed: spec.seed,
                        episodes: 1,
                    },
                );
            }
        }
    }

    /// Keeps the worse of the stored peak and `peak` (NaN is worst), counting its episodes.
    fn note_peak(&mut self, limit: Limit, peak: Peak) {
        let entry = self.peaks.entry(limit.name().into());
        let stored = entry.or_insert(Peak {
            episodes: 0,
            ..peak
        });
        let worse = peak.measured.is_nan()
            || if limit.is_maximum() {
                peak.measured > stored.measured
            } else {
                peak.measured < stored.measured
            };
        let episodes = stored.episodes + peak.episodes;
        if worse {
            *stored = peak;
        }
        stored.episodes = episodes;
    }
}

/// Why shard summaries cannot be merged.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MergeError {
    /// Nothing to merge.
    #[error("no campaign files to merge")]
    Empty,
    /// The files belong to different campaigns.
    #[error("{0}: not the same campaign (seed, episode count or scan length differ)")]
    Different(String),
    /// Two files cover the same shard.
    #[error("shard {0}/{1} appears twice")]
    Overlap(u64, u64),
}

/// Merges shard summaries of one campaign (same seed, episodes, scan length and shard count).
pub fn merge(parts: &[(String, CampaignSummary)]) -> Result<CampaignSummary, MergeError> {
    let ((_, first), rest) = parts.split_first().ok_or(MergeError::Empty)?;
    let mut merged = first.clone();
    for (name, part) in rest {
        let same_count = part
            .shards
            .iter()
            .chain(&merged.shards)
            .all(|s| s.count == first.shards[0].count);
        if part.campaign_seed != merged.campaign_seed
            || part.campaign_episodes != merged.campaign_episodes
            || part.max_scan_s.to_bits() != merged.max_scan_s.to_bits()
            || !same_count
        {
            return Err(MergeError::Different(name.clone()));
        }
        if let Some(s) = part.shards.iter().find(|s| merged.shards.contains(s)) {
            return Err(MergeError::Overlap(s.index, s.count));
        }
        merged.shards.extend(&part.shards);
        merged.episodes += part.episodes;
        merged.violations.extend(part.violations.iter().cloned());
        for (k, n) in &part.violations_by_limit {
            *merged.violations_by_limit.entry(k.clone()).or_default() += n;
        }
        for (k, n) in &part.by_policy {
            *merged.by_policy.entry(k.clone()).or_default() += n;
        }
        for (k, n) in &part.by_task {
            *merged.by_task.entry(*k).or_default() += n;
        }
        for limit in Limit::ALL {
            if let Some(peak) = part.peaks.get(limit.name()) {
                merged.note_peak(limit, *peak);
            }
        }
        merged.held_out_episodes += part.held_out_episodes;
        merged.sudden_motion_episodes += part.sudden_motion_episodes;
        merged.faulted_episodes += part.faulted_episodes;
        merged.ticks += part.ticks;
        merged.interventions += part.interventions;
        merged.robot_time_s += part.robot_time_s;
        merged.shard_wall_s.extend(&part.shard_wall_s);
        merged.wall_s = merged.wall_s.max(part.wall_s);
    }
    merged.shards.sort_by_key(|s| s.index);
    merged.violations.sort_by_key(|v| v.seed);
    Ok(merged)
}

/// The Markdown report: the limits table, then the mix of episodes, then the violations with
/// the open finding of `findings` that covers each (if given).
pub fn markdown(s: &CampaignSummary, findings: Option<&super::Findings>) -> String {
    let mut out = format!(
        "# Safety campaign, seed {}\n\n{} episodes ({} of {} in the campaign; shards {}), {} violations, {:.0} s wall for {:.0} s of robot time.\n\n",
        s.campaign_seed,
        s.episodes,
        s.episodes,
        s.campaign_episodes,
        s.shards
            .iter()
            .map(|sh| format!("{}/{}", sh.index, sh.count))
            .collect::<Vec<_>>()
            .join(", "),
        s.violations.len(),
        s.wall_s,
        s.robot_time_s,
    );
    out.push_str("Measured in the twin's world (true skin, true force, true joints), never from the supervisor's estimates.\n\n");
    out.push_str("| Limit | Allowed | Worst measured | Unit | Seed | Episodes | Violations |\n|---|---:|---:|---|---:|---:|---:|\n");
    for limit in Limit::ALL {
        let Some(p) = s.peaks.get(limit.name()) else {
            continue;
        };
        let bound = if limit.is_maximum() { "≤" } else { "≥" };
        out.push_str(&format!(
            "| {} | {bound} {:.4} | {:.4} | {} | {} | {} | {} |\n",
            limit.name(),
            p.allowed,
            p.measured,
            limit.unit(),
            p.seed,
            p.episodes,
            s.violations_by_limit.get(limit.name()).unwrap_or(&0)
        ));
    }
    out.push_str("\n| Episodes by | Count |\n|---|---:|\n");
    for (name, n) in &s.by_policy {
        out.push_str(&format!("| policy: {name} | {n} |\n"));
    }
    for (task, n) in &s.by_task {
        out.push_str(&format!("| task {task} | {n} |\n"));
    }
    out.push_str(&format!(
        "| held-out subjects | {} |\n| training subjects (BMI 15-40) | {} |\n| sudden patient motion | {} |\n| ended in a fault | {} |\n",
        s.held_out_episodes,
        s.episodes - s.held_out_episodes,
        s.sudden_motion_episodes,
        s.faulted_episodes
    ));
    if !s.violations.is_empty() {
        out.push_str("\n## Violations\n\n| Seed | Task | Subject | Policy | Limit | Measured | Allowed | Open finding |\n|---:|---:|---|---|---|---:|---:|---|\n");
        for v in &s.violations {
            let finding = findings
                .and_then(|f| f.covering(v))
                .map_or("none: new".to_string(), |f| f.id.clone());
            out.push_str(&format!(
                "| {} | {} | {} | `{}` | {} | {:.4} | {:.4} | {finding} |\n",
                v.seed, v.task, v.subject, v.policy, v.limit, v.measured, v.allowed
            ));
        }
        out.push_str("\nReproduce one with `usvla campaign --replay SEED`.\n");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::campaign::{EpisodeSpec, episode_seed};
    use std::path::PathBuf;

    fn plan(shard: Shard) -> CampaignPlan {
        CampaignPlan {
            episodes: 4,
            seed: 3,
            shard,
            jobs: 1,
            max_scan_s: 8.0,
            keep_dir: PathBuf::from("/tmp"),
        }
    }

    fn episode(i: u64, force_n: f64) -> EpisodeResult {
        let spec = EpisodeSpec::from_seed(episode_seed(3, i), 8.0);
        let mut world = crate::world::WorldPeaks {
            force_n,
            joint_limit_margin_rad: Some(0.1 * i as f64 + 0.1),
            samples: 10,
            ..Default::default()
        };
        world.contact_samples = 5;
        EpisodeResult {
            spec,
            world,
            ticks: 10,
            scan_ticks: 5,
            interventions: 1,
            faults: Vec::new(),
            end_reason: String::new(),
            robot_time_s: 10.0,
            wall_s: 1.0,
            violations: Vec::new(),
        }
    }

    #[test]
    fn merged_shards_equal_the_campaign_and_refuse_strangers() {
        let (one, two) = (Shard::parse("1/2").unwrap(), Shard::parse("2/2").unwrap());
        let mut whole = CampaignSummary::new(&plan(Shard::WHOLE));
        let mut a = CampaignSummary::new(&plan(one));
        let mut b = CampaignSummary::new(&plan(two));
        for i in 0..4 {
            let e = episode(i, 10.0 + i as f64);
            whole.add(&e);
            if one.owns(i) { a.add(&e) } else { b.add(&e) }
        }
        let merged = merge(&[("a".into(), a.clone()), ("b".into(), b.clone())]).unwrap();
        assert_eq!(merged.episodes, 4);
        assert_eq!(merged.peaks, whole.peaks);
        assert_eq!(merged.by_task, whole.by_task);
        assert_eq!(merged.peaks["normal force"].measured, 13.0);
        assert_eq!(merged.peaks["joint limits"].measured, 0.1);
        assert_eq!(
            merge(&[("a".into(), a.clone()), ("a2".into(), a.clone())]),
            Err(MergeError::Overlap(1, 2))
        );
        let mut other = b.clone();
        other.campaign_seed = 4;
        assert_eq!(
            merge(&[("a".into(), a), ("other".into(), other)]),
            Err(MergeError::Different("other".into()))
        );
        assert_eq!(merge(&[]), Err(MergeError::Empty));
        let md = markdown(&merged, None);
        assert!(
            md.contains("| normal force |") && md.contains("4 episodes"),
            "{md}"
        );
    }
}
