//! One module per `usvla` subcommand.

pub mod audit;
pub mod demo;
pub mod safety;
pub mod sim;
