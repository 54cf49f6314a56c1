//! The plugin manifest: a TOML file that says what a policy plugin is, where it runs and what it
//! emits. Its content goes into the audit log, so it is validated strictly: unknown fields are
//! refused and every error is one line that names the field.
//!
//! ```toml
//! name = "us-vla"
//! kind = "process"                  # "builtin", "openpi" or "process"
//! endpoint = "ws://127.0.0.1:8000"  # openpi and process; openpis:// or wss:// for TLS
//! command = ["python", "serve_policy.py", "--port", "8000"]   # process only
//! chunk_length = 50
//! deadline_ms = 1000
//! weights_sha256 = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"
//!
//! [action]
//! space = "absolute_tcp_pose"
//! rotation = "roll_pitch_yaw"
//!
//! [observation_keys]                # optional; US-VLA names by default
//! state = "state"
//!
//! [tls]                             # optional, TLS endpoints only
//! ca_file = "site-ca.pem"           # only this CA is trusted
//! pinned_sha256 = "SHA256:<64 hex digits of the server certificate's SHA-256>"
//! ```

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::ActionConvention;
use crate::tls::TlsManifest;

/// Longest chunk a manifest may declare.
pub const MAX_CHUNK_LENGTH: usize = 1000;
/// Longest per-request deadline a manifest may declare, milliseconds.
pub const MAX_DEADLINE_MS: u64 = 60_000;
/// Longest start-up wait a manifest may declare, seconds.
pub const MAX_STARTUP_TIMEOUT_S: f64 = 3600.0;

/// Where a plugin runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PluginKind {
    /// Compiled into `usvla`; `builtin` names it (e.g. `hold`, `scripted:circle`).
    Builtin,
    /// An openpi-compatible server that is already running at `endpoint`.
    Openpi,
    /// A server the supervisor spawns with `command`, then reaches at `endpoint`.
    Process,
}

/// Names of the observation fields on the wire (openpi request keys).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObservationKeys {
    /// Probe state vector.
    pub state: String,
    /// Side RGB camera.
    pub side_camera: String,
    /// Wrist RGB camera.
    pub wrist_camera: String,
    /// Ultrasound frame.
    pub ultrasound_camera: String,
    /// Clinical instruction text.
    pub prompt: String,
    /// Measured TCP wrench; not sent unless named (US-VLA does not take it).
    pub wrench: Option<String>,
}

impl Default for ObservationKeys {
    /// The US-VLA request keys.
    fn default() -> Self {
        Self {
            state: "state".into(),
            side_camera: "side_camera".into(),
            wrist_camera: "wrist_camera".into(),
            ultrasound_camera: "ultrasound_camera".into(),
            prompt: "prompt".into(),
            wrench: None,
        }
    }
}

impl ObservationKeys {
    /// All keys in use, with the field each belongs to.
    pub fn named(&self) -> Vec<(&'static str, &str)> {
        let mut keys = vec![
            ("state", self.state.as_str()),
            ("side_camera", self.side_camera.as_str()),
            ("wrist_camera", self.wrist_camera.as_str()),
            ("ultrasound_camera", self.ultrasound_camera.as_str()),
            ("prompt", self.prompt.as_str()),
        ];
        if let Some(w) = &self.wrench {
            keys.push(("wrench", w.as_str()));
        }
        keys
    }
}

/// A validated plugin manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PluginManifest {
    /// Name for the audit log and operator.
    pub name: String,
    /// Where the plugin runs.
    pub kind: PluginKind,
    /// URL of the server (kinds `openpi` and `process`): `openpi://` or `ws://` (plain),
    /// `openpis://` or `wss://` (TLS).
    #[serde(default)]
    pub endpoint: Option<String>,
    /// Program and arguments to spawn (kind `process`).
    #[serde(default)]
    pub command: Option<Vec<String>>,
    /// Built-in policy spec (kind `builtin`).
    #[serde(default)]
    pub builtin: Option<String>,
    /// Name of the environment variable holding the API key sent as `Authorization: Api-Key`.
    #[serde(default)]
    pub api_key_env: Option<String>,
    /// Wire names of the observation fields.
    #[serde(default)]
    pub observation_keys: ObservationKeys,
    /// Action space and rotation convention.
    pub action: ActionConvention,
    /// Rows per chunk.
    pub chunk_length: usize,
    /// Per-request deadline, milliseconds.
    pub deadline_ms: u64,
    /// How long a spawned process may take to answer `/healthz`, seconds.
    #[serde(default = "default_startup_timeout_s")]
    pub startup_timeout_s: f64,
    /// SHA-256 of the weights, 64 lowercase hex digits, where the policy has weights.
    #[serde(default)]
    pub weights_sha256: Option<String>,
    /// How the server's TLS certificate is checked (TLS endpoints only).
    #[serde(default)]
    pub tls: Option<TlsManifest>,
}

fn default_startup_timeout_s() -> f64 {
    120.0
}

/// A manifest that was refused: the field and what is wrong with it, on one line.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub struct ManifestError {
    /// Dotted path of the offending field (`action.rotation`), or `manifest` for the whole file.
    pub field: String,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for ManifestError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "manifest field `{}`: {}", self.field, self.message)
    }
}

impl ManifestError {
    fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            message: one_line(&message.into()),
        }
    }
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

impl PluginManifest {
    /// Parses and validates a manifest from TOML text.
    pub fn from_toml(text: &str) -> Result<Self, ManifestError> {
        let manifest: Self = toml::from_str(text).map_err(|e| toml_error(text, &e))?;
        manifest.validate()?;
        Ok(manifest)
    }

    /// Reads, parses and validates a manifest file; a relative `tls.ca_file` is taken from the
    /// manifest's directory.
    pub fn from_file(path: &std::path::Path) -> Result<Self, ManifestError> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            ManifestError::new("manifest", format!("cannot read {}: {e}", path.display()))
        })?;
        let mut manifest = Self::from_toml(&text)?;
        if let Some(ca) = manifest.tls.as_mut().and_then(|t| t.ca_file.as_mut())
            && ca.is_relative()
        {
            *ca = path
                .parent()
                .unwrap_or(std::path::Path::new("."))
                .join(&*ca);
        }
        Ok(manifest)
    }

    /// Checks the fields against each other and against sane ranges.
    pub fn validate(&self) -> Result<(), ManifestError> {
        if self.name.trim().is_empty() {
            return Err(ManifestError::new("name", "must not be empty"));
        }
        match self.kind {
            PluginKind::Builtin => {
                if self.builtin.as_deref().is_none_or(|s| s.trim().is_empty()) {
                    return Err(ManifestError::new(
                        "builtin",
                        "kind \"builtin\" needs a builtin spec",
                    ));
                }
                if self.endpoint.is_some() || self.command.is_some() || self.tls.is_some() {
                    let field = if self.endpoint.is_some() {
                        "endpoint"
                    } else if self.command.is_some() {
                        "command"
                    } else {
                        "tls"
                    };
                    return Err(ManifestError::new(
                        field,
                        "not allowed for kind \"builtin\"",
                    ));
                }
            }
            PluginKind::Openpi | PluginKind::Process => {
                let kind = if self.kind == PluginKind::Openpi {
                    "openpi"
                } else {
                    "process"
                };
                let endpoint = self.endpoint.as_deref().ok_or_else(|| {
                    ManifestError::new("endpoint", format!("kind \"{kind}\" needs an endpoint"))
                })?;
                let secure = check_endpoint(endpoint)?;
                if let Some(tls) = &self.tls {
                    if !secure {
                        return Err(ManifestError::new(
                            "tls",
                            format!(
                                "{endpoint:?} is plain: a [tls] section needs an openpis:// or wss:// endpoint"
                            ),
                        ));
                    }
                    if tls.ca_file.is_none() && tls.pinned_sha256.is_none() {
                        return Err(ManifestError::new(
                            "tls",
                            "give `ca_file`, `pinned_sha256` or both",
                        ));
                    }
                }
                if self.builtin.is_some() {
                    return Err(ManifestError::new(
                        "builtin",
                        format!("not allowed for kind \"{kind}\""),
                    ));
                }
                match (&self.command, self.kind) {
                    (Some(_), PluginKind::Openpi) => {
                        return Err(ManifestError::new(
                            "command",
                            "not allowed for kind \"openpi\" (use \"process\")",
                        ));
                    }
                    (None, PluginKind::Process) => {
                        return Err(ManifestError::new(
                            "command",
                            "kind \"process\" needs a command",
                        ));
                    }
                    (Some(command), _)
                        if command
                            .first()
                            .is_none_or(|program| program.trim().is_empty()) =>
                    {
                        return Err(ManifestError::new(
                            "command",
                            "needs a program as its first element",
                        ));
                    }
                    _ => {}
                }
            }
        }
        if let Some(var) = &self.api_key_env
            && (var.is_empty() || var.contains('=') || var.contains('\0'))
        {
            return Err(ManifestError::new(
                "api_key_env",
                format!("{var:?} is not an environment variable name"),
            ));
        }
        let mut seen: Vec<&str> = Vec::new();
        for (field, key) in self.observation_keys.named() {
            if key.is_empty() {
                return Err(ManifestError::new(
                    format!("observation_keys.{field}"),
                    "must not be empty",
                ));
            }
            if seen.contains(&key) {
                return Err(ManifestError::new(
                    format!("observation_keys.{field}"),
                    format!("key {key:?} is used twice"),
                ));
            }
            seen.push(key);
        }
        if self.chunk_length == 0 || self.chunk_length > MAX_CHUNK_LENGTH {
            return Err(ManifestError::new(
                "chunk_length",
                format!("{} is outside 1..={MAX_CHUNK_LENGTH}", self.chunk_length),
            ));
        }
        if self.deadline_ms == 0 || self.deadline_ms > MAX_DEADLINE_MS {
            return Err(ManifestError::new(
                "deadline_ms",
                format!("{} is outside 1..={MAX_DEADLINE_MS}", self.deadline_ms),
            ));
        }
        if !(self.startup_timeout_s > 0.0 && self.startup_timeout_s <= MAX_STARTUP_TIMEOUT_S) {
            return Err(ManifestError::new(
                "startup_timeout_s",
                format!(
                    "{} is outside (0, {MAX_STARTUP_TIMEOUT_S}]",
                    self.startup_timeout_s
                ),
            ));
        }
        if let Some(hash) = &self.weights_sha256
            && (hash.len() != 64
                || !hash
                    .bytes()
                    .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b)))
        {
            return Err(ManifestError::new(
                "weights_sha256",
                "must be 64 lowercase hexadecimal digits",
            ));
        }
        Ok(())
    }

    /// The deadline as a duration.
    pub fn deadline(&self) -> std::time::Duration {
        std::time::Duration::from_millis(self.deadline_ms)
    }
}

/// URL schemes of an openpi endpoint and whether each is TLS; `openpi+wss://` is the spelling
/// DESIGN.md uses for `openpis://`.
pub const ENDPOINT_SCHEMES: [(&str, bool); 5] = [
    ("openpi://", false),
    ("ws://", false),
    ("openpis://", true),
    ("openpi+wss://", true),
    ("wss://", true),
];

/// Checks an endpoint's form (the openpi client parses it in full); true for a TLS scheme.
fn check_endpoint(endpoint: &str) -> Result<bool, ManifestError> {
    let (rest, secure) = ENDPOINT_SCHEMES
        .iter()
        .find_map(|(scheme, secure)| endpoint.strip_prefix(scheme).map(|rest| (rest, *secure)))
        .ok_or_else(|| {
            ManifestError::new(
                "endpoint",
                format!("{endpoint:?} must start with openpi://, openpis://, ws:// or wss://"),
            )
        })?;
    let authority = rest.split('/').next().unwrap_or("");
    if authority.is_empty()
        || authority
            .chars()
            .any(|c| c.is_whitespace() || c.is_control())
    {
        return Err(ManifestError::new(
            "endpoint",
            format!("{endpoint:?} has no valid host"),
        ));
    }
    if let Some((_, port)) = authority.rsplit_once(':')
        && !authority.ends_with(']')
        && port.parse::<u16>().is_err()
    {
        return Err(ManifestError::new(
            "endpoint",
            format!("{endpoint:?} has an invalid port"),
        ));
    }
    Ok(secure)
}

/// Turns a TOML error into a one-line error naming the field it concerns.
fn toml_error(text: &str, error: &toml::de::Error) -> ManifestError {
    let message = error.message();
    // serde names the field itself for missing and unknown fields.
    for pattern in [
        "missing field `",
        "unknown field `",
        "duplicate key `",
        "duplicate field `",
    ] {
        if let Some(start) = message.find(pattern) {
            let rest = &message[start + pattern.len()..];
            if let Some(end) = rest.find('`') {
                let key = &rest[..end];
                let table = error
                    .span()
                    .map(|s| table_at(text, s.start))
                    .unwrap_or_default();
                return ManifestError::new(join(&table, key), message);
            }
        }
    }
    let field = error
        .span()
        .and_then(|span| key_at(text, span.start))
        .unwrap_or_else(|| "manifest".into());
    let line = error
        .span()
        .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1);
    match line {
        Some(line) => ManifestError::new(field, format!("{message} (line {line})")),
        None => ManifestError::new(field, message),
    }
}

fn join(table: &str, key: &str) -> String {
    if table.is_empty() {
        key.to_string()
    } else {
        format!("{table}.{key}")
    }
}

/// The `[table]` header in force at byte `offset`, empty for the root table.
fn table_at(text: &str, offset: usize) -> String {
    let before = text.get(..offset.min(text.len())).unwrap_or(text);
    for line in before.lines().rev() {
        let line = line.trim();
        if line.starts_with('[') {
            return line
                .trim_matches(|c| c == '[' || c == ']')
                .trim()
                .to_string();
        }
    }
    String::new()
}

/// The dotted key of the `key = value` line containing byte `offset`.
fn key_at(text: &str, offset: usize) -> Option<String> {
    let offset = offset.min(text.len());
    let start = text.get(..offset)?.rfind('\n').map_or(0, |i| i + 1);
    let line = text[start..].lines().next().unwrap_or("");
    let table = table_at(text, start);
    let (key, _) = line.split_once('=')?;
    let key = key.trim().trim_matches('"');
    if key.is_empty() || key.starts_with('[') {
        return if table.is_empty() { None } else { Some(table) };
    }
    Some(join(&table, key))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ActionSpace, RotationConvention};
    use proptest::prelude::*;

    const GOOD: &str = r#"
name = "us-vla"
kind = "process"
endpoint = "ws://127.0.0.1:8000"
command = ["python", "serve.py", "--port", "8000"]
chunk_length = 50
deadline_ms = 1000
weights_sha256 = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08"

[action]
space = "absolute_tcp_pose"
rotation = "roll_pitch_yaw"

[observation_keys]
prompt = "instruction"
"#;

    fn err(text: &str) -> ManifestError {
        PluginManifest::from_toml(text).expect_err("manifest should be refused")
    }

    #[test]
    fn a_good_manifest_parses_with_defaults() {
        let m = PluginManifest::from_toml(GOOD).unwrap();
        assert_eq!(m.kind, PluginKind::Process);
        assert_eq!(
            m.action,
            ActionConvention {
                space: ActionSpace::AbsoluteTcpPose,
                rotation: RotationConvention::RollPitchYaw
            }
        );
        assert_eq!(m.observation_keys.prompt, "instruction");
        assert_eq!(m.observation_keys.state, "state");
        assert_eq!(m.observation_keys.ultrasound_camera, "ultrasound_camera");
        assert_eq!(m.deadline(), std::time::Duration::from_secs(1));
        assert_eq!(m.startup_timeout_s, 120.0);
    }

    #[test]
    fn errors_name_the_field_on_one_line() {
        let cases = [
            (GOOD.replace("chunk_length = 50\n", ""), "chunk_length"),
            (
                GOOD.replace("chunk_length = 50", "chunk_length = 0"),
                "chunk_length",
            ),
            (
                GOOD.replace("chunk_length = 50", "chunk_length = \"fifty\""),
                "chunk_length",
            ),
            (
                GOOD.replace("deadline_ms = 1000", "deadline_ms = 600000"),
                "deadline_ms",
            ),
            (
                GOOD.replace("roll_pitch_yaw", "euler_zyx"),
                "action.rotation",
            ),
            (
                GOOD.replace("\"ws://127.0.0.1:8000\"", "\"http://x\""),
                "endpoint",
            ),
            (
                GOOD.replace("\"ws://127.0.0.1:8000\"", "\"ws://host:99999\""),
                "endpoint",
            ),
            (
                GOOD.replace(
                    "command = [\"python\", \"serve.py\", \"--port\", \"8000\"]",
                    "command = []",
                ),
                "command",
            ),
            (
                GOOD.replace("kind = \"process\"", "kind = \"openpi\""),
                "command",
            ),
            (GOOD.replace("9f86d0", "XYZ"), "weights_sha256"),
            (
                GOOD.replace("prompt = \"instruction\"", "prompt = \"state\""),
                "observation_keys.prompt",
            ),
            (
                GOOD.replace("prompt = \"instruction\"", "colour = \"red\""),
                "observation_keys.colour",
            ),
            (
                format!("{GOOD}\nextra = 1\n")
                    .replace("[observation_keys]\nprompt = \"instruction\"", ""),
                "action.extra",
            ),
            (GOOD.replace("name = \"us-vla\"", "name = \"\""), "name"),
            (format!("{GOOD}\n[tls]\nca_file = \"ca.pem\"\n"), "tls"),
            (
                format!("{GOOD}\n[tls]\n").replace("ws://", "openpis://"),
                "tls",
            ),
            (
                format!("{GOOD}\n[tls]\npinned_sha256 = \"SHA256:12\"\n")
                    .replace("ws://", "wss://"),
                "tls.pinned_sha256",
            ),
            (
                format!("{GOOD}\n[tls]\ncafile = \"ca.pem\"\n").replace("ws://", "wss://"),
                "tls.cafile",
            ),
        ];
        for (text, field) in cases {
            let e = err(&text);
            assert_eq!(e.field, field, "{e}");
            let shown = e.to_string();
            assert!(!shown.contains('\n'), "{shown}");
            assert!(shown.contains(field), "{shown}");
        }
    }

    #[test]
    fn builtin_manifests_need_a_spec_and_no_endpoint() {
        let text = r#"
name = "hold"
kind = "builtin"
builtin = "hold"
chunk_length = 50
deadline_ms = 100
action = { space = "absolute_tcp_pose", rotation = "quaternion" }
"#;
        assert!(PluginManifest::from_toml(text).is_ok());
        assert_eq!(
            err(&text.replace("builtin = \"hold\"", "")).field,
            "builtin"
        );
        let with_endpoint = format!("endpoint = \"ws://a:1\"\n{text}");
        assert_eq!(err(&with_endpoint).field, "endpoint");
    }

    #[test]
    fn tls_endpoints_take_a_ca_file_beside_the_manifest_and_a_pin() {
        let pin = format!("SHA256:{}", "0f".repeat(32));
        let text = format!("{GOOD}\n[tls]\nca_file = \"site-ca.pem\"\npinned_sha256 = \"{pin}\"\n")
            .replace("ws://127.0.0.1:8000", "openpis://gpu-box:8443");
        let dir = std::env::temp_dir().join(format!("policy-api-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("us-vla.toml");
        std::fs::write(&path, &text).unwrap();
        let m = PluginManifest::from_file(&path).unwrap();
        let tls = m.tls.unwrap();
        assert_eq!(tls.ca_file.unwrap(), dir.join("site-ca.pem"));
        assert_eq!(tls.pinned_sha256.unwrap().to_string(), pin);
        std::fs::remove_dir_all(&dir).unwrap();
        for scheme in ["openpi://", "ws://", "wss://", "openpi+wss://"] {
            let text = GOOD.replace("ws://", scheme);
            assert!(PluginManifest::from_toml(&text).is_ok(), "{scheme}");
        }
    }

    proptest! {
        #[test]
        fn arbitrary_text_never_panics(text in "\\PC{0,300}") {
            if let Err(e) = PluginManifest::from_toml(&text) {
                prop_assert!(!e.to_string().contains('\n'));
            }
        }

        #[test]
        fn arbitrary_bytes_in_a_good_manifest_never_panic(cut in 0..GOOD.len(), junk in "[\\x00-\\x7f]{0,20}") {
            let mut text = GOOD.to_string();
            if text.is_char_boundary(cut) {
                text.insert_str(cut, &junk);
            }
            if let Err(e) = PluginManifest::from_toml(&text) {
                prop_assert!(!e.to_string().contains('\n'));
            }
        }
    }
}
