//! `usvla campaign`: seeded random and hostile sessions judged by the twin's world, in
//! parallel and in shards; `merge` joins shard results; `--replay SEED` reruns one episode.

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Mutex;
use supervisor::campaign::{self, CampaignPlan, CampaignSummary, EpisodeSpec, Shard};

/// Options of `usvla campaign`.
#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct CampaignArgs {
    #[command(subcommand)]
    command: Option<CampaignCommand>,
    #[command(flatten)]
    run: RunArgs,
}

/// Subcommands of `usvla campaign`.
#[derive(Subcommand)]
enum CampaignCommand {
    /// Merge the JSON results of a campaign's shards into one (and its Markdown beside it).
    Merge {
        /// Shard results (`usvla campaign --shard K/N --out FILE.json`).
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Merged JSON results; the Markdown report goes beside it (`.md`).
        #[arg(long)]
        out: PathBuf,
        /// The register of open findings to mark the violations with
        /// (`safety/campaign-findings.toml`).
        #[arg(long)]
        findings: Option<PathBuf>,
    },
}

#[derive(Args)]
struct RunArgs {
    /// Episodes of the whole campaign (over all shards).
    #[arg(long, default_value_t = 200)]
    episodes: u64,
    /// Sessions at once (default: the number of cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Campaign seed: with the episode index it fixes every episode.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Run only shard K of N (episode i belongs to shard i mod N + 1).
    #[arg(long, default_value = "1/1", value_parser = Shard::parse)]
    shard: Shard,
    /// JSON results; the Markdown report (`.md`) and one JSON line per episode
    /// (`.episodes.jsonl`) go beside it.
    #[arg(long, default_value = "usvla-campaign.json")]
    out: PathBuf,
    /// Longest scan per episode, s.
    #[arg(long, default_value_t = 8.0)]
    max_scan_s: f64,
    /// Where violating episodes keep their audit logs (default: `<out stem>-violations/`
    /// beside the results; with `--replay`, the log is always kept there).
    #[arg(long)]
    keep_dir: Option<PathBuf>,
    /// The register of open findings to mark the violations with in the report
    /// (`safety/campaign-findings.toml`); a violation counts whether a finding covers it or not.
    #[arg(long)]
    findings: Option<PathBuf>,
    /// Rerun the one episode of this seed (from a violation's `seed`), keep its log, print
    /// its result and exit 1 if it breaks a limit.
    #[arg(long, conflicts_with_all = ["episodes", "shard"])]
    replay: Option<u64>,
}

/// Runs `usvla campaign`.
pub fn run(args: &CampaignArgs) -> anyhow::Result<ExitCode> {
    match &args.command {
        Some(CampaignCommand::Merge {
            files,
            out,
            findings,
        }) => merge(files, out, findings.as_deref()),
        None => match args.run.replay {
            Some(seed) => replay(&args.run, seed),
            None => run_campaign(&args.run),
        },
    }
}

fn check(args: &RunArgs) -> anyhow::Result<PathBuf> {
    if !(args.max_scan_s.is_finite() && args.max_scan_s > 0.0 && args.max_scan_s <= 600.0) {
        bail!("--max-scan-s must be in (0, 600]");
    }
    if args.episodes == 0 || args.episodes > 10_000_000 {
        bail!("--episodes must be 1 to 10000000");
    }
    Ok(args.keep_dir.clone().unwrap_or_else(|| {
        let stem = args.out.file_stem().map_or("usvla-campaign".into(), |s| {
            s.to_string_lossy().into_owned()
        });
        args.out.with_file_name(format!("{stem}-violations"))
    }))
}

fn run_campaign(args: &RunArgs) -> anyhow::Result<ExitCode> {
    let keep_dir = check(args)?;
    let findings = load_findings(args.findings.as_deref())?;
    let plan = CampaignPlan {
        episodes: args.episodes,
        seed: args.seed,
        shard: args.shard,
        jobs: super::jobs(args.jobs),
        max_scan_s: args.max_scan_s,
        keep_dir,
    };
    let lines_path = args.out.with_extension("episodes.jsonl");
    let lines = std::fs::File::create(&lines_path)
        .with_context(|| format!("cannot write {}", lines_path.display()))?;
    let lines = Mutex::new(std::io::BufWriter::new(lines));
    let total = (0..plan.episodes).filter(|i| plan.shard.owns(*i)).count();
    let bar = super::progress_bar(total, "episodes");
    let violating = std::sync::atomic::AtomicU64::new(0);
    let summary = campaign::run(&plan, &super::policy_factory, &|r| {
        if !r.violations.is_empty() {
            violating.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        if let Ok(line) = serde_json::to_string(r) {
            let mut out = lines.lock().unwrap_or_else(|p| p.into_inner());
            let _ = writeln!(out, "{line}");
        }
        bar.set_message(format!(
            "{} violating; last: task {} {} {}",
            violating.load(std::sync::atomic::Ordering::Relaxed),
            r.spec.task,
            r.spec.subject,
            r.spec.policy
        ));
        bar.inc(1);
    })
    .map_err(|e| anyhow::anyhow!(e))?;
    bar.finish_and_clear();
    lines
        .into_inner()
        .unwrap_or_else(|p| p.into_inner())
        .flush()
        .with_context(|| format!("cannot write {}", lines_path.display()))?;
    write_results(&summary, &args.out, findings.as_ref())?;
    println!("episodes {}", lines_path.display());
    Ok(exit_code(&summary))
}

fn replay(args: &RunArgs, seed: u64) -> anyhow::Result<ExitCode> {
    let keep_dir = check(args)?;
    audit_logs::create_private_dir(&keep_dir)
        .with_context(|| format!("cannot create {}", keep_dir.display()))?;
    let spec = EpisodeSpec::from_seed(seed, args.max_scan_s);
    let result = campaign::run_episode(&spec, &keep_dir, &keep_dir, &super::policy_factory, true);
    super::print_json(&result)?;
    Ok(if result.violations.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}

/// The findings register at `path`, if one is named.
fn load_findings(path: Option<&Path>) -> anyhow::Result<Option<campaign::Findings>> {
    path.map(|p| {
        let text =
            std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?;
        campaign::Findings::parse(&text).with_context(|| p.display().to_string())
    })
    .transpose()
}

fn merge(files: &[PathBuf], out: &Path, findings: Option<&Path>) -> anyhow::Result<ExitCode> {
    let findings = load_findings(findings)?;
    let mut parts = Vec::with_capacity(files.len());
    for f in files {
        let text =
            std::fs::read_to_string(f).with_context(|| format!("cannot read {}", f.display()))?;
        let summary: CampaignSummary = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a campaign result", f.display()))?;
        parts.push((f.display().to_string(), summary));
    }
    let merged = campaign::merge(&parts)?;
    write_results(&merged, out, findings.as_ref())?;
    Ok(exit_code(&merged))
}

fn write_results(
    summary: &CampaignSummary,
    out: &Path,
    findings: Option<&campaign::Findings>,
) -> anyhow::Result<()> {
    std::fs::write(out, serde_json::to_string_pretty(summary)?)
        .with_context(|| format!("cannot write {}", out.display()))?;
    let md_path = out.with_extension("md");
    let md = campaign::markdown(summary, findings);
    std::fs::write(&md_path, &md).with_context(|| format!("cannot write {}", md_path.display()))?;
    println!("{md}");
    println!("results {}, report {}", out.display(), md_path.display());
    Ok(())
}

/// 0 with no violation, 1 with any.
fn exit_code(summary: &CampaignSummary) -> ExitCode {
    if summary.violations.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    }
}
