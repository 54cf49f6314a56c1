//! Pose conventions, seeded randomness helpers and the spatial hash behind the speckle.

use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::{Rng, SeedableRng};

/// Converts a US-VLA state or action row (x, y, z in m, roll-pitch-yaw in rad, extrinsic x-y-z,
/// i.e. `R = Rz(yaw) Ry(pitch) Rx(roll)`) into a pose. `None` when the row is not 6 finite values.
pub fn pose_from_xyz_rpy(row: &[f64]) -> Option<Isometry3<f64>> {
    if row.len() != 6 || row.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let rotation = UnitQuaternion::from_euler_angles(row[3], row[4], row[5]);
    Some(Isometry3::from_parts(
        Translation3::new(row[0], row[1], row[2]),
        rotation,
    ))
}

/// Converts a pose into the US-VLA row (x, y, z, roll, pitch, yaw); angles in (-pi, pi].
pub fn xyz_rpy_from_pose(pose: &Isometry3<f64>) -> [f64; 6] {
    let t = pose.translation.vector;
    let (roll, pitch, yaw) = pose.rotation.euler_angles();
    [t.x, t.y, t.z, roll, pitch, yaw]
}

/// Shifts `angle` by whole turns so that it lies within pi of `reference` (angle unwrapping).
pub fn unwrap_angle(reference: f64, angle: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    angle - two_pi * ((angle - reference) / two_pi).round()
}

/// Geodesic angle between two rotations, rad.
pub fn rotation_angle(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    a.angle_to(b)
}

/// Rotation whose columns are the given orthonormal x, y, z axes (right-handed).
pub(crate) fn rotation_from_axes(
    x: Vector3<f64>,
    y: Vector3<f64>,
    z: Vector3<f64>,
) -> UnitQuaternion<f64> {
    let m = nalgebra::Matrix3::from_columns(&[x, y, z]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// Probe orientation from a beam direction (TCP z) and a marker direction (TCP x, made orthogonal).
pub fn probe_rotation(beam: Vector3<f64>, marker: Vector3<f64>) -> UnitQuaternion<f64> {
    let z = beam.normalize();
    let x = (marker - z * marker.dot(&z)).normalize();
    let y = z.cross(&x);
    rotation_from_axes(x, y, z)
}

/// Seeded generator used everywhere randomness is needed (the supervisor's recording
/// perturbations too).
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Uniform draw in `[lo, hi)`.
pub fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    let unit = (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
    lo + (hi - lo) * unit
}

/// Uniform draw in `[-half, half)`.
pub(crate) fn jitter(rng: &mut ChaCha8Rng, half: f64) -> f64 {
    uniform(rng, -half, half)
}

/// 64-bit finaliser (splitmix64): a cheap, well-mixed hash of one word.
#[inline]
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of an integer lattice cell and a salt.
#[inline]
pub(crate) fn hash_cell(ix: i64, iy: i64, iz: i64, salt: u64) -> u64 {
    let h = (ix as u64).wrapping_mul(0x8DA6_B343)
        ^ (iy as u64).wrapping_mul(0xD816_3841)
        ^ (iz as u64).wrapping_mul(0xCB1A_B31F)
        ^ salt.wrapping_mul(0x1656_67B1);
    mix64(h)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rpy_round_trip_and_unwrap() {
        let row = [0.4, -0.1, 0.2, 3.1, 0.3, -2.0];
        let pose = pose_from_xyz_rpy(&row).unwrap();
        let back = xyz_rpy_from_pose(&pose);
        let again = pose_from_xyz_rpy(&back).unwrap();
        assert!(pose.rotation.angle_to(&again.rotation) < 1e-9);
        assert!((unwrap_angle(3.1, -3.1) - (std::f64::consts::TAU - 3.1)).abs() < 1e-12);
        assert!(pose_from_xyz_rpy(&[0.0; 5]).is_none());
        assert!(pose_from_xyz_rpy(&[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0]).is_none());
    }

    #[test]
    fn probe_rotation_has_the_asked_axes() {
        let r = probe_rotation(Vector3::new(0.0, 0.0, -1.0), Vector3::new(0.0, 1.0, 0.3));
        assert!((r * Vector3::z() - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
        assert!((r * Vector3::x() - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
    }
}
