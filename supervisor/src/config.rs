//! The session configuration: one TOML file (`configs/sim.toml`, `configs/trial.example.toml`).
//!
//! Every field has a meaning a clinician or engineer can check; a bad value is refused with a
//! one-line error that names the field. Paths are relative to the config file's directory.

use safety_qp::Limits;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

mod destinations;
mod sensors;
pub use destinations::{PolicyDestination, destination};
pub use sensors::{
    DepthCalibration, IgtlStream, ImageCoordinates, PixelFormat, SensorSource, SensorsConfig,
    StreamRole,
};

/// A configuration problem, naming the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("config field `{field}`: {reason}")]
pub struct ConfigError {
    /// Dotted field path, e.g. `policy.blending`.
    pub field: String,
    /// Why it is refused.
    pub reason: String,
}

fn bad(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError {
        field: field.to_string(),
        reason: reason.into(),
    }
}

/// Where the robot is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Connect {
    /// A UR7e twin started inside this process on free loopback ports, with the virtual patient
    /// of `[sensors]` as its environment.
    EmbeddedTwin,
    /// A robot (or a `usvla twin serve`) at `host` and the given ports.
    Tcp,
}

/// `[robot]`: the arm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobotConfig {
    /// Embedded twin or a robot over TCP.
    pub connect: Connect,
    /// Robot host (`connect = "tcp"`).
    pub host: String,
    /// RTDE port.
    pub rtde_port: u16,
    /// Secondary interface port (program upload).
    pub secondary_port: u16,
    /// Dashboard port.
    pub dashboard_port: u16,
    /// The robot is a twin (`usvla twin serve`), so lock-step is allowed.
    pub is_twin: bool,
    /// Lock-step: the twin's clock waits for each tick's command (twins only), so a run is
    /// reproducible and runs faster than real time.
    pub lock_step: bool,
    /// Driver force reflex on the TCP force magnitude, N (design default 25 N).
    pub reflex_force_n: f64,
    /// Time allowed for connecting, uploading the control program and arming, s.
    pub startup_timeout_s: f64,
    /// Height above the first scan pose where an embedded twin starts the arm, m.
    pub ready_height_m: f64,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            connect: Connect::EmbeddedTwin,
            host: "127.0.0.1".into(),
            rtde_port: 30004,
            secondary_port: 30002,
            dashboard_port: 29999,
            is_twin: false,
            lock_step: false,
            reflex_force_n: 25.0,
            startup_timeout_s: 5.0,
            ready_height_m: 0.06,
        }
    }
}

/// How a new chunk is merged with the one executing (DESIGN.md section 3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Blending {
    /// The newest chunk replaces the rest of the old one.
    LatestOnly,
    /// Over the overlap the target moves linearly from the old chunk to the new one.
    WeightedAverage,
    /// Real-time-chunking style: the steps that execute while the next chunk is inferred
    /// (`freeze_steps`) stay as they were; the new chunk takes over after them.
    Freeze,
}

/// `[policy]`: who proposes the motion and how chunks are scheduled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// A `--policy` spec: `expert`, `hold`, `replay:FILE`, `usvla:DIR`, `manifest:FILE`,
    /// `openpis://host:port` (TLS), `openpi://host:port` (plain), ...
    pub spec: String,
    /// The remote policy endpoints that may receive this session's patient images (images
    /// from real sensors), e.g. `["openpis://gpu-box:8443"]`; setup refuses a remote policy
    /// not named here (loopback and process plugins included) before connecting. In-process
    /// policies and simulated images need no entry.
    pub allowed_endpoints: Vec<String>,
    /// Allow plain (`openpi://`, `ws://`) endpoints on other machines in `allowed_endpoints`:
    /// patient images then cross the network unencrypted. For an isolated lab network only.
    pub allow_plain_remote: bool,
    /// Chunk blending.
    pub blending: Blending,
    /// Request the next chunk when the unexecuted part of the current one falls below this
    /// fraction of a chunk.
    pub request_below_fraction: f64,
    /// Steps kept from the old chunk with `blending = "freeze"`.
    pub freeze_steps: usize,
    /// Lock-step only: a chunk becomes available this many ticks after its observation (the
    /// modelled inference latency; the tick loop waits for it, so a run is reproducible).
    pub lock_step_latency_ticks: u64,
    /// Lock-step only: the longest wall time, s, the tick loop waits for a due chunk (and
    /// preflight for the health check, at least 5 s) before a `policy/deadline` fault. Robot time stands
    /// still meanwhile, so a slow policy (a large network on a CPU) changes how long a run
    /// takes, not what it decides; this only catches a policy that hangs. In real time the
    /// limits' `chunk_deadline_s` of robot time applies instead.
    pub lock_step_wait_s: f64,
    /// Robot time of consecutive ticks on a fallback (hold or retract instead of the filtered
    /// step) after which the supervisor faults, retracts and hands over to the operator, s.
    pub max_fallback_s: f64,
    /// Seed for policies that draw random numbers (the expert, noise of a network).
    pub seed: u64,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            spec: "expert".into(),
            allowed_endpoints: Vec::new(),
            allow_plain_remote: false,
            blending: Blending::WeightedAverage,
            request_below_fraction: 0.5,
            freeze_steps: 3,
            lock_step_latency_ticks: 2,
            lock_step_wait_s: 60.0,
            max_fallback_s: 1.0,
            seed: 0,
        }
    }
}

/// `[audit]`: the session's MCAP log.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AuditConfig {
    /// Directory for session files (created if missing).
    pub dir: PathBuf,
    /// The ed25519 secret key from `usvla audit keygen`: a file private to its owner (mode
    /// 0600), `env:NAME` (an environment variable holding the hex key) or `fd:N` (a file
    /// descriptor left open by a secrets manager). Absent: a fresh key per session, whose
    /// public key is in the session's metadata, so its logs prove integrity but not authorship.
    pub signing_key: Option<audit_logs::SigningKeySource>,
    /// Log the observation images.
    pub images: bool,
    /// Log the images of every scan tick, not only the policy's observations (lock-step
    /// only, as rendering at 15 Hz cannot keep a real-time tick): a 15 Hz record for
    /// `usvla record` and `usvla audit export --lerobot`.
    pub frames_every_tick: bool,
    /// Log every robot state package (500 Hz).
    pub robot_state: bool,
    /// Refuse to grow a session file past this size, MiB (a guard against a full disk).
    pub max_file_mib: Option<u64>,
}

impl Default for AuditConfig {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("sessions"),
            signing_key: None,
            images: true,
            frames_every_tick: false,
            robot_state: true,
            max_file_mib: None,
        }
    }
}

/// `[task]`: what to scan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskConfig {
    /// The paper's task number, 1-5.
    pub task: u8,
    /// Instruction shown to the policy (default: the task's standard instruction).
    pub instruction: Option<String>,
    /// Which of the protocol's eight start poses the approach goes to (0-7).
    pub start_pose: usize,
    /// Descend to the scanning force before the policy takes over (trial practice); off, the
    /// policy starts hovering above the skin as in the paper's protocol.
    pub descend_before_scan: bool,
    /// Longest scan before the supervisor gives up and retracts, s.
    pub max_scan_s: f64,
    /// How long the probe holds a reached view before retracting, s.
    pub hold_s: f64,
    /// Retract distance along the probe axis at the end, m.
    pub retract_m: f64,
    /// Half extents (x, y) of the registered body-surface region around the scan pose, m.
    pub region_half_extent_m: [f64; 2],
}

impl Default for TaskConfig {
    fn default() -> Self {
        Self {
            task: 4,
            instruction: None,
            start_pose: 0,
            descend_before_scan: false,
            max_scan_s: 60.0,
            hold_s: 1.0,
            retract_m: 0.04,
            region_half_extent_m: [0.08, 0.08],
        }
    }
}

/// `[survey]`: the pre-scan sweep of the wrist depth camera and the skin-normal confidence
/// map built from it (module `survey`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SurveyConfig {
    /// Horizontal offsets of the viewpoints from the ready pose, m; the wrist camera's depth
    /// is taken at the ready pose and at each of them (the last one, at the ready pose again,
    /// leaves the probe above the approach target).
    pub offsets_m: Vec<[f64; 2]>,
    /// Distance of the probe face from the registered skin at a viewpoint, along the skin's
    /// normal, m.
    pub clearance_m: f64,
    /// Radius around the approach target's skin point that must have a bounded normal in
    /// every cell before the approach, m (the probe face and a chunk's travel).
    pub required_radius_m: f64,
    /// Rotation tolerance of the depth cameras' extrinsic calibration, deg.
    pub calibration_deg: f64,
    /// Largest turn of the skin normal with breathing, deg.
    pub breathing_deg: f64,
    /// Depth noise floor of the cameras, m.
    pub depth_noise_m: f64,
}

impl Default for SurveyConfig {
    fn default() -> Self {
        Self {
            offsets_m: vec![[0.0, 0.03], [0.0, -0.03], [0.0, 0.0]],
            clearance_m: 0.07,
            required_radius_m: 0.02,
            calibration_deg: 1.0,
            breathing_deg: 2.0,
            depth_noise_m: 0.0005,
        }
    }
}

/// `[operator]`: who is at the console.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OperatorConfig {
    /// Operator role or pseudonym written with every operator action.
    pub name: String,
    /// Start the session without waiting for `start` on the console.
    pub auto_start: bool,
    /// Acknowledge a safe stop automatically after this many seconds (unattended simulation
    /// only; absent: wait for the operator).
    pub auto_acknowledge_s: Option<f64>,
    /// Print the live status line every this many seconds of robot time.
    pub status_every_s: f64,
}

impl Default for OperatorConfig {
    fn default() -> Self {
        Self {
            name: "operator".into(),
            auto_start: false,
            auto_acknowledge_s: None,
            status_every_s: 0.5,
        }
    }
}

/// A whole session configuration.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SessionConfig {
    /// Session identifier (default: derived from the UTC start).
    pub session_id: Option<String>,
    /// Subject pseudonym for the audit log (never a patient's name).
    pub subject_pseudonym: Option<String>,
    /// The arm.
    pub robot: RobotConfig,
    /// Ultrasound and cameras.
    pub sensors: SensorsConfig,
    /// The policy and chunk scheduling.
    pub policy: PolicyConfig,
    /// A limits TOML file (relative to the config file); exclusive with `[limits]`.
    pub limits_file: Option<PathBuf>,
    /// Inline limits (DESIGN.md section 4 defaults where absent).
    pub limits: Option<Limits>,
    /// The audit log.
    pub audit: AuditConfig,
    /// The task.
    pub task: TaskConfig,
    /// The pre-scan survey.
    pub survey: SurveyConfig,
    /// The operator.
    pub operator: OperatorConfig,
    /// Recording perturbations of the scan's executed targets (twin only; absent: none).
    pub perturbation: Option<PerturbationConfig>,
}

/// `[perturbation]`: seeded bumps added to the scan's targets before the safety filter, for
/// demonstrations that show recovery (module `perturbation`). Lock-step twin only.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerturbationConfig {
    /// Peak horizontal displacement of a bump, mm (0-20).
    pub translation_mm: f64,
    /// Peak turn of a bump about a horizontal axis, deg (0-10).
    pub rotation_deg: f64,
}

impl PerturbationConfig {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(self.translation_mm.is_finite() && (0.0..=20.0).contains(&self.translation_mm)) {
            return Err(bad(
                "perturbation.translation_mm",
                "must be within 0..=20 mm",
            ));
        }
        if !(self.rotation_deg.is_finite() && (0.0..=10.0).contains(&self.rotation_deg)) {
            return Err(bad(
                "perturbation.rotation_deg",
                "must be within 0..=10 deg",
            ));
        }
        Ok(())
    }
}

impl SessionConfig {
    /// Parses and validates a config; relative paths are resolved against `base_dir`.
    pub fn from_toml(text: &str, base_dir: &Path) -> Result<Self, ConfigError> {
        let mut config: SessionConfig = toml::from_str(text).map_err(|e| {
            let field = e
                .span()
                .and_then(|s| text.get(..s.start))
                .map(|before| format!("line {}", before.lines().count().max(1)))
                .unwrap_or_else(|| "toml".into());
            bad(&field, e.message().replace('\n', " "))
        })?;
        config.resolve_paths(base_dir);
        config.validate()?;
        Ok(config)
    }

    /// Reads, parses and validates a config file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| bad("file", format!("cannot read {}: {e}", path.display())))?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_toml(&text, base)
    }

    fn resolve_paths(&mut self, base: &Path) {
        let join = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        if let Some(p) = self.limits_file.as_mut() {
            join(p);
        }
        join(&mut self.audit.dir);
        if let Some(audit_logs::SigningKeySource::File(p)) = self.audit.signing_key.as_mut() {
            join(p);
        }
        for spec_prefix in ["manifest:", "replay:", "usvla:"] {
            if let Some(rest) = self.policy.spec.strip_prefix(spec_prefix) {
                let p = PathBuf::from(rest);
                if p.is_relative() {
                    self.policy.spec = format!("{spec_prefix}{}", base.join(p).display());
                }
            }
        }
    }

    /// The limits in force: the file, the inline table, or the defaults; validated.
    pub fn effective_limits(&self) -> Result<Limits, ConfigError> {
        let limits = match (&self.limits_file, &self.limits) {
            (Some(_), Some(_)) => {
                return Err(bad(
                    "limits_file",
                    "give either `limits_file` or a `[limits]` table, not both",
                ));
            }
            (Some(path), None) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|e| bad("limits_file", format!("{}: {e}", path.display())))?;
                safety_wire::limits_from_toml(&text)
                    .map_err(|e| bad("limits_file", e.to_string()))?
            }
            (None, Some(limits)) => limits.clone(),
            (None, None) => Limits::default(),
        };
        limits.validate().map_err(|e| {
            bad(
                &format!("limits.{}", e.field.trim_start_matches("limits.")),
                e.reason.clone(),
            )
        })?;
        Ok(limits)
    }

    /// Checks every value; the first problem is the error.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let r = &self.robot;
        if !(r.reflex_force_n.is_finite() && r.reflex_force_n > 0.0 && r.reflex_force_n <= 50.0) {
            return Err(bad("robot.reflex_force_n", "must be in (0, 50] N"));
        }
        if !(r.startup_timeout_s.is_finite() && r.startup_timeout_s > 0.0) {
            return Err(bad("robot.startup_timeout_s", "must be positive"));
        }
        if !(r.ready_height_m.is_finite() && (0.0..=0.3).contains(&r.ready_height_m)) {
            return Err(bad("robot.ready_height_m", "must be within 0..=0.3 m"));
        }
        if r.lock_step && r.connect == Connect::Tcp && !r.is_twin {
            return Err(bad(
                "robot.lock_step",
                "lock-step is for twins only: set `is_twin = true` for a `usvla twin serve`",
            ));
        }
        if let Some(p) = &self.perturbation {
            if !r.lock_step {
                return Err(bad(
                    "perturbation",
                    "needs `robot.lock_step = true`: perturbations are for recordings in the twin, never a patient",
                ));
            }
            p.validate()?;
        }
        if self.audit.frames_every_tick && !r.lock_step {
            return Err(bad(
                "audit.frames_every_tick",
                "needs `robot.lock_step = true`: a real-time tick cannot wait for rendering",
            ));
        }
        if r.connect == Connect::Tcp && r.host.trim().is_empty() {
            return Err(bad("robot.host", "must not be empty"));
        }
        self.sensors.validate(r)?;
        let p = &self.policy;
        if p.spec.trim().is_empty() {
            return Err(bad("policy.spec", "must name a policy"));
        }
        p.validate_allowed_endpoints()?;
        if !(p.request_below_fraction.is_finite()
            && p.request_below_fraction > 0.0
            && p.request_below_fraction <= 1.0)
        {
            return Err(bad("policy.request_below_fraction", "must be in (0, 1]"));
        }
        if p.freeze_steps > 49 {
            return Err(bad("policy.freeze_steps", "must be below the chunk length"));
        }
        if p.lock_step_latency_ticks > 15 {
            return Err(bad("policy.lock_step_latency_ticks", "at most 15 (1 s)"));
        }
        if !(p.lock_step_wait_s.is_finite()
            && p.lock_step_wait_s > 0.0
            && p.lock_step_wait_s <= 3600.0)
        {
            return Err(bad("policy.lock_step_wait_s", "must be in (0, 3600] s"));
        }
        if !(p.max_fallback_s.is_finite() && p.max_fallback_s > 0.0 && p.max_fallback_s <= 60.0) {
            return Err(bad("policy.max_fallback_s", "must be in (0, 60] s"));
        }
        let v = &self.survey;
        if v.offsets_m.len() > 16
            || v.offsets_m
                .iter()
                .flatten()
                .any(|o| !(o.is_finite() && o.abs() <= 0.15))
        {
            return Err(bad(
                "survey.offsets_m",
                "at most 16 offsets, each within 0.15 m",
            ));
        }
        if !(v.clearance_m.is_finite() && (0.03..=0.3).contains(&v.clearance_m)) {
            return Err(bad("survey.clearance_m", "must be within 0.03..=0.3 m"));
        }
        if !(v.required_radius_m.is_finite() && (0.0..=0.1).contains(&v.required_radius_m)) {
            return Err(bad("survey.required_radius_m", "must be within 0..=0.1 m"));
        }
        for (field, value) in [
            ("survey.calibration_deg", v.calibration_deg),
            ("survey.breathing_deg", v.breathing_deg),
        ] {
            if !(value.is_finite() && (0.0..=20.0).contains(&value)) {
                return Err(bad(field, "must be within 0..=20 deg"));
            }
        }
        if !(v.depth_noise_m.is_finite() && (0.0..=0.01).contains(&v.depth_noise_m)) {
            return Err(bad("survey.depth_noise_m", "must be within 0..=0.01 m"));
        }
        let t = &self.task;
        sim::TaskId::from_number(t.task).map_err(|e| bad("task.task", e.to_string()))?;
        if t.start_pose > 7 {
            return Err(bad("task.start_pose", "must be 0..=7"));
        }
        if let Some(i) = &t.instruction
            && (i.trim().is_empty() || i.len() > 512)
        {
            return Err(bad("task.instruction", "must be 1 to 512 characters"));
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !(positive(t.max_scan_s) && t.max_scan_s <= 3600.0) {
            return Err(bad("task.max_scan_s", "must be in (0, 3600] s"));
        }
        if !(t.hold_s.is_finite() && (0.0..=60.0).contains(&t.hold_s)) {
            return Err(bad("task.hold_s", "must be within 0..=60 s"));
        }
        if !(positive(t.retract_m) && t.retract_m <= 0.1) {
            return Err(bad("task.retract_m", "must be in (0, 0.1] m"));
        }
        if !t
            .region_half_extent_m
            .iter()
            .all(|v| v.is_finite() && (0.03..=0.4).contains(v))
        {
            return Err(bad("task.region_half_extent_m", "each within 0.03..=0.4 m"));
        }
        let o = &self.operator;
        if o.name.trim().is_empty() || o.name.len() > 64 {
            return Err(bad("operator.name", "must be 1 to 64 characters"));
        }
        if let Some(a) = o.auto_acknowledge_s
            && !(a.is_finite() && a >= 0.0)
        {
            return Err(bad("operator.auto_acknowledge_s", "must be non-negative"));
        }
        if !(positive(o.status_every_s)) {
            return Err(bad("operator.status_every_s", "must be positive"));
        }
        if let Some(m) = self.audit.max_file_mib
            && m == 0
        {
            return Err(bad("audit.max_file_mib", "must be at least 1"));
        }
        self.effective_limits().map(|_| ())
    }

    /// Whether the session runs in a twin (embedded, or a robot marked `is_twin`), so that the
    /// simulation's ground truth scores it.
    pub fn has_ground_truth(&self) -> bool {
        self.robot.connect == Connect::EmbeddedTwin || self.robot.is_twin
    }

    /// The instruction the policy is given.
    pub fn instruction(&self) -> String {
        match &self.task.instruction {
            Some(i) => i.clone(),
            None => sim::TaskId::from_number(self.task.task)
                .map(|t| t.instruction().to_string())
                .unwrap_or_default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn parse(text: &str) -> Result<SessionConfig, ConfigError> {
        SessionConfig::from_toml(text, Path::new("/tmp"))
    }

    #[test]
    fn an_empty_config_is_the_simulated_default() {
        let c = parse("").unwrap();
        assert_eq!(c.robot.connect, Connect::EmbeddedTwin);
        assert_eq!(c.task.task, 4);
        assert_eq!(c.sensors.subject, "heldout-22.9");
        assert_eq!(c.audit.dir, PathBuf::from("/tmp/sessions"));
    }

    #[test]
    fn bad_values_name_their_field() {
        let cases = [
            ("[task]\ntask = 9", "task.task"),
            ("[task]\nstart_pose = 8", "task.start_pose"),
            (
                "[policy]\nrequest_below_fraction = 0.0",
                "policy.request_below_fraction",
            ),
            ("[policy]\nspec = \"\"", "policy.spec"),
            (
                "[policy]\nallowed_endpoints = [\"http://gpu-box\"]",
                "policy.allowed_endpoints[0]",
            ),
            (
                "[policy]\nallowed_endpoints = [\"openpis://a\", \"openpi://gpu-box\"]",
                "policy.allowed_endpoints[1]",
            ),
            (
                "[policy]\nlock_step_wait_s = 0.0",
                "policy.lock_step_wait_s",
            ),
            (
                "[policy]\nlock_step_wait_s = nan",
                "policy.lock_step_wait_s",
            ),
            ("[robot]\nreflex_force_n = -1.0", "robot.reflex_force_n"),
            (
                "[robot]\nconnect = \"tcp\"\nlock_step = true",
                "robot.lock_step",
            ),
            ("[sensors]\nsubject = \"alice\"", "sensors.subject"),
            (
                "[robot]\nconnect = \"tcp\"\n[sensors]\nsource = \"v4l2\"",
                "sensors.ultrasound_device",
            ),
            (
                "[sensors.ultrasound]\naddress = \"h:1\"\ndevice = \"US\"",
                "sensors.ultrasound",
            ),
            (
                "[robot]\nlock_step = true\n[sensors]\nsource = \"openigtlink\"",
                "sensors.source",
            ),
            (
                "[sensors]\nsource = \"openigtlink\"\n[sensors.ultrasound]\naddress = \"nohost\"\ndevice = \"US\"",
                "sensors.ultrasound.address",
            ),
            (
                "[sensors]\nsource = \"openigtlink\"\n[sensors.ultrasound]\naddress = \"h:1\"\ndevice = \"a name of 21 letters!\"",
                "sensors.ultrasound.device",
            ),
            (
                "[sensors]\nsource = \"openigtlink\"\n[sensors.ultrasound]\naddress = \"h:1\"\ndevice = \"US\"\npixel = \"depth16\"",
                "sensors.ultrasound.pixel",
            ),
            (
                "[sensors]\nsource = \"openigtlink\"\n[sensors.ultrasound]\naddress = \"h:1\"\ndevice = \"US\"\nmax_age_s = 0.0",
                "sensors.ultrasound.max_age_s",
            ),
            (
                "[sensors]\nsource = \"openigtlink\"\n[sensors.ultrasound]\naddress = \"h:1\"\ndevice = \"US\"\nframe_rate = 3",
                "line",
            ),
            (
                "[sensors]\nsource = \"openigtlink\"\n[sensors.depth]\naddress = \"h:1\"\ndevice = \"D\"",
                "sensors.depth.camera",
            ),
            (
                "[sensors]\nsource = \"openigtlink\"\n[sensors.depth]\naddress = \"h:1\"\ndevice = \"D\"\ncamera = { eye_m = [0.0, 0.0, 1.0], look_at_m = [0.0, 0.0, 0.0], up = [0.0, 0.0, 1.0], horizontal_fov_deg = 60.0 }",
                "sensors.depth.camera",
            ),
            (
                "[sensors]\nsource = \"openigtlink\"\n[sensors.depth]\naddress = \"h:1\"\ndevice = \"D\"\ncamera = { eye_m = [1.0, 0.0, 1.0], look_at_m = [0.0, 0.0, 0.0], up = [0.0, 0.0, 1.0], horizontal_fov_deg = 180.0 }",
                "sensors.depth.camera.horizontal_fov_deg",
            ),
            (
                "[sensors]\nsource = \"openigtlink\"\n[sensors.wrist_camera]\naddress = \"h:1\"\ndevice = \"W\"\ndepth_scale_mm = 1.0",
                "sensors.wrist_camera.depth_scale_mm",
            ),
            ("[limits.force]\nhard_max_n = 40.0", "limits.force"),
            ("[operator]\nname = \"\"", "operator.name"),
        ];
        for (text, field) in cases {
            let e = parse(text).expect_err(text);
            assert!(e.field.starts_with(field), "{text}: {e}");
            assert!(!e.to_string().contains('\n'));
        }
    }

    #[test]
    fn the_signing_key_is_a_file_a_variable_or_a_descriptor() {
        use audit_logs::SigningKeySource;
        let key = |text: &str| {
            parse(&format!("[audit]\nsigning_key = \"{text}\"")).map(|c| c.audit.signing_key)
        };
        assert_eq!(
            key("keys/a.key").unwrap(),
            Some(SigningKeySource::File(PathBuf::from("/tmp/keys/a.key")))
        );
        assert_eq!(
            key("env:USVLA_KEY").unwrap(),
            Some(SigningKeySource::Env("USVLA_KEY".into()))
        );
        assert_eq!(key("fd:3").unwrap(), Some(SigningKeySource::Fd(3)));
        for bad in ["env:", "fd:x", "fd:2", ""] {
            let e = key(bad).expect_err(bad);
            assert!(!e.to_string().contains('\n'), "{e}");
        }
    }

    #[test]
    fn unknown_fields_and_bad_toml_are_one_line_errors() {
        for text in ["[robot]\nspeed = 3", "[task\n", "task = 4"] {
            let e = parse(text).expect_err(text);
            assert!(!e.to_string().contains('\n'), "{e}");
        }
    }

    #[test]
    fn the_shipped_configs_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let sim = SessionConfig::from_file(&dir.join("sim.toml")).unwrap();
        assert_eq!(sim.robot.connect, Connect::EmbeddedTwin);
        let trial = SessionConfig::from_file(&dir.join("trial.example.toml")).unwrap();
        assert_eq!(trial.sensors.source, SensorSource::Openigtlink);
        trial.sensors.require_every_stream().unwrap();
        assert!(trial.task.descend_before_scan);
        assert!(trial.sends_patient_images());
        assert_eq!(
            trial.policy.allowed_endpoints,
            ["openpis://gpu-box.site.local:8443"]
        );
    }

    proptest! {
        #[test]
        fn arbitrary_text_never_panics(text in ".{0,400}") {
            let _ = parse(&text);
        }

        #[test]
        fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            let _ = parse(&String::from_utf8_lossy(&bytes));
        }
    }
}
