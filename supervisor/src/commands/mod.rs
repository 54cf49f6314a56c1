//! One module per `usvla` subcommand.

pub mod audit;
pub mod demo;
pub mod eval;
pub mod policy;
pub mod run;
pub mod safety;
pub mod sim;
pub mod twin;
pub mod usvla_net;
