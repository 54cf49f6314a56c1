//! `usvla safety filter|schema|hazards|soup`.

use anyhow::Context;
use clap::Subcommand;
use safety_wire::{FilterResponse, process_line, schemas};
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use supervisor::risk::hazards::HazardFile;
use supervisor::risk::soup::{Purposes, drift, soup_markdown};
use supervisor::risk::test_log::TestLog;
use supervisor::risk::trace::{TestStatus, Tracer};
use supervisor::risk::{table, workspace::Workspace};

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
    /// Print the hazard analysis of `safety/hazards.toml` (ISO 14971: hazards, causes, harms,
    /// risks before and after control, the controls with their code, limits and tests) as
    /// Markdown or JSON. `--check` exits 1, listing each problem on one line, when a hazard has
    /// no control, an item or test it names does not exist, a limit differs from
    /// `safety_qp::Limits::default()`, or (with `--test-log`) a verifying test did not run and
    /// pass in that `cargo test` log.
    Hazards {
        /// The hazard file.
        #[arg(long, default_value = "safety/hazards.toml")]
        file: PathBuf,
        /// The workspace the file's paths are relative to (needs `cargo` for `--check` and
        /// `--test-log`).
        #[arg(long, default_value = ".")]
        workspace: PathBuf,
        /// Print JSON instead of Markdown.
        #[arg(long)]
        json: bool,
        /// Check every reference; exit 1 on any problem.
        #[arg(long)]
        check: bool,
        /// A `cargo test` log (stdout and stderr together) whose outcomes the table shows and
        /// `--check` requires.
        #[arg(long, value_name = "FILE")]
        test_log: Option<PathBuf>,
    },
    /// Write the list of software of unknown provenance (IEC 62304): every package of
    /// `Cargo.lock` with version, licence, source, role and use. `--check` exits 1 when the
    /// committed list differs from what the lock file gives now.
    Soup {
        /// The workspace (runs `cargo metadata` there; may fetch manifests from the registry).
        #[arg(long, default_value = ".")]
        workspace: PathBuf,
        /// Purposes of the direct dependencies.
        #[arg(long, default_value = "safety/soup-purposes.toml")]
        purposes: PathBuf,
        /// The list to write, or with `--check` to compare.
        #[arg(long, default_value = "safety/soup.md")]
        out: PathBuf,
        /// Compare with `--out` instead of writing it.
        #[arg(long)]
        check: bool,
    },
}

/// Runs a safety subcommand.
pub fn run(command: SafetyCommand) -> anyhow::Result<ExitCode> {
    match command {
        SafetyCommand::Schema => {
            println!("{}", serde_json::to_string_pretty(&schemas())?);
            Ok(ExitCode::SUCCESS)
        }
        SafetyCommand::Filter => filter_lines(std::io::stdin().lock(), std::io::stdout().lock()),
        SafetyCommand::Hazards {
            file,
            workspace,
            json,
            check,
            test_log,
        } => hazards(&file, &workspace, json, check, test_log.as_deref()),
        SafetyCommand::Soup {
            workspace,
            purposes,
            out,
            check,
        } => soup(&workspace, &purposes, &out, check),
    }
}

/// Prints the hazard table and, with `check`, fails on every problem found.
fn hazards(
    file: &Path,
    workspace: &Path,
    json: bool,
    check: bool,
    test_log: Option<&Path>,
) -> anyhow::Result<ExitCode> {
    let hazards = HazardFile::load(file)?;
    let log = test_log
        .map(|path| {
            std::fs::read(path)
                .map(|bytes| TestLog::parse(&String::from_utf8_lossy(&bytes)))
                .with_context(|| format!("cannot read the test log {}", path.display()))
        })
        .transpose()?;
    let loaded = if check || log.is_some() {
        Some(Workspace::load(workspace, false)?)
    } else {
        None
    };
    let tracer = loaded.as_ref().map(|w| Tracer::new(w, log.as_ref()));
    let status = |test: &str| {
        tracer
            .as_ref()
            .and_then(|t| t.test_status(test).ok())
            .unwrap_or(TestStatus::NotChecked)
    };
    let text = if json {
        table::json(&hazards, &status)
    } else {
        table::markdown(&hazards, &status)
    };
    println!("{text}");
    let Some(tracer) = tracer.filter(|_| check) else {
        return Ok(ExitCode::SUCCESS);
    };
    let problems = tracer.problems(&hazards);
    for problem in &problems {
        eprintln!("usvla: {}: {problem}", file.display());
    }
    let controls: usize = hazards.hazards.iter().map(|h| h.controls.len()).sum();
    if problems.is_empty() {
        eprintln!(
            "usvla: {} hazards, {controls} controls: every item and test resolves{}",
            hazards.hazards.len(),
            if log.is_some() {
                " and every test passed in the log"
            } else {
                ""
            }
        );
        Ok(ExitCode::SUCCESS)
    } else {
        eprintln!("usvla: {}: {} problems", file.display(), problems.len());
        Ok(ExitCode::from(1))
    }
}

/// Writes the SOUP list, or with `check` compares it with the committed one.
fn soup(workspace: &Path, purposes: &Path, out: &Path, check: bool) -> anyhow::Result<ExitCode> {
    let purposes = Purposes::load(purposes)?;
    let loaded = Workspace::load(workspace, true)?;
    let generated = soup_markdown(&loaded, &purposes)?;
    if !check {
        std::fs::write(out, &generated)
            .with_context(|| format!("cannot write {}", out.display()))?;
        eprintln!("usvla: wrote {}", out.display());
        return Ok(ExitCode::SUCCESS);
    }
    let committed =
        std::fs::read_to_string(out).with_context(|| format!("cannot read {}", out.display()))?;
    match drift(&committed, &generated) {
        Ok(()) => {
            eprintln!("usvla: {} matches Cargo.lock", out.display());
            Ok(ExitCode::SUCCESS)
        }
        Err(summary) => {
            eprintln!(
                "usvla: {} is out of date with Cargo.lock: {summary}; run `usvla safety soup` \
                 and commit it",
                out.display()
            );
            Ok(ExitCode::from(1))
        }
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
