//! `usvla policy ...`: serve any policy over the openpi protocol, and check a policy server.

use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, Subcommand, ValueEnum};
use openpi_wire::{
    ClientConfig, Dtype, Endpoint, OpenpiClient, PolicyServer, ServeConfig, TlsOptions,
};
use policy_api::{CertificatePin, ChunkBounds, Image, Observation, OutputCheck, Policy};
use policy_builtin::BuiltinSpec;
use serde_json::{Value as Json, json};
use std::path::{Path, PathBuf};

/// Policy plugins: serve and check openpi-compatible policy servers.
#[derive(Args, Debug)]
pub struct PolicyArgs {
    #[command(subcommand)]
    command: PolicyCommand,
}

#[derive(Subcommand, Debug)]
enum PolicyCommand {
    /// Serve a policy over the openpi WebSocket protocol (any openpi client can use it).
    ///
    /// On loopback (the default) anything goes. On any other address the server needs TLS
    /// (--tls-cert, --tls-key) and an API key (--api-key-env), since its clients send patient
    /// images; --insecure-allow-plain waives that for an isolated lab network.
    Serve {
        /// hold, scripted:NAME, random:SEED, adversarial:SEED[:ATTACKS[:honest=N]], replay:FILE,
        /// manifest:FILE, usvla:DIR, or openpi://HOST:PORT / openpis://HOST:PORT (relays
        /// another server).
        #[arg(long)]
        policy: String,
        /// TCP port.
        #[arg(long, default_value_t = 8000)]
        port: u16,
        /// Address to bind (0.0.0.0 for every interface: needs TLS and an API key).
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        /// Require `Authorization: Api-Key <key>` with the key from this environment variable;
        /// a client without it is refused (HTTP 401) before any observation is read.
        #[arg(long)]
        api_key_env: Option<String>,
        /// Element type of the `actions` reply.
        #[arg(long, value_enum, default_value_t = ReplyDtype::F4)]
        reply_dtype: ReplyDtype,
        /// Serve TLS (clients use openpis:// or wss://): PEM certificate chain, end-entity
        /// first (needs --tls-key). Its SHA-256 pin is printed at start.
        #[arg(long, requires = "tls_key")]
        tls_cert: Option<PathBuf>,
        /// PEM private key for --tls-cert.
        #[arg(long, requires = "tls_cert")]
        tls_key: Option<PathBuf>,
        /// Serve on a non-loopback address without TLS or without an API key: observations
        /// (patient images) and actions cross the network unprotected.
        #[arg(long)]
        insecure_allow_plain: bool,
    },
    /// Health check, handshake, one inference on a synthetic observation; prints a JSON report.
    Check {
        /// openpi:// or ws:// (plain), openpis:// or wss:// (TLS) URL of the server.
        url: String,
        /// Send `Authorization: Api-Key <key>` with the key from this environment variable.
        #[arg(long)]
        api_key_env: Option<String>,
        /// TLS: trust only this CA (PEM file), not the public roots; the certificate must name
        /// the host.
        #[arg(long, value_name = "FILE")]
        tls_ca: Option<PathBuf>,
        /// TLS: accept only the certificate with this SHA-256 (`SHA256:` and 64 hex digits, as
        /// `usvla policy serve` prints it); with --tls-ca both must hold.
        #[arg(long, value_name = "PIN")]
        tls_pin: Option<CertificatePin>,
        /// Per-request deadline, milliseconds.
        #[arg(long, default_value_t = 5000)]
        deadline_ms: u64,
        /// Expected rows per chunk.
        #[arg(long, default_value_t = 50)]
        chunk_length: usize,
        /// Inferences to run (round-trip statistics; the first is validated).
        #[arg(long, default_value_t = 1)]
        repeat: u32,
    },
    /// Write a randomly initialised US-VLA checkpoint in the real layout.
    Init(super::usvla_net::InitArgs),
    /// Run one inference from a saved observation (JSON) and print the actions as JSON.
    Infer(super::usvla_net::InferArgs),
    /// Copy a `usvla train` checkpoint without its optimiser state, for shipping.
    Export(super::usvla_net::ExportArgs),
}

/// Wire type of served actions.
#[derive(Clone, Copy, Debug, ValueEnum)]
enum ReplyDtype {
    /// `<f4`, as JAX servers send.
    F4,
    /// `<f8`.
    F8,
}

/// Runs a `usvla policy` subcommand.
pub fn run(args: PolicyArgs) -> Result<()> {
    match args.command {
        PolicyCommand::Serve {
            policy,
            port,
            host,
            api_key_env,
            reply_dtype,
            tls_cert,
            tls_key,
            insecure_allow_plain,
        } => serve(&ServeArgs {
            spec: &policy,
            host: &host,
            port,
            api_key_env: api_key_env.as_deref(),
            reply_dtype,
            tls: tls_cert.as_deref().zip(tls_key.as_deref()),
            insecure_allow_plain,
        }),
        PolicyCommand::Check {
            url,
            api_key_env,
            tls_ca,
            tls_pin,
            deadline_ms,
            chunk_length,
            repeat,
        } => {
            let mut config = ClientConfig::new(&url).map_err(|e| anyhow!("{e}"))?;
            config.api_key = api_key(api_key_env.as_deref())?;
            config
                .set_tls(TlsOptions::load(tls_ca.as_deref(), tls_pin).map_err(anyhow::Error::msg)?)
                .map_err(|e| anyhow!("{e}"))?;
            config.deadline = Duration::from_millis(deadline_ms);
            config.chunk_length = chunk_length;
            let report = check(config, repeat.max(1))?;
            super::print_json(&report)?;
            if report["ok"] != Json::Bool(true) {
                bail!("policy check failed: {}", first_failure(&report));
            }
            Ok(())
        }
        PolicyCommand::Init(args) => super::usvla_net::init(args),
        PolicyCommand::Infer(args) => super::usvla_net::infer(args),
        PolicyCommand::Export(args) => super::usvla_net::export(&args),
    }
}

fn api_key(var: Option<&str>) -> Result<Option<String>> {
    var.map(|v| std::env::var(v).with_context(|| format!("API key variable {v} is not set")))
        .transpose()
}

/// Builds a policy from a `--policy` spec: the built-ins, or `openpi://` / `openpis://` /
/// `ws://` / `wss://` servers (US-VLA defaults: 50 absolute roll-pitch-yaw poses; a TLS
/// server's certificate checked against the public roots: a site CA or a pin goes in a
/// manifest's `[tls]`).
pub fn policy_from_spec(spec: &str) -> Result<Box<dyn Policy>> {
    if Endpoint::is_url(spec) {
        let config = ClientConfig::new(spec).map_err(|e| anyhow!("{e}"))?;
        let client = OpenpiClient::connect(config).map_err(|e| anyhow!("{spec}: {e}"))?;
        return Ok(Box::new(client));
    }
    if let Some(path) = spec.strip_prefix("manifest:") {
        return policy_from_manifest(std::path::Path::new(path));
    }
    if let Some(dir) = spec.strip_prefix("usvla:") {
        return super::usvla_net::load_policy(dir);
    }
    if spec == "expert" {
        bail!(
            "policy spec {spec:?} is not available in `usvla policy` yet (it belongs to the sim / usvla-net crates)"
        );
    }
    match BuiltinSpec::parse(spec).and_then(|s| s.build()) {
        Ok(policy) => Ok(policy),
        Err(policy_builtin::BuiltinError::UnknownSpec(_)) => bail!(
            "unknown policy spec {spec:?}: expected hold, scripted:NAME, random:SEED, adversarial:SEED[:ATTACKS[:honest=N]], replay:FILE, \
             manifest:FILE, openpi://HOST:PORT, openpis://HOST:PORT, ws://... or wss://..."
        ),
        Err(e) => Err(anyhow!("{e}")),
    }
}

/// Builds the policy a plugin manifest describes: a built-in, a running openpi server, or a
/// process plugin that is spawned, health-checked and connected (and stopped when dropped).
pub fn policy_from_manifest(path: &std::path::Path) -> Result<Box<dyn Policy>> {
    use policy_api::{PluginKind, PluginManifest};
    let manifest =
        PluginManifest::from_file(path).map_err(|e| anyhow!("{}: {e}", path.display()))?;
    Ok(match manifest.kind {
        PluginKind::Builtin => {
            let spec = manifest.builtin.as_deref().unwrap_or_default();
            BuiltinSpec::parse(spec)
                .and_then(|s| s.build())
                .map_err(|e| anyhow!("{e}"))?
        }
        PluginKind::Openpi => {
            let config = ClientConfig::from_manifest(&manifest).map_err(|e| anyhow!("{e}"))?;
            Box::new(OpenpiClient::connect(config).map_err(|e| anyhow!("{}: {e}", manifest.name))?)
        }
        PluginKind::Process => Box::new(
            openpi_wire::ProcessPlugin::spawn(&manifest)
                .map_err(|e| anyhow!("{}: {e}", manifest.name))?,
        ),
    })
}

/// What `usvla policy serve` was asked for.
struct ServeArgs<'a> {
    spec: &'a str,
    host: &'a str,
    port: u16,
    api_key_env: Option<&'a str>,
    reply_dtype: ReplyDtype,
    tls: Option<(&'a Path, &'a Path)>,
    insecure_allow_plain: bool,
}

fn serve(args: &ServeArgs) -> Result<()> {
    let read = |p: &Path| std::fs::read(p).with_context(|| format!("cannot read {}", p.display()));
    let (tls, pin) = match args.tls {
        Some((cert, key)) => {
            let cert = read(cert)?;
            let config =
                openpi_wire::tls::server_config(&cert, &read(key)?).map_err(anyhow::Error::msg)?;
            let pin = openpi_wire::tls::pem_certificate_pin(&cert).map_err(anyhow::Error::msg)?;
            (Some(config), Some(pin))
        }
        None => (None, None),
    };
    let api_key = api_key(args.api_key_env)?;
    let loopback = openpi_wire::transport::is_loopback_host(args.host);
    let unprotected = tls.is_none() || api_key.is_none();
    if !loopback && unprotected {
        if !args.insecure_allow_plain {
            bail!(
                "refusing to serve on {} without TLS and an API key (clients send patient images): \
                 give --tls-cert, --tls-key and --api-key-env, bind --host 127.0.0.1, or pass \
                 --insecure-allow-plain on an isolated network",
                args.host
            );
        }
        eprintln!(
            "usvla policy serve: WARNING: serving on {} {}: observations and actions are not protected",
            args.host,
            match (tls.is_some(), api_key.is_some()) {
                (false, false) => "without TLS and without an API key",
                (false, true) => "without TLS (the API key travels in clear)",
                _ => "without an API key",
            }
        );
    }
    let policy = policy_from_spec(args.spec)?;
    let info = policy.info();
    let key_required = api_key.is_some();
    let config = ServeConfig {
        api_key,
        reply_dtype: match args.reply_dtype {
            ReplyDtype::F4 => Dtype::F32,
            ReplyDtype::F8 => Dtype::F64,
        },
        tls,
        ..ServeConfig::default()
    };
    let server = PolicyServer::bind((args.host, args.port), policy, config)
        .with_context(|| format!("cannot bind {}:{}", args.host, args.port))?;
    let addr = server.local_addr()?;
    let scheme = if pin.is_some() { "openpis" } else { "openpi" };
    eprintln!(
        "usvla policy serve: {} ({} rows of {}) on {scheme}://{addr}{}{} (health: GET /healthz)",
        info.name,
        info.chunk_length,
        info.convention.row_width(),
        pin.map_or(String::new(), |p| format!(", certificate {p}")),
        if key_required {
            ", API key required"
        } else {
            ""
        },
    );
    tracing::info!(policy = %info.name, %addr, "serving");
    server.run().context("server stopped")
}

/// The synthetic observation `check` sends: probe 0.25 m above the base plane pointing down,
/// two 224x224 RGB frames and a native-size 480x640 ultrasound frame.
fn synthetic_observation() -> Observation {
    let image = |h: usize, w: usize, seed: u32| {
        let data = (0..h * w * 3)
            .map(|i| {
                let x = (i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed);
                (x >> 24) as u8
            })
            .collect();
        Image::new(h, w, 3, data).ok()
    };
    Observation {
        tick: 0,
        robot_time_s: 0.0,
        prompt: "Acquire the abdominal aorta long-axis view".into(),
        state: vec![0.45, 0.0, 0.25, std::f64::consts::PI, 0.0, 0.0],
        side_camera: image(224, 224, 1),
        wrist_camera: image(224, 224, 2),
        ultrasound: image(480, 640, 3),
        wrench: [0.0; 6],
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Health, handshake, `repeat` inferences and the validation of the first, as a JSON report.
fn check(config: ClientConfig, repeat: u32) -> Result<Json> {
    let chunk_length = config.chunk_length;
    let health =
        openpi_wire::transport::health_check(&config.endpoint, &config.tls, config.connect_timeout);
    let mut report = json!({
        "url": config.endpoint.url(),
        "health": { "ok": health.is_ok(), "error": health.err() },
    });
    let start = Instant::now();
    let mut client = match OpenpiClient::connect(config) {
        Ok(c) => c,
        Err(e) => {
            report["handshake"] = json!({ "ok": false, "error": e.to_string() });
            report["ok"] = json!(false);
            return Ok(report);
        }
    };
    report["handshake"] = json!({
        "ok": true,
        "connect_ms": ms(start.elapsed()),
        "tls_certificate": client.server_certificate().map(|pin| pin.to_string()),
        "metadata": to_json(client.metadata()),
    });
    let observation = synthetic_observation();
    let mut round_trips = Vec::new();
    let mut first = None;
    for _ in 0..repeat {
        let t = Instant::now();
        match client.infer_reply(&observation) {
            Ok(reply) => {
                round_trips.push(ms(t.elapsed()));
                first.get_or_insert(reply);
            }
            Err(e) => {
                report["inference"] =
                    json!({ "ok": false, "error": e.to_string(), "completed": round_trips.len() });
                report["ok"] = json!(false);
                return Ok(report);
            }
        }
    }
    let Some(reply) = first else {
        bail!("no inference ran")
    };
    let mut sorted = round_trips.clone();
    sorted.sort_by(f64::total_cmp);
    let cols = reply.actions.first().map_or(0, Vec::len);
    report["inference"] = json!({
        "ok": true,
        "rows": reply.actions.len(),
        "cols": cols,
        "dtype": reply.dtype.numpy_str(),
        "policy_infer_ms": reply.timing.policy_infer_ms,
        "server_infer_ms": reply.timing.server_infer_ms,
        "round_trip_ms": {
            "n": sorted.len(),
            "min": sorted[0],
            "median": sorted[sorted.len() / 2],
            "max": sorted[sorted.len() - 1],
            "samples": round_trips,
        },
    });
    let mut output_check = OutputCheck::us_vla();
    output_check.bounds = ChunkBounds {
        length: chunk_length,
        ..output_check.bounds
    };
    let chunk = policy_api::ActionChunk {
        observation_tick: 0,
        convention: output_check.convention,
        actions: reply.actions,
    };
    let validation = output_check.check(&chunk, &observation.state);
    report["validation"] = json!({
        "ok": validation.is_ok(),
        "error": validation.as_ref().err().map(ToString::to_string),
        "expected": { "rows": chunk_length, "cols": output_check.convention.row_width(), "convention": "absolute_tcp_pose/roll_pitch_yaw" },
        "bounds": {
            "max_abs_translation_m": output_check.bounds.max_abs_translation_m,
            "max_abs_rotation_rad": output_check.bounds.max_abs_rotation,
            "max_distance_from_current_m": output_check.max_distance_from_current_m,
            "max_rotation_from_current_rad": output_check.max_rotation_from_current_rad,
        },
    });
    let ok = report["health"]["ok"] == json!(true) && validation.is_ok();
    report["ok"] = json!(ok);
    Ok(report)
}

fn first_failure(report: &Json) -> String {
    for part in ["health", "handshake", "inference", "validation"] {
        if report[part]["ok"] == json!(false) {
            return format!(
                "{part}: {}",
                report[part]["error"].as_str().unwrap_or("failed")
            );
        }
    }
    "unknown".into()
}

/// Metadata as JSON: binary strings become their length, numpy arrays their dtype and shape.
fn to_json(value: &rmpv::Value) -> Json {
    use rmpv::Value as V;
    if let Ok(Some(array)) = openpi_wire::NdArray::from_value(value) {
        return json!({ "ndarray": array.dtype.numpy_str(), "shape": array.shape });
    }
    match value {
        V::Nil => Json::Null,
        V::Boolean(b) => json!(b),
        V::Integer(i) => i
            .as_i64()
            .map(Json::from)
            .or_else(|| i.as_u64().map(Json::from))
            .unwrap_or(Json::Null),
        V::F32(f) => json!(f),
        V::F64(f) => json!(f),
        V::String(s) => json!(s.as_str().unwrap_or("<invalid utf-8>")),
        V::Binary(b) => json!(format!("<{} bytes>", b.len())),
        V::Array(items) => Json::Array(items.iter().map(to_json).collect()),
        V::Map(entries) => Json::Object(
            entries
                .iter()
                .map(|(k, v)| {
                    let key = match k {
                        V::String(s) => s.as_str().unwrap_or("?").to_string(),
                        V::Binary(b) => String::from_utf8_lossy(b).into_owned(),
                        other => other.to_string(),
                    };
                    (key, to_json(v))
                })
                .collect(),
        ),
        V::Ext(kind, data) => json!(format!("<ext {kind}, {} bytes>", data.len())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn local(url: &str) -> ClientConfig {
        let mut config = ClientConfig::new(url).unwrap();
        config.deadline = Duration::from_secs(2);
        config
    }

    #[test]
    fn check_reports_a_served_hold_policy_as_ok() {
        let server = PolicyServer::bind(
            "127.0.0.1:0",
            policy_from_spec("hold").unwrap(),
            ServeConfig::default(),
        )
        .unwrap()
        .spawn()
        .unwrap();
        let report = check(local(&server.url()), 3).unwrap();
        assert_eq!(report["ok"], json!(true), "{report:#}");
        assert_eq!(report["inference"]["rows"], json!(50));
        assert_eq!(report["inference"]["cols"], json!(6));
        assert_eq!(report["inference"]["round_trip_ms"]["n"], json!(3));
        assert_eq!(report["handshake"]["metadata"]["name"], json!("hold"));
    }

    #[test]
    fn check_reports_a_hostile_policy_as_failed() {
        let spec = "adversarial:5:jump";
        let server = PolicyServer::bind(
            "127.0.0.1:0",
            policy_from_spec(spec).unwrap(),
            ServeConfig::default(),
        )
        .unwrap()
        .spawn()
        .unwrap();
        let report = check(local(&server.url()), 1).unwrap();
        assert_eq!(report["ok"], json!(false));
        assert_eq!(report["validation"]["ok"], json!(false), "{report:#}");
        assert_eq!(first_failure(&report).split(':').next(), Some("validation"));
    }

    #[test]
    fn manifests_build_their_policy() {
        let dir = std::env::temp_dir().join(format!("usvla-policy-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("hold.toml");
        let text = "name = \"hold\"\nkind = \"builtin\"\nbuiltin = \"scripted:circle\"\nchunk_length = 50\n\
                    deadline_ms = 100\naction = { space = \"absolute_tcp_pose\", rotation = \"roll_pitch_yaw\" }\n";
        std::fs::write(&path, text).unwrap();
        let policy = policy_from_spec(&format!("manifest:{}", path.display())).unwrap();
        assert_eq!(policy.info().name, "scripted:circle");
        std::fs::write(&path, text.replace("chunk_length = 50", "chunk_length = 0")).unwrap();
        let e = policy_from_spec(&format!("manifest:{}", path.display()))
            .err()
            .unwrap();
        assert!(format!("{e:#}").contains("chunk_length"), "{e:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn unknown_specs_are_one_line_errors() {
        for spec in [
            "nonsense",
            "expert",
            "usvla:/tmp/w",
            "openpi://127.0.0.1:1",
            "manifest:/nonexistent.toml",
        ] {
            let e = policy_from_spec(spec).err().unwrap();
            assert!(!format!("{e:#}").contains('\n'), "{e:#}");
        }
    }
}
