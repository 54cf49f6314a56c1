//! A simple closed loop for scoring policies on the virtual patient without the supervisor: a
//! kinematic probe follows the chunk's poses, the speed limits of DESIGN.md section 4 are
//! applied as a plain per-tick clamp (the real safety filter lives in `safety-qp`), contact comes
//! from the patient model, and the success test of section 7 scores every 15 Hz tick.

use crate::expert::TICK_S;
use crate::frame::{ImageRenderer, observation};
use crate::geometry::pose_from_xyz_rpy;
use crate::patient::VirtualPatient;
use crate::tasks::{PlaneError, SuccessCriteria, SuccessTracker, Task};
use nalgebra::{Isometry3, Vector3};
use policy_api::{ActionSpace, ChunkBounds, Policy, PolicyError, RotationConvention};

/// Speed limits applied as a clamp (DESIGN.md section 4 defaults).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SpeedLimits {
    /// Free-space TCP speed, m/s.
    pub free_m_s: f64,
    /// TCP speed within `near_distance_m` of the skin or in contact, m/s.
    pub near_m_s: f64,
    /// TCP speed along the skin normal into the tissue, near or in contact, m/s.
    pub into_tissue_m_s: f64,
    /// Angular speed, rad/s.
    pub angular_rad_s: f64,
    /// Distance from the skin below which `near_m_s` applies, m.
    pub near_distance_m: f64,
}

impl Default for SpeedLimits {
    fn default() -> Self {
        Self {
            free_m_s: 0.05,
            near_m_s: 0.015,
            into_tissue_m_s: 0.005,
            angular_rad_s: 0.5,
            near_distance_m: 0.02,
        }
    }
}

/// Closed-loop settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopConfig {
    /// Ask the policy for a new chunk every this many ticks.
    pub replan_every_ticks: u64,
    /// Give up after this many ticks (15 Hz).
    pub max_ticks: u64,
    /// Render camera and ultrasound images into each observation.
    pub render_images: bool,
    /// Speed clamp.
    pub limits: SpeedLimits,
    /// Success test.
    pub criteria: SuccessCriteria,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            replan_every_ticks: 5,
            max_ticks: 900,
            render_images: false,
            limits: SpeedLimits::default(),
            criteria: SuccessCriteria::default(),
        }
    }
}

/// Outcome of one episode.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeResult {
    /// Whether the success test passed.
    pub success: bool,
    /// Tick at which it passed, or the number of ticks run.
    pub ticks: u64,
    /// Largest axial contact force seen, N.
    pub max_axial_force_n: f64,
    /// Error at the last tick.
    pub final_error: PlaneError,
    /// Axial force at the last tick, N.
    pub final_force_n: f64,
}

/// Why an episode could not run.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LoopError {
    /// The policy failed or returned an invalid chunk.
    #[error("policy: {0}")]
    Policy(#[from] PolicyError),
    /// The policy's action convention is not absolute poses in roll-pitch-yaw.
    #[error("the closed loop needs absolute TCP poses in roll-pitch-yaw")]
    Convention,
}

/// Clamps the step from `from` toward `to` to the speed limits for one tick.
pub fn clamp_step(
    patient: &VirtualPatient,
    from: &Isometry3<f64>,
    to: &Isometry3<f64>,
    time_s: f64,
    limits: &SpeedLimits,
) -> Isometry3<f64> {
    let half = 0.5 * patient.probe.fov_rad;
    let faces = patient.face_distances(from, time_s, &[-half, 0.0, half]);
    let (dist, normal) =
        faces
            .iter()
            .map(|(_, d, n)| (*d, *n))
            .fold(
                (f64::MAX, Vector3::z()),
                |a, b| if b.0 < a.0 { b } else { a },
            );
    let near = dist < limits.near_distance_m;
    let mut dp = to.translation.vector - from.translation.vector;
    if near {
        let inward = -dp.dot(&normal);
        let cap = limits.into_tissue_m_s * TICK_S;
        if inward > cap {
            dp += normal * (inward - cap);
        }
    }
    let vmax = if near {
        limits.near_m_s
    } else {
        limits.free_m_s
    } * TICK_S;
    if dp.norm() > vmax {
        dp *= vmax / dp.norm();
    }
    let rel = to.rotation * from.rotation.inverse();
    let wmax = limits.angular_rad_s * TICK_S;
    let rotation = if rel.angle() > wmax {
        from.rotation.slerp(&to.rotation, wmax / rel.angle())
    } else {
        to.rotation
    };
    Isometry3::from_parts((from.translation.vector + dp).into(), rotation)
}

/// One tick of an episode, for demonstrations and diagnosis (scoring truth included: never feed
/// `error` to a policy).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickRecord {
    /// Tick number.
    pub tick: u64,
    /// Probe pose, base frame.
    pub pose: Isometry3<f64>,
    /// Axial contact force, N.
    pub axial_force_n: f64,
    /// Plane error (scoring only).
    pub error: PlaneError,
}

/// Runs one episode of `task` from `start` with `policy` (reset first).
pub fn run_episode(
    patient: &VirtualPatient,
    task: &Task,
    start: &Isometry3<f64>,
    policy: &mut dyn Policy,
    config: &LoopConfig,
) -> Result<EpisodeResult, LoopError> {
    run_episode_recorded(patient, task, start, policy, config, None)
}

/// [`run_episode`], optionally recording every tick.
pub fn run_episode_recorded(
    patient: &VirtualPatient,
    task: &Task,
    start: &Isometry3<f64>,
    policy: &mut dyn Policy,
    config: &LoopConfig,
    mut record: Option<&mut Vec<TickRecord>>,
) -> Result<EpisodeResult, LoopError> {
    let info = policy.info();
    if info.convention.space != ActionSpace::AbsoluteTcpPose
        || info.convention.rotation != RotationConvention::RollPitchYaw
    {
        return Err(LoopError::Convention);
    }
    policy.reset()?;
    let bounds = ChunkBounds {
        length: info.chunk_length,
        max_abs_translation_m: 2.0,
        max_abs_rotation: 4.0 * std::f64::consts::PI,
    };
    let mut renderer = config.render_images.then(|| ImageRenderer::new(patient));
    let mut tracker = SuccessTracker::new(config.criteria);
    let mut pose = *start;
    let mut velocity = Vector3::zeros();
    let mut chunk: Vec<Isometry3<f64>> = Vec::new();
    let mut chunk_tick = 0u64;
    let mut max_force: f64 = 0.0;
    let replan = config.replan_every_ticks.max(1);
    let mut last = (
        PlaneError {
            out_of_plane_m: f64::NAN,
            lateral_m: f64::NAN,
            angle_rad: f64::NAN,
        },
        0.0,
    );
    for tick in 0..config.max_ticks {
        let time_s = tick as f64 * TICK_S;
        let contact = patient.contact_detail(&pose, &velocity, time_s);
        max_force = max_force.max(contact.axial_force_n);
        let error = task.plane_error(patient, &pose, time_s);
        last = (error, contact.axial_force_n);
        if let Some(r) = record.as_mut() {
            r.push(TickRecord {
                tick,
                pose,
                axial_force_n: contact.axial_force_n,
                error,
            });
        }
        if tracker.update(tick, &error, contact.axial_force_n) {
            break;
        }
        if tick % replan == 0 || (tick - chunk_tick) as usize >= chunk.len() {
            let images = renderer.as_mut().map(|r| r.render(patient, &pose, time_s));
            let obs = observation(
                tick,
                time_s,
                task.instruction(),
                &pose,
                &contact,
                images.as_ref(),
            );
            let answer = policy.infer(&obs)?;
            answer.validate(&bounds)?;
            chunk = answer
                .actions
                .iter()
                .map(|row| {
                    pose_from_xyz_rpy(row).ok_or(PolicyError::Shape("bad action row".into()))
                })
                .collect::<Result<_, _>>()?;
            chunk_tick = tick;
        }
        let index = (tick - chunk_tick) as usize;
        let target = chunk.get(index).copied().unwrap_or(pose);
        let next = clamp_step(patient, &pose, &target, time_s, &config.limits);
        velocity = (next.translation.vector - pose.translation.vector) / TICK_S;
        pose = next;
    }
    Ok(EpisodeResult {
        success: tracker.succeeded_at_tick.is_some(),
        ticks: tracker.succeeded_at_tick.unwrap_or(config.max_ticks),
        max_axial_force_n: max_force,
        final_error: last.0,
        final_force_n: last.1,
    })
}
