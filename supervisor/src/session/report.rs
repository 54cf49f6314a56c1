//! The session report: faults, latency percentiles, the registration, the outcome.

use super::*;

/// A fault with its source and machine-readable code.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FaultSeen {
    /// Robot time, s.
    pub robot_time_s: f64,
    /// Component: `driver`, `policy`, `sensor`, `audit`, `filter`, `preflight`.
    pub source: String,
    /// Code.
    pub code: String,
    /// Message.
    pub message: String,
}

/// Median and 99th percentile of one latency, ms.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Percentiles {
    /// Median, ms.
    pub median_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
}

impl Percentiles {
    /// Percentiles of durations in seconds.
    pub fn of(samples: &[f64]) -> Self {
        if samples.is_empty() {
            return Self::default();
        }
        let mut s = samples.to_vec();
        s.sort_by(f64::total_cmp);
        let at = |q: f64| s[((s.len() - 1) as f64 * q).round() as usize] * 1e3;
        Self {
            median_ms: at(0.5),
            p99_ms: at(0.99),
        }
    }
}

/// Where a tick's wall time went.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct LatencyReport {
    /// From the tick's robot state arriving to its images and observation (sensor reads).
    pub sensors: Percentiles,
    /// Tick QP and verifier (`SafetyFilter::tick`).
    pub filter: Percentiles,
    /// Handing the tick record to the audit writer.
    pub log: Percentiles,
    /// Handing the verified command to the driver.
    pub driver: Percentiles,
    /// The whole tick, from its robot state to the command.
    pub total: Percentiles,
    /// Chunk QP per chunk (wall time on the chunk-QP thread).
    pub chunk_filter: Percentiles,
    /// Image capture or rendering per observation (wall time on the frames thread).
    pub capture: Percentiles,
    /// Policy inference per chunk (wall time on the policy thread).
    pub inference: Percentiles,
}

/// The registration result (after the survey: every view fused).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RegistrationReport {
    /// Depth views fused (the side camera and the wrist camera's survey views).
    pub views: usize,
    /// Fraction of the fit region's cells with a bounded normal estimate.
    pub normal_coverage: f64,
    /// Fraction of the cells within `survey.required_radius_m` of the approach target's skin
    /// point with a bounded normal estimate (1 is required).
    pub target_coverage: f64,
    /// Median normal error bound over the cells with one, deg.
    pub normal_bound_median_deg: f64,
    /// Largest normal error bound over the cells with one, deg.
    pub normal_bound_max_deg: f64,
    /// Twin only: largest angle between a cell's normal estimate and the true normal at its
    /// centre over the scan region, deg.
    pub normal_error_max_deg: Option<f64>,
    /// Twin only: cells of the scan region whose true normal lies outside their bound.
    pub normal_bound_misses: Option<usize>,
    /// Depth points used.
    pub points_used: usize,
    /// Depth points rejected as not skin.
    pub points_rejected: usize,
    /// Fraction of the fit region with depth points.
    pub coverage: f64,
    /// RMS residual of the fit, mm.
    pub rms_residual_mm: f64,
    /// RMS error against the true surface (twin only), mm.
    pub rms_error_mm: Option<f64>,
    /// Largest error against the true surface (twin only), mm.
    pub max_error_mm: Option<f64>,
}

/// Ground truth: the tick of a scan nearest the view (least `Score::tolerance_multiple`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ClosestView {
    /// The pose error there as a multiple of the view's tolerances (at most 1 within them).
    pub tolerance_multiple: f64,
    /// Distance from the target plane there, mm.
    pub distance_mm: f64,
    /// Angle from the target plane there, deg.
    pub angle_deg: f64,
    /// True axial force there, N.
    pub force_n: f64,
}

/// What happened in a session.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct SessionReport {
    /// State at the end.
    pub final_state: String,
    /// Why the session ended.
    pub end_reason: String,
    /// Ticks decided (tick records written).
    pub ticks: u64,
    /// Ticks of the scan.
    pub scan_ticks: u64,
    /// Chunks received.
    pub chunks: u64,
    /// Chunks refused (validation or chunk QP).
    pub chunks_refused: u64,
    /// Ticks where the filter changed or replaced the nominal step.
    pub interventions: u64,
    /// Interventions per constraint family.
    pub interventions_by_constraint: BTreeMap<String, u64>,
    /// Ticks that sent a fallback.
    pub fallbacks: u64,
    /// Safe stops.
    pub safe_stops: u64,
    /// Faults, in order.
    pub faults: Vec<FaultSeen>,
    /// Largest axial force the robot measured, N.
    pub max_measured_force_n: f64,
    /// Largest tilt from the reference axis, degrees.
    pub max_tilt_deg: f64,
    /// Ground truth: whether the view was reached (simulation only).
    pub success: Option<bool>,
    /// Ground truth: scan ticks to success (simulation only).
    pub success_tick: Option<u64>,
    /// Ground truth: largest true axial contact force at a tick, N (simulation only).
    pub max_true_force_n: Option<f64>,
    /// Ground truth: the scored tick nearest the view (simulation only).
    pub closest_view: Option<ClosestView>,
    /// Ground truth: scored ticks with the true force in the scanning band (simulation only).
    pub scanning_force_ticks: u64,
    /// Body-surface registration.
    pub registration: Option<RegistrationReport>,
    /// What the live view streamed (`--rerun-connect`), if there was one.
    pub live_view: Option<LiveViewReport>,
    /// Robot time the session spanned, s.
    pub robot_time_s: f64,
    /// Wall time, s.
    pub wall_s: f64,
    /// Latency breakdown.
    pub latency: LatencyReport,
}
