//! The UR7e side of the supervisor: what the robot twin needs from the world it touches.
//!
//! At this stage the crate holds the twin's [`Environment`] contract (the contact wrench the
//! twin's force sensor reads) and the spring plane used by tests. Kinematics, the RTDE client,
//! the URScript control program, the driver and the twin server arrive with issue 3.
//!
//! This crate must never move the arm with anything but a `safety_qp::VerifiedCommand`.

mod environment;

pub use environment::{ContactSample, Environment, SpringPlane};
