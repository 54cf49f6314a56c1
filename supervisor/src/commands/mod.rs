//! One module per `usvla` subcommand.

pub mod demo;
pub mod safety;
pub mod sim;
pub mod twin;
