//! The UR7e as the driver (`hw-ur7e`) and the twin (`ur7e-twin`) both see it: the arm's
//! kinematics from the shipped URDF, its links' collision hulls, the RTDE wire format and client,
//! our URScript control program with its register contract, and the controller's mode codes.
//!
//! Modules: [`kinematics`] (URDF, FK, Jacobian, IK), [`geometry`] (link collision hulls),
//! [`rtde`] (wire format and client), [`contract`] (the control program and its registers) and
//! [`modes`] (robot, safety and runtime mode codes). `urscript/CONTRACT.md` beside this crate
//! documents the register contract.
//!
//! This crate must never move an arm or stand in for one: it holds models and wire formats only.
//! Motion belongs to the driver, which takes only verified commands, and simulation to the twin.

pub mod contract;
pub mod geometry;
pub mod kinematics;
pub mod modes;
pub mod rtde;

pub use kinematics::{ProbeTool, Ur7e};

/// Where a UR controller listens: its host and the ports of the three interfaces the driver
/// uses.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ControllerAddress {
    /// Host name or address.
    pub host: String,
    /// RTDE port (30004 on a robot).
    pub rtde_port: u16,
    /// Secondary interface port (30002 on a robot).
    pub secondary_port: u16,
    /// Dashboard port (29999 on a robot).
    pub dashboard_port: u16,
}
