//! `usvla`: the one command-line entry point (DESIGN.md section 9).

mod commands;

use clap::{Parser, Subcommand};

/// US-VLA supervisor: safety-verified control of robotic abdominal ultrasound.
#[derive(Parser)]
#[command(name = "usvla", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The UR7e digital twin.
    Twin(commands::twin::TwinArgs),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let result = match Cli::parse().command {
        Command::Twin(args) => commands::twin::run(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("usvla: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
