//! `usvla`: the one command-line entry point of the supervisor (DESIGN.md section 9).
//!
//! Each subcommand lives in its own module under `commands/`; this file only parses and
//! dispatches. Errors end the process with a one-line reason and a non-zero exit code.

mod commands;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Safety-verified supervisor for autonomous robotic abdominal ultrasound.
#[derive(Parser)]
#[command(name = "usvla", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// One whole simulated session: twin, virtual patient, policy, safety stack, audit log.
    Demo(commands::demo::DemoArgs),
    /// A scanning session against the robot or a twin, with the operator console.
    Run(commands::run::RunArgs),
    /// The paper's evaluation protocol through the full stack.
    Eval(commands::eval::EvalArgs),
    /// Safety campaign: thousands of random and hostile sessions judged in the twin's world.
    Campaign(commands::campaign::CampaignArgs),
    /// Expert demonstrations in the virtual patient as a LeRobot v3.0 dataset.
    Record(commands::record::RecordArgs),
    /// Train the US-VLA network on recorded demonstrations (flow matching, as pi0.5 trains).
    Train(commands::train::TrainArgs),
    /// The safety filter as a command-line tool.
    #[command(subcommand)]
    Safety(commands::safety::SafetyCommand),
    /// Policy plugins: serve and check openpi-compatible policy servers.
    Policy(commands::policy::PolicyArgs),
    /// The virtual patient: render its images.
    #[command(subcommand)]
    Sim(commands::sim::SimCommand),
    /// The UR7e digital twin.
    Twin(commands::twin::TwinArgs),
    /// Image sources: commission the OpenIGTLink streams.
    #[command(subcommand)]
    Sensors(commands::sensors::SensorsCommand),
    /// Audit logs: verify, replay, recover, summary, report, export, fingerprint, keygen.
    #[command(subcommand)]
    Audit(commands::audit::AuditCommand),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(args) => commands::demo::run(&args),
        Command::Run(args) => commands::run::run(&args),
        Command::Eval(args) => commands::eval::run(&args),
        Command::Campaign(args) => commands::campaign::run(&args),
        Command::Record(args) => commands::record::run(&args),
        Command::Train(args) => commands::train::run(&args),
        Command::Safety(command) => commands::safety::run(command),
        Command::Policy(args) => commands::policy::run(args).map(|()| ExitCode::SUCCESS),
        Command::Sim(command) => commands::sim::run(command).map(|()| ExitCode::SUCCESS),
        Command::Twin(args) => commands::twin::run(args),
        Command::Sensors(command) => commands::sensors::run(command),
        Command::Audit(command) => commands::audit::run(command),
    };
    match result {
        Ok(code) => code,
        Err(error) => {
            eprintln!("usvla: {}", format!("{error:#}").replace('\n', " "));
            ExitCode::from(2)
        }
    }
}
