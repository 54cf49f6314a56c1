//! The virtual patient (DESIGN.md section 7): a seeded family of subjects with an analytic,
//! labelled anatomy, breathing and sudden motion, a nonlinear skin contact model (the UR7e twin's
//! [`ur7e_twin::Environment`]), B-mode ultrasound and camera images rendered from the scene, the
//! five standard-plane tasks with their success test, and a scripted expert sonographer
//! ([`policy_api::Policy`]) that demonstrates them.
//!
//! Frames: `base` (robot base, z up), `patient` (see [`anatomy`]), `tcp` (probe face centre,
//! z along the beam, x toward the marker). Units SI.
//!
//! This crate must never leak ground truth (target planes, plane errors, anatomy labels) into a
//! policy [`policy_api::Observation`]: observations carry only images, the probe state, the
//! measured wrench and the instruction. Only the scorer and the expert (a demonstrator that is
//! given the target at construction) see the truth.

pub mod anatomy;
pub mod camera;
pub mod closed_loop;
pub mod contact;
pub mod expert;
pub mod frame;
pub mod geometry;
pub mod patient;
pub mod subject;
pub mod tasks;
pub mod ultrasound;

pub use anatomy::{
    AcousticProps, Anatomy, BreathFrame, KidneyFrame, Label, Landmarks, Tissue, Torso,
};
pub use camera::{
    DepthImage, PinholeCamera, StaticLayerCache, render_rgb, render_rgb_depth,
    render_rgb_depth_cached,
};
pub use closed_loop::{
    EpisodeResult, LoopConfig, LoopError, SpeedLimits, TickRecord, clamp_step, run_episode,
    run_episode_recorded,
};
pub use contact::{
    FACE_NODES_X, FACE_NODES_Y, FRICTION_REGULARISATION_M_S, Skin, TissueLaw, face_contact,
};
pub use expert::{EXPERT_CHUNK_LENGTH, Expert, ExpertSpeeds, TICK_S};
pub use frame::{CAMERA_SIZE, ImageRenderer, SimImages, observation};
pub use geometry::{
    pose_from_xyz_rpy, probe_rotation, rotation_angle, unwrap_angle, xyz_rpy_from_pose,
};
pub use patient::{ContactDetail, HeightMap, ProbeGeometry, SuddenMotion, VirtualPatient};
pub use subject::{Breathing, HELD_OUT_BMIS, HELD_OUT_NAMES, Subject, SubjectError};
pub use tasks::{PlaneError, SuccessCriteria, SuccessTracker, Task, TaskError, TaskId};
pub use ultrasound::{UltrasoundConfig, UltrasoundRenderer};
