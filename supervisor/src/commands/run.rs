//! `usvla run --config FILE`: a scanning session against the robot or a twin, with the
//! operator console on the terminal (commands on standard input, status on standard error) and
//! the session report as JSON on standard output.

use anyhow::Context;
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;
use supervisor::config::SessionConfig;
use supervisor::operator::Console;
use supervisor::setup::{SetupOptions, prepare};

/// Options of `usvla run`.
#[derive(Args)]
pub struct RunArgs {
    /// Session config (TOML; see `configs/sim.toml` and `configs/trial.example.toml`).
    #[arg(long)]
    pub config: PathBuf,
    /// Also stream the session live to a Rerun viewer at HOST:PORT (its gRPC port, 9876 by
    /// default; start one with `rerun`). Build with `--features rerun`.
    #[arg(long, value_name = "ADDR")]
    pub rerun_connect: Option<String>,
}

/// Runs one session.
pub fn run(args: &RunArgs) -> anyhow::Result<ExitCode> {
    let config = SessionConfig::from_file(&args.config)?;
    let text = std::fs::read_to_string(&args.config)
        .with_context(|| format!("cannot read {}", args.config.display()))?;
    let operator = Console::stdin(
        config.operator.auto_start,
        config.operator.auto_acknowledge_s,
    );
    let options = SetupOptions {
        config_text: Some(text),
        rerun_connect: args.rerun_connect.clone(),
        ..SetupOptions::default()
    };
    let prepared = prepare(config, &super::policy_factory, Box::new(operator), &options)?;
    let audit_path = prepared.audit_path.clone();
    let report = supervisor::session::run(prepared.parts)?;
    if let Some(twin) = prepared.twin {
        twin.shutdown();
    }
    crate::commands::demo::print_report(&mut std::io::stderr(), &report)?;
    eprintln!("usvla run: audit log {}", audit_path.display());
    let json = serde_json::json!({ "audit_log": audit_path, "report": report });
    println!("{}", serde_json::to_string_pretty(&json)?);
    Ok(if report.faults.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
