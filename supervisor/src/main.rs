//! `usvla`: the one command-line entry point (DESIGN.md section 9).

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod commands;

/// US-VLA supervisor.
#[derive(Debug, Parser)]
#[command(name = "usvla", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Audit logs: verify, recover, summary, keygen.
    #[command(subcommand)]
    Audit(commands::audit::AuditCommand),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Audit(c) => commands::audit::run(c),
    };
    result.unwrap_or_else(|e| {
        eprintln!("usvla: {e:#}");
        ExitCode::from(1)
    })
}
