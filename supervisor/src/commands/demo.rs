//! `usvla demo`: one whole simulated session in this process.
//!
//! The UR7e twin on free loopback ports in lock-step (reproducible, faster than real time), the
//! virtual patient as its environment and as the source of the ultrasound and camera images,
//! the expert policy unless `--policy` says otherwise, the whole safety stack and the signed
//! audit log. Prints one screen of results and the paths of the files written.

use anyhow::Context;
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;
use supervisor::config::SessionConfig;
use supervisor::operator::ScriptedOperator;
use supervisor::session::SessionReport;
use supervisor::setup::{SetupOptions, prepare};

/// Options of `usvla demo`.
#[derive(Args)]
pub struct DemoArgs {
    /// Task number of the paper (1 aorta, 2 subxiphoid, 3 subcostal, 4 left kidney long axis,
    /// 5 left kidney transverse).
    #[arg(long, default_value_t = 4)]
    pub task: u8,
    /// Subject on the bed (`heldout-18.1`, `heldout-22.9`, `heldout-26.0`, `train-N`).
    #[arg(long, default_value = "heldout-22.9")]
    pub subject: String,
    /// Policy spec: expert, hold, scripted:NAME, random:SEED, adversarial:SEED[:ATTACKS[:honest=N]],
    /// replay:FILE, usvla:DIR, manifest:FILE, openpis://HOST:PORT (TLS), openpi://HOST:PORT
    /// (plain, for loopback).
    #[arg(long, default_value = "expert")]
    pub policy: String,
    /// Directory for the audit log.
    #[arg(long, default_value = "usvla-demo")]
    pub out: PathBuf,
    /// Also export the session as a Rerun recording to this file (build with `--features rerun`).
    #[arg(long)]
    pub rerun: Option<PathBuf>,
    /// Also stream the session live to a Rerun viewer at HOST:PORT (its gRPC port, 9876 by
    /// default; start one with `rerun`). Build with `--features rerun`.
    #[arg(long, value_name = "ADDR")]
    pub rerun_connect: Option<String>,
    /// Which of the protocol's eight start poses to begin from.
    #[arg(long, default_value_t = 0)]
    pub start_pose: usize,
    /// Seed of the expert's variation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Limits TOML (tighter than the DESIGN.md defaults; looser needs a logged override).
    #[arg(long)]
    pub limits: Option<PathBuf>,
    /// Print the live status line and every transition.
    #[arg(long)]
    pub verbose: bool,
}

/// Runs the demo session.
pub fn run(args: &DemoArgs) -> anyhow::Result<ExitCode> {
    if let Some(rrd) = &args.rerun {
        anyhow::ensure!(
            cfg!(feature = "rerun"),
            "--rerun needs a build with the `rerun` feature: cargo build --release -p supervisor --features rerun"
        );
        anyhow::ensure!(!rrd.exists(), "{} exists: choose a new file", rrd.display());
    }
    let mut config = SessionConfig::default();
    config.task.task = args.task;
    config.task.start_pose = args.start_pose;
    config.sensors.subject = args.subject.clone();
    config.policy.spec = args.policy.clone();
    config.policy.seed = args.seed;
    config.robot.lock_step = true;
    config.audit.dir = args.out.clone();
    config.operator.auto_start = true;
    config.limits_file = args.limits.clone();
    config.operator.auto_acknowledge_s = Some(1.0);
    config.validate()?;
    let mut operator = ScriptedOperator::new(config.operator.auto_acknowledge_s);
    operator.verbose = args.verbose;
    println!(
        "usvla demo: task {} ({}) on {}, policy {}, twin in lock-step",
        args.task,
        config.instruction(),
        args.subject,
        args.policy
    );
    let options = SetupOptions {
        rerun_connect: args.rerun_connect.clone(),
        ..SetupOptions::default()
    };
    let prepared = prepare(config, &super::policy_factory, Box::new(operator), &options)?;
    let audit_path = prepared.audit_path.clone();
    let report = supervisor::session::run(prepared.parts)?;
    if let Some(twin) = prepared.twin {
        twin.shutdown();
    }
    print_report(&mut std::io::stdout(), &report)?;
    let verified = audit_logs::verify(&audit_path, &audit_logs::VerifyOptions::default())
        .with_context(|| format!("cannot verify {}", audit_path.display()))?;
    println!(
        "  audit log            {} ({})",
        audit_path.display(),
        if verified.status.exit_code() == 0 {
            "verified: chain, signatures, completeness".to_string()
        } else {
            format!("VERIFY FAILED: {:?}", verified.status)
        }
    );
    if let Some(rrd) = &args.rerun {
        crate::commands::audit::export(&audit_path, rrd)?;
        println!("  rerun recording      {}", rrd.display());
    }
    println!(
        "  check it yourself    usvla audit verify {0} && usvla audit replay {0}",
        audit_path.display()
    );
    Ok(
        if report.faults.is_empty() && verified.status.exit_code() == 0 {
            ExitCode::SUCCESS
        } else {
            ExitCode::from(1)
        },
    )
}

/// The one screen of results.
pub fn print_report(out: &mut dyn std::io::Write, report: &SessionReport) -> std::io::Result<()> {
    let yes_no = |b: bool| if b { "yes" } else { "no" };
    writeln!(
        out,
        "  success              {}",
        report.success.map_or("not scored", |s| yes_no(s))
    )?;
    writeln!(
        out,
        "  timesteps (15 Hz)    {}",
        report.success_tick.map_or_else(
            || format!("{} (not reached)", report.scan_ticks),
            |t| t.to_string()
        )
    )?;
    writeln!(
        out,
        "  max force            {:.2} N measured, {:.2} N true (hard limit 20 N)",
        report.max_measured_force_n,
        report.max_true_force_n.unwrap_or(f64::NAN)
    )?;
    writeln!(out, "  max tilt             {:.1} deg", report.max_tilt_deg)?;
    writeln!(
        out,
        "  interventions        {} of {} ticks {:?}",
        report.interventions, report.ticks, report.interventions_by_constraint
    )?;
    writeln!(
        out,
        "  chunks               {} ({} refused), fallbacks {}, safe stops {}",
        report.chunks, report.chunks_refused, report.fallbacks, report.safe_stops
    )?;
    if let Some(r) = &report.registration {
        writeln!(
            out,
            "  surface registration {} views, {} points, error rms {:.2} mm, max {:.2} mm",
            r.views,
            r.points_used,
            r.rms_error_mm.unwrap_or(f64::NAN),
            r.max_error_mm.unwrap_or(f64::NAN)
        )?;
        writeln!(
            out,
            "  skin normal          bounded on {:.0}% of the region, {:.0}% of the target \
             region; bound median {:.1} deg, max {:.1} deg; true error max {:.1} deg, {} cells \
             outside their bound",
            r.normal_coverage * 100.0,
            r.target_coverage * 100.0,
            r.normal_bound_median_deg,
            r.normal_bound_max_deg,
            r.normal_error_max_deg.unwrap_or(f64::NAN),
            r.normal_bound_misses.map_or("?".into(), |m| m.to_string())
        )?;
    }
    if let Some(v) = &report.live_view {
        writeln!(
            out,
            "  live view            {}: {} records sent, {} left out (queue full), {} failed{}",
            v.address,
            v.entries_sent,
            v.entries_dropped,
            v.entries_failed,
            v.first_error
                .as_ref()
                .map_or_else(String::new, |e| format!(" ({e})"))
        )?;
    }
    for f in report.faults.iter().take(5) {
        writeln!(
            out,
            "  fault                {}/{}: {}",
            f.source, f.code, f.message
        )?;
    }
    if report.faults.len() > 5 {
        writeln!(out, "  (and {} more faults)", report.faults.len() - 5)?;
    }
    writeln!(
        out,
        "  session              {} after {:.1} s robot time, {:.1} s wall ({:.1}x real time)",
        report.end_reason,
        report.robot_time_s,
        report.wall_s,
        report.robot_time_s / report.wall_s.max(1e-9)
    )?;
    let l = &report.latency;
    writeln!(
        out,
        "  tick latency (ms)    total {:.3}/{:.3}, filter {:.3}/{:.3}, log {:.4}/{:.4}, driver {:.4}/{:.4}, sensors {:.3}/{:.3} (median/p99)",
        l.total.median_ms,
        l.total.p99_ms,
        l.filter.median_ms,
        l.filter.p99_ms,
        l.log.median_ms,
        l.log.p99_ms,
        l.driver.median_ms,
        l.driver.p99_ms,
        l.sensors.median_ms,
        l.sensors.p99_ms
    )?;
    Ok(())
}
