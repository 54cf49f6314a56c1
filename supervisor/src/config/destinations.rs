//! Where a session's observations go. A session whose observations carry images from real
//! sensors (patient images) sends them only to in-process policies and to the remote endpoints
//! `[policy] allowed_endpoints` names; setup refuses any other before it connects to anything.
//! A plain (`openpi://`, `ws://`) endpoint on another machine is refused unless
//! `allow_plain_remote` says the network is isolated: TLS (`openpis://`) is the rule.

use super::{ConfigError, PolicyConfig, SensorSource, SessionConfig, bad};
use openpi_wire::Endpoint;
use policy_api::{PluginKind, PluginManifest};
use std::path::Path;

/// Where a policy spec sends its observations.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PolicyDestination {
    /// A policy in this process (`expert`, the built-ins, `replay:`, `usvla:`).
    InProcess,
    /// An openpi server: a URL spec, or the endpoint of an `openpi` or `process` manifest.
    Remote(Endpoint),
}

/// Where `spec` sends observations; a manifest is read to find its endpoint.
pub fn destination(spec: &str) -> Result<PolicyDestination, ConfigError> {
    let remote = |url: &str| {
        Endpoint::parse(url)
            .map(PolicyDestination::Remote)
            .map_err(|e| bad("policy.spec", e))
    };
    if Endpoint::is_url(spec) {
        return remote(spec);
    }
    let Some(path) = spec.strip_prefix("manifest:") else {
        return Ok(PolicyDestination::InProcess);
    };
    let manifest = PluginManifest::from_file(Path::new(path))
        .map_err(|e| bad("policy.spec", format!("{path}: {e}")))?;
    match (manifest.kind, manifest.endpoint.as_deref()) {
        (PluginKind::Builtin, _) => Ok(PolicyDestination::InProcess),
        (_, Some(url)) => remote(url),
        (_, None) => Err(bad("policy.spec", format!("{path}: no endpoint"))),
    }
}

/// The refusal of a plain endpoint on another machine, or `None`.
fn plain_remote(endpoint: &Endpoint, field: &str) -> Option<ConfigError> {
    (!endpoint.secure && !endpoint.is_loopback()).then(|| {
        bad(
            field,
            format!(
                "{} is plain: patient images would cross the network unencrypted; use \
                 openpis://{} (or `policy.allow_plain_remote = true` on an isolated network)",
                endpoint.url(),
                endpoint.authority()
            ),
        )
    })
}

impl PolicyConfig {
    /// Checks `allowed_endpoints`: each a valid endpoint, plain ones on other machines only
    /// with `allow_plain_remote`.
    pub(super) fn validate_allowed_endpoints(&self) -> Result<(), ConfigError> {
        for (i, url) in self.allowed_endpoints.iter().enumerate() {
            let field = format!("policy.allowed_endpoints[{i}]");
            let endpoint = Endpoint::parse(url).map_err(|e| bad(&field, e))?;
            if !self.allow_plain_remote
                && let Some(refusal) = plain_remote(&endpoint, &field)
            {
                return Err(refusal);
            }
        }
        Ok(())
    }
}

impl SessionConfig {
    /// True when observations carry images from real sensors (anything but the simulation).
    pub fn sends_patient_images(&self) -> bool {
        self.sensors.source != SensorSource::Sim && self.sensors.images_in_observations
    }

    /// Refuses a policy this session may not send its patient images to: a remote endpoint
    /// that `policy.allowed_endpoints` does not name, or a plain one on another machine.
    /// Connects to nothing; setup and `run --dry-run` call it before the policy is built.
    pub fn check_policy_destination(&self) -> Result<(), ConfigError> {
        if !self.sends_patient_images() {
            return Ok(());
        }
        let PolicyDestination::Remote(endpoint) = destination(&self.policy.spec)? else {
            return Ok(());
        };
        if !self.policy.allow_plain_remote
            && let Some(refusal) = plain_remote(&endpoint, "policy.spec")
        {
            return Err(refusal);
        }
        let listed = self
            .policy
            .allowed_endpoints
            .iter()
            .any(|url| Endpoint::parse(url).is_ok_and(|allowed| allowed == endpoint));
        if listed {
            Ok(())
        } else {
            Err(bad(
                "policy.allowed_endpoints",
                format!(
                    "{} may not receive patient images: list it in `allowed_endpoints`",
                    endpoint.url()
                ),
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn session(spec: &str, allowed: &[&str]) -> SessionConfig {
        let mut config = SessionConfig::default();
        config.sensors.source = SensorSource::Openigtlink;
        config.policy.spec = spec.into();
        config.policy.allowed_endpoints = allowed.iter().map(|s| s.to_string()).collect();
        config
    }

    fn refused(config: &SessionConfig) -> ConfigError {
        let e = config.check_policy_destination().unwrap_err();
        assert!(!e.to_string().contains('\n'), "{e}");
        e
    }

    #[test]
    fn in_process_policies_are_always_allowed() {
        for spec in [
            "expert",
            "hold",
            "scripted:circle",
            "replay:x.jsonl",
            "usvla:/w",
        ] {
            session(spec, &[]).check_policy_destination().unwrap();
        }
    }

    #[test]
    fn a_remote_endpoint_must_be_listed() {
        let e = refused(&session("openpis://gpu-box:8443", &[]));
        assert_eq!(e.field, "policy.allowed_endpoints");
        assert!(
            e.reason
                .starts_with("wss://gpu-box:8443/ may not receive patient images")
        );
        refused(&session(
            "openpis://gpu-box:8443",
            &["openpis://gpu-box:8444"],
        ));
        refused(&session(
            "openpis://other:8443",
            &["openpis://gpu-box:8443"],
        ));
        // The same endpoint however it is spelled.
        session("openpis://gpu-box:8443", &["wss://GPU-box:8443/"])
            .check_policy_destination()
            .unwrap();
        // Loopback too: a local port may be a tunnel to anywhere.
        refused(&session("openpi://127.0.0.1:8000", &[]));
        session("openpi://127.0.0.1:8000", &["ws://127.0.0.1:8000"])
            .check_policy_destination()
            .unwrap();
    }

    #[test]
    fn plain_endpoints_on_other_machines_need_the_explicit_allowance() {
        let mut config = session("openpi://gpu-box:8000", &["openpi://gpu-box:8000"]);
        let e = refused(&config);
        assert_eq!(e.field, "policy.spec");
        assert!(e.reason.contains("use openpis://gpu-box:8000"), "{e}");
        let e = config.policy.validate_allowed_endpoints().unwrap_err();
        assert_eq!(e.field, "policy.allowed_endpoints[0]");
        config.policy.allow_plain_remote = true;
        config.policy.validate_allowed_endpoints().unwrap();
        config.check_policy_destination().unwrap();
    }

    #[test]
    fn simulated_images_and_image_free_observations_go_anywhere() {
        let mut config = session("openpi://gpu-box:8000", &[]);
        config.sensors.source = SensorSource::Sim;
        config.check_policy_destination().unwrap();
        config.sensors.source = SensorSource::Openigtlink;
        config.sensors.images_in_observations = false;
        config.check_policy_destination().unwrap();
    }

    #[test]
    fn a_manifest_is_judged_by_its_endpoint() {
        let dir = std::env::temp_dir().join(format!("usvla-destinations-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let write = |name: &str, head: &str| {
            let path = dir.join(name);
            let text = format!(
                "name = \"p\"\n{head}\nchunk_length = 50\ndeadline_ms = 1000\n\
                 action = {{ space = \"absolute_tcp_pose\", rotation = \"roll_pitch_yaw\" }}\n"
            );
            std::fs::write(&path, text).unwrap();
            format!("manifest:{}", path.display())
        };
        let remote = write(
            "remote.toml",
            "kind = \"openpi\"\nendpoint = \"openpis://gpu-box:8443\"",
        );
        let builtin = write("builtin.toml", "kind = \"builtin\"\nbuiltin = \"hold\"");
        assert_eq!(
            refused(&session(&remote, &[])).field,
            "policy.allowed_endpoints"
        );
        session(&remote, &["openpis://gpu-box:8443"])
            .check_policy_destination()
            .unwrap();
        session(&builtin, &[]).check_policy_destination().unwrap();
        let missing = format!("manifest:{}", dir.join("missing.toml").display());
        assert_eq!(refused(&session(&missing, &[])).field, "policy.spec");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
