//! Conversions between the rotation conventions a policy may declare.
//!
//! Roll-pitch-yaw is extrinsic x-y-z (equivalently intrinsic z-y'-x''):
//! `R = Rz(yaw) * Ry(pitch) * Rx(roll)`. Rotation vectors are axis times angle. Quaternions
//! travel as `[x, y, z, w]`. All angles are radians.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::{PolicyError, RotationConvention};

/// Largest deviation of a quaternion's norm from one that is still accepted as a rotation.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// Rotation from roll, pitch and yaw (extrinsic x-y-z).
pub fn rpy_to_quaternion(rpy: [f64; 3]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2])
}

/// Roll, pitch and yaw of a rotation, each in `[-pi, pi]`, pitch in `[-pi/2, pi/2]`.
pub fn quaternion_to_rpy(q: &UnitQuaternion<f64>) -> [f64; 3] {
    let (roll, pitch, yaw) = q.euler_angles();
    [roll, pitch, yaw]
}

/// Rotation from a rotation vector (axis times angle).
pub fn rotvec_to_quaternion(v: [f64; 3]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(Vector3::from(v))
}

/// Rotation vector of a rotation, angle in `[0, pi]`.
pub fn quaternion_to_rotvec(q: &UnitQuaternion<f64>) -> [f64; 3] {
    q.scaled_axis().into()
}

/// Builds a rotation from the values of one convention; refuses wrong widths, non-finite
/// values and quaternions whose norm is not one (within [`QUATERNION_NORM_TOLERANCE`]).
pub fn to_quaternion(
    convention: RotationConvention,
    values: &[f64],
) -> Result<UnitQuaternion<f64>, PolicyError> {
    if values.len() != convention.width() {
        return Err(PolicyError::Shape(format!(
            "{convention:?} rotation needs {} values, got {}",
            convention.width(),
            values.len()
        )));
    }
    if let Some(col) = values.iter().position(|v| !v.is_finite()) {
        return Err(PolicyError::NonFinite { row: 0, col });
    }
    match convention {
        RotationConvention::RollPitchYaw => {
            Ok(rpy_to_quaternion([values[0], values[1], values[2]]))
        }
        RotationConvention::RotationVector => {
            Ok(rotvec_to_quaternion([values[0], values[1], values[2]]))
        }
        RotationConvention::Quaternion => {
            let q = Quaternion::new(values[3], values[0], values[1], values[2]);
            let norm = q.norm();
            if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
                return Err(PolicyError::Convention(format!(
                    "quaternion norm {norm} is not 1"
                )));
            }
            Ok(UnitQuaternion::new_normalize(q))
        }
    }
}

/// Encodes a rotation in a convention (quaternions as `[x, y, z, w]`).
pub fn from_quaternion(convention: RotationConvention, q: &UnitQuaternion<f64>) -> Vec<f64> {
    match convention {
        RotationConvention::RollPitchYaw => quaternion_to_rpy(q).to_vec(),
        RotationConvention::RotationVector => quaternion_to_rotvec(q).to_vec(),
        RotationConvention::Quaternion => vec![q.i, q.j, q.k, q.w],
    }
}

/// Re-encodes rotation values from one convention into another.
pub fn convert(
    from: RotationConvention,
    to: RotationConvention,
    values: &[f64],
) -> Result<Vec<f64>, PolicyError> {
    Ok(from_quaternion(to, &to_quaternion(from, values)?))
}

/// A pose from one action row (three translation values in m, then the rotation).
pub fn row_to_pose(
    convention: RotationConvention,
    row: &[f64],
) -> Result<Isometry3<f64>, PolicyError> {
    if row.len() != 3 + convention.width() {
        return Err(PolicyError::Shape(format!(
            "pose row needs {} values, got {}",
            3 + convention.width(),
            row.len()
        )));
    }
    if let Some(col) = row[..3].iter().position(|v| !v.is_finite()) {
        return Err(PolicyError::NonFinite { row: 0, col });
    }
    let rotation = to_quaternion(convention, &row[3..])?;
    Ok(Isometry3::from_parts(
        Translation3::new(row[0], row[1], row[2]),
        rotation,
    ))
}

/// One action row from a pose.
pub fn pose_to_row(convention: RotationConvention, pose: &Isometry3<f64>) -> Vec<f64> {
    let t = pose.translation.vector;
    let mut row = vec![t.x, t.y, t.z];
    row.extend(from_quaternion(convention, &pose.rotation));
    row
}

/// `angle + 2 pi k` for the integer `k` that brings it closest to `reference`.
pub fn unwrap_angle(angle: f64, reference: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    angle - tau * ((angle - reference) / tau).round()
}

/// The angle wrapped into `[-pi, pi]`.
pub fn wrap_angle(angle: f64) -> f64 {
    unwrap_angle(angle, 0.0)
}

/// Of the rotation vectors equivalent to `v` (same axis, angle plus `2 pi k`, or the opposite
/// axis), the one closest to `reference`.
pub fn unwrap_rotvec(v: [f64; 3], reference: [f64; 3]) -> [f64; 3] {
    let v = Vector3::from(v);
    let reference = Vector3::from(reference);
    let angle = v.norm();
    if angle < 1e-12 {
        // The identity: its equivalents are 2 pi k about any axis; take the reference's axis.
        let r = reference.norm();
        if r < 1e-12 {
            return v.into();
        }
        let k = (r / std::f64::consts::TAU).round();
        return (reference / r * (std::f64::consts::TAU * k)).into();
    }
    let axis = v / angle;
    // Angles along `axis` that give the same rotation: angle + 2 pi k, k integer.
    let along = axis.dot(&reference);
    let k = ((along - angle) / std::f64::consts::TAU).round();
    let candidate = axis * (angle + std::f64::consts::TAU * k);
    candidate.into()
}

/// `q` or `-q` (the same rotation), whichever lies in the hemisphere of `reference`.
pub fn unwrap_quaternion(q: [f64; 4], reference: [f64; 4]) -> [f64; 4] {
    let dot: f64 = q.iter().zip(reference.iter()).map(|(a, b)| a * b).sum();
    if dot < 0.0 { q.map(|x| -x) } else { q }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    fn same_rotation(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> bool {
        a.angle_to(b) < 1e-9
    }

    fn angle() -> impl Strategy<Value = f64> {
        -PI..PI
    }

    fn unit_quaternion() -> impl Strategy<Value = [f64; 4]> {
        (-1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64)
            .prop_filter("non-degenerate", |(x, y, z, w)| {
                x * x + y * y + z * z + w * w > 1e-3
            })
            .prop_map(|(x, y, z, w)| {
                let n = (x * x + y * y + z * z + w * w).sqrt();
                [x / n, y / n, z / n, w / n]
            })
    }

    #[test]
    fn roll_pitch_yaw_is_extrinsic_xyz() {
        let (r, p, y) = (0.3, -0.4, 1.2);
        let expected = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), y)
            * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), p)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), r);
        assert!(same_rotation(&rpy_to_quaternion([r, p, y]), &expected));
    }

    #[test]
    fn quaternion_layout_is_xyzw() {
        let q = to_quaternion(RotationConvention::Quaternion, &[0.0, 0.0, 1.0, 0.0]).unwrap();
        assert!((q.angle() - PI).abs() < 1e-12);
        assert!((q.axis().unwrap().z.abs() - 1.0).abs() < 1e-12);
        assert!(matches!(
            to_quaternion(RotationConvention::Quaternion, &[0.0, 0.0, 0.5, 0.0]),
            Err(PolicyError::Convention(_))
        ));
        assert!(matches!(
            to_quaternion(RotationConvention::Quaternion, &[0.0; 3]),
            Err(PolicyError::Shape(_))
        ));
        assert!(matches!(
            to_quaternion(RotationConvention::RotationVector, &[0.0, f64::NAN, 0.0]),
            Err(PolicyError::NonFinite { col: 1, .. })
        ));
    }

    #[test]
    fn unwrapping_picks_the_nearest_equivalent() {
        assert!((unwrap_angle(-3.1, 3.1) - (2.0 * PI - 3.1)).abs() < 1e-12);
        assert!((unwrap_angle(0.2, 0.0) - 0.2).abs() < 1e-12);
        assert!((wrap_angle(7.0) - (7.0 - 2.0 * PI)).abs() < 1e-12);
        let flipped = unwrap_rotvec([0.0, 0.0, -3.1], [0.0, 0.0, 3.1]);
        assert!((flipped[2] - (2.0 * PI - 3.1)).abs() < 1e-12);
        assert_eq!(
            unwrap_quaternion([0.0, 0.0, 0.0, -1.0], [0.0, 0.0, 0.0, 1.0]),
            [-0.0, -0.0, -0.0, 1.0]
        );
    }

    proptest! {
        #[test]
        fn rpy_round_trips_through_every_convention(r in angle(), p in -PI / 2.0..PI / 2.0, y in angle()) {
            let q = rpy_to_quaternion([r, p, y]);
            for to in [RotationConvention::RollPitchYaw, RotationConvention::RotationVector, RotationConvention::Quaternion] {
                let there = convert(RotationConvention::RollPitchYaw, to, &[r, p, y]).unwrap();
                let back = to_quaternion(to, &there).unwrap();
                prop_assert!(same_rotation(&q, &back), "{to:?}: {there:?}");
                let rpy = convert(to, RotationConvention::RollPitchYaw, &there).unwrap();
                prop_assert!(same_rotation(&q, &rpy_to_quaternion([rpy[0], rpy[1], rpy[2]])));
            }
            // Away from gimbal lock the angles themselves come back.
            if p.abs() < PI / 2.0 - 1e-3 {
                let rpy = quaternion_to_rpy(&q);
                for (a, b) in rpy.iter().zip([r, p, y]) {
                    prop_assert!((wrap_angle(a - b)).abs() < 1e-6, "{rpy:?} vs {:?}", [r, p, y]);
                }
            }
        }

        #[test]
        fn rotvec_round_trips(x in -1.0..1.0f64, y in -1.0..1.0f64, z in -1.0..1.0f64, angle in 0.0..PI - 1e-3) {
            let n = (x * x + y * y + z * z).sqrt();
            prop_assume!(n > 1e-3);
            let v = [x / n * angle, y / n * angle, z / n * angle];
            let back = quaternion_to_rotvec(&rotvec_to_quaternion(v));
            for (a, b) in back.iter().zip(v) {
                prop_assert!((a - b).abs() < 1e-9, "{back:?} vs {v:?}");
            }
        }

        #[test]
        fn quaternion_round_trips_up_to_sign(q in unit_quaternion()) {
            let unit = to_quaternion(RotationConvention::Quaternion, &q).unwrap();
            for via in [RotationConvention::RollPitchYaw, RotationConvention::RotationVector] {
                let there = from_quaternion(via, &unit);
                let back = from_quaternion(RotationConvention::Quaternion, &to_quaternion(via, &there).unwrap());
                let back = unwrap_quaternion([back[0], back[1], back[2], back[3]], q);
                for (a, b) in back.iter().zip(q) {
                    prop_assert!((a - b).abs() < 1e-9, "{via:?}: {back:?} vs {q:?}");
                }
            }
        }

        #[test]
        fn unwrapped_values_keep_the_rotation(v in proptest::array::uniform3(-10.0..10.0f64), reference in proptest::array::uniform3(-10.0..10.0f64)) {
            let u = unwrap_rotvec(v, reference);
            prop_assert!(same_rotation_loose(&rotvec_to_quaternion(v), &rotvec_to_quaternion(u)));
            let rpy = [unwrap_angle(v[0], reference[0]), unwrap_angle(v[1], reference[1]), unwrap_angle(v[2], reference[2])];
            for i in 0..3 {
                prop_assert!((rpy[i] - reference[i]).abs() <= PI + 1e-9);
            }
            prop_assert!(same_rotation_loose(&rpy_to_quaternion(v), &rpy_to_quaternion(rpy)));
        }

        #[test]
        fn pose_rows_round_trip(t in proptest::array::uniform3(-2.0..2.0f64), q in unit_quaternion()) {
            let mut row = t.to_vec();
            row.extend(q);
            let pose = row_to_pose(RotationConvention::Quaternion, &row).unwrap();
            let rpy_row = pose_to_row(RotationConvention::RollPitchYaw, &pose);
            let again = row_to_pose(RotationConvention::RollPitchYaw, &rpy_row).unwrap();
            prop_assert!((pose.translation.vector - again.translation.vector).norm() < 1e-12);
            prop_assert!(same_rotation(&pose.rotation, &again.rotation));
        }
    }

    fn same_rotation_loose(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> bool {
        a.angle_to(b) < 1e-7
    }
}
