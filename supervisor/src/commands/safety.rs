//! `usvla safety filter` and `usvla safety schema`.

use anyhow::Context;
use clap::Subcommand;
use safety_qp::{FilterResponse, process_line, schemas};
use std::io::{BufRead, Write};
use std::process::ExitCode;

/// Safety filter tools.
#[derive(Subcommand)]
pub enum SafetyCommand {
    /// Read JSON lines `{"state":…, "limits":…, "nominal":…}` on stdin (nominal is
    /// `{"step":[dx,dy,dz,rx,ry,rz]}` or `{"chunk":[pose,…]}`) and write one JSON decision per
    /// line on stdout. A malformed line gives an error record and processing goes on; the exit
    /// code is 1 if any line was bad.
    Filter,
    /// Print the JSON schemas of the filter's request and response lines.
    Schema,
}

/// Runs a safety subcommand.
pub fn run(command: SafetyCommand) -> anyhow::Result<ExitCode> {
    match command {
        SafetyCommand::Schema => {
            println!("{}", serde_json::to_string_pretty(&schemas())?);
            Ok(ExitCode::SUCCESS)
        }
        SafetyCommand::Filter => filter_lines(std::io::stdin().lock(), std::io::stdout().lock()),
    }
}

fn filter_lines(input: impl BufRead, mut output: impl Write) -> anyhow::Result<ExitCode> {
    let mut any_bad = false;
    for (index, line) in input.lines().enumerate() {
        let line_number = index + 1;
        let response = match line {
            Ok(line) if line.trim().is_empty() => continue,
            Ok(line) => process_line(line_number, &line),
            Err(e) => FilterResponse::Error {
                line: line_number,
                error: format!("unreadable line: {e}"),
            },
        };
        any_bad |= matches!(response, FilterResponse::Error { .. });
        serde_json::to_writer(&mut output, &response).context("writing a decision")?;
        output.write_all(b"\n").context("writing a decision")?;
    }
    output.flush().context("flushing decisions")?;
    Ok(if any_bad {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
}
