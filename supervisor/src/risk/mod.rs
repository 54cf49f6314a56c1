//! Risk-management records for a trial's technical file: the hazard analysis of
//! `safety/hazards.toml` (ISO 14971) traced to the code that implements each control and the
//! tests that verify it, and the list of software of unknown provenance (IEC 62304).
//!
//! Modules: [`hazards`] (the file and its own consistency), [`trace`] (its references checked
//! against the workspace and a CI test log), [`source`] (finding items and tests in Rust
//! source), [`test_log`] (what a `cargo test` run printed), [`workspace`] (`cargo metadata`),
//! [`table`] (the Markdown and JSON tables), [`soup`] (the SOUP list).
//!
//! This module must never report a control as verified when its test did not run and pass in
//! the log it was given, and never accept a reference it could not resolve.

pub mod hazards;
pub mod soup;
pub mod source;
pub mod table;
pub mod test_log;
pub mod trace;
pub mod workspace;

/// Why a risk record could not be read or made.
#[derive(Debug, thiserror::Error)]
pub enum RiskError {
    /// A file could not be read.
    #[error("cannot read {path}: {reason}")]
    Read {
        /// The file.
        path: String,
        /// The operating system's reason.
        reason: String,
    },
    /// A file is not valid TOML of its schema.
    #[error("{path}: {reason}")]
    Parse {
        /// The file.
        path: String,
        /// What is wrong, on one line.
        reason: String,
    },
    /// `cargo metadata` failed or printed something unexpected.
    #[error("{reason}")]
    Cargo {
        /// What went wrong, on one line.
        reason: String,
    },
    /// The SOUP list cannot be made.
    #[error("{reason}")]
    Soup {
        /// What is missing, on one line.
        reason: String,
    },
}
