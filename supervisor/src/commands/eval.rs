//! `usvla eval`: the paper's protocol through the full stack, in parallel, with a progress bar.
//! Writes the per-trial results as JSON, a Markdown table laid out like the paper's Table 1, and
//! a PNG plot of the success rate reached by each timestep per task.

use anyhow::{Context, bail};
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;
use supervisor::evaluation::{self, EvalPlan};

/// Options of `usvla eval`.
#[derive(Args)]
pub struct EvalArgs {
    /// Policy spec: expert, hold, scripted:NAME, random:SEED, adversarial:SEED[:ATTACKS[:honest=N]],
    /// replay:FILE, usvla:DIR, manifest:FILE, openpis://HOST:PORT (TLS), openpi://HOST:PORT
    /// (plain, for loopback).
    #[arg(long)]
    pub policy: String,
    /// Task numbers, comma separated.
    #[arg(long, default_value = "1,2,3,4,5", value_delimiter = ',')]
    pub tasks: Vec<u8>,
    /// Subjects, comma separated (default: the three held-out subjects).
    #[arg(long, value_delimiter = ',')]
    pub subjects: Vec<String>,
    /// Trials per task and subject.
    #[arg(long, default_value_t = 10)]
    pub trials: u32,
    /// JSON results file; the Markdown table and the PNG plot go beside it (`.md`, `.png`).
    #[arg(long, default_value = "usvla-eval.json")]
    pub out: PathBuf,
    /// Keep every session's audit log in this directory.
    #[arg(long)]
    pub audit_dir: Option<PathBuf>,
    /// Sessions at once (default: the number of cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Longest scan per trial, s.
    #[arg(long, default_value_t = 60.0)]
    pub max_scan_s: f64,
}

/// Runs the evaluation.
pub fn run(args: &EvalArgs) -> anyhow::Result<ExitCode> {
    let subjects = if args.subjects.is_empty() {
        sim::HELD_OUT_NAMES.iter().map(|s| s.to_string()).collect()
    } else {
        args.subjects.clone()
    };
    for s in &subjects {
        sim::Subject::from_name(s).map_err(|e| anyhow::anyhow!("--subjects: {e}"))?;
    }
    for t in &args.tasks {
        sim::TaskId::from_number(*t).map_err(|e| anyhow::anyhow!("--tasks: {e}"))?;
    }
    if args.trials == 0 || args.trials > 1000 {
        bail!("--trials must be 1 to 1000");
    }
    if !(args.max_scan_s.is_finite() && args.max_scan_s > 0.0 && args.max_scan_s <= 3600.0) {
        bail!("--max-scan-s must be in (0, 3600]");
    }
    let parallel = super::jobs(args.jobs);
    let plan = EvalPlan {
        policy: args.policy.clone(),
        tasks: args.tasks.clone(),
        subjects,
        trials: args.trials,
        audit_dir: args.audit_dir.clone(),
        parallel,
        max_scan_s: args.max_scan_s,
    };
    let total = plan.tasks.len() * plan.subjects.len() * plan.trials as usize;
    let bar = super::progress_bar(total, "trials");
    let started = std::time::Instant::now();
    let results = evaluation::run(&plan, &super::policy_factory, &|r| {
        bar.set_message(format!(
            "task {} {} trial {}: {}",
            r.task,
            r.subject,
            r.trial,
            if r.success { "success" } else { "no" }
        ));
        bar.inc(1);
    })
    .map_err(|e| anyhow::anyhow!(e))?;
    bar.finish_and_clear();
    let wall_s = started.elapsed().as_secs_f64();
    if let Some(e) = results.iter().find_map(|r| r.error.as_ref()) {
        bail!("a trial could not run: {e}");
    }
    let robot_s: f64 = results.iter().map(|r| r.robot_time_s).sum();
    let summary = evaluation::summarise(&results);
    let json = serde_json::json!({
        "policy": plan.policy,
        "tasks": summary,
        "trials": results,
        "wall_s": wall_s,
        "robot_time_s": robot_s,
        "real_time_factor": robot_s / wall_s.max(1e-9),
        "parallel": parallel,
    });
    std::fs::write(&args.out, serde_json::to_string_pretty(&json)?)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    let table = evaluation::markdown_table(&plan.policy, &results);
    let md = args.out.with_extension("md");
    std::fs::write(&md, &table).with_context(|| format!("cannot write {}", md.display()))?;
    let png = args.out.with_extension("png");
    evaluation::plot_png(&results, &png)?;
    println!("{table}");
    println!(
        "{total} trials in {wall_s:.1} s wall for {robot_s:.1} s robot time ({:.1}x real time over {parallel} jobs)",
        robot_s / wall_s.max(1e-9)
    );
    println!(
        "results {}, table {}, plot {}",
        args.out.display(),
        md.display(),
        png.display()
    );
    Ok(ExitCode::SUCCESS)
}
