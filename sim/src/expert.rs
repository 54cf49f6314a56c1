//! The expert sonographer: a scripted [`Policy`] that demonstrates the five tasks.
//!
//! It is given the ground truth at construction (the patient model and the task's target), as a
//! demonstrator may be; that truth never enters an [`Observation`]. Each chunk is 50 absolute
//! TCP poses at 15 Hz (x, y, z in m, roll-pitch-yaw in rad, unwrapped), planned from the
//! observed probe state and force. Behaviour, as a sonographer scans:
//! 1. approach: move above the expected window with the probe roughly oriented, then descend
//!    along the beam slowly until the skin is felt;
//! 2. contact: regulate the axial force to a scanning force in 5-10 N (integral action on the
//!    measured force), following the skin as the patient breathes;
//! 3. sweep, rotate and tilt: slide from the first-guess window toward the target while turning
//!    the probe, the guess errors shrinking over time (coarse to fine);
//! 4. refine and hold, with a small physiological tremor.
//!
//! Variability (seeded, redrawn at every [`Policy::reset`]): first-guess window offset 8-20 mm,
//! orientation error 6-14 degrees about a random axis, convergence time constant, scanning force
//! 6.5-8.5 N, speed, tremor 0.15-0.35 mm. All planned motion respects the speed limits of
//! DESIGN.md section 4 with a margin.

use crate::geometry::{jitter, pose_from_xyz_rpy, rng, uniform, unwrap_angle, xyz_rpy_from_pose};
use crate::patient::VirtualPatient;
use crate::tasks::Task;
use nalgebra::{Isometry3, Point3, Unit, UnitQuaternion, Vector3};
use policy_api::{
    ActionChunk, ActionConvention, ActionSpace, Observation, Policy, PolicyError, PolicyInfo,
    RotationConvention,
};
use rand_chacha::ChaCha8Rng;

/// Rows per chunk.
pub const EXPERT_CHUNK_LENGTH: usize = 50;
/// Control period, s (15 Hz).
pub const TICK_S: f64 = 1.0 / 15.0;

/// Speed settings of the expert's own plans (below the safety limits).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExpertSpeeds {
    /// Free-space speed, m/s.
    pub free_m_s: f64,
    /// Speed within 20 mm of the skin or in contact, m/s.
    pub near_m_s: f64,
    /// Speed along the skin normal into the tissue near or in contact, m/s.
    pub normal_m_s: f64,
    /// Angular speed, rad/s.
    pub angular_rad_s: f64,
}

impl Default for ExpertSpeeds {
    fn default() -> Self {
        Self {
            free_m_s: 0.04,
            near_m_s: 0.012,
            normal_m_s: 0.004,
            angular_rad_s: 0.42,
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Episode {
    offset: Vector3<f64>,
    orientation_error: UnitQuaternion<f64>,
    tau_s: f64,
    force_n: f64,
    speed: f64,
    tremor_m: f64,
    tremor_phase: [f64; 3],
}

/// The scripted expert.
#[derive(Clone, Debug)]
pub struct Expert {
    patient: VirtualPatient,
    task: Task,
    seed: u64,
    episodes: u64,
    speeds: ExpertSpeeds,
    rng: ChaCha8Rng,
    episode: Episode,
    touched: bool,
    descending: bool,
    /// Angle to the hover orientation at the previous inference, rad.
    hover_angle_rad: Option<f64>,
    contact_time_s: f64,
    last_time_s: Option<f64>,
    depth_m: f64,
}

/// Distance below which the probe counts as near the skin, m.
const NEAR_SKIN_M: f64 = 0.02;
/// Hover stand-off above the window before descending, m.
const HOVER_M: f64 = 0.025;
/// Least turn toward the hover orientation between two inferences that counts as progress,
/// rad.
const HOVER_STALL_RAD: f64 = 0.002;
/// Assumed stiffness for the force integrator, N/m (a safe guess inside 0.2-2 N/mm).
const STIFFNESS_GUESS_N_M: f64 = 1000.0;

impl Expert {
    /// An expert for `task` on `patient` (ground truth), seeded.
    pub fn new(patient: VirtualPatient, task: Task, seed: u64) -> Expert {
        let mut r = rng(seed);
        let episode = Self::draw(&mut r);
        Expert {
            patient,
            task,
            seed,
            episodes: 0,
            speeds: ExpertSpeeds::default(),
            rng: r,
            episode,
            touched: false,
            descending: false,
            hover_angle_rad: None,
            contact_time_s: 0.0,
            last_time_s: None,
            depth_m: 0.0,
        }
    }

    fn draw(r: &mut ChaCha8Rng) -> Episode {
        let angle = uniform(r, 0.0, std::f64::consts::TAU);
        let radius = uniform(r, 0.008, 0.020);
        let axis = Vector3::new(jitter(r, 1.0), jitter(r, 1.0), jitter(r, 1.0));
        let axis = if axis.norm() < 1e-3 {
            Vector3::x()
        } else {
            axis.normalize()
        };
        Episode {
            offset: Vector3::new(radius * angle.cos(), radius * angle.sin(), 0.0),
            orientation_error: UnitQuaternion::from_axis_angle(
                &Unit::new_normalize(axis),
                uniform(r, 6.0, 14.0).to_radians(),
            ),
            tau_s: uniform(r, 1.2, 2.5),
            force_n: uniform(r, 6.5, 8.5),
            speed: uniform(r, 0.8, 1.0),
            tremor_m: uniform(r, 0.00015, 0.00035),
            tremor_phase: [
                uniform(r, 0.0, 6.3),
                uniform(r, 0.0, 6.3),
                uniform(r, 0.0, 6.3),
            ],
        }
    }

    /// The goal pose at `time_s` given `contact_s` seconds of contact so far.
    fn goal(&self, time_s: f64, contact_s: f64, in_contact: bool) -> (Isometry3<f64>, f64) {
        let ep = &self.episode;
        let target = self.task.target_in_base(&self.patient, time_s);
        let w = if self.touched {
            (-contact_s / ep.tau_s).exp()
        } else {
            1.0
        };
        let err = UnitQuaternion::identity().slerp(&ep.orientation_error, w);
        let rotation = target.rotation * err;
        let tremor = |i: usize, hz: f64| {
            ep.tremor_m * (std::f64::consts::TAU * hz * time_s + ep.tremor_phase[i]).sin()
        };
        let local = ep.offset * w + Vector3::new(tremor(0, 0.9), tremor(1, 1.3), 0.0);
        let window = target.translation.vector + target.rotation * local;
        let beam = rotation * Vector3::z();
        let skin = self
            .patient
            .skin_along(&Point3::from(window - beam * 0.15), &beam, time_s)
            .map(|(p, _)| p.coords)
            .unwrap_or(window);
        let depth = if in_contact || self.touched {
            self.depth_m
        } else {
            -HOVER_M
        };
        (
            Isometry3::from_parts((skin + beam * depth).into(), rotation),
            w,
        )
    }

    fn skin_distance(&self, pose: &Isometry3<f64>, time_s: f64) -> (f64, Vector3<f64>) {
        let half = 0.5 * self.patient.probe.fov_rad;
        let faces = self
            .patient
            .face_distances(pose, time_s, &[-half, 0.0, half]);
        faces
            .iter()
            .map(|(_, d, n)| (*d, *n))
            .fold(
                (f64::MAX, Vector3::z()),
                |a, b| if b.0 < a.0 { b } else { a },
            )
    }

    fn step(&self, from: &Isometry3<f64>, goal: &Isometry3<f64>, time_s: f64) -> Isometry3<f64> {
        let s = &self.speeds;
        let k = self.episode.speed;
        let (dist, normal) = self.skin_distance(from, time_s);
        let near = dist < NEAR_SKIN_M;
        let mut dp = goal.translation.vector - from.translation.vector;
        if near {
            let inward = -dp.dot(&normal);
            let cap = s.normal_m_s * k * TICK_S;
            if inward > cap {
                dp += normal * (inward - cap);
            }
        }
        let vmax = if near { s.near_m_s } else { s.free_m_s } * k * TICK_S;
        if dp.norm() > vmax {
            dp *= vmax / dp.norm();
        }
        let rel = goal.rotation * from.rotation.inverse();
        let angle = rel.angle();
        let wmax = s.angular_rad_s * k * TICK_S;
        let rotation = if angle > wmax {
            from.rotation.slerp(&goal.rotation, wmax / angle)
        } else {
            goal.rotation
        };
        Isometry3::from_parts((from.translation.vector + dp).into(), rotation)
    }
}

impl Policy for Expert {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: "sim-expert".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            convention: ActionConvention {
                space: ActionSpace::AbsoluteTcpPose,
                rotation: RotationConvention::RollPitchYaw,
            },
            chunk_length: EXPERT_CHUNK_LENGTH,
            weights_sha256: None,
        }
    }

    fn reset(&mut self) -> Result<(), PolicyError> {
        self.episodes += 1;
        self.rng = rng(self.seed ^ crate::geometry::mix64(self.episodes));
        self.episode = Self::draw(&mut self.rng);
        self.touched = false;
        self.descending = false;
        self.hover_angle_rad = None;
        self.contact_time_s = 0.0;
        self.last_time_s = None;
        self.depth_m = 0.0;
        Ok(())
    }

    fn infer(&mut self, observation: &Observation) -> Result<ActionChunk, PolicyError> {
        let pose = pose_from_xyz_rpy(&observation.state).ok_or_else(|| {
            PolicyError::Failed("state must be 6 finite values (x, y, z, roll, pitch, yaw)".into())
        })?;
        let time_s = observation.robot_time_s;
        if !time_s.is_finite() || observation.wrench.iter().any(|v| !v.is_finite()) {
            return Err(PolicyError::Failed(
                "non-finite time or wrench in the observation".into(),
            ));
        }
        let dt = self.last_time_s.map_or(0.0, |t| (time_s - t).max(0.0));
        self.last_time_s = Some(time_s);
        let force = Vector3::new(
            observation.wrench[0],
            observation.wrench[1],
            observation.wrench[2],
        );
        let axial_n = -force.dot(&(pose.rotation * Vector3::z()));
        let in_contact = axial_n > 0.5;
        if in_contact && !self.touched {
            self.touched = true;
            self.depth_m = 0.0;
        }
        if self.touched {
            let error_n = self.episode.force_n - axial_n;
            // Sweep and turn only while the scanning force is established (coarse to fine).
            if error_n.abs() < 3.0 {
                self.contact_time_s += dt;
            }
            // Integral force control on the indentation, with a felt (secant) stiffness.
            let stiffness = if self.depth_m > 0.001 && axial_n > 1.0 {
                (1.2 * axial_n / self.depth_m).clamp(200.0, 4000.0)
            } else {
                STIFFNESS_GUESS_N_M
            };
            let (gain, limit) = if error_n < -3.0 {
                (1.0, 0.004)
            } else {
                (0.6, 0.002)
            };
            let correction = (gain * error_n / stiffness).clamp(-limit, limit);
            self.depth_m = (self.depth_m + correction).clamp(-0.004, 0.035);
        }
        if !self.touched && !self.descending {
            let (hover, _) = self.goal(time_s, 0.0, false);
            let angle = hover.rotation.angle_to(&pose.rotation);
            // A probe the safety filter holds on the edge of its tilt cone stops turning toward
            // the hover orientation: descend from the closest it gets, as a sonographer would.
            let stalled = self
                .hover_angle_rad
                .is_some_and(|before| before - angle < HOVER_STALL_RAD);
            self.hover_angle_rad = Some(angle);
            self.descending = (hover.translation.vector - pose.translation.vector).norm() < 0.004
                && (angle < 0.05 || stalled);
        }
        let descending = self.descending && !self.touched;
        let mut rows = Vec::with_capacity(EXPERT_CHUNK_LENGTH);
        let mut current = pose;
        let mut previous = xyz_rpy_from_pose(&pose);
        for k in 1..=EXPERT_CHUNK_LENGTH {
            let t = time_s + k as f64 * TICK_S;
            let contact_s = self.contact_time_s + k as f64 * TICK_S;
            let (mut goal, _) = self.goal(t, contact_s, self.touched);
            if descending {
                // Down the beam until slightly into the skin; the step caps the normal speed.
                let beam = goal.rotation * Vector3::z();
                goal.translation.vector += beam * (HOVER_M + 0.004);
            }
            current = self.step(&current, &goal, t);
            let mut row = xyz_rpy_from_pose(&current);
            for i in 3..6 {
                row[i] = unwrap_angle(previous[i], row[i]);
            }
            previous = row;
            rows.push(row.to_vec());
        }
        Ok(ActionChunk {
            observation_tick: observation.tick,
            convention: self.info().convention,
            actions: rows,
        })
    }
}
