//! Poses and steps as they cross the crate boundary, and the few rotation helpers the filter
//! and the verifier both need.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// A TCP pose in the base frame: position and rotation vector (axis times angle).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    /// Position of the probe face centre, m.
    pub position_m: [f64; 3],
    /// Orientation as a rotation vector, rad.
    pub rotation_vector_rad: [f64; 3],
}

impl Pose {
    /// The pose as an isometry.
    pub fn to_isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(Vector3::from(self.position_m)),
            UnitQuaternion::from_scaled_axis(Vector3::from(self.rotation_vector_rad)),
        )
    }

    /// The pose of an isometry.
    pub fn from_isometry(iso: &Isometry3<f64>) -> Self {
        Self {
            position_m: iso.translation.vector.into(),
            rotation_vector_rad: iso.rotation.scaled_axis().into(),
        }
    }

    /// Whether every number is finite.
    pub fn is_finite(&self) -> bool {
        self.position_m
            .iter()
            .chain(&self.rotation_vector_rad)
            .all(|v| v.is_finite())
    }
}

/// One tick's motion from the last commanded pose: translation and small rotation (rotation
/// vector), both in the base frame. The new pose is `p + dp`, `exp(dphi) * R`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, JsonSchema, Default)]
#[serde(deny_unknown_fields)]
pub struct Step {
    /// Translation, m.
    pub dp_m: [f64; 3],
    /// Rotation vector, rad.
    pub dphi_rad: [f64; 3],
}

impl Step {
    /// The step from six values `[dx, dy, dz, rx, ry, rz]`.
    pub fn from_array(values: [f64; 6]) -> Self {
        Self {
            dp_m: [values[0], values[1], values[2]],
            dphi_rad: [values[3], values[4], values[5]],
        }
    }

    /// The six values `[dx, dy, dz, rx, ry, rz]`.
    pub fn to_array(&self) -> [f64; 6] {
        [
            self.dp_m[0],
            self.dp_m[1],
            self.dp_m[2],
            self.dphi_rad[0],
            self.dphi_rad[1],
            self.dphi_rad[2],
        ]
    }

    /// Translation as a vector.
    pub fn dp(&self) -> Vector3<f64> {
        Vector3::from(self.dp_m)
    }

    /// Rotation vector as a vector.
    pub fn dphi(&self) -> Vector3<f64> {
        Vector3::from(self.dphi_rad)
    }

    /// Applies the step to a pose: `p + dp`, `exp(dphi) * R`.
    pub fn apply(&self, pose: &Isometry3<f64>) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(pose.translation.vector + self.dp()),
            UnitQuaternion::from_scaled_axis(self.dphi()) * pose.rotation,
        )
    }

    /// The step that takes `from` to `to`.
    pub fn between(from: &Isometry3<f64>, to: &Isometry3<f64>) -> Self {
        let dp = to.translation.vector - from.translation.vector;
        let dphi = (to.rotation * from.rotation.inverse()).scaled_axis();
        Self {
            dp_m: dp.into(),
            dphi_rad: dphi.into(),
        }
    }
}

/// Probe axis (TCP z axis, along the beam into the patient) of a pose, base frame.
pub fn probe_axis(pose: &Isometry3<f64>) -> Vector3<f64> {
    pose.rotation * Vector3::z()
}

/// Two unit vectors completing `axis` (unit) to a right-handed orthonormal basis.
pub fn orthonormal_complement(axis: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if axis.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let first = axis.cross(&helper).normalize();
    let second = axis.cross(&first);
    (first, second)
}

/// Angle between two non-zero vectors, rad, robust near 0 and pi.
pub fn angle_between(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_between_and_apply_are_inverse() {
        let from = Pose {
            position_m: [0.1, 0.2, 0.3],
            rotation_vector_rad: [3.0, 0.1, -0.2],
        }
        .to_isometry();
        let to = Pose {
            position_m: [0.12, 0.19, 0.28],
            rotation_vector_rad: [2.9, 0.15, -0.1],
        }
        .to_isometry();
        let step = Step::between(&from, &to);
        let reached = step.apply(&from);
        assert!((reached.translation.vector - to.translation.vector).norm() < 1e-12);
        assert!(reached.rotation.angle_to(&to.rotation) < 1e-12);
    }

    #[test]
    fn complement_is_orthonormal() {
        for axis in [
            Vector3::x(),
            Vector3::y(),
            Vector3::z(),
            Vector3::new(1.0, 2.0, -3.0).normalize(),
        ] {
            let (a, b) = orthonormal_complement(&axis);
            assert!(
                a.dot(&axis).abs() < 1e-12 && b.dot(&axis).abs() < 1e-12 && a.dot(&b).abs() < 1e-12
            );
            assert!((a.norm() - 1.0).abs() < 1e-12 && (b.norm() - 1.0).abs() < 1e-12);
            assert!((a.cross(&b) - axis).norm() < 1e-12);
        }
    }

    #[test]
    fn angles_are_robust_at_the_extremes() {
        let z = Vector3::z();
        assert_eq!(angle_between(&z, &z), 0.0);
        assert!((angle_between(&z, &-z) - std::f64::consts::PI).abs() < 1e-12);
        assert!(
            (angle_between(&z, &Vector3::new(1.0, 0.0, 1.0)) - std::f64::consts::FRAC_PI_4).abs()
                < 1e-12
        );
    }
}
