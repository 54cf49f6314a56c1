//! Endpoints, plain and TLS streams, and the `/healthz` check.

use std::io::{self, Read, Write};
use std::net::{IpAddr, SocketAddr, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use policy_api::CertificatePin;
use policy_api::manifest::ENDPOINT_SCHEMES;
use rustls::pki_types::ServerName;
use thiserror::Error;

use crate::tls::{self, TlsOptions};

/// Where an openpi server listens: `ws://host:port/path` or `wss://host:port/path`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Endpoint {
    /// `wss` (TLS) rather than `ws`.
    pub secure: bool,
    /// Host name (lower case) or address (IPv6 without brackets).
    pub host: String,
    /// TCP port.
    pub port: u16,
    /// Request path, starting with `/`.
    pub path: String,
}

impl Endpoint {
    /// True when `spec` starts with one of the endpoint schemes (a remote policy).
    pub fn is_url(spec: &str) -> bool {
        ENDPOINT_SCHEMES
            .iter()
            .any(|(scheme, _)| spec.starts_with(scheme))
    }

    /// Parses `openpi://` (plain) and `openpis://` (TLS) URLs, default port 8000, and `ws://`
    /// (port 80) and `wss://` (port 443); `openpi+wss://` is read as `openpis://`.
    pub fn parse(url: &str) -> Result<Self, String> {
        let (scheme, secure) = ENDPOINT_SCHEMES
            .iter()
            .find(|(scheme, _)| url.starts_with(scheme))
            .ok_or_else(|| format!("{url:?}: expected openpi://, openpis://, ws:// or wss://"))?;
        let rest = &url[scheme.len()..];
        let default_port = match *scheme {
            "ws://" => 80,
            "wss://" => 443,
            _ => 8000,
        };
        let secure = *secure;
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
            host: host.to_ascii_lowercase(),
            port,
            path,
        })
    }

    /// True when the host is this machine (`localhost` or a loopback address), so nothing sent
    /// there crosses a network.
    pub fn is_loopback(&self) -> bool {
        is_loopback_host(&self.host)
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

/// `localhost`, or an address in 127.0.0.0/8 or `::1` (names are not resolved).
pub fn is_loopback_host(host: &str) -> bool {
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host.eq_ignore_ascii_case("localhost")
        || host.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// Why a connection could not be opened.
#[derive(Debug, Error)]
pub enum OpenError {
    /// No TCP connection, or it broke during the TLS handshake (worth another attempt).
    #[error("{0}")]
    Connect(String),
    /// The TLS configuration or the server's certificate was refused (another attempt cannot
    /// help, and the client never falls back to plain).
    #[error("TLS: {0}")]
    Tls(String),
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

    /// The pin of the certificate a TLS server presented (`None` for plain streams).
    pub fn peer_certificate_pin(&self) -> Option<CertificatePin> {
        match self {
            Stream::Plain(_) => None,
            Stream::Tls(s) => s
                .conn
                .peer_certificates()
                .and_then(|chain| chain.first())
                .map(|cert| tls::certificate_pin(cert)),
        }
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

/// Opens a TCP connection within `timeout` and, for `wss`, completes the TLS handshake (the
/// server's certificate checked as `tls` says) before anything is sent.
pub fn open(endpoint: &Endpoint, tls: &TlsOptions, timeout: Duration) -> Result<Stream, OpenError> {
    let deadline = Instant::now() + timeout;
    let addrs: Vec<SocketAddr> = (endpoint.host.as_str(), endpoint.port)
        .to_socket_addrs()
        .map_err(|e| OpenError::Connect(format!("cannot resolve {}: {e}", endpoint.authority())))?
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
                return handshake(endpoint, tls, tcp, deadline);
            }
            Err(e) => last = format!("cannot connect to {addr}: {e}"),
        }
    }
    Err(OpenError::Connect(last))
}

/// The TLS handshake on a fresh TCP connection, within `deadline`.
fn handshake(
    endpoint: &Endpoint,
    options: &TlsOptions,
    mut tcp: TcpStream,
    deadline: Instant,
) -> Result<Stream, OpenError> {
    let config = tls::client_config(options).map_err(OpenError::Tls)?;
    let name = ServerName::try_from(endpoint.host.clone())
        .map_err(|e| OpenError::Tls(format!("server name {:?}: {e}", endpoint.host)))?;
    let mut conn =
        rustls::ClientConnection::new(config, name).map_err(|e| OpenError::Tls(e.to_string()))?;
    while conn.is_handshaking() {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(OpenError::Connect(format!(
                "TLS handshake with {} timed out",
                endpoint.authority()
            )));
        }
        let left = Some(left.max(Duration::from_millis(1)));
        let _ = tcp.set_read_timeout(left);
        let _ = tcp.set_write_timeout(left);
        if let Err(e) = conn.complete_io(&mut tcp) {
            let refusal = e
                .get_ref()
                .and_then(|inner| inner.downcast_ref::<rustls::Error>());
            return Err(match refusal {
                Some(refusal) => OpenError::Tls(tls::describe_handshake_error(
                    refusal,
                    options,
                    &endpoint.host,
                )),
                // A server that closes with the client's hello unread resets the connection
                // instead of ending it: the same refusal.
                None if matches!(
                    e.kind(),
                    io::ErrorKind::UnexpectedEof | io::ErrorKind::ConnectionReset
                ) =>
                {
                    OpenError::Connect(format!(
                        "{} closed the connection during the TLS handshake (a plain ws:// server, \
                     or one at its connection limit?)",
                        endpoint.authority()
                    ))
                }
                None => {
                    OpenError::Connect(format!("TLS handshake with {}: {e}", endpoint.authority()))
                }
            });
        }
    }
    Ok(Stream::Tls(Box::new(rustls::StreamOwned::new(conn, tcp))))
}

/// `GET /healthz` on the endpoint's host and port: `Ok` on status 200, else the reason.
pub fn health_check(
    endpoint: &Endpoint,
    tls: &TlsOptions,
    timeout: Duration,
) -> Result<(), String> {
    let deadline = Instant::now() + timeout;
    let mut stream = open(endpoint, tls, timeout).map_err(|e| e.to_string())?;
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
        let e = Endpoint::parse("openpis://GPU-Box").unwrap();
        assert_eq!((e.secure, e.host.as_str(), e.port), (true, "gpu-box", 8000));
        assert_eq!(e, Endpoint::parse("wss://gpu-box:8000/").unwrap());
        assert!(Endpoint::is_url("openpis://x") && !Endpoint::is_url("manifest:x"));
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
    fn loopback_is_localhost_and_loopback_addresses_only() {
        for host in [
            "localhost",
            "LOCALHOST",
            "127.0.0.1",
            "127.3.2.1",
            "::1",
            "[::1]",
        ] {
            assert!(is_loopback_host(host), "{host}");
        }
        for host in [
            "gpu-box",
            "0.0.0.0",
            "::",
            "10.0.0.1",
            "localhost.example.org",
        ] {
            assert!(!is_loopback_host(host), "{host}");
        }
        assert!(
            Endpoint::parse("openpi://[::1]:8000")
                .unwrap()
                .is_loopback()
        );
        assert!(!Endpoint::parse("openpis://gpu-box").unwrap().is_loopback());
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
