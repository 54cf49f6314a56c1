//! `openpis://` and API keys over loopback: a site CA as the only trusted issuer, certificate
//! pins, name checks, a plain server mistaken for TLS, and keys refused with 401 before the
//! policy is touched. Every refusal is one line.

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::Arc;
use std::sync::atomic::Ordering;

use common::{Knobs, client, observation, serve};
use openpi_wire::{ClientError, OpenpiClient, ServeConfig, ServerHandle, TlsOptions, tls};
use policy_api::{CertificatePin, Policy};
use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};

/// A certificate authority of its own.
fn authority(name: &str) -> CertifiedIssuer<'static, KeyPair> {
    let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params
        .distinguished_name
        .push(rcgen::DnType::CommonName, name);
    CertifiedIssuer::self_signed(params, KeyPair::generate().unwrap()).unwrap()
}

/// A server certificate and key (PEM) for `names`, signed by `ca`, or self-signed without one.
fn server_certificate(
    ca: Option<&CertifiedIssuer<'static, KeyPair>>,
    names: &[&str],
) -> (String, String) {
    let params =
        CertificateParams::new(names.iter().map(|n| n.to_string()).collect::<Vec<_>>()).unwrap();
    let key = KeyPair::generate().unwrap();
    let cert = match ca {
        Some(ca) => params.signed_by(&key, ca).unwrap(),
        None => params.self_signed(&key).unwrap(),
    };
    (cert.pem(), key.serialize_pem())
}

fn tls_server(cert_pem: &str, key_pem: &str, api_key: Option<&str>) -> (ServerHandle, Arc<Knobs>) {
    let config = ServeConfig {
        tls: Some(tls::server_config(cert_pem.as_bytes(), key_pem.as_bytes()).unwrap()),
        api_key: api_key.map(str::to_string),
        ..ServeConfig::default()
    };
    serve("tls", false, config)
}

fn trust(
    ca: Option<&CertifiedIssuer<'static, KeyPair>>,
    pin: Option<CertificatePin>,
) -> TlsOptions {
    TlsOptions {
        ca_pem: ca.map(|ca| ca.pem().into_bytes()),
        pinned: pin,
    }
}

fn connect(url: &str, options: TlsOptions, key: Option<&str>) -> Result<OpenpiClient, ClientError> {
    let mut config = client(url);
    config.set_tls(options)?;
    config.api_key = key.map(str::to_string);
    OpenpiClient::connect(config)
}

/// The error of a connection that must be refused, checked to be one line.
fn refused(url: &str, options: TlsOptions, key: Option<&str>) -> String {
    let e = connect(url, options, key)
        .err()
        .expect("the connection must be refused")
        .to_string();
    assert!(!e.contains('\n'), "{e}");
    e
}

fn pin_of(pem: &str) -> CertificatePin {
    tls::pem_certificate_pin(pem.as_bytes()).unwrap()
}

#[test]
fn a_site_ca_is_the_only_issuer_trusted() {
    let site = authority("site CA");
    let (cert, key) = server_certificate(Some(&site), &["localhost", "127.0.0.1"]);
    let (server, _) = tls_server(&cert, &key, None);
    let url = format!("openpis://localhost:{}", server.addr().port());

    let mut c = connect(&url, trust(Some(&site), None), None).unwrap();
    c.health().unwrap();
    assert_eq!(c.infer(&observation()).unwrap().actions.len(), 50);
    assert_eq!(c.server_certificate(), Some(pin_of(&cert)));

    let other = authority("another CA");
    assert_eq!(
        refused(&url, trust(Some(&other), None), None),
        "TLS: the server's certificate is not issued by the configured CA (unknown issuer)"
    );
    let e = refused(&url, TlsOptions::default(), None);
    assert!(
        e.contains("not issued by a public root CA (unknown issuer)"),
        "{e}"
    );
}

#[test]
fn the_certificate_must_name_the_host() {
    let site = authority("site CA");
    let (cert, key) = server_certificate(Some(&site), &["localhost"]);
    let (server, _) = tls_server(&cert, &key, None);
    let e = refused(
        &format!("openpis://127.0.0.1:{}", server.addr().port()),
        trust(Some(&site), None),
        None,
    );
    assert!(
        e.starts_with(
            "TLS: the server's certificate is not valid for the name 127.0.0.1 (name mismatch"
        ),
        "{e}"
    );
    assert!(e.contains("localhost"), "{e}");
}

#[test]
fn a_pin_accepts_exactly_one_certificate() {
    let (cert, key) = server_certificate(None, &["localhost"]);
    let (server, _) = tls_server(&cert, &key, None);
    let port = server.addr().port();
    // A pin names the certificate itself: issuer and names are not checked.
    let url = format!("openpis://127.0.0.1:{port}");
    let mut c = connect(&url, trust(None, Some(pin_of(&cert))), None).unwrap();
    assert_eq!(c.infer(&observation()).unwrap().actions.len(), 50);

    let (other, _) = server_certificate(None, &["localhost"]);
    let e = refused(&url, trust(None, Some(pin_of(&other))), None);
    assert_eq!(
        e,
        format!(
            "TLS: the server's certificate {} does not match the pinned {}",
            pin_of(&cert),
            pin_of(&other)
        )
    );
}

#[test]
fn a_ca_and_a_pin_together_must_both_hold() {
    let site = authority("site CA");
    let (cert, key) = server_certificate(Some(&site), &["localhost"]);
    let (server, _) = tls_server(&cert, &key, None);
    let url = format!("openpis://localhost:{}", server.addr().port());
    connect(&url, trust(Some(&site), Some(pin_of(&cert))), None).unwrap();
    let e = refused(
        &url,
        trust(Some(&authority("other")), Some(pin_of(&cert))),
        None,
    );
    assert!(e.contains("unknown issuer"), "{e}");
    let (other, _) = server_certificate(Some(&site), &["localhost"]);
    let e = refused(&url, trust(Some(&site), Some(pin_of(&other))), None);
    assert!(e.contains("does not match the pinned"), "{e}");
}

#[test]
fn a_plain_server_is_never_taken_for_tls() {
    let (server, _) = serve("plain", false, ServeConfig::default());
    let port = server.addr().port();
    let e = refused(
        &format!("openpis://127.0.0.1:{port}"),
        TlsOptions::default(),
        None,
    );
    assert_eq!(
        e,
        "TLS: 127.0.0.1 did not answer with TLS (a plain ws:// server?)"
    );
    let mut plain = client(&format!("openpi://127.0.0.1:{port}"));
    let e = plain
        .set_tls(trust(None, Some(CertificatePin([0; 32]))))
        .unwrap_err();
    assert!(
        e.to_string()
            .contains("needs an openpis:// or wss:// endpoint"),
        "{e}"
    );
}

/// An upgrade request with `authorization` and, in the same write, a small observation frame.
fn upgrade_with_an_observation(addr: std::net::SocketAddr, authorization: Option<&str>) -> String {
    let mut small = observation();
    small.ultrasound = None;
    small.side_camera = None;
    small.wrist_camera = None;
    let payload = openpi_wire::messages::encode_observation(&small, &Default::default()).unwrap();
    let mut bytes = format!(
        "GET / HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n{}\r\n",
        authorization.map_or(String::new(), |a| format!("Authorization: {a}\r\n"))
    )
    .into_bytes();
    // A masked binary frame (mask 0, so the payload stays as it is), 16-bit length.
    bytes.extend_from_slice(&[0x82, 0xfe]);
    bytes.extend_from_slice(&u16::try_from(payload.len()).unwrap().to_be_bytes());
    bytes.extend_from_slice(&[0; 4]);
    bytes.extend_from_slice(&payload);
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(std::time::Duration::from_secs(3)))
        .unwrap();
    s.write_all(&bytes).unwrap();
    let mut answer = Vec::new();
    let mut buf = [0u8; 1024];
    while !answer.windows(4).any(|w| w == b"\r\n\r\n") {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => answer.extend_from_slice(&buf[..n]),
        }
    }
    String::from_utf8_lossy(&answer).into_owned()
}

#[test]
fn a_missing_or_wrong_api_key_is_refused_before_the_policy_sees_anything() {
    let config = ServeConfig {
        api_key: Some("s3cret".into()),
        ..ServeConfig::default()
    };
    let (server, knobs) = serve("keyed", false, config);
    let url = server.url();
    assert_eq!(
        refused(&url, TlsOptions::default(), None),
        "the policy server requires an API key (HTTP 401) and none is configured"
    );
    assert_eq!(
        refused(&url, TlsOptions::default(), Some("guess")),
        "the policy server refused the API key (HTTP 401)"
    );
    for authorization in [
        None,
        Some("Api-Key guess"),
        Some("Api-Key s3cre"),
        Some("s3cret"),
    ] {
        let answer = upgrade_with_an_observation(server.addr(), authorization);
        assert!(
            answer.starts_with("HTTP/1.1 401"),
            "{authorization:?}: {answer}"
        );
    }
    assert_eq!(
        knobs.calls.load(Ordering::SeqCst),
        0,
        "the policy was reset or asked"
    );
    assert_eq!(server.requests(), 0);

    let answer = upgrade_with_an_observation(server.addr(), Some("Api-Key s3cret"));
    assert!(answer.starts_with("HTTP/1.1 101"), "{answer}");
    let mut c = connect(&url, TlsOptions::default(), Some("s3cret")).unwrap();
    c.infer(&observation()).unwrap();
    assert!(knobs.calls.load(Ordering::SeqCst) >= 2);
}

#[test]
fn api_keys_work_over_tls() {
    let (cert, key) = server_certificate(None, &["localhost"]);
    let (server, knobs) = tls_server(&cert, &key, Some("k3y"));
    let url = format!("openpis://localhost:{}", server.addr().port());
    let pinned = || trust(None, Some(pin_of(&cert)));
    assert_eq!(
        refused(&url, pinned(), Some("wrong")),
        "the policy server refused the API key (HTTP 401)"
    );
    assert_eq!(knobs.calls.load(Ordering::SeqCst), 0);
    let mut c = connect(&url, pinned(), Some("k3y")).unwrap();
    assert_eq!(c.infer(&observation()).unwrap().actions.len(), 50);
}

#[test]
fn a_tls_server_at_its_connection_limit_closes_instead_of_answering_in_plain_text() {
    let (cert, key) = server_certificate(None, &["localhost"]);
    let config = ServeConfig {
        tls: Some(tls::server_config(cert.as_bytes(), key.as_bytes()).unwrap()),
        max_connections: 1,
        ..ServeConfig::default()
    };
    let (server, _) = serve("capped", false, config);
    let url = format!("openpis://localhost:{}", server.addr().port());
    let _first = connect(&url, trust(None, Some(pin_of(&cert))), None).unwrap();
    let mut second = client(&url);
    second.set_tls(trust(None, Some(pin_of(&cert)))).unwrap();
    second.backoff.attempts = 1;
    let e = OpenpiClient::connect(second).err().expect("over the cap");
    assert!(
        e.to_string()
            .contains("closed the connection during the TLS handshake"),
        "{e}"
    );
}
