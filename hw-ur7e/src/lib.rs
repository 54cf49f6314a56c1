//! The UR7e side of the supervisor: kinematics from the shipped URDF, the RTDE client, our URScript
//! control program and its register contract, the 500 Hz driver, and a twin of the robot that
//! speaks the same protocols (RTDE, secondary interface, dashboard) over real sockets.
//!
//! Modules: [`kinematics`] (URDF, FK, Jacobian, IK), [`geometry`] (link collision hulls),
//! [`rtde`] (wire format and client), [`contract`] (the control program's registers),
//! [`driver`] (the 500 Hz driver), [`dashboard`] (dashboard client, program upload) and
//! [`twin`] (the in-process robot). See `README.md` beside this crate for the twin's config,
//! the RTDE fields it serves and the dashboard subset, and `urscript/CONTRACT.md` for the
//! register contract.
//!
//! This crate must never move the arm with anything but a `safety_qp::VerifiedCommand`: the
//! driver's only motion API ([`Driver::command`]) takes one. The driver's own motions are limited
//! to stopping (mode HOLD: after [`Driver::stop`], any fault, or a missed command deadline) and
//! the back-off along the probe axis away from the patient (after the force reflex, or on
//! [`Driver::withdraw`]); the [`driver`] module documents why each is safe without the verifier.

pub mod contract;
pub mod dashboard;
pub mod driver;
#[cfg(test)]
mod driver_tests;
#[cfg(test)]
mod driver_timing_tests;
mod environment;
pub mod geometry;
pub mod kinematics;
pub mod modes;
pub mod rtde;
pub mod twin;

pub use driver::{Driver, DriverConfig, DriverError, Fault, RobotState};
pub use environment::{ContactSample, Environment, SpringPlane};
pub use kinematics::{ProbeTool, Ur7e};
pub use twin::{Twin, TwinConfig};
