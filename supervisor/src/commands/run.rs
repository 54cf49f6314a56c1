//! `usvla run --config FILE`: a scanning session against the robot or a twin, with the
//! operator console on the terminal (commands on standard input, status on standard error) and
//! the session report as JSON on standard output. With `--dry-run` nothing moves and no program
//! is uploaded: the config is checked in full, the policy is built and named, and every image
//! stream and the robot's state stream are read for `--seconds` (as `usvla sensors check`).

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
    /// Check without moving: the config, the policy, every sensor stream and the robot's state.
    #[arg(long)]
    pub dry_run: bool,
    /// With `--dry-run`: how long to read the streams, s.
    #[arg(long, default_value_t = 5.0, requires = "dry_run")]
    pub seconds: f64,
}

/// Runs one session.
pub fn run(args: &RunArgs) -> anyhow::Result<ExitCode> {
    let config = SessionConfig::from_file(&args.config)?;
    if args.dry_run {
        return dry_run(&config, args.seconds);
    }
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
    let key_fingerprint = prepared.key_fingerprint.clone();
    eprintln!(
        "usvla run: audit log {}, signed with the key {key_fingerprint}",
        audit_path.display()
    );
    let report = supervisor::session::run(prepared.parts)?;
    if let Some(twin) = prepared.twin {
        twin.shutdown();
    }
    crate::commands::demo::print_report(&mut std::io::stderr(), &report)?;
    eprintln!("usvla run: audit log {}", audit_path.display());
    let json = serde_json::json!({
        "audit_log": audit_path,
        "signing_key_fingerprint": key_fingerprint,
        "report": report,
    });
    println!("{}", serde_json::to_string_pretty(&json)?);
    Ok(if report.faults.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}

/// `usvla run --dry-run`: everything a session would check before it moves, without moving.
fn dry_run(config: &SessionConfig, seconds: f64) -> anyhow::Result<ExitCode> {
    use supervisor::config::{Connect, SensorSource};
    if config.robot.connect != Connect::Tcp {
        anyhow::bail!("--dry-run reads a robot or a twin over TCP: set `robot.connect = \"tcp\"`");
    }
    if config.sensors.source != SensorSource::Openigtlink {
        anyhow::bail!(
            "--dry-run reads the OpenIGTLink streams: `sensors.source = \"openigtlink\"` (the simulation needs no commissioning; V4L2 is not implemented)"
        );
    }
    config.sensors.require_every_stream()?;
    config.effective_limits()?;
    config.check_policy_destination()?;
    let policy = if config.policy.spec == "expert" {
        serde_json::json!({ "name": "expert", "note": "built from the scene at setup" })
    } else {
        let p = super::policy_factory(&config.policy.spec).map_err(anyhow::Error::msg)?;
        serde_json::to_value(p.info())?
    };
    let signing_key = match &config.audit.signing_key {
        Some(source) => {
            let key = source.load().context("the audit signing key")?;
            serde_json::json!(audit_logs::fingerprint(&key.verifying_key()))
        }
        None => serde_json::json!(null),
    };
    let sensors = supervisor::sensors::check::check(config, seconds).map_err(anyhow::Error::msg)?;
    let ok = sensors.ok;
    let json = serde_json::json!({
        "dry_run": true,
        "policy": policy,
        "signing_key_fingerprint": signing_key,
        "sensors": sensors,
        "ok": ok,
    });
    println!("{}", serde_json::to_string_pretty(&json)?);
    Ok(if ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
