//! Recording perturbations: seeded bumps added to the scan's executed targets so that a
//! demonstration shows how the demonstrator recovers (noise injection in the manner of DART).
//!
//! The bump is added to the plan's target before the safety filter, so every limit holds as
//! for any nominal; the audit log keeps the plan's own target (`plan_target`), which is the
//! dataset's action: the demonstrator's answer to the displaced state it observes.
//!
//! Schedule, from the seed: the first bump starts 1-3 s into the scan, each next one 2-4 s
//! after the previous one ended. A bump lasts [`BUMP_S`] with the weight `sin²(π τ / BUMP_S)`
//! (smooth in and out, peak in the middle), and moves the target by `translation_mm` in a
//! random horizontal direction and turns it by `rotation_deg` about a random horizontal axis
//! (world frame, about the target's own position).

use crate::config::PerturbationConfig;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// Duration of one bump, s.
pub const BUMP_S: f64 = 1.5;
/// Longest scan a schedule covers, s (beyond it no bump starts).
const HORIZON_S: f64 = 3600.0;

/// One bump: start (s since the scan began) and peak offsets.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Bump {
    start_s: f64,
    translation_m: Vector3<f64>,
    rotation_rad: Vector3<f64>,
}

/// The seeded bumps of one session.
#[derive(Clone, Debug, PartialEq)]
pub struct Perturbation {
    bumps: Vec<Bump>,
}

impl Perturbation {
    /// The schedule for `config` with the session's `seed`.
    pub fn new(config: &PerturbationConfig, seed: u64) -> Self {
        let mut rng = sim::geometry::rng(seed ^ 0x7065_7274_7572_6221);
        let mut bumps = Vec::new();
        let mut start_s = sim::geometry::uniform(&mut rng, 1.0, 3.0);
        while start_s < HORIZON_S {
            let heading = sim::geometry::uniform(&mut rng, 0.0, std::f64::consts::TAU);
            let axis_heading = sim::geometry::uniform(&mut rng, 0.0, std::f64::consts::TAU);
            let horizontal = |angle: f64| Vector3::new(angle.cos(), angle.sin(), 0.0);
            bumps.push(Bump {
                start_s,
                translation_m: horizontal(heading) * config.translation_mm * 1e-3,
                rotation_rad: horizontal(axis_heading) * config.rotation_deg.to_radians(),
            });
            start_s += BUMP_S + sim::geometry::uniform(&mut rng, 2.0, 4.0);
        }
        Self { bumps }
    }

    /// The weight of the bump active `scan_s` into the scan, with it; `None` between bumps.
    fn active(&self, scan_s: f64) -> Option<(f64, &Bump)> {
        let index = self.bumps.partition_point(|b| b.start_s <= scan_s);
        let bump = self.bumps.get(index.checked_sub(1)?)?;
        let tau = scan_s - bump.start_s;
        (tau < BUMP_S).then(|| ((std::f64::consts::PI * tau / BUMP_S).sin().powi(2), bump))
    }

    /// `target` with the bump active `scan_s` into the scan added (unchanged between bumps).
    pub fn apply(&self, target: &Isometry3<f64>, scan_s: f64) -> Isometry3<f64> {
        let Some((weight, bump)) = self.active(scan_s) else {
            return *target;
        };
        let turn = UnitQuaternion::from_scaled_axis(bump.rotation_rad * weight);
        Isometry3::from_parts(
            Translation3::from(target.translation.vector + bump.translation_m * weight),
            turn * target.rotation,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> PerturbationConfig {
        PerturbationConfig {
            translation_mm: 6.0,
            rotation_deg: 3.0,
        }
    }

    #[test]
    fn bumps_are_seeded_bounded_smooth_and_zero_between() {
        let p = Perturbation::new(&config(), 5);
        assert_eq!(p, Perturbation::new(&config(), 5));
        assert_ne!(p, Perturbation::new(&config(), 6));
        let target = Isometry3::translation(0.1, 0.2, 0.3);
        let mut moved = 0;
        let mut previous = target;
        for i in 0..(60 * 15) {
            let t = i as f64 / 15.0;
            let q = p.apply(&target, t);
            let offset = (q.translation.vector - target.translation.vector).norm();
            let turn = q.rotation.angle_to(&target.rotation);
            assert!(offset <= 6e-3 + 1e-12 && turn <= 3f64.to_radians() + 1e-12);
            // Horizontal only.
            assert!((q.translation.z - 0.3).abs() < 1e-15);
            // Smooth: at most the peak times pi / (15 Hz x 1.5 s) per tick (the slope of sin²).
            let step = (q.translation.vector - previous.translation.vector).norm();
            assert!(step <= 6e-3 * std::f64::consts::PI / (15.0 * BUMP_S) + 1e-9);
            previous = q;
            if offset > 1e-3 {
                moved += 1;
            }
        }
        // A bump every 3.5-5.5 s: about 11-17 in a minute, each above 1 mm for ~1 s.
        assert!((100..400).contains(&moved), "{moved}");
        assert_eq!(p.apply(&target, 0.5), target, "no bump in the first second");
    }
}
