//! The UR7e side of the supervisor: kinematics from the shipped URDF, the RTDE client, our URScript
//! control program and its register contract, the 500 Hz driver, and a twin of the robot that
//! speaks the same protocols (RTDE, secondary interface, dashboard) over real sockets.
//!
//! This crate must never move the arm with anything but a `safety_qp::VerifiedCommand`: the
//! driver's only motion API takes one, and the driver's own motions are limited to stopping and
//! backing off along the probe axis.

pub mod contract;
pub mod dashboard;
pub mod driver;
#[cfg(test)]
mod driver_tests;
mod environment;
pub mod geometry;
pub mod kinematics;
pub mod rtde;
pub mod twin;

pub use driver::{Driver, DriverConfig, DriverError, Fault, RobotState};
pub use environment::{ContactSample, Environment, SpringPlane};
pub use kinematics::{ProbeTool, Ur7e};
pub use twin::{Twin, TwinConfig};
