//! The `usvla` subcommands, one module per area.
pub mod audit;
