//! One module per `usvla` subcommand.

pub mod audit;
pub mod demo;
pub mod eval;
pub mod policy;
pub mod record;
pub mod run;
pub mod safety;
pub mod sim;
pub mod twin;
pub mod usvla_net;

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
