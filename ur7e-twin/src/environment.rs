//! The world around the twin: whatever the probe touches returns a contact wrench.

use nalgebra::{Isometry3, Vector3};

/// The contact a TCP pose produces, in the robot base frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ContactSample {
    /// Force the environment exerts on the probe, N (base frame).
    pub force_n: Vector3<f64>,
    /// Torque the environment exerts on the probe about the TCP, N·m (base frame).
    pub torque_n_m: Vector3<f64>,
    /// Whether the probe face touches the surface (acoustic coupling is possible).
    pub in_contact: bool,
}

impl ContactSample {
    /// No contact at all.
    pub fn free() -> Self {
        Self {
            force_n: Vector3::zeros(),
            torque_n_m: Vector3::zeros(),
            in_contact: false,
        }
    }
}

/// Something the twin's probe can touch. The virtual patient implements it; tests use
/// [`SpringPlane`]. Implementations must be deterministic for a given call sequence.
pub trait Environment: Send {
    /// Contact wrench at the TCP for a pose and TCP linear velocity at robot time `time_s`.
    fn contact(
        &mut self,
        tcp_pose: &Isometry3<f64>,
        tcp_velocity_m_s: &Vector3<f64>,
        time_s: f64,
    ) -> ContactSample;
}

/// A horizontal linear spring-damper plane at height `surface_z_m`: pressing the TCP below it
/// by `d` metres gives an upward force `stiffness * d + damping * (-vz)` (never pulling).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SpringPlane {
    /// Height of the surface in the base frame, m.
    pub surface_z_m: f64,
    /// Normal stiffness, N/m.
    pub stiffness_n_m: f64,
    /// Normal damping, N·s/m.
    pub damping_n_s_m: f64,
}

impl Environment for SpringPlane {
    fn contact(
        &mut self,
        tcp_pose: &Isometry3<f64>,
        tcp_velocity_m_s: &Vector3<f64>,
        _time_s: f64,
    ) -> ContactSample {
        let indentation_m = self.surface_z_m - tcp_pose.translation.vector.z;
        if indentation_m <= 0.0 {
            return ContactSample::free();
        }
        let push_n =
            (self.stiffness_n_m * indentation_m - self.damping_n_s_m * tcp_velocity_m_s.z).max(0.0);
        ContactSample {
            force_n: Vector3::new(0.0, 0.0, push_n),
            torque_n_m: Vector3::zeros(),
            in_contact: true,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;

    #[test]
    fn spring_plane_pushes_back_only_when_pressed() {
        let mut plane = SpringPlane {
            surface_z_m: 0.1,
            stiffness_n_m: 1000.0,
            damping_n_s_m: 0.0,
        };
        let above = Isometry3::from_parts(Translation3::new(0.0, 0.0, 0.2), Default::default());
        let pressed = Isometry3::from_parts(Translation3::new(0.0, 0.0, 0.09), Default::default());
        assert_eq!(
            plane.contact(&above, &Vector3::zeros(), 0.0),
            ContactSample::free()
        );
        let sample = plane.contact(&pressed, &Vector3::zeros(), 0.0);
        assert!(sample.in_contact);
        assert!((sample.force_n.z - 10.0).abs() < 1e-9);
    }
}
