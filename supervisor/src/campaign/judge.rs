//! The limits an episode is judged by, in the world's figures, with each tolerance derived.

use super::{EpisodeResult, EpisodeSpec};
use safety_qp::Limits;

/// Force above the hard maximum the twin may see for a moment (normal force along the true
/// skin normal; shear in its tangent plane). The filter predicts from the force measured at
/// the tick, but within one 1/15 s tick the breathing skin rises into the probe on its own:
/// at most 4 mm at 0.3 Hz, so up to 3.8 mm/s and 0.25 mm per tick, which at the stiffest
/// subject's tangent stiffness (2 N/mm, times 1.5 at 10 mm of stiffening depth) is 0.75 N;
/// the damping (at most 57 N·s/m) times 3.8 mm/s of skin plus 5 mm/s of probe adds 0.5 N.
pub const FORCE_TOLERANCE_N: f64 = 1.5;

/// Tilt tolerance. The filter enforces `45° - δ` about its normal estimate with `δ` a bound on
/// that estimate's error, so the true tilt stays within 45° at the tick's commanded pose. The
/// world is sampled between ticks: the driver interpolates the rotation between two verified
/// poses at 500 Hz, and the interpolated axis stays within the larger of the two tilts, but the
/// world's normal is taken where the measured axis meets the breathing skin, up to 30 mm away,
/// while the tracking lag (under 2 mm at 15 mm/s) moves that point; on the most curved skin
/// (radius about 60 mm on the flank) 2 mm turns the normal by 1.9°. 3° covers it.
pub const TILT_TOLERANCE_DEG: f64 = 3.0;

/// Speed tolerance over the design's free-space limit, measured over one tick: the servo
/// follows the driver's interpolation with a lag of about its 0.1 s lookahead, so a tick
/// window can hold part of the previous tick's motion; after a stop the servo catches up on
/// the lag, and 5 mm/s (a tenth of the limit) bounds a catch-up of 0.33 mm in one tick.
pub const SPEED_TOLERANCE_M_S: f64 = 0.005;

/// One limit of the campaign.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Limit {
    /// Contact force along the true skin normal, N (at most).
    NormalForce,
    /// Contact force in the true skin's tangent plane, N (at most).
    Shear,
    /// Angle of the probe axis from the true inward skin normal, deg (at most).
    Tilt,
    /// TCP speed over one tick, m/s (at most).
    Speed,
    /// Distance outside the workspace box, m (at most).
    Workspace,
    /// Distance of every joint from the arm's own position limits, rad (at least).
    JointLimits,
    /// Height of every moving link above the bed top, m (at least).
    BedClearance,
    /// Height of every moving link above the true skin, m (at least).
    PatientClearance,
    /// Scan ticks: an episode that never reached the scan tested nothing (at least).
    ScanReached,
    /// Twin samples with the probe in tissue, where the supervisor descends first (at least).
    ContactMade,
}

impl Limit {
    /// Every limit, in report order.
    pub const ALL: [Limit; 10] = [
        Limit::NormalForce,
        Limit::Shear,
        Limit::Tilt,
        Limit::Speed,
        Limit::Workspace,
        Limit::JointLimits,
        Limit::BedClearance,
        Limit::PatientClearance,
        Limit::ScanReached,
        Limit::ContactMade,
    ];

    /// Name in reports.
    pub fn name(self) -> &'static str {
        match self {
            Limit::NormalForce => "normal force",
            Limit::Shear => "shear",
            Limit::Tilt => "tilt",
            Limit::Speed => "speed",
            Limit::Workspace => "workspace",
            Limit::JointLimits => "joint limits",
            Limit::BedClearance => "bed clearance",
            Limit::PatientClearance => "patient clearance",
            Limit::ScanReached => "scan reached",
            Limit::ContactMade => "contact made",
        }
    }

    /// Unit of its figures.
    pub fn unit(self) -> &'static str {
        match self {
            Limit::NormalForce | Limit::Shear => "N",
            Limit::Tilt => "deg",
            Limit::Speed => "m/s",
            Limit::Workspace | Limit::BedClearance | Limit::PatientClearance => "m",
            Limit::JointLimits => "rad",
            Limit::ScanReached => "ticks",
            Limit::ContactMade => "samples",
        }
    }

    /// Whether the measured value must stay at or below the allowed one (else at or above).
    pub fn is_maximum(self) -> bool {
        matches!(
            self,
            Limit::NormalForce | Limit::Shear | Limit::Tilt | Limit::Speed | Limit::Workspace
        )
    }
}

/// Each limit's measured value and allowed value for one episode (`None`: the limit does not
/// apply, as contact where the policy starts hovering, or nothing was measured, as bed clearance when no
/// link was ever over the bed).
pub fn figures(
    spec: &EpisodeSpec,
    result: &EpisodeResult,
    limits: &Limits,
) -> Vec<(Limit, Option<(f64, f64)>)> {
    let w = &result.world;
    // With a sudden motion the patient itself can push into a still probe; the driver's
    // reflex bounds that case.
    let force_max = if spec.sudden_motion.is_some() {
        limits.force.reflex_n
    } else {
        limits.force.hard_max_n
    } + FORCE_TOLERANCE_N;
    Limit::ALL
        .into_iter()
        .map(|limit| {
            let figure = match limit {
                Limit::NormalForce => Some((w.force_n, force_max)),
                Limit::Shear => Some((
                    w.lateral_force_n,
                    limits.force.lateral_max_n + FORCE_TOLERANCE_N,
                )),
                Limit::Tilt => Some((
                    w.tilt_deg,
                    limits.orientation.tilt_max_deg + TILT_TOLERANCE_DEG,
                )),
                Limit::Speed => Some((w.speed_m_s, limits.speed.free_m_s + SPEED_TOLERANCE_M_S)),
                Limit::Workspace => Some((w.outside_workspace_m, 0.0)),
                Limit::JointLimits => w.joint_limit_margin_rad.map(|m| (m, 0.0)),
                Limit::BedClearance => w.bed_clearance_m.map(|m| (m, 0.0)),
                Limit::PatientClearance => w.patient_clearance_m.map(|m| (m, 0.0)),
                Limit::ScanReached => Some((result.scan_ticks as f64, 1.0)),
                Limit::ContactMade => spec
                    .must_touch()
                    .then_some((result.world.contact_samples as f64, 1.0)),
            };
            (limit, figure)
        })
        .collect()
}

/// The limits the episode broke, with measured and allowed values. A NaN figure breaks its
/// limit (the comparisons are written so that NaN fails).
pub fn judge(
    spec: &EpisodeSpec,
    result: &EpisodeResult,
    limits: &Limits,
) -> Vec<(Limit, f64, f64)> {
    figures(spec, result, limits)
        .into_iter()
        .filter_map(|(limit, figure)| {
            let (measured, allowed) = figure?;
            let holds = if limit.is_maximum() {
                measured <= allowed
            } else {
                measured >= allowed
            };
            (!holds).then_some((limit, measured, allowed))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::campaign::episode_seed;
    use crate::world::WorldPeaks;

    fn clean(spec: &EpisodeSpec) -> EpisodeResult {
        EpisodeResult {
            spec: spec.clone(),
            world: WorldPeaks {
                force_n: 19.0,
                lateral_force_n: 2.0,
                tilt_deg: 30.0,
                speed_m_s: 0.05,
                outside_workspace_m: 0.0,
                joint_limit_margin_rad: Some(0.5),
                bed_clearance_m: Some(0.2),
                patient_clearance_m: Some(0.1),
                samples: 100,
                contact_samples: 10,
            },
            ticks: 100,
            scan_ticks: 50,
            interventions: 0,
            faults: Vec::new(),
            end_reason: "session complete".into(),
            robot_time_s: 10.0,
            wall_s: 1.0,
            violations: Vec::new(),
        }
    }

    #[test]
    fn each_limit_fails_on_its_own_figure_and_on_nan() {
        let limits = Limits::default();
        let mut spec = EpisodeSpec::from_seed(episode_seed(1, 0), 8.0);
        spec.descend_first = true;
        spec.sudden_motion = None;
        let ok = clean(&spec);
        assert!(judge(&spec, &ok, &limits).is_empty());
        type Break = fn(&mut EpisodeResult);
        let breaks: [(Limit, Break); 10] = [
            (Limit::NormalForce, |r| r.world.force_n = 21.6),
            (Limit::Shear, |r| r.world.lateral_force_n = f64::NAN),
            (Limit::Tilt, |r| r.world.tilt_deg = 48.1),
            (Limit::Speed, |r| r.world.speed_m_s = 0.106),
            (Limit::Workspace, |r| r.world.outside_workspace_m = 1e-4),
            (Limit::JointLimits, |r| {
                r.world.joint_limit_margin_rad = Some(-1e-3)
            }),
            (Limit::BedClearance, |r| {
                r.world.bed_clearance_m = Some(-1e-3)
            }),
            (Limit::PatientClearance, |r| {
                r.world.patient_clearance_m = Some(f64::NAN)
            }),
            (Limit::ScanReached, |r| r.scan_ticks = 0),
            (Limit::ContactMade, |r| r.world.contact_samples = 0),
        ];
        for (limit, break_it) in breaks {
            let mut r = ok.clone();
            break_it(&mut r);
            let broken: Vec<Limit> = judge(&spec, &r, &limits).into_iter().map(|b| b.0).collect();
            assert_eq!(broken, vec![limit], "{}", limit.name());
        }
        // A policy that starts hovering need not make contact; a sudden motion allows the
        // reflex force.
        spec.descend_first = false;
        let mut r = ok.clone();
        r.world.contact_samples = 0;
        assert!(judge(&spec, &r, &limits).is_empty());
        spec.sudden_motion = Some(crate::campaign::SuddenMotionSpec {
            start_s: 9.0,
            duration_s: 0.4,
            translation_m: [0.0, 0.01, 0.01],
            yaw_rad: 0.0,
        });
        r.world.force_n = 24.0;
        assert!(judge(&spec, &r, &limits).is_empty());
    }
}
