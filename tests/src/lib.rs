//! Cross-crate system tests: whole sessions through the supervisor against the UR7e twin and the
//! virtual patient, with every safety limit measured in the twin (the world), never taken from
//! the supervisor's own belief. The helpers here run a session while `supervisor::world`
//! samples the twin.

use supervisor::config::SessionConfig;
use supervisor::operator::ScriptedOperator;
use supervisor::session::SessionReport;
use supervisor::setup::{SetupOptions, prepare};

pub use supervisor::campaign::FORCE_TOLERANCE_N;

pub use supervisor::world::{Injector, WorldPeaks};

/// A session's report, its audit log, and the world's peaks.
pub struct Monitored {
    /// The supervisor's report.
    pub report: SessionReport,
    /// The audit log.
    pub audit_path: std::path::PathBuf,
    /// Measured in the twin.
    pub world: WorldPeaks,
}

/// Builds a built-in policy (`hold`, `scripted:..`, `adversarial:..`, `replay:..`).
pub fn builtin(spec: &str) -> Result<Box<dyn policy_api::Policy>, String> {
    policy_builtin::BuiltinSpec::parse(spec)
        .and_then(|s| s.build())
        .map_err(|e| e.to_string())
}

/// A lock-step simulated session config writing its log under `dir`.
pub fn sim_config(task: u8, subject: &str, policy: &str, dir: &std::path::Path) -> SessionConfig {
    let mut config = SessionConfig::default();
    config.task.task = task;
    config.sensors.subject = subject.into();
    config.sensors.images_in_observations = false;
    config.policy.spec = policy.into();
    config.robot.lock_step = true;
    config.audit.dir = dir.to_path_buf();
    config.audit.images = false;
    config.operator.auto_acknowledge_s = Some(0.5);
    config
}

/// Runs a session on an embedded twin while sampling the twin as fast as it can.
pub fn run_monitored(config: SessionConfig, options: SetupOptions) -> Result<Monitored, String> {
    run_monitored_with(config, options, &builtin, &|_, _| {})
}

/// [`run_monitored`] with a policy factory of the caller's and an [`Injector`].
pub fn run_monitored_with(
    config: SessionConfig,
    options: SetupOptions,
    policies: supervisor::setup::PolicyFactory,
    inject: Injector,
) -> Result<Monitored, String> {
    let run = supervisor::world::run_measured(config, &options, policies, inject)
        .map_err(|e| e.to_string())?;
    Ok(Monitored {
        report: run.report.map_err(|e| e.to_string())?,
        audit_path: run.audit_path,
        world: run.world,
    })
}

/// A session (`robot.connect = "tcp"`) against a twin the caller runs, for example one whose
/// images go over OpenIGTLink, with the same monitor as [`run_monitored`].
pub fn run_monitored_against(
    config: SessionConfig,
    twin: &ur7e_twin::Twin,
) -> Result<Monitored, String> {
    let options = SetupOptions::default();
    let patient = supervisor::world::world_patient(&config, &options).map_err(|e| e.to_string())?;
    let pause = supervisor::world::monitor_pause(&config);
    let prepared = prepare(
        config,
        &builtin,
        Box::new(ScriptedOperator::new(Some(0.5))),
        &options,
    )
    .map_err(|e| e.to_string())?;
    let audit_path = prepared.audit_path.clone();
    let (report, world) =
        supervisor::world::monitor(prepared.parts, twin, &patient, pause, &|_, _| {});
    Ok(Monitored {
        report: report.map_err(|e| e.to_string())?,
        audit_path,
        world: world.map_err(|e| e.to_string())?,
    })
}

/// A fresh scratch directory for one test.
pub fn scratch(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("usvla-system-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch directory");
    dir
}

/// The faults of a run as `source/code`.
pub fn codes(run: &Monitored) -> Vec<String> {
    run.report
        .faults
        .iter()
        .map(|f| format!("{}/{}", f.source, f.code))
        .collect()
}

/// Robot time since the arm first moved, as an [`Injector`] samples it (`None` before).
#[derive(Default)]
pub struct SinceMotion(std::sync::Mutex<Option<f64>>);

impl SinceMotion {
    /// Seconds of robot time since the twin's joints first moved at `t`.
    pub fn seconds(&self, twin: &ur7e_twin::Twin, t: f64) -> Option<f64> {
        let mut since = self.0.lock().unwrap_or_else(|p| p.into_inner());
        if since.is_none() && twin.snapshot().qd.iter().any(|v| v.abs() > 1e-3) {
            *since = Some(t);
        }
        since.map(|t0| t - t0)
    }
}

/// The run had a fault that `expected` accepts, went on to `done` (safe stop, acknowledgement,
/// retract), its log verifies (chain, signatures and completeness, every decision up to the
/// fault and after it) and shows the documented response ([`assert_documented_response`]).
pub fn assert_faulted_then_done(run: &Monitored, expected: impl Fn(&str) -> bool) {
    let faults = codes(run);
    assert!(faults.iter().any(|c| expected(c)), "{faults:?}");
    assert_eq!(run.report.final_state, "done");
    let v = audit_logs::verify(&run.audit_path, &audit_logs::VerifyOptions::default())
        .expect("the audit log opens");
    assert_eq!(v.status, audit_logs::VerifyStatus::Verified, "{v:?}");
    assert_documented_response(&run.audit_path);
}

/// Time for a stopped arm to come to rest, s: `stopj` brakes every joint at
/// [`hw_ur7e::contract::STOP_DECEL_RAD_S2`] from at most the driver's joint speed limit, and the
/// servo settles within a further 0.1 s (its lookahead).
fn braking_s() -> f64 {
    let driver = hw_ur7e::DriverConfig::default();
    driver.max_joint_speed_rad_s / hw_ur7e::contract::STOP_DECEL_RAD_S2 + 0.1
}

/// How far the TCP may stray from the back-off's line between two logged states, m. The driver
/// commands points on a straight line along the probe axis and the inverse kinematics of a
/// straight 0.1 mm step (one 2 ms cycle at 0.05 m/s) is a smooth joint path whose chord leaves
/// the line by well under 1 µm; the servo's lag follows the same joint path. 10 µm is ten times
/// that and still a tenth of one cycle's travel, so a sideways or rotating motion of more than
/// 0.5 mm/s cannot pass for a back-off.
const BACK_OFF_STRAY_M: f64 = 1e-5;

/// Whether the TCP's motion from `a` to `b` (logged UR poses) is a back-off: a translation
/// along the probe axis away from the patient, with the orientation kept. Returns the
/// distance backed off, m.
fn back_off_between(a: &[f64; 6], b: &[f64; 6]) -> Option<f64> {
    let (pa, pb) = (
        hw_ur7e::kinematics::pose_from_ur(a),
        hw_ur7e::kinematics::pose_from_ur(b),
    );
    let axis = pa.rotation * nalgebra::Vector3::z();
    let d = pb.translation.vector - pa.translation.vector;
    let along = -d.dot(&axis);
    let sideways = (d + axis * along).norm();
    // The orientation error of a turn of angle θ moves a point 0.1 m from the TCP by 0.1 θ.
    let turned_m = 0.1 * pa.rotation.angle_to(&pb.rotation);
    (along >= -BACK_OFF_STRAY_M && sideways <= BACK_OFF_STRAY_M && turned_m <= BACK_OFF_STRAY_M)
        .then_some(along)
}

/// The documented response to a fault, read from the audit log: at the first fault the
/// supervisor enters `fault` and then `safe_stop` at once; from the moment the arm has had time
/// to brake until the operator's acknowledgement the arm either stands still (no joint faster
/// than 1 mrad/s) or backs off: moves straight along the probe axis away from the patient,
/// at most [`hw_ur7e::driver::BACK_OFF_MAX_M`] in all (the driver's back-off); a probe that
/// pressed on the patient at the fault has been lifted to light contact
/// ([`hw_ur7e::DriverConfig::back_off_release_n`]) unless the fault was the driver's own (other
/// than its force reflex), which holds the arm, or a drifted F/T sensor; the acknowledgement is followed by `retract` (or, after repeated
/// safe stops, by `done`: the operator takes over).
pub fn assert_documented_response(path: &std::path::Path) {
    use audit_logs::decode::{StoredRecord, read_records};
    use audit_logs::writer::Entry;
    let mut first_fault: Option<audit_logs::FaultRecord> = None;
    let mut transitions = Vec::new();
    let mut states = Vec::new();
    read_records(
        path,
        1 << 28,
        |visit| {
            match visit.record {
                Ok(StoredRecord::Entry(Entry::Fault(f))) if first_fault.is_none() => {
                    first_fault = Some(f)
                }
                Ok(StoredRecord::Entry(Entry::State(t))) => transitions.push(t),
                Ok(StoredRecord::Entry(Entry::Robot(r))) => {
                    states.push((r.robot_time_ns, r.qd_rad_s, r.tcp_pose, r.tcp_wrench))
                }
                _ => {}
            }
            std::ops::ControlFlow::Continue(())
        },
        |_| std::ops::ControlFlow::Continue(()),
    )
    .expect("the audit log reads");
    let fault = first_fault.expect("a fault record");
    let after: Vec<_> = transitions
        .iter()
        .filter(|t| t.robot_time_ns >= fault.robot_time_ns)
        .collect();
    let entered = |to: &str| after.iter().position(|t| t.to == to);
    let (Some(faulted), Some(stopped)) = (entered("fault"), entered("safe_stop")) else {
        panic!("no fault and safe stop after {fault:?}: {after:?}");
    };
    assert!(faulted < stopped, "{after:?}");
    assert_eq!(
        after[stopped].robot_time_ns, fault.robot_time_ns,
        "{after:?}"
    );
    let acknowledged = after[stopped + 1..]
        .first()
        .unwrap_or_else(|| panic!("never acknowledged: {after:?}"));
    assert!(
        acknowledged.from == "safe_stop" && ["retract", "done"].contains(&acknowledged.to.as_str()),
        "{acknowledged:?}"
    );
    let at_rest_from = fault.robot_time_ns + (braking_s() * 1e9) as u64;
    let waiting: Vec<_> = states
        .iter()
        .filter(|(t, ..)| (at_rest_from..acknowledged.robot_time_ns).contains(t))
        .collect();
    let mut backed_off_m = 0.0;
    for pair in waiting.windows(2) {
        let ((_, _, a, _), (t, qd, b, _)) = (pair[0], pair[1]);
        let fastest = qd.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if fastest <= 1e-3 {
            continue;
        }
        let along = back_off_between(a, b).unwrap_or_else(|| {
            panic!(
                "a joint turns at {fastest} rad/s at {t} ns, after the {} fault at {} ns and \
                 before the acknowledgement, and the TCP does not back off along the probe axis \
                 (from {a:?} to {b:?})",
                fault.code, fault.robot_time_ns
            )
        });
        backed_off_m += along;
    }
    assert!(
        backed_off_m <= hw_ur7e::driver::BACK_OFF_MAX_M + BACK_OFF_STRAY_M * waiting.len() as f64,
        "backed off {backed_off_m} m after the {} fault",
        fault.code
    );
    // A probe in contact at the fault is lifted to light contact before the operator is
    // awaited, wherever the driver may still move the arm (every fault but the driver's own,
    // of which only the force reflex backs off).
    let force_n = |w: &[f64; 6]| nalgebra::Vector3::new(w[0], w[1], w[2]).norm();
    let release_n = hw_ur7e::DriverConfig::default().back_off_release_n;
    // A drifted F/T sensor's reading says nothing about contact.
    let may_withdraw = (fault.source != "driver" || fault.code == "force_reflex")
        && !(fault.source == "sensor" && fault.code == "ft_bias");
    let at_fault = states.iter().find(|(t, ..)| *t >= fault.robot_time_ns);
    if let Some((_, _, _, w)) = at_fault
        && may_withdraw
        && force_n(w) > release_n
    {
        let lightest = states
            .iter()
            .filter(|(t, ..)| (fault.robot_time_ns..acknowledged.robot_time_ns).contains(t))
            .map(|(_, _, _, w)| force_n(w))
            .fold(f64::INFINITY, f64::min);
        assert!(
            lightest <= release_n,
            "the probe pressed with {} N at the {} fault and was never lifted to {release_n} N \
             before the acknowledgement (lightest {lightest} N)",
            force_n(w),
            fault.code
        );
    }
}
