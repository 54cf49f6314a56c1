//! The UR7e driver: the 500 Hz loop that moves the arm over RTDE through our URScript control
//! program, with its fast monitors, and the dashboard client that uploads the program and reads
//! the robot's modes. The arm's model and wire formats are `ur7e-model`'s (re-exported here as
//! [`kinematics`], [`geometry`], [`rtde`], [`contract`] and [`modes`]); the twin it is tested
//! against is `ur7e-twin`, which this crate does not depend on: it meets a twin as it meets a
//! robot, at a [`ControllerAddress`]. See `README.md` beside this crate for the monitors, the
//! driver's own motions and the twin's configuration.
//!
//! This crate must never move the arm with anything but a `safety_qp::VerifiedCommand`: the
//! driver's only motion API ([`Driver::command`]) takes one. The driver's own motions are limited
//! to stopping (mode HOLD: after [`Driver::stop`], any fault, or a missed command deadline) and
//! the back-off along the probe axis away from the patient (after the force reflex, or on
//! [`Driver::withdraw`]); the [`driver`] module documents why each is safe without the verifier.

pub mod dashboard;
pub mod driver;
#[cfg(test)]
mod driver_tests;
#[cfg(test)]
mod driver_timing_tests;

pub use driver::{Driver, DriverConfig, DriverError, Fault, LockStep, RobotState};
pub use ur7e_model::{ControllerAddress, ProbeTool, Ur7e};
pub use ur7e_model::{contract, geometry, kinematics, modes, rtde};
