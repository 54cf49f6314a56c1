//! Building a session from its config: the twin (embedded) or the robot's address, the driver,
//! the policy, the sensors, the audit writer with its attachments.

use crate::config::{Connect, SensorSource, SessionConfig};
use crate::inference::InferenceWorker;
use crate::live_view::LiveView;
use crate::operator::Operator;
use crate::scene::Scene;
use crate::sensors::openigtlink::IgtlSensors;
use crate::sensors::{GroundTruth, Sensors, SimSensors};
use crate::session::SessionParts;
use audit_logs::{AttachmentData, PolicyIdentity, SessionInfo, SessionWriter, WriterOptions};
use hw_ur7e::{Driver, DriverConfig, ProbeTool};
use policy_api::Policy;
use std::path::{Path, PathBuf};
use ur7e_twin::Clock;
use ur7e_twin::{Twin, TwinConfig};

/// Joint speed the driver's per-cycle monitor allows, rad/s.
pub const MAX_JOINT_SPEED_RAD_S: f64 = 2.0;

/// Wall-clock silence tolerated from a lock-step twin, s.
pub const LOCK_STEP_STALE_WALL_S: f64 = 2.0;

/// Why a session could not be set up. One line, naming the part.
#[derive(Debug, thiserror::Error)]
#[error("{part}: {reason}")]
pub struct SetupError {
    /// `config`, `twin`, `driver`, `policy`, `audit`, `sensors`, `scene`, `live_view`.
    pub part: &'static str,
    /// Why.
    pub reason: String,
}

fn err(part: &'static str, reason: impl std::fmt::Display) -> SetupError {
    SetupError {
        part,
        reason: reason.to_string().replace('\n', " "),
    }
}

/// Makes a policy from a spec other than `expert` (the binary's `--policy` resolution).
pub type PolicyFactory<'a> = &'a (dyn Fn(&str) -> Result<Box<dyn Policy>, String> + Sync);

/// A session ready to run, and the twin it runs against when embedded.
pub struct Prepared {
    /// The embedded twin (dropped after the session).
    pub twin: Option<Twin>,
    /// The session's parts.
    pub parts: SessionParts,
    /// The audit log file.
    pub audit_path: PathBuf,
    /// Fingerprint of the public key the log is signed with ([`audit_logs::fingerprint`]).
    pub key_fingerprint: String,
}

/// Options the caller decides (not in the config file).
#[derive(Clone, Debug, Default)]
pub struct SetupOptions {
    /// The config file's text, attached to the log (the serialised config when absent).
    pub config_text: Option<String>,
    /// Audit file name (default: `<session id>.mcap`).
    pub audit_file_name: Option<String>,
    /// Sensor fault injection: freeze the ultrasound after this robot time, s.
    pub freeze_ultrasound_after_s: Option<f64>,
    /// Patient fault injection: a sudden motion of the patient (embedded twin).
    pub sudden_motion: Option<sim::SuddenMotion>,
    /// Robot fault injection: the twin's own protective-stop force, N (embedded twin).
    pub twin_protective_force_n: Option<f64>,
    /// Also stream the session live to the Rerun viewer at this address (`--rerun-connect`).
    pub rerun_connect: Option<String>,
    /// Compute fault injection: the chunk QP takes at least this long, s of wall time.
    pub slow_chunk_qp_s: Option<f64>,
    /// Policy fault injection: seeded noise on every action the policy proposes.
    pub action_noise: Option<policy_builtin::ActionNoise>,
}

/// Builds a session: starts an embedded twin where configured, connects the driver, makes the
/// policy (`expert` is built here from the scene), opens the audit log.
pub fn prepare(
    config: SessionConfig,
    policy_factory: PolicyFactory,
    operator: Box<dyn Operator>,
    options: &SetupOptions,
) -> Result<Prepared, SetupError> {
    let limits = config.effective_limits().map_err(|e| err("config", e))?;
    // Before anything connects: patient images go only to the endpoints the config names.
    config
        .check_policy_destination()
        .map_err(|e| err("policy", e))?;
    let tool = ProbeTool::default();
    if config.sensors.source == SensorSource::V4l2 {
        return Err(err(
            "sensors",
            "V4L2 capture is not implemented in this build (it cannot be tested without a capture device): capture through PLUS and use `source = \"openigtlink\"`",
        ));
    }
    if config.sensors.source == SensorSource::Openigtlink {
        if config.robot.connect == Connect::EmbeddedTwin {
            return Err(err(
                "sensors",
                "OpenIGTLink frames show the robot's world: use `robot.connect = \"tcp\"` (a robot or `usvla twin serve --igtl`)",
            ));
        }
        config
            .sensors
            .require_every_stream()
            .map_err(|e| err("config", e))?;
    }
    // The signing key first: a session that could not sign its log never touches the robot.
    let key = match &config.audit.signing_key {
        Some(source) => source.load().map_err(|e| err("audit", e))?,
        None => audit_logs::keys::random_signing_key().map_err(|e| err("audit", e))?,
    };
    let key_fingerprint = audit_logs::fingerprint(&key.verifying_key());
    let live_view = match &options.rerun_connect {
        Some(address) => Some(LiveView::connect(address).map_err(|e| err("live_view", e.0))?),
        None => None,
    };
    let mut scene = Scene::from_config(&config, &tool).map_err(|e| err("scene", e))?;
    if let Some(motion) = options.sudden_motion {
        scene.patient.add_sudden_motion(motion);
    }
    let lock_step = config.robot.lock_step;
    let (twin, mut driver_config) = match config.robot.connect {
        Connect::EmbeddedTwin => {
            let defaults = TwinConfig::default();
            let twin_config = TwinConfig {
                initial_q_rad: scene.ready_q_rad,
                tool,
                protective_force_n: options
                    .twin_protective_force_n
                    .unwrap_or(defaults.protective_force_n),
                ..TwinConfig::ephemeral(if lock_step {
                    Clock::LockStep
                } else {
                    Clock::RealTime
                })
            };
            let twin = Twin::start(twin_config, Box::new(scene.patient.clone()))
                .map_err(|e| err("twin", e))?;
            let driver_config =
                DriverConfig::for_controller(&twin.controller_address(), twin.config().tool);
            (Some(twin), driver_config)
        }
        Connect::Tcp => (
            None,
            DriverConfig {
                host: config.robot.host.clone(),
                rtde_port: config.robot.rtde_port,
                secondary_port: config.robot.secondary_port,
                dashboard_port: config.robot.dashboard_port,
                tool,
                ..DriverConfig::default()
            },
        ),
    };
    driver_config.lock_step = lock_step.then(|| hw_ur7e::LockStep {
        clock_gate: true,
        ..hw_ur7e::LockStep::default()
    });
    if lock_step {
        // A lock-step twin's clock stops while the driver waits (for a tick, or for the audit
        // log to take a state), so silence on the wall clock is not staleness; the robot-time
        // check (`stale_robot_s`) still applies.
        driver_config.stale_wall_s = LOCK_STEP_STALE_WALL_S;
    }
    // The probe's TCP lies well beyond the wrist, so the filter's 0.5 rad/s about the TCP can
    // ask more than 1 rad/s of single joints; 2 rad/s stays inside the UR7e's own joint speed
    // limits and still catches an IK branch jump (a jump is orders of magnitude larger).
    driver_config.max_joint_speed_rad_s = MAX_JOINT_SPEED_RAD_S;
    driver_config.reflex_force_n = config.robot.reflex_force_n;
    driver_config.startup_timeout_s = config.robot.startup_timeout_s;
    let policy: Box<dyn Policy> = if config.policy.spec == "expert" {
        Box::new(sim::Expert::new(
            scene.patient.clone(),
            scene.task.clone(),
            config.policy.seed,
        ))
    } else {
        policy_factory(&config.policy.spec).map_err(|e| err("policy", e))?
    };
    let mut policy = match options.action_noise {
        Some(noise) => Box::new(policy_builtin::Noisy::new(policy, noise)),
        None => policy,
    };
    policy.reset().map_err(|e| err("policy", e))?;
    let info = policy.info();
    let inference = InferenceWorker::spawn(policy).map_err(|e| err("policy", e))?;
    // Sensors before the robot: a session whose images do not come never arms the arm.
    let sensors: Box<dyn Sensors> = match config.sensors.source {
        SensorSource::Openigtlink => Box::new(
            IgtlSensors::connect(
                &config.sensors,
                std::time::Duration::from_secs_f64(config.robot.startup_timeout_s),
            )
            .map_err(|e| err("sensors", e))?,
        ),
        SensorSource::Sim | SensorSource::V4l2 => {
            let mut sim_sensors = SimSensors::new(scene.patient.clone());
            if let Some(t) = options.freeze_ultrasound_after_s {
                sim_sensors.freeze_ultrasound_after(t);
            }
            Box::new(sim_sensors)
        }
    };
    let driver = Driver::connect(driver_config).map_err(|e| err("driver", e))?;
    let start_ns = driver.state().map_or(0, |s| crate::robot_ns(s.timestamp_s));
    let session_id = config.session_id.clone().unwrap_or_else(default_session_id);
    audit_logs::create_private_dir(&config.audit.dir)
        .map_err(|e| err("audit", format!("{}: {e}", config.audit.dir.display())))?;
    let audit_path = config.audit.dir.join(
        options
            .audit_file_name
            .clone()
            .unwrap_or_else(|| format!("{session_id}.mcap")),
    );

    let mut session_info = SessionInfo::new(
        session_id,
        config
            .subject_pseudonym
            .clone()
            .unwrap_or_else(|| config.sensors.subject.clone()),
    );
    session_info.software_version = env!("CARGO_PKG_VERSION").into();
    session_info.robot_time_start_ns = start_ns;
    session_info.policy = Some(PolicyIdentity {
        name: if config.policy.spec == "expert" {
            "expert".into()
        } else {
            info.name.clone()
        },
        version: info.version.clone(),
        weights_sha256: info.weights_sha256.clone(),
    });
    session_info.limits_sha256 = Some(limits.stable_hash().map_err(|e| err("limits", e))?);
    let writer_options = WriterOptions {
        max_file_bytes: config.audit.max_file_mib.map(|m| m << 20),
        ..WriterOptions::default()
    };
    let writer = SessionWriter::create(&audit_path, session_info, key, writer_options)
        .map_err(|e| err("audit", e))?;
    for attachment in attachments(&config, &limits, options)? {
        writer.attach(attachment).map_err(|e| err("audit", e))?;
    }
    let truth = config
        .has_ground_truth()
        .then(|| GroundTruth::new(scene.patient.clone(), scene.task.clone()));
    Ok(Prepared {
        twin,
        audit_path,
        key_fingerprint,
        parts: SessionParts {
            limits,
            driver,
            writer,
            inference,
            sensors,
            ground_truth: truth,
            operator,
            scan_pose: scene.start_pose,
            region: scene.region,
            lock_step,
            live_view,
            chunk_qp_delay: options
                .slow_chunk_qp_s
                .and_then(|s| std::time::Duration::try_from_secs_f64(s).ok()),
            config,
        },
    })
}

fn attachments(
    config: &SessionConfig,
    limits: &safety_qp::Limits,
    options: &SetupOptions,
) -> Result<Vec<AttachmentData>, SetupError> {
    let config_text = match &options.config_text {
        Some(t) => t.clone(),
        None => toml_text(config),
    };
    let mut out = vec![
        AttachmentData {
            name: "session.toml".into(),
            media_type: "application/toml".into(),
            data: config_text.into_bytes(),
        },
        AttachmentData {
            name: "limits.toml".into(),
            media_type: "application/toml".into(),
            data: toml_text(limits).into_bytes(),
        },
        AttachmentData {
            name: "ur7e.urdf".into(),
            media_type: "application/xml".into(),
            data: hw_ur7e::kinematics::UR7E_URDF.as_bytes().to_vec(),
        },
        AttachmentData {
            name: "usvla_servo.script".into(),
            media_type: "text/plain".into(),
            data: hw_ur7e::contract::PROGRAM.as_bytes().to_vec(),
        },
    ];
    if let Some(path) = config.policy.spec.strip_prefix("manifest:") {
        let data = std::fs::read(Path::new(path))
            .map_err(|e| err("policy", format!("manifest {path}: {e}")))?;
        out.push(AttachmentData {
            name: "plugin.toml".into(),
            media_type: "application/toml".into(),
            data,
        });
    }
    Ok(out)
}

/// TOML text of a value (a comment saying why where it cannot be written as TOML).
fn toml_text(value: &impl serde::Serialize) -> String {
    toml::to_string(value).unwrap_or_else(|e| format!("# not serialisable as TOML: {e}\n"))
}

/// `usvla-YYYYMMDDTHHMMSSmmmZ-PID`: unique per process and millisecond.
pub fn default_session_id() -> String {
    let utc = crate::session::utc_now();
    let compact: String = utc.chars().filter(|c| c.is_ascii_alphanumeric()).collect();
    format!("usvla-{compact}-{}", std::process::id())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_remote_policy_off_the_allow_list_is_refused_before_anything_connects() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/trial.example.toml");
        let mut config = SessionConfig::from_file(&path).unwrap();
        config.policy.spec = "openpis://elsewhere.example:8443".into();
        let factory = |spec: &str| -> Result<Box<dyn Policy>, String> {
            panic!("setup built the policy {spec} it had to refuse")
        };
        let operator = Box::new(crate::operator::ScriptedOperator::new(None));
        let e = prepare(config, &factory, operator, &SetupOptions::default())
            .err()
            .expect("the endpoint is not on the list");
        assert_eq!(e.part, "policy");
        assert!(
            e.reason
                .contains("wss://elsewhere.example:8443/ may not receive patient images"),
            "{e}"
        );
    }
}
