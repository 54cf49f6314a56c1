//! `usvla policy serve` with TLS and an API key, and `usvla policy check` against it with
//! `--tls-ca` and `--tls-pin`, as a user runs them: every refusal is one line.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};

const KEY_VAR: &str = "USVLA_TLS_CLI_TEST_KEY";

fn usvla(args: &[&str], key: Option<&str>) -> (i32, String, String) {
    let mut command = Command::new(env!("CARGO_BIN_EXE_usvla"));
    command.args(args).env_remove(KEY_VAR);
    if let Some(key) = key {
        command.env(KEY_VAR, key);
    }
    let out = command.output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

/// Kills the server when the test ends.
struct Server(std::process::Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("usvla-tls-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Writes `NAME.pem` (a CA's certificate) and returns the CA.
fn authority(dir: &Path, name: &str) -> CertifiedIssuer<'static, KeyPair> {
    let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params
        .distinguished_name
        .push(rcgen::DnType::CommonName, name);
    let ca = CertifiedIssuer::self_signed(params, KeyPair::generate().unwrap()).unwrap();
    std::fs::write(dir.join(format!("{name}.pem")), ca.pem()).unwrap();
    ca
}

/// Starts `usvla policy serve` with a certificate for localhost signed by `ca` and an API key;
/// returns it, its port and the pin it printed.
fn serve_tls(dir: &Path, ca: &CertifiedIssuer<'static, KeyPair>) -> (Server, u16, String) {
    let key = KeyPair::generate().unwrap();
    let cert = CertificateParams::new(vec!["localhost".to_string()])
        .unwrap()
        .signed_by(&key, ca)
        .unwrap();
    std::fs::write(dir.join("server.pem"), cert.pem()).unwrap();
    std::fs::write(dir.join("server.key"), key.serialize_pem()).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_usvla"))
        .args(["policy", "serve", "--policy", "hold", "--port", "0"])
        .arg("--tls-cert")
        .arg(dir.join("server.pem"))
        .arg("--tls-key")
        .arg(dir.join("server.key"))
        .args(["--api-key-env", KEY_VAR])
        .env(KEY_VAR, "right-key")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    stderr.read_line(&mut line).unwrap();
    // Keep reading, so that the server's warnings never meet a closed pipe.
    std::thread::spawn(move || std::io::copy(&mut stderr, &mut std::io::sink()));
    let server = Server(child);
    // "... on openpis://127.0.0.1:PORT, certificate SHA256:..., API key required (health: ...)"
    let address = line
        .split(" on openpis://")
        .nth(1)
        .unwrap_or_else(|| panic!("{line}"));
    let port = address
        .split(',')
        .next()
        .and_then(|a| a.rsplit(':').next())
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("{line}"));
    let pin = line
        .split("certificate ")
        .nth(1)
        .and_then(|rest| rest.split(',').next())
        .unwrap_or_else(|| panic!("{line}"))
        .to_string();
    assert!(line.contains("API key required"), "{line}");
    (server, port, pin)
}

/// The one-line error of a refused `usvla policy check`.
fn check_refused(args: &[&str], key: Option<&str>) -> String {
    let mut all = vec!["policy", "check"];
    all.extend_from_slice(args);
    let (code, _, stderr) = usvla(&all, key);
    assert_ne!(code, 0, "{stderr}");
    let line = stderr.trim_end();
    assert!(!line.contains('\n'), "{line}");
    line.to_string()
}

#[test]
fn serve_needs_tls_and_a_key_off_loopback() {
    for extra in [&[][..], &["--api-key-env", KEY_VAR][..]] {
        let mut args = vec![
            "policy", "serve", "--policy", "hold", "--host", "0.0.0.0", "--port", "0",
        ];
        args.extend_from_slice(extra);
        let (code, _, stderr) = usvla(&args, Some("k"));
        assert_eq!(code, 2, "{stderr}");
        assert!(
            stderr.starts_with(
                "usvla: refusing to serve on 0.0.0.0 without TLS and an API key (clients send patient images)"
            ),
            "{stderr}"
        );
        assert_eq!(stderr.lines().count(), 1, "{stderr}");
    }
}

#[test]
fn check_trusts_the_site_ca_or_the_pin_and_sends_the_key() {
    let dir = temp_dir("check");
    let site = authority(&dir, "site-ca");
    authority(&dir, "other-ca");
    let (_server, port, pin) = serve_tls(&dir, &site);
    assert!(pin.starts_with("SHA256:") && pin.len() == 71, "{pin}");
    let url = format!("openpis://localhost:{port}");
    let ca = dir.join("site-ca.pem").display().to_string();
    let other = dir.join("other-ca.pem").display().to_string();

    for trust in [["--tls-ca", ca.as_str()], ["--tls-pin", pin.as_str()]] {
        let (code, stdout, stderr) = usvla(
            &[
                "policy",
                "check",
                &url,
                "--api-key-env",
                KEY_VAR,
                trust[0],
                trust[1],
            ],
            Some("right-key"),
        );
        assert_eq!(code, 0, "{stderr}");
        let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        assert_eq!(report["ok"], true, "{report:#}");
        assert_eq!(report["handshake"]["tls_certificate"], pin.as_str());
        assert_eq!(report["inference"]["rows"], 50);
    }

    let e = check_refused(&[&url, "--tls-ca", &other], Some("right-key"));
    assert!(
        e.ends_with(
            "TLS: the server's certificate is not issued by the configured CA (unknown issuer)"
        ),
        "{e}"
    );
    let wrong = format!("SHA256:{}", "00".repeat(32));
    let e = check_refused(&[&url, "--tls-pin", &wrong], None);
    assert!(
        e.ends_with(&format!(
            "TLS: the server's certificate {pin} does not match the pinned {wrong}"
        )),
        "{e}"
    );
    let e = check_refused(&[&url, "--tls-ca", &ca], None);
    assert!(
        e.ends_with("the policy server requires an API key (HTTP 401) and none is configured"),
        "{e}"
    );
    let e = check_refused(
        &[&url, "--tls-ca", &ca, "--api-key-env", KEY_VAR],
        Some("guess"),
    );
    assert!(
        e.ends_with("the policy server refused the API key (HTTP 401)"),
        "{e}"
    );
    let e = check_refused(
        &[&format!("openpi://localhost:{port}"), "--tls-pin", &pin],
        None,
    );
    assert!(e.contains("needs an openpis:// or wss:// endpoint"), "{e}");
    let (code, _, stderr) = usvla(&["policy", "check", &url, "--tls-pin", "SHA256:12"], None);
    assert_eq!(code, 2);
    assert!(stderr.contains("not a certificate pin"), "{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_dry_run_refuses_a_policy_endpoint_off_the_allow_list() {
    let dir = temp_dir("dry-run");
    let trial = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/trial.example.toml");
    let text = std::fs::read_to_string(trial).unwrap().replace(
        "spec = \"manifest:../plugins/us-vla.toml\"",
        "spec = \"openpis://elsewhere.example:8443\"",
    );
    let config = dir.join("site.toml");
    std::fs::write(&config, text).unwrap();
    let (code, _, stderr) = usvla(
        &["run", "--config", config.to_str().unwrap(), "--dry-run"],
        None,
    );
    assert_eq!(code, 2, "{stderr}");
    assert_eq!(
        stderr.trim_end(),
        "usvla: config field `policy.allowed_endpoints`: wss://elsewhere.example:8443/ may not \
         receive patient images: list it in `allowed_endpoints`"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
