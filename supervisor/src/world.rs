//! The world as the twin has it, measured beside a session: the true contact force split along
//! the true skin normal, the tilt from that normal, the TCP speed, the workspace, the arm's
//! joint limits and the clearance of its links from the patient and the bed.
//!
//! The system tests and `usvla campaign` judge every limit by these figures. This module must
//! never read the supervisor's own estimates (registered skin, filtered force, situation): a
//! limit that holds only in the supervisor's belief is not a limit.

use crate::config::SessionConfig;
use crate::operator::ScriptedOperator;
use crate::session::{SessionError, SessionParts, SessionReport};
use crate::setup::{PolicyFactory, SetupOptions, prepare};
use hw_ur7e::geometry::ArmGeometry;
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};
use sim::VirtualPatient;
use std::sync::atomic::{AtomicBool, Ordering};
use ur7e_twin::Twin;

/// Robot time between two clearance checks, s. The arm's links move at most about 1 m/s
/// (2 rad/s at under 0.5 m of reach), so a link can come 10 mm closer between two checks;
/// the speed and force limits near the patient keep the real motion far below that.
const CLEARANCE_PERIOD_S: f64 = 0.01;
/// Robot time over which the TCP speed is taken, s: one supervisor tick. DESIGN.md states the
/// speed limit per tick (`|dp| <= v_max dt` between two verified poses 1/15 s apart); the
/// driver's 500 Hz interpolation and the servo's tracking lag shape the motion inside a tick,
/// so a shorter window measures the servo rather than the limit.
const SPEED_WINDOW_S: f64 = 1.0 / 15.0;
/// The tilt is taken only where the probe axis meets the skin within this distance of the
/// TCP, m: far above the skin the tilt limit is about the vertical, not the skin under it.
const TILT_REACH_M: f64 = 0.03;

/// Limits as measured in the twin over a whole session.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct WorldPeaks {
    /// Largest contact force along the true skin normal (the force the filter bounds), N.
    pub force_n: f64,
    /// Largest contact force in the true skin's tangent plane (shear, friction included), N.
    pub lateral_force_n: f64,
    /// Largest angle between the probe axis and the true inward skin normal under it, deg.
    pub tilt_deg: f64,
    /// Largest TCP speed over one tick (1/15 s) of robot time, m/s.
    pub speed_m_s: f64,
    /// Largest distance outside the default workspace box, m (0: never outside).
    pub outside_workspace_m: f64,
    /// Smallest distance of any joint from the arm's own position limits, rad (negative:
    /// past a limit); absent before the first sample.
    pub joint_limit_margin_rad: Option<f64>,
    /// Smallest height of a moving link's hull vertex above the bed top, m (absent: no vertex
    /// was ever over the bed).
    pub bed_clearance_m: Option<f64>,
    /// Smallest height of a moving link's hull vertex above the true skin under it, m (absent:
    /// no vertex was ever over the patient).
    pub patient_clearance_m: Option<f64>,
    /// Twin snapshots taken.
    pub samples: u64,
    /// Snapshots with the probe face in the tissue.
    pub contact_samples: u64,
}

/// The smaller of a running minimum and a new value.
fn least(current: Option<f64>, value: f64) -> Option<f64> {
    Some(current.map_or(value, |c| c.min(value)))
}

/// Called with the twin and its robot time at every sample: how a fault test acts on the world
/// (cut the cable, bias the F/T sensor, kill the policy's process).
pub type Injector<'a> = &'a (dyn Fn(&Twin, f64) + Sync);

/// Why the world could not be measured.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// The monitor thread panicked: it measured nothing, so nothing may be concluded.
    #[error("the twin monitor thread panicked")]
    MonitorPanicked,
    /// The arm's collision geometry could not be built.
    #[error("arm geometry: {0}")]
    Geometry(#[from] hw_ur7e::geometry::GeometryError),
    /// The session could not be set up.
    #[error("setup: {0}")]
    Setup(String),
    /// The config has no embedded twin to measure.
    #[error("the session has no embedded twin to measure")]
    NoTwin,
}

/// A session's report, its audit log, and the world's peaks.
pub struct Measured {
    /// The supervisor's report (or why the session failed).
    pub report: Result<SessionReport, SessionError>,
    /// The audit log.
    pub audit_path: std::path::PathBuf,
    /// Measured in the twin.
    pub world: WorldPeaks,
}

/// Prepares the session of `config` on an embedded twin and runs it while measuring the world.
pub fn run_measured(
    config: SessionConfig,
    options: &SetupOptions,
    policies: PolicyFactory,
    inject: Injector,
) -> Result<Measured, WorldError> {
    let patient = world_patient(&config, options)?;
    let pause = monitor_pause(&config);
    let prepared = prepare(
        config,
        policies,
        Box::new(ScriptedOperator::new(Some(0.5))),
        options,
    )
    .map_err(|e| WorldError::Setup(e.to_string()))?;
    let twin = prepared.twin.ok_or(WorldError::NoTwin)?;
    let audit_path = prepared.audit_path.clone();
    let (report, world) = monitor(prepared.parts, &twin, &patient, pause, inject);
    twin.shutdown();
    Ok(Measured {
        report,
        audit_path,
        world: world?,
    })
}

/// The twin's patient as the session's scene places it, with the options' sudden motion.
pub fn world_patient(
    config: &SessionConfig,
    options: &SetupOptions,
) -> Result<VirtualPatient, WorldError> {
    let scene = crate::scene::Scene::from_config(config, &hw_ur7e::ProbeTool::default())
        .map_err(|e| WorldError::Setup(e.to_string()))?;
    let mut patient = scene.patient;
    if let Some(m) = options.sudden_motion {
        patient.add_sudden_motion(m);
    }
    Ok(patient)
}

/// In lock-step the twin runs only while the supervisor waits, in bursts: the monitor samples
/// as fast as it can so that it sees every state. On the twin's own clock it steps every 2 ms,
/// so sampling every 1 ms still sees each state, and leaves the cores to the twin's sender and
/// the driver's reader, whose 10 ms freshness limit a spinning monitor on two cores can break.
pub fn monitor_pause(config: &SessionConfig) -> Option<std::time::Duration> {
    (!config.robot.lock_step).then(|| std::time::Duration::from_millis(1))
}

/// Runs the session while a monitor thread samples `twin` (sleeping `pause` between samples,
/// or yielding where `None`).
pub fn monitor(
    parts: SessionParts,
    twin: &Twin,
    patient: &VirtualPatient,
    pause: Option<std::time::Duration>,
    inject: Injector,
) -> (
    Result<SessionReport, SessionError>,
    Result<WorldPeaks, WorldError>,
) {
    let geometry = match ArmGeometry::shared() {
        Ok(g) => g,
        Err(e) => return (crate::session::run(parts), Err(e.into())),
    };
    let kinematics = hw_ur7e::Ur7e::with_probe(&twin.config().tool);
    let done = AtomicBool::new(false);
    std::thread::scope(|scope| {
        let monitor = scope.spawn(|| {
            let mut world = Sampler::new(patient, geometry, &kinematics);
            while !done.load(Ordering::Relaxed) {
                let s = twin.snapshot();
                inject(twin, s.time_s);
                world.sample(&s);
                match pause {
                    Some(pause) => std::thread::sleep(pause),
                    None => std::thread::yield_now(),
                }
            }
            world.peaks
        });
        let report = crate::session::run(parts);
        done.store(true, Ordering::Relaxed);
        let world = monitor.join().map_err(|_| WorldError::MonitorPanicked);
        (report, world)
    })
}

/// The running measurement.
struct Sampler<'a> {
    patient: &'a VirtualPatient,
    geometry: &'a ArmGeometry,
    kinematics: &'a hw_ur7e::Ur7e,
    limits: safety_qp::Limits,
    peaks: WorldPeaks,
    speed_window: Option<(f64, Vector3<f64>)>,
    last_clearance_s: Option<f64>,
}

impl<'a> Sampler<'a> {
    fn new(
        patient: &'a VirtualPatient,
        geometry: &'a ArmGeometry,
        kinematics: &'a hw_ur7e::Ur7e,
    ) -> Self {
        Self {
            patient,
            geometry,
            kinematics,
            limits: safety_qp::Limits::default(),
            peaks: WorldPeaks::default(),
            speed_window: None,
            last_clearance_s: None,
        }
    }

    fn sample(&mut self, s: &ur7e_twin::TwinSnapshot) {
        let peaks = &mut self.peaks;
        peaks.samples += 1;
        let f = Vector3::new(s.raw_wrench[0], s.raw_wrench[1], s.raw_wrench[2]);
        // The twin's force split along the true skin normal of its contact model.
        let contact = self
            .patient
            .contact_detail(&s.tcp_pose, &Vector3::zeros(), s.time_s);
        if contact.indentation_m > 0.0 {
            let normal_force = f.dot(&contact.normal);
            peaks.contact_samples += 1;
            peaks.force_n = peaks.force_n.max(normal_force);
            peaks.lateral_force_n = peaks
                .lateral_force_n
                .max((f - contact.normal * normal_force).norm());
        }
        let p = s.tcp_pose.translation.vector;
        let axis = s.tcp_pose.rotation * Vector3::z();
        if let Some((q, n)) =
            self.patient
                .skin_along(&Point3::from(p - axis * 0.2), &axis, s.time_s)
            && (q.coords - p).norm() < TILT_REACH_M
        {
            peaks.tilt_deg = peaks.tilt_deg.max(axis.angle(&-n).to_degrees());
        }
        let w = &self.limits.workspace;
        let outside = (0..3)
            .map(|i| (w.min_m[i] - p[i]).max(p[i] - w.max_m[i]).max(0.0))
            .fold(0.0, f64::max);
        peaks.outside_workspace_m = peaks.outside_workspace_m.max(outside);
        let margin = self
            .kinematics
            .limits()
            .iter()
            .zip(&s.q)
            .map(|(l, q)| (q - l.lower_rad).min(l.upper_rad - q))
            .fold(f64::INFINITY, f64::min);
        peaks.joint_limit_margin_rad = least(peaks.joint_limit_margin_rad, margin);
        match self.speed_window {
            Some((t0, p0)) if s.time_s - t0 >= SPEED_WINDOW_S => {
                let speed = (p - p0).norm() / (s.time_s - t0);
                if speed > peaks.speed_m_s {
                    tracing::debug!(
                        time_s = s.time_s,
                        speed_m_s = speed,
                        "world: new TCP speed peak"
                    );
                    peaks.speed_m_s = speed;
                }
                self.speed_window = Some((s.time_s, p));
            }
            None => self.speed_window = Some((s.time_s, p)),
            _ => {}
        }
        if self
            .last_clearance_s
            .is_none_or(|t| s.time_s - t >= CLEARANCE_PERIOD_S)
        {
            self.last_clearance_s = Some(s.time_s);
            self.clearance(&s.q, s.time_s);
        }
    }

    /// The height of every moving link's hull vertex above the surface under it. A hull that
    /// enters the body has a vertex below the surface unless the surface bulges between its
    /// vertices; the hulls enclose the meshes, so this errs toward finding contact.
    fn clearance(&mut self, q: &[f64; 6], time_s: f64) {
        for (link, vertices) in self.geometry.placed(self.kinematics, q).vertices() {
            // The base and shoulder are fixed to the mounting beside the bed.
            if link == "base" || link == "shoulder" {
                continue;
            }
            for v in vertices {
                let under = self.patient.surface_at(v.x, v.y, time_s);
                let gap = v.z - under.height_m;
                let peaks = &mut self.peaks;
                if under.skin {
                    peaks.patient_clearance_m = least(peaks.patient_clearance_m, gap);
                } else {
                    peaks.bed_clearance_m = least(peaks.bed_clearance_m, gap);
                }
            }
        }
    }
}
