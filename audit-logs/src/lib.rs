//! The audit log (DESIGN.md section 8). Not yet implemented: issue 5 builds the MCAP session
//! writer, the hash chain, signed checkpoints and the verify, recover, replay and summary tools.
//!
//! This crate must never drop a record silently or block the control loop.
