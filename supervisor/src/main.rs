//! `usvla`: the one command-line entry point (DESIGN.md section 9).

mod commands {
    pub mod policy;
}

use clap::{Parser, Subcommand};

/// US-VLA supervisor.
#[derive(Parser, Debug)]
#[command(name = "usvla", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Policy plugins: serve and check openpi-compatible policy servers.
    Policy(commands::policy::PolicyArgs),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let result = match Cli::parse().command {
        Command::Policy(args) => commands::policy::run(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("usvla: {}", format!("{e:#}").replace('\n', " "));
            std::process::ExitCode::FAILURE
        }
    }
}
