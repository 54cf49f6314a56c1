//! `usvla record`: expert demonstrations in the virtual patient as a LeRobot v3.0 dataset,
//! through the full stack, in parallel, with a progress bar.

use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;
use supervisor::recording::{self, RecordPlan};

/// Options of `usvla record`.
#[derive(Args)]
pub struct RecordArgs {
    /// The dataset directory to write (must not exist).
    #[arg(long)]
    pub out: PathBuf,
    /// Task numbers, comma separated.
    #[arg(long, default_value = "1,2,3,4,5", value_delimiter = ',')]
    pub tasks: Vec<u8>,
    /// Training subjects, comma separated (`train-N`; held-out subjects are refused).
    #[arg(
        long,
        default_value = "train-1,train-2,train-3,train-4,train-5,train-6,train-7,train-8",
        value_delimiter = ','
    )]
    pub subjects: Vec<String>,
    /// Protocol start poses, comma separated (default: all eight).
    #[arg(long, default_value = "0,1,2,3,4,5,6,7", value_delimiter = ',')]
    pub start_poses: Vec<u32>,
    /// Episodes per (task, subject, start pose) cell.
    #[arg(long, default_value_t = 1)]
    pub episodes_per_cell: u32,
    /// Seed of the episodes' policy seeds: one seed, one byte-identical dataset.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Sessions at once (default: the number of cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Demonstrator policy spec.
    #[arg(long, default_value = "expert")]
    pub policy: String,
    /// Longest scan per episode, s.
    #[arg(long, default_value_t = 60.0)]
    pub max_scan_s: f64,
    /// Keep every session's audit log in this directory (default: deleted once exported).
    #[arg(long)]
    pub keep_logs: Option<PathBuf>,
    /// Keep unsuccessful episodes too (default: only successful ones).
    #[arg(long)]
    pub keep_failed: bool,
    /// Recovery demonstrations: seeded bumps of the executed target, peak displacement in mm
    /// (0-20); the recorded action stays the demonstrator's target.
    #[arg(long, default_value_t = 0.0)]
    pub perturb_mm: f64,
    /// Peak turn of the bumps, deg (0-10).
    #[arg(long, default_value_t = 0.0)]
    pub perturb_deg: f64,
}

/// Records the demonstrations.
pub fn run(args: &RecordArgs) -> anyhow::Result<ExitCode> {
    let jobs = super::jobs(args.jobs);
    let plan = RecordPlan {
        policy: args.policy.clone(),
        tasks: args.tasks.clone(),
        subjects: args.subjects.clone(),
        start_poses: args.start_poses.clone(),
        episodes_per_cell: args.episodes_per_cell,
        seed: args.seed,
        jobs,
        max_scan_s: args.max_scan_s,
        out: args.out.clone(),
        keep_logs: args.keep_logs.clone(),
        keep_failed: args.keep_failed,
        perturbation: (args.perturb_mm != 0.0 || args.perturb_deg != 0.0).then_some(
            supervisor::config::PerturbationConfig {
                translation_mm: args.perturb_mm,
                rotation_deg: args.perturb_deg,
            },
        ),
    };
    plan.validate()?;
    let total = plan.episodes().len();
    let bar = super::progress_bar(total, "sessions");
    let report = recording::record(&plan, &super::policy_factory, &|episode, result| {
        bar.set_message(format!(
            "task {} {} start {}: {}",
            episode.task,
            episode.subject,
            episode.start_pose,
            if result.success { "success" } else { "dropped" }
        ));
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    super::print_json(&report)?;
    eprintln!(
        "recorded {} of {} sessions ({} frames, {:.1} MB, {:.0} bytes per episode) into {} in {:.1} s ({:.0} sessions per hour over {jobs} jobs); {} dropped",
        report.episodes,
        report.sessions,
        report.frames,
        report.bytes as f64 / 1e6,
        report.bytes as f64 / report.episodes.max(1) as f64,
        report.dataset.display(),
        report.wall_s,
        report.sessions_per_hour,
        report.dropped.len()
    );
    Ok(ExitCode::SUCCESS)
}
