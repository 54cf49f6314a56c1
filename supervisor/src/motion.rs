//! The supervisor's own scripted motions (approach, contact descent, retract) as nominal steps.
//! They go through the same tick QP and verifier as a policy's steps; they are shaped to stay
//! inside the limits on their own (speed, acceleration, braking distance), so that the filter's
//! intervention count measures the policy, not the script.

use nalgebra::{Isometry3, Vector3};
use safety_qp::Step;

/// Fraction of each limit a scripted motion uses.
pub const SCRIPT_FRACTION: f64 = 0.8;

/// A translation step of length at most `max_m` toward `delta`, also limited so that the
/// previous step length `previous_m` grows by at most `accel_m` and the remaining distance
/// can still be braked at that rate (`v <= sqrt(2 a d)`, in step units:
/// `s <= sqrt(2 accel_m d)`).
fn shaped(delta: Vector3<f64>, previous_m: f64, max_m: f64, accel_m: f64) -> Vector3<f64> {
    let d = delta.norm();
    if d < 1e-9 {
        return Vector3::zeros();
    }
    let length = d
        .min(max_m)
        .min(previous_m + accel_m)
        .min((2.0 * accel_m * d).sqrt());
    delta * (length / d)
}

/// Limits a scripted motion respects, per tick.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepLimits {
    /// Largest translation per tick, m.
    pub translation_m: f64,
    /// Largest rotation per tick, rad.
    pub rotation_rad: f64,
    /// Largest change of the translation step per tick, m.
    pub accel_m: f64,
    /// Largest change of the rotation step per tick, rad.
    pub angular_accel_rad: f64,
}

impl StepLimits {
    /// [`SCRIPT_FRACTION`] of the given speeds (m/s, rad/s) and accelerations (m/s², rad/s²)
    /// at tick period `dt`.
    pub fn new(
        speed_m_s: f64,
        angular_rad_s: f64,
        accel_m_s2: f64,
        angular_accel: f64,
        dt: f64,
    ) -> Self {
        let f = SCRIPT_FRACTION;
        Self {
            translation_m: f * speed_m_s * dt,
            rotation_rad: f * angular_rad_s * dt,
            accel_m: f * accel_m_s2 * dt * dt,
            angular_accel_rad: f * angular_accel * dt * dt,
        }
    }
}

/// The next step from `from` toward `goal`.
pub fn toward(
    from: &Isometry3<f64>,
    goal: &Isometry3<f64>,
    previous: &Step,
    limits: &StepLimits,
) -> Step {
    let dp = shaped(
        goal.translation.vector - from.translation.vector,
        previous.dp().norm(),
        limits.translation_m,
        limits.accel_m,
    );
    let dphi = shaped(
        (goal.rotation * from.rotation.inverse()).scaled_axis(),
        previous.dphi().norm(),
        limits.rotation_rad,
        limits.angular_accel_rad,
    );
    Step::from_array([dp.x, dp.y, dp.z, dphi.x, dphi.y, dphi.z])
}

/// A step along the probe axis (positive: into the patient) at most `speed_step_m` long,
/// ramped by `accel_m` from the previous step.
pub fn along_axis(
    from: &Isometry3<f64>,
    signed_m: f64,
    previous: &Step,
    limits: &StepLimits,
) -> Step {
    let axis = from.rotation * Vector3::z();
    let length = signed_m
        .abs()
        .min(limits.translation_m)
        .min(previous.dp().norm() + limits.accel_m);
    let dp = axis * length * signed_m.signum();
    Step::from_array([dp.x, dp.y, dp.z, 0.0, 0.0, 0.0])
}

/// Whether `a` is within `position_m` and `angle_rad` of `b`.
pub fn reached(a: &Isometry3<f64>, b: &Isometry3<f64>, position_m: f64, angle_rad: f64) -> bool {
    (a.translation.vector - b.translation.vector).norm() <= position_m
        && a.rotation.angle_to(&b.rotation) <= angle_rad
}

/// `pose` with its probe axis (`+z`) turned toward `reference` (a unit vector) until the
/// angle between them is at most `max_rad`; `None` if it already is. The turn is about
/// `z × reference`, the shortest one, so the position and the roll about the axis are kept.
pub fn within_tilt(
    pose: &Isometry3<f64>,
    reference: &Vector3<f64>,
    max_rad: f64,
) -> Option<Isometry3<f64>> {
    let axis = pose.rotation * Vector3::z();
    let tilt = axis.angle(reference);
    if tilt <= max_rad {
        return None;
    }
    let about = nalgebra::Unit::try_new(axis.cross(reference), 1e-12)?;
    let turn = nalgebra::UnitQuaternion::from_axis_angle(&about, tilt - max_rad);
    Some(Isometry3::from_parts(
        pose.translation,
        turn * pose.rotation,
    ))
}

/// `pose` turned toward `reference` to the smallest tilt in `[min_rad, max_rad]` that `admits`
/// accepts (as [`within_tilt`]; bisection to 0.1 degree, on the premise that a less turned pose
/// is admitted wherever a more turned one is), or to `max_rad` where no smaller tilt is
/// admitted; `None` where the pose is within `min_rad` of `reference` already.
pub fn least_admitted_tilt(
    pose: &Isometry3<f64>,
    reference: &Vector3<f64>,
    min_rad: f64,
    max_rad: f64,
    admits: impl Fn(&Isometry3<f64>) -> bool,
) -> Option<Isometry3<f64>> {
    let turned = |tilt: f64| within_tilt(pose, reference, tilt).unwrap_or(*pose);
    let smallest = within_tilt(pose, reference, min_rad)?;
    if admits(&smallest) {
        return Some(smallest);
    }
    // `low` is never admitted; `high` is admitted (or the most turned allowed).
    let (mut low, mut high) = (min_rad, max_rad);
    if !admits(&turned(high)) {
        return Some(turned(high));
    }
    while high - low > 0.1f64.to_radians() {
        let mid = 0.5 * (low + high);
        if admits(&turned(mid)) {
            high = mid;
        } else {
            low = mid;
        }
    }
    Some(turned(high))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> StepLimits {
        StepLimits::new(0.05, 0.5, 0.5, 2.0, 1.0 / 15.0)
    }

    #[test]
    fn a_scripted_move_ramps_cruises_brakes_and_arrives() {
        let l = limits();
        let goal = Isometry3::translation(0.1, 0.0, 0.0);
        let mut at = Isometry3::identity();
        let mut previous = Step::default();
        let mut ticks = 0;
        while !reached(&at, &goal, 1e-4, 1e-4) {
            let step = toward(&at, &goal, &previous, &l);
            assert!(step.dp().norm() <= l.translation_m + 1e-12);
            assert!((step.dp() - previous.dp()).norm() <= l.accel_m + 1e-9);
            at = step.apply(&at);
            previous = step;
            ticks += 1;
            assert!(ticks < 200, "never arrived");
        }
        assert!(ticks > 30, "0.1 m at 40 mm/s takes more than 2 s: {ticks}");
    }

    #[test]
    fn an_axis_step_follows_the_probe() {
        let l = limits();
        let down = Isometry3::rotation(Vector3::x() * std::f64::consts::PI);
        let step = along_axis(&down, 1.0, &Step::default(), &l);
        assert!(step.dp().z < 0.0 && step.dp().x.abs() < 1e-12);
    }

    #[test]
    fn a_pose_past_the_tilt_cone_is_turned_onto_its_edge() {
        let down = -Vector3::z();
        // Probe axis 50 degrees from straight down, about x.
        let tilted =
            Isometry3::rotation(Vector3::x() * (std::f64::consts::PI - 50f64.to_radians()));
        let max = 42f64.to_radians();
        let turned = within_tilt(&tilted, &down, max).expect("outside the cone");
        let axis = turned.rotation * Vector3::z();
        assert!((axis.angle(&down) - max).abs() < 1e-9);
        assert_eq!(turned.translation, tilted.translation);
        // The turn is the shortest one: 8 degrees.
        assert!((turned.rotation.angle_to(&tilted.rotation) - 8f64.to_radians()).abs() < 1e-9);
        assert!(within_tilt(&turned, &down, max + 1e-6).is_none());
    }

    #[test]
    fn the_least_tilt_an_arm_admits_is_found_within_a_tenth_of_a_degree() {
        let down = -Vector3::z();
        let tilted =
            Isometry3::rotation(Vector3::x() * (std::f64::consts::PI - 40f64.to_radians()));
        let tilt = |p: &Isometry3<f64>| (p.rotation * Vector3::z()).angle(&down).to_degrees();
        let (five, forty) = (5f64.to_radians(), 38f64.to_radians());
        // Everything admitted: turned all the way to the smallest tilt.
        let all = least_admitted_tilt(&tilted, &down, five, forty, |_| true).unwrap();
        assert!((tilt(&all) - 5.0).abs() < 1e-9);
        // Only tilts of 23 degrees or more admitted: the least of them, to 0.1 degree.
        let some = least_admitted_tilt(&tilted, &down, five, forty, |p| tilt(p) >= 23.0).unwrap();
        assert!((23.0..23.1).contains(&tilt(&some)), "{}", tilt(&some));
        // Nothing admitted: the most turned the cone allows.
        let none = least_admitted_tilt(&tilted, &down, five, forty, |_| false).unwrap();
        assert!((tilt(&none) - 38.0).abs() < 1e-9);
        // Already within the smallest tilt: no turn.
        assert!(least_admitted_tilt(&all, &down, five, forty, |_| false).is_none());
    }
}
