//! Subcommands of `usvla`, one module per area.

pub mod twin;
