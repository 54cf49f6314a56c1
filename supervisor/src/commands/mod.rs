//! One module per `usvla` subcommand.

pub mod audit;
pub mod demo;
pub mod policy;
pub mod safety;
pub mod sim;
pub mod twin;
pub mod usvla_net;
