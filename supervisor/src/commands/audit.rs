//! `usvla audit verify|replay|recover|summary|report|export|fingerprint|keygen` (DESIGN.md
//! section 9).
//!
//! Every command prints JSON on stdout and a one-line verdict on stderr. Exit codes: 0 success
//! (verified; recovered without a cut; summary of a complete file; report of a verified
//! session; key written), 3 a verify
//! failure (tampered or corrupt), 4 incomplete (truncated, recovered with a cut, no session
//! end, refused records), 2 an error (file missing, bad key) or bad usage.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Subcommand;

/// Exit code for an incomplete but intact session.
const EXIT_INCOMPLETE: u8 = 4;

/// `usvla audit ...`
#[derive(Debug, Subcommand)]
pub enum AuditCommand {
    /// Check a session's integrity: CRCs, hash chain, signatures, checkpoints, completeness.
    /// Exit 0 verified, 3 failed, 4 incomplete.
    Verify {
        /// The session file (.mcap).
        file: PathBuf,
        /// Public key file (hex) the session must be signed with: the only proof of who wrote
        /// the log. Without it the key embedded in the file is used, which proves the log is
        /// unchanged since it was signed, but not by whom.
        #[arg(long)]
        public_key: Option<PathBuf>,
        /// Cap on one record's length, bytes.
        #[arg(long, default_value_t = audit_logs::reader::DEFAULT_RECORD_LIMIT)]
        record_limit: usize,
    },
    /// Re-run the safety filter on every logged tick and chunk request and compare with the
    /// logged decisions bit for bit. Exit 0 all reproduced, 3 a mismatch or an unreplayable
    /// record, 4 nothing to replay or the file not readable to its end.
    Replay {
        /// The session file.
        file: PathBuf,
    },
    /// Salvage every intact record of a file whose writer was killed into a new, valid MCAP
    /// file with a marker where it was cut. Exit 0 nothing cut, 4 cut.
    Recover {
        /// The damaged session file.
        file: PathBuf,
        /// Where to write the recovered file (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
    /// JSON summary of a session: duration, ticks, chunks, interventions, fallbacks, extremes,
    /// time per state, faults, policy and limits. Exit 4 if the file could not be read to its end.
    Summary {
        /// The session file.
        file: PathBuf,
    },
    /// A self-contained HTML report of one session for the trial record: subject and operator
    /// pseudonyms, task, UTC start, state timeline, success and timesteps, force, tilt and
    /// speed against their limits, the filter's interventions and fallbacks, faults, operator
    /// actions, ultrasound frames at contact, target and end, and the verification of the
    /// hash chain and signatures with the key's fingerprint. Views offline, prints to PDF. A
    /// tampered or truncated log still gets a report, whose banner says so. Exit 0 verified,
    /// 3 failed (tampered or corrupt), 4 incomplete.
    Report {
        /// The session file (.mcap).
        file: PathBuf,
        /// The HTML file to write (must not exist).
        #[arg(long, value_name = "REPORT.html")]
        out: PathBuf,
        /// Public key file (hex) the session must be signed with, as for `verify`: the only
        /// proof of who wrote the log.
        #[arg(long)]
        public_key: Option<PathBuf>,
        /// Cap on one record's length, bytes.
        #[arg(long, default_value_t = audit_logs::reader::DEFAULT_RECORD_LIMIT)]
        record_limit: usize,
    },
    /// Export sessions. `--rerun OUT.rrd` (one session): a Rerun recording with the TCP path,
    /// nominal and filtered chunk trajectories, probe and body surface in 3D, images, force,
    /// torque and constraint margins as time series, state changes and the text log (needs a
    /// build with the cargo feature `rerun`; exit 4 when only the readable part of an
    /// incomplete file was exported). `--lerobot DIR` (one or more sessions): a LeRobot v3.0
    /// dataset, one episode per session, one frame per scan tick (the sessions must have logged
    /// their images every tick, `[audit] frames_every_tick = true`, as `usvla record` does).
    #[command(group(clap::ArgGroup::new("format").required(true).args(["rerun", "lerobot"])))]
    Export {
        /// The session files (.mcap).
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// The recording to write (must not exist).
        #[arg(long, value_name = "OUT.rrd")]
        rerun: Option<PathBuf>,
        /// The dataset directory to write (must not exist).
        #[arg(long, value_name = "DIR")]
        lerobot: Option<PathBuf>,
        /// Export sessions whose log does not verify (incomplete or tampered); the dataset card
        /// records each log's verdict.
        #[arg(long)]
        allow_unverified: bool,
    },
    /// Print the fingerprint of a signing key (`--key`: a file, `env:NAME` or `fd:N`, as in the
    /// session config) or of a public key file, to compare with the one a session printed at
    /// its start and `usvla audit verify` reports.
    #[command(group(clap::ArgGroup::new("which").required(true).args(["key", "public_key"])))]
    Fingerprint {
        /// The secret key, as `[audit] signing_key` names it.
        #[arg(long, value_name = "SOURCE")]
        key: Option<audit_logs::SigningKeySource>,
        /// A public key file (hex).
        #[arg(long, value_name = "FILE")]
        public_key: Option<PathBuf>,
    },
    /// Generate an ed25519 key pair for signing sessions (`audit-signing.key`, mode 0600, and
    /// `audit-signing.pub`, in a directory created 0700).
    Keygen {
        /// Directory for the key pair (created if missing; existing keys are never overwritten).
        #[arg(long)]
        out: PathBuf,
    },
}

/// Runs one audit command.
pub fn run(command: AuditCommand) -> Result<ExitCode> {
    match command {
        AuditCommand::Verify {
            file,
            public_key,
            record_limit,
        } => {
            let options = verify_options(public_key, record_limit)?;
            let report = audit_logs::verify(&file, &options)?;
            super::print_json(&report)?;
            eprintln!("{}", report.message);
            Ok(ExitCode::from(report.status.exit_code() as u8))
        }
        AuditCommand::Replay { file } => {
            let report = audit_logs::replay(&file)?;
            super::print_json(&report)?;
            eprintln!(
                "replayed {} tick and {} chunk decisions: {} identical, {} mismatched, {} unreplayable, {} without a filter run",
                report.ticks_replayed,
                report.chunks_replayed,
                report.matched,
                report.mismatches.len(),
                report.unreplayable.len(),
                report.not_run
            );
            Ok(ExitCode::from(report.exit_code() as u8))
        }
        AuditCommand::Recover { file, out } => {
            let report = audit_logs::recover(&file, &out)?;
            super::print_json(&report)?;
            let cut = report.reason != "complete";
            eprintln!(
                "recovered {} records into {}{}",
                report.records_kept,
                out.display(),
                if cut {
                    format!(
                        ", cut after record {} ({})",
                        report
                            .cut_after_record
                            .map_or("none".into(), |n| n.to_string()),
                        report.reason
                    )
                } else {
                    String::new()
                }
            );
            Ok(if cut {
                ExitCode::from(EXIT_INCOMPLETE)
            } else {
                ExitCode::SUCCESS
            })
        }
        AuditCommand::Summary { file } => {
            let summary = audit_logs::summarise(&file)?;
            super::print_json(&summary)?;
            match &summary.read_problem {
                Some(p) => {
                    eprintln!("summary of the readable part only: {p}");
                    Ok(ExitCode::from(EXIT_INCOMPLETE))
                }
                None => Ok(ExitCode::SUCCESS),
            }
        }
        AuditCommand::Report {
            file,
            out,
            public_key,
            record_limit,
        } => report(&file, &out, verify_options(public_key, record_limit)?),
        AuditCommand::Export {
            files,
            rerun,
            lerobot,
            allow_unverified,
        } => match (rerun, lerobot) {
            (Some(out), None) => match files.as_slice() {
                [file] => export(file, &out),
                _ => anyhow::bail!("--rerun exports one session; give exactly one file"),
            },
            (None, Some(dir)) => export_lerobot(&files, &dir, allow_unverified),
            _ => anyhow::bail!("give one of --rerun OUT.rrd or --lerobot DIR"),
        },
        AuditCommand::Fingerprint { key, public_key } => {
            let public = match (key, public_key) {
                (Some(source), _) => source.load()?.verifying_key(),
                (None, Some(path)) => audit_logs::load_public_key(&path)?,
                (None, None) => anyhow::bail!("give --key SOURCE or --public-key FILE"),
            };
            super::print_json(&serde_json::json!({
                "public_key": audit_logs::chain::to_hex(public.as_bytes()),
                "fingerprint": audit_logs::fingerprint(&public),
            }))?;
            Ok(ExitCode::SUCCESS)
        }
        AuditCommand::Keygen { out } => {
            let files = audit_logs::generate_keypair(&out)?;
            let public = audit_logs::load_public_key(&files.public)?;
            super::print_json(&serde_json::json!({
                "secret_key": files.secret.display().to_string(),
                "public_key_file": files.public.display().to_string(),
                "public_key": files.public_hex,
                "fingerprint": audit_logs::fingerprint(&public),
            }))?;
            eprintln!(
                "wrote {} and {}",
                files.secret.display(),
                files.public.display()
            );
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// What `verify` checks with: the pinned public key, if given, and the record cap.
fn verify_options(
    public_key: Option<PathBuf>,
    record_limit: usize,
) -> Result<audit_logs::VerifyOptions> {
    let key = public_key
        .map(|p| audit_logs::load_public_key(&p))
        .transpose()
        .context("loading the public key")?;
    Ok(audit_logs::VerifyOptions {
        public_key: key,
        record_limit,
        ..Default::default()
    })
}

/// Writes the HTML report of `file` to `out` (`usvla audit report`); the exit code is the
/// session's verdict.
fn report(
    file: &std::path::Path,
    out: &std::path::Path,
    options: audit_logs::VerifyOptions,
) -> Result<ExitCode> {
    if out.exists() {
        anyhow::bail!(
            "{} exists: the report never overwrites a file",
            out.display()
        );
    }
    let started = std::time::Instant::now();
    let report = supervisor::audit_report::build(file, &options)?;
    supervisor::audit_report::write_new(out, &report.html)?;
    let elapsed_s = started.elapsed().as_secs_f64();
    super::print_json(&serde_json::json!({
        "report": out.display().to_string(),
        "bytes": report.html.len(),
        "status": report.verify.status,
        "message": report.verify.message,
        "public_key_fingerprint": report.verify.public_key_fingerprint,
        "key_pinned": report.verify.key_pinned,
        "elapsed_s": elapsed_s,
    }))?;
    eprintln!(
        "wrote {} ({} KB) in {elapsed_s:.2} s: {}",
        out.display(),
        report.html.len().div_ceil(1024),
        report.verify.message
    );
    Ok(ExitCode::from(report.verify.status.exit_code() as u8))
}

/// Exports sessions as a LeRobot dataset (`usvla audit export --lerobot`): every log must
/// export, or no dataset is left.
fn export_lerobot(
    files: &[PathBuf],
    dir: &std::path::Path,
    allow_unverified: bool,
) -> Result<ExitCode> {
    use supervisor::dataset::{self, ExportOptions};
    let started = std::time::Instant::now();
    let mut writer = lerobot_dataset::DatasetWriter::create(
        dir,
        dataset::spec(),
        lerobot_dataset::WriterOptions::default(),
    )?;
    let options = ExportOptions { allow_unverified };
    let mut episodes = Vec::new();
    for file in files {
        match dataset::export_log(&mut writer, file, &options) {
            Ok(episode) => episodes.push(episode),
            Err(e) => {
                // Nothing of a half-made dataset is left behind.
                let _ = writer.abort();
                return Err(e.into());
            }
        }
    }
    let card = dataset::card_sources(
        "Source sessions",
        "Each episode is one audit log exported by `usvla audit export --lerobot`.",
        &episodes,
    );
    let summary = writer.finish(&card)?;
    let elapsed_s = started.elapsed().as_secs_f64();
    super::print_json(&serde_json::json!({
        "dataset": summary.root.display().to_string(),
        "episodes": episodes,
        "frames": summary.frames,
        "bytes": summary.bytes,
        "elapsed_s": elapsed_s,
    }))?;
    eprintln!(
        "exported {} sessions ({} frames, {} bytes) to {} in {elapsed_s:.1} s",
        summary.episodes,
        summary.frames,
        summary.bytes,
        summary.root.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// Exports a session as a Rerun recording (`usvla audit export`, `usvla demo --rerun`).
#[cfg(feature = "rerun")]
pub fn export(file: &std::path::Path, out: &std::path::Path) -> Result<ExitCode> {
    let report = audit_logs::rerun_export::export_rrd(file, out)?;
    super::print_json(&report)?;
    eprintln!(
        "exported {} of {} records to {} ({} bytes) in {:.2} s{}",
        report.records_exported,
        report.records_read,
        out.display(),
        report.rrd_bytes,
        report.elapsed_s,
        report
            .read_problem
            .as_ref()
            .map_or(String::new(), |p| format!("; readable part only: {p}"))
    );
    Ok(if report.complete_file {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(EXIT_INCOMPLETE)
    })
}

/// Without the `rerun` feature: a one-line error.
#[cfg(not(feature = "rerun"))]
pub fn export(_file: &std::path::Path, _out: &std::path::Path) -> Result<ExitCode> {
    anyhow::bail!(
        "this usvla build lacks the `rerun` feature: rebuild with `cargo build --release -p supervisor --features rerun`"
    )
}
