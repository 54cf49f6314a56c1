//! Endpoints, plain and TLS streams, and the `/healthz` check.

use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::Arc;
use std::time::{Duration, Instant};

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer, ServerName};

/// Where an openpi server listens: `ws://host:port/path` or `wss://host:port/path`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Endpoint {
    /// `wss` (TLS) rather than `ws`.
    pub secure: bool,
    /// Host name or address (IPv6 without brackets).
    pub host: String,
    /// TCP port.
    pub port: u16,
    /// Request path, starting with `/`.
    pub path: String,
}

impl Endpoint {
    /// Parses `ws://`, `wss://`, `openpi://` (plain, default port 8000) and `openpi+wss://`
    /// URLs. Ports default to 80 for `ws`, 443 for `wss` and 8000 for `openpi`.
    pub fn parse(url: &str) -> Result<Self, String> {
        let (secure, default_port, rest) = if let Some(r) = url.strip_prefix("wss://") {
            (true, 443, r)
        } else if let Some(r) = url.strip_prefix("ws://") {
            (false, 80, r)
        } else if let Some(r) = url.strip_prefix("openpi+wss://") {
            (true, 8000, r)
        } else if let Some(r) = url.strip_prefix("openpi://") {
            (false, 8000, r)
        } else {
            return Err(format!(
                "{url:?}: expected ws://, wss://, openpi:// or openpi+wss://"
            ));
        };
        let (authority, path) = match rest.find('/') {
            Some(i) => (&rest[..i], rest[i..].to_string()),
            None => (rest, "/".to_string()),
        };
        if authority.contains('@') {
            return Err(format!(
                "{url:?}: user info in the URL is not supported (use an API key)"
            ));
        }
        let (host, port) = if let Some(v6) = authority.strip_prefix('[') {
            let (host, after) = v6
                .split_once(']')
                .ok_or_else(|| format!("{url:?}: unclosed IPv6 bracket"))?;
            let port = match after.strip_prefix(':') {
                Some(p) => p
                    .parse()
                    .map_err(|_| format!("{url:?}: invalid port {p:?}"))?,
                None if after.is_empty() => default_port,
                None => return Err(format!("{url:?}: junk after the IPv6 address")),
            };
            (host.to_string(), port)
        } else {
            match authority.rsplit_once(':') {
                Some((h, p)) => (
                    h.to_string(),
                    p.parse()
                        .map_err(|_| format!("{url:?}: invalid port {p:?}"))?,
                ),
                None => (authority.to_string(), default_port),
            }
        };
        if host.is_empty() || host.chars().any(|c| c.is_whitespace() || c.is_control()) {
            return Err(format!("{url:?}: no valid host"));
        }
        if path.chars().any(|c| c.is_whitespace() || c.is_control()) {
            return Err(format!("{url:?}: invalid path"));
        }
        Ok(Self {
            secure,
            host,
            port,
            path,
        })
    }

    /// `host:port` with IPv6 hosts bracketed.
    pub fn authority(&self) -> String {
        if self.host.contains(':') {
            format!("[{}]:{}", self.host, self.port)
        } else {
            format!("{}:{}", self.host, self.port)
        }
    }

    /// The `ws://` or `wss://` URL.
    pub fn url(&self) -> String {
        format!(
            "{}://{}{}",
            if self.secure { "wss" } else { "ws" },
            self.authority(),
            self.path
        )
    }
}

/// TLS settings for `wss` endpoints.
#[derive(Clone, Debug, Default)]
pub struct TlsOptions {
    /// PEM certificates trusted in addition to the Mozilla roots (e.g. a site CA).
    pub extra_roots_pem: Option<Vec<u8>>,
}

/// A plain or TLS (rustls, ring provider) TCP stream.
pub enum Stream {
    /// `ws://`
    Plain(TcpStream),
    /// `wss://`
    Tls(Box<rustls::StreamOwned<rustls::ClientConnection, TcpStream>>),
}

impl Stream {
    fn tcp(&self) -> &TcpStream {
        match self {
            Stream::Plain(s) => s,
            Stream::Tls(s) => s.get_ref(),
        }
    }

    /// Sets the read timeout of the underlying socket (`None` blocks).
    pub fn set_read_timeout(&self, timeout: Option<Duration>) -> io::Result<()> {
        self.tcp()
            .set_read_timeout(timeout.map(|t| t.max(Duration::from_millis(1))))
    }

    /// Sets the write timeout of the underlying socket (`None` blocks).
    pub fn set_write_timeout(&self, timeout: Option<Duration>) -> io::Result<()> {
        self.tcp()
            .set_write_timeout(timeout.map(|t| t.max(Duration::from_millis(1))))
    }
}

impl Read for Stream {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self {
            Stream::Plain(s) => s.read(buf),
            Stream::Tls(s) => s.read(buf),
        }
    }
}

impl Write for Stream {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        match self {
            Stream::Plain(s) => s.write(buf),
            Stream::Tls(s) => s.write(buf),
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        match self {
            Stream::Plain(s) => s.flush(),
            Stream::Tls(s) => s.flush(),
        }
    }
}

/// The rustls client configuration: ring provider, Mozilla roots plus any extra roots.
pub fn tls_client_config(options: &TlsOptions) -> Result<Arc<rustls::ClientConfig>, String> {
    let mut roots = rustls::RootCertStore {
        roots: webpki_roots::TLS_SERVER_ROOTS.to_vec(),
    };
    if let Some(pem) = &options.extra_roots_pem {
        let mut added = 0;
        for cert in CertificateDer::pem_slice_iter(pem) {
            let cert = cert.map_err(|e| format!("extra TLS roots: {e}"))?;
            roots
                .add(cert)
                .map_err(|e| format!("extra TLS roots: {e}"))?;
            added += 1;
        }
        if added == 0 {
            return Err("extra TLS roots: no certificate in the PEM data".into());
        }
    }
    let config = rustls::ClientConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| format!("TLS configuration: {e}"))?
        .with_root_certificates(roots)
        .with_no_client_auth();
    Ok(Arc::new(config))
}

/// The ring crypto provider (lean builds: no aws-lc-rs C build). rustls 0.23.48 deprecates it
/// only because ring lacks post-quantum key exchange.
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    #[allow(deprecated)]
    Arc::new(rustls::crypto::ring::default_provider())
}

/// A rustls server configuration from a PEM certificate chain and a PEM private key.
pub fn tls_server_config(
    cert_chain_pem: &[u8],
    key_pem: &[u8],
) -> Result<Arc<rustls::ServerConfig>, String> {
    let certs = CertificateDer::pem_slice_iter(cert_chain_pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| format!("TLS certificate: {e}"))?;
    if certs.is_empty() {
        return Err("TLS certificate: no certificate in the PEM data".into());
    }
    let key = PrivateKeyDer::from_pem_slice(key_pem).map_err(|e| format!("TLS key: {e}"))?;
    let config = rustls::ServerConfig::builder_with_provider(provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| format!("TLS configuration: {e}"))?
        .with_no_client_auth()
        .with_single_cert(certs, key)
        .map_err(|e| format!("TLS certificate and key: {e}"))?;
    Ok(Arc::new(config))
}

/// Opens a TCP (and for `wss` a TLS) connection within `timeout`.
pub fn open(endpoint: &Endpoint, tls: &TlsOptions, timeout: Duration) -> Result<Stream, String> {
    let deadline = Instant::now() + timeout;
    let addrs: Vec<SocketAddr> = (endpoint.host.as_str(), endpoint.port)
        .to_socket_addrs()
        .map_err(|e| format!("cannot resolve {}: {e}", endpoint.authority()))?
        .collect();
    let mut last = format!("{} resolves to no address", endpoint.authority());
    for addr in addrs {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            last = format!("connect to {} timed out", endpoint.authority());
            break;
        }
        match TcpStream::connect_timeout(&addr, left) {
            Ok(tcp) => {
                let _ = tcp.set_nodelay(true);
                if !endpoint.secure {
                    return Ok(Stream::Plain(tcp));
                }
                let config = tls_client_config(tls)?;
                let name = ServerName::try_from(endpoint.host.clone())
                    .map_err(|e| format!("TLS server name {:?}: {e}", endpoint.host))?;
                let conn =
                    rustls::ClientConnection::new(config, name).map_err(|e| format!("TLS: {e}"))?;
                return Ok(Stream::Tls(Box::new(rustls::StreamOwned::new(conn, tcp))));
            }
            Err(e) => last = format!("cannot connect to {addr}: {e}"),
        }
    }
    Err(last)
}

/// `GET /healthz` on the endpoint's host and port: `Ok` on status 200, else the reason.
pub fn health_check(
    endpoint: &Endpoint,
    tls: &TlsOptions,
    timeout: Duration,
) -> Result<(), String> {
    let deadline = Instant::now() + timeout;
    let mut stream = open(endpoint, tls, timeout)?;
    let left = || deadline.saturating_duration_since(Instant::now());
    stream
        .set_write_timeout(Some(left()))
        .map_err(|e| e.to_string())?;
    let request = format!(
        "GET /healthz HTTP/1.1\r\nHost: {}\r\nConnection: close\r\n\r\n",
        endpoint.authority()
    );
    stream
        .write_all(request.as_bytes())
        .map_err(|e| format!("health check: {e}"))?;
    stream.flush().map_err(|e| format!("health check: {e}"))?;
    let mut head = Vec::new();
    let mut byte = [0u8; 256];
    while !head.windows(2).any(|w| w == b"\r\n") {
        if left().is_zero() {
            return Err("health check timed out".into());
        }
        stream
            .set_read_timeout(Some(left()))
            .map_err(|e| e.to_string())?;
        match stream.read(&mut byte) {
            Ok(0) => break,
            Ok(n) => head.extend_from_slice(&byte[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                return Err("health check timed out".into());
            }
            Err(e) => return Err(format!("health check: {e}")),
        }
        if head.len() > 4096 {
            break;
        }
    }
    let line = String::from_utf8_lossy(&head);
    let status_line = line.lines().next().unwrap_or("").trim().to_string();
    let status = status_line.split_whitespace().nth(1).unwrap_or("");
    if status == "200" {
        Ok(())
    } else if status_line.is_empty() {
        Err("health check: empty answer".into())
    } else {
        Err(format!("health check answered {status_line:?}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn endpoints_parse() {
        let e = Endpoint::parse("openpi://gpu-box:8123").unwrap();
        assert_eq!(
            (e.secure, e.host.as_str(), e.port, e.path.as_str()),
            (false, "gpu-box", 8123, "/")
        );
        assert_eq!(Endpoint::parse("openpi://gpu-box").unwrap().port, 8000);
        let e = Endpoint::parse("wss://[::1]/policy").unwrap();
        assert_eq!(
            (e.secure, e.host.as_str(), e.port, e.path.as_str()),
            (true, "::1", 443, "/policy")
        );
        assert_eq!(e.url(), "wss://[::1]:443/policy");
        assert_eq!(
            Endpoint::parse("openpi+wss://h:9").unwrap().url(),
            "wss://h:9/"
        );
        for bad in [
            "http://x",
            "ws://",
            "ws://h:x",
            "ws://h:70000",
            "ws://u@h",
            "ws://[::1",
            "ws://h /a",
        ] {
            assert!(Endpoint::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn extra_roots_must_hold_a_certificate() {
        assert!(tls_client_config(&TlsOptions::default()).is_ok());
        let e = tls_client_config(&TlsOptions {
            extra_roots_pem: Some(b"not pem".to_vec()),
        })
        .unwrap_err();
        assert!(e.contains("no certificate"), "{e}");
    }

    proptest! {
        #[test]
        fn arbitrary_urls_never_panic(url in "\\PC{0,60}", tail in "\\PC{0,30}") {
            let _ = Endpoint::parse(&url);
            let _ = Endpoint::parse(&format!("ws://{tail}"));
            let _ = Endpoint::parse(&format!("wss://[{tail}"));
        }
    }
}
