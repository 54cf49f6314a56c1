//! One module per `usvla` subcommand.

pub mod audit;
pub mod campaign;
pub mod demo;
pub mod eval;
pub mod policy;
pub mod record;
pub mod run;
pub mod safety;
pub mod sensors;
pub mod sim;
pub mod train;
pub mod twin;
pub mod usvla_net;

/// The policy resolver the supervisor's setup takes: a `--policy` spec to a policy, errors as
/// one line.
pub fn policy_factory(spec: &str) -> Result<Box<dyn policy_api::Policy>, String> {
    policy::policy_from_spec(spec).map_err(|e| format!("{e:#}"))
}

/// Sessions to run at once: `--jobs`, or the number of cores, within 1 to 64.
pub fn jobs(requested: Option<usize>) -> usize {
    requested
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .clamp(1, 64)
}

/// A progress bar over `total` sessions of a batch, counted as `what` ("trials", "sessions").
pub fn progress_bar(total: usize, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(total as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{bar:40}} {{pos}}/{{len}} {what}, {{elapsed}} elapsed, eta {{eta}} {{msg}}"
        ))
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar
}

/// Writes a JSON report to stdout; a closed pipe (`| head`) is not an error.
pub fn print_json(report: &impl serde::Serialize) -> anyhow::Result<()> {
    use anyhow::Context;
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let written = serde_json::to_writer_pretty(&mut out, report)
        .map_err(std::io::Error::from)
        .and_then(|()| writeln!(out))
        .and_then(|()| out.flush());
    match written {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        other => other.context("cannot write the report"),
    }
}
