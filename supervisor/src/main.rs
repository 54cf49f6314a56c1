//! `usvla`: the one command-line entry point (DESIGN.md section 9).

mod commands {
    pub mod sim;
}

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Safety-verified supervisory controller for autonomous robotic abdominal ultrasound.
#[derive(Debug, Parser)]
#[command(name = "usvla", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Virtual patient: render images.
    #[command(subcommand)]
    Sim(commands::sim::SimCommand),
}

fn main() -> ExitCode {
    let result = match Cli::parse().command {
        Command::Sim(command) => commands::sim::run(command),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {error:#}");
            ExitCode::FAILURE
        }
    }
}
