//! The supervisor: the clinical-trial session around the safety core (DESIGN.md sections 3, 4
//! and 9).
//!
//! A session ([`session::run`]) owns the UR7e driver, the safety filter, the audit writer,
//! the sensors, the policy (on its own inference thread) and the operator. It runs the state
//! machine of [`state::SupervisorState`] on the robot clock at 15 Hz: preflight, a scripted and
//! filtered approach, contact, the scan with the policy in the loop, hold, retract, done, and from
//! anywhere a fault that stops the arm and waits for the operator.
//!
//! Modules: [`config`] (the session TOML), [`registration`] (body surface from depth images),
//! [`survey`] (the pre-scan survey and the skin-normal confidence map), [`chunks`] (chunk
//! scheduling and blending), [`inference`] (the policy thread), [`offload`] (the chunk QP's and
//! the image capture's threads), [`live_view`] (streaming to a Rerun viewer), [`sensors`]
//! (cameras and ultrasound: the virtual patient in simulation, OpenIGTLink streams otherwise),
//! [`twin_frames`] (the virtual patient's images served over OpenIGTLink), [`state`] (states and
//! transitions), [`operator`] (console and scripted operators), [`motion`] (scripted steps),
//! [`scene`] (the simulated scene), [`session`] (the state machine and the tick loop), [`setup`]
//! (building a session from its config), [`evaluation`] (the paper's protocol over many
//! sessions), [`dataset`] (sessions as LeRobot dataset episodes), [`recording`] (`usvla
//! record`: expert demonstrations in the virtual patient), [`perturbation`] (seeded bumps of
//! the executed targets for recovery demonstrations), [`plot`] (figures as SVG and PNG),
//! [`audit_report`] (`usvla audit report`: a session's HTML page for the trial record), [`risk`]
//! (the hazard analysis traced to code and tests, and the SOUP list), [`world`] (the twin's world
//! measured beside a session: true force, tilt, speed, joints, clearance), [`campaign`] (`usvla
//! campaign`: thousands of random and hostile sessions judged by the world).
//!
//! This crate must never send the arm anything but a `safety_qp::VerifiedCommand` (the driver's
//! motion API takes nothing else), never keep moving when the audit log refuses a record, and
//! never let a policy, a sensor or an operator block the tick loop.

pub mod audit_report;
pub mod campaign;
pub mod chunks;
pub mod config;
pub mod dataset;
pub mod evaluation;
pub mod inference;
pub mod live_view;
pub mod motion;
pub mod offload;
pub mod operator;
pub mod perturbation;
pub mod plot;
pub mod recording;
pub mod registration;
pub mod risk;
pub mod scene;
pub mod sensors;
pub mod session;
pub mod setup;
pub mod state;
pub mod survey;
pub mod training;
pub mod twin_frames;
pub mod world;

/// Supervisor tick rate, Hz (DESIGN.md section 3).
pub const TICK_HZ: f64 = 15.0;
/// Supervisor tick period, s.
pub const TICK_S: f64 = 1.0 / TICK_HZ;

/// Nanoseconds of a robot time in seconds (negative or non-finite times map to 0).
pub fn robot_ns(time_s: f64) -> u64 {
    if time_s.is_finite() && time_s > 0.0 {
        (time_s * 1e9).round() as u64
    } else {
        0
    }
}
