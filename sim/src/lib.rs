//! The virtual patient (DESIGN.md section 7). Not yet implemented: issue 4 builds the phantom,
//! breathing, contact, images, the five tasks and the expert here.
//!
//! This crate must never leak ground truth (the target plane error) into a policy observation.
