//! An openpi-compatible server for any [`Policy`] (`usvla policy serve`).
//!
//! Protocol, as the official openpi server speaks it: `GET /healthz` answers 200; a WebSocket
//! connection first receives the metadata map, then each binary observation message gets one
//! binary reply with `actions`, `policy_timing` and `server_timing` (`infer_ms`,
//! `prev_total_ms`). On any error the server sends a traceback-style text frame and closes with
//! code 1011. Each connection starts a new episode (`Policy::reset`); connections share one
//! policy, served one request at a time.
//!
//! With an API key, an upgrade request without `Authorization: Api-Key <key>` (compared in
//! constant time) is answered `401 Unauthorized` and closed: the policy is never reset and no
//! observation is read from that connection.

use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use policy_api::{ObservationKeys, Policy, PolicyError};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;
use tungstenite::handshake::machine::TryParse;
use tungstenite::handshake::server::{Request, create_response, write_response};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, Role, WebSocketConfig};
use tungstenite::{Message, WebSocket};

use crate::codec::{self, Dtype, Limits};
use crate::messages::{self, Timing};

/// Largest HTTP request head accepted before the upgrade.
const MAX_HEAD_BYTES: usize = 16 * 1024;
/// Rate the served observations are stamped at (the supervisor's tick rate), Hz.
const TICK_RATE_HZ: f64 = 15.0;

/// Server settings.
#[derive(Clone, Debug)]
pub struct ServeConfig {
    /// Wire names of the observation fields.
    pub keys: ObservationKeys,
    /// When set, clients must send `Authorization: Api-Key <key>`.
    pub api_key: Option<String>,
    /// Element type of the `actions` reply (`<f4` or `<f8`).
    pub reply_dtype: Dtype,
    /// Size limits on requests.
    pub limits: Limits,
    /// Time a client has to complete the HTTP upgrade.
    pub handshake_timeout: Duration,
    /// Serve `wss` with this TLS configuration (see [`crate::tls::server_config`]).
    pub tls: Option<Arc<rustls::ServerConfig>>,
    /// Connections served at once; further ones get `503 Service Unavailable` (with TLS: are
    /// closed).
    pub max_connections: usize,
}

impl Default for ServeConfig {
    /// US-VLA keys, no API key, `<f4` actions (as JAX servers send), 10 s handshake timeout,
    /// plain `ws`, 32 connections.
    fn default() -> Self {
        Self {
            keys: ObservationKeys::default(),
            api_key: None,
            reply_dtype: Dtype::F32,
            limits: Limits::default(),
            handshake_timeout: Duration::from_secs(10),
            tls: None,
            max_connections: 32,
        }
    }
}

struct Shared {
    policy: Mutex<Box<dyn Policy>>,
    config: ServeConfig,
    /// SHA-256 of the `Authorization` value required, `Api-Key <key>`.
    authorization: Option<[u8; 32]>,
    metadata: Vec<u8>,
    stop: AtomicBool,
    requests: AtomicU64,
    active: AtomicUsize,
}

/// A bound, not yet running server.
pub struct PolicyServer {
    listener: TcpListener,
    shared: Arc<Shared>,
}

impl PolicyServer {
    /// Binds `addr` (e.g. `0.0.0.0:8000`, or port 0 for any free port).
    pub fn bind(
        addr: impl ToSocketAddrs,
        policy: Box<dyn Policy>,
        config: ServeConfig,
    ) -> io::Result<Self> {
        let listener = TcpListener::bind(addr)?;
        let metadata = codec::pack(&messages::metadata_value(&policy.info(), &config.keys));
        let authorization = config
            .api_key
            .as_ref()
            .map(|key| Sha256::digest(format!("Api-Key {key}")).into());
        let shared = Arc::new(Shared {
            policy: Mutex::new(policy),
            config,
            authorization,
            metadata,
            stop: AtomicBool::new(false),
            requests: AtomicU64::new(0),
            active: AtomicUsize::new(0),
        });
        Ok(Self { listener, shared })
    }

    /// The address actually bound.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// Accepts connections until stopped, one thread per connection.
    pub fn run(self) -> io::Result<()> {
        for stream in self.listener.incoming() {
            if self.shared.stop.load(Ordering::SeqCst) {
                break;
            }
            match stream {
                Ok(mut stream) => {
                    let shared = Arc::clone(&self.shared);
                    if shared.active.fetch_add(1, Ordering::SeqCst) >= shared.config.max_connections
                    {
                        shared.active.fetch_sub(1, Ordering::SeqCst);
                        // A TLS client would take plain text for a broken server: it only
                        // sees the connection close.
                        if shared.config.tls.is_none() {
                            let _ = stream.set_write_timeout(Some(Duration::from_secs(1)));
                            let _ = stream.write_all(
                                b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n",
                            );
                        }
                        continue;
                    }
                    let peer = stream
                        .peer_addr()
                        .map(|a| a.to_string())
                        .unwrap_or_default();
                    let worker = Arc::clone(&shared);
                    let spawned = std::thread::Builder::new()
                        .name(format!("openpi-conn-{peer}"))
                        .spawn(move || {
                            if let Err(e) = handle(stream, &worker) {
                                tracing::debug!(%peer, error = %e, "connection ended");
                            }
                            worker.active.fetch_sub(1, Ordering::SeqCst);
                        });
                    if let Err(e) = spawned {
                        shared.active.fetch_sub(1, Ordering::SeqCst);
                        tracing::warn!(error = %e, "cannot start a connection thread");
                    }
                }
                Err(e) => tracing::warn!(error = %e, "accept failed"),
            }
        }
        Ok(())
    }

    /// Runs the server on a background thread.
    pub fn spawn(self) -> io::Result<ServerHandle> {
        let addr = self.local_addr()?;
        let shared = Arc::clone(&self.shared);
        let thread = std::thread::Builder::new()
            .name("openpi-server".into())
            .spawn(move || {
                if let Err(e) = self.run() {
                    tracing::error!(error = %e, "policy server stopped");
                }
            })?;
        Ok(ServerHandle {
            addr,
            shared,
            thread: Some(thread),
        })
    }
}

/// A server running on a background thread; stops when dropped.
pub struct ServerHandle {
    addr: SocketAddr,
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl ServerHandle {
    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `ws://127.0.0.1:PORT` (loopback) for this server.
    pub fn url(&self) -> String {
        format!("ws://127.0.0.1:{}", self.addr.port())
    }

    /// Replies built so far (counted just before each is sent).
    pub fn requests(&self) -> u64 {
        self.shared.requests.load(Ordering::SeqCst)
    }

    /// Stops accepting, lets open connections end, and joins the accept thread.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        // Wake the blocking accept.
        let _ = TcpStream::connect_timeout(
            &SocketAddr::from(([127, 0, 0, 1], self.addr.port())),
            Duration::from_secs(1),
        );
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

impl Drop for ServerHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// A server-side plain or TLS stream.
pub enum ServerStream {
    /// `ws`
    Plain(TcpStream),
    /// `wss`
    Tls(Box<rustls::StreamOwned<rustls::ServerConnection, TcpStream>>),
}

impl ServerStream {
    fn tcp(&self) -> &TcpStream {
        match self {
            ServerStream::Plain(s) => s,
            ServerStream::Tls(s) => s.get_ref(),
        }
    }
}

impl Read for ServerStream {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self {
            ServerStream::Plain(s) => s.read(buf),
            ServerStream::Tls(s) => s.read(buf),
        }
    }
}

impl Write for ServerStream {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        match self {
            ServerStream::Plain(s) => s.write(buf),
            ServerStream::Tls(s) => s.write(buf),
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        match self {
            ServerStream::Plain(s) => s.flush(),
            ServerStream::Tls(s) => s.flush(),
        }
    }
}

fn plain_response(stream: &mut ServerStream, status: &str, body: &str) -> io::Result<()> {
    let response = format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    stream.write_all(response.as_bytes())?;
    stream.flush()
}

fn is_timeout(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
    )
}

/// Reads the HTTP request head; answers `/healthz`, refuses bad requests, upgrades the rest.
fn handle(tcp: TcpStream, shared: &Shared) -> io::Result<()> {
    let _ = tcp.set_nodelay(true);
    tcp.set_read_timeout(Some(shared.config.handshake_timeout))?;
    tcp.set_write_timeout(Some(shared.config.handshake_timeout))?;
    let mut stream = match &shared.config.tls {
        Some(tls) => {
            let conn = rustls::ServerConnection::new(Arc::clone(tls)).map_err(io::Error::other)?;
            ServerStream::Tls(Box::new(rustls::StreamOwned::new(conn, tcp)))
        }
        None => ServerStream::Plain(tcp),
    };
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 4096];
    let (used, request) = loop {
        let n = stream.read(&mut buf)?;
        if n == 0 {
            return Ok(());
        }
        head.extend_from_slice(&buf[..n]);
        match Request::try_parse(&head) {
            Ok(Some(parsed)) => break parsed,
            Ok(None) if head.len() < MAX_HEAD_BYTES => {}
            Ok(None) => {
                return plain_response(
                    &mut stream,
                    "431 Request Header Fields Too Large",
                    "request head too large\n",
                );
            }
            Err(e) => return plain_response(&mut stream, "400 Bad Request", &format!("{e}\n")),
        }
    };
    if request.uri().path() == "/healthz" {
        return plain_response(&mut stream, "200 OK", "OK\n");
    }
    if let Some(expected) = &shared.authorization {
        let given = request
            .headers()
            .get("Authorization")
            .map(|v| Sha256::digest(v.as_bytes()));
        // Equal-length digests compared in constant time: the answer's timing tells nothing
        // about how much of a guessed key was right.
        let accepted = given.is_some_and(|given| bool::from(given.as_slice().ct_eq(expected)));
        if !accepted {
            tracing::warn!(
                peer = %stream.tcp().peer_addr().map(|a| a.to_string()).unwrap_or_default(),
                "refused a connection without the API key"
            );
            return plain_response(
                &mut stream,
                "401 Unauthorized",
                "missing or wrong API key\n",
            );
        }
    }
    let response = match create_response(&request) {
        Ok(r) => r,
        Err(e) => {
            return plain_response(
                &mut stream,
                "426 Upgrade Required",
                &format!("expected a WebSocket upgrade: {e}\n"),
            );
        }
    };
    let mut out = Vec::new();
    write_response(&mut out, &response).map_err(io::Error::other)?;
    stream.write_all(&out)?;
    stream.flush()?;
    let config = WebSocketConfig::default()
        .max_message_size(Some(shared.config.limits.max_message_bytes))
        .max_frame_size(Some(shared.config.limits.max_message_bytes));
    let rest = head[used..].to_vec();
    stream
        .tcp()
        .set_read_timeout(Some(Duration::from_millis(250)))?;
    stream
        .tcp()
        .set_write_timeout(Some(Duration::from_secs(30)))?;
    let mut socket = WebSocket::from_partially_read(stream, rest, Role::Server, Some(config));
    serve_connection(&mut socket, shared)
}

fn serve_connection(socket: &mut WebSocket<ServerStream>, shared: &Shared) -> io::Result<()> {
    let to_io = |e: tungstenite::Error| io::Error::other(e.to_string());
    socket
        .send(Message::Binary(shared.metadata.clone().into()))
        .map_err(to_io)?;
    if let Err(e) = lock(shared).reset() {
        return fail(socket, &format!("PolicyError: reset failed: {e}"));
    }
    let mut tick: u64 = 0;
    let mut prev_total_ms: Option<f64> = None;
    loop {
        let message = match socket.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Io(e)) if is_timeout(&e) => {
                if shared.stop.load(Ordering::SeqCst) {
                    let _ = socket.close(Some(CloseFrame {
                        code: CloseCode::Away,
                        reason: "server stopping".into(),
                    }));
                    let _ = socket.flush();
                    return Ok(());
                }
                continue;
            }
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                return Ok(());
            }
            Err(tungstenite::Error::Capacity(e)) => {
                return fail(socket, &format!("MessageTooLarge: {e}"));
            }
            Err(e) => return Err(to_io(e)),
        };
        let bytes = match message {
            Message::Binary(bytes) => bytes,
            Message::Text(_) => {
                return fail(
                    socket,
                    "ProtocolError: expected a binary msgpack frame, got a text frame",
                );
            }
            Message::Close(_) => {
                let _ = socket.flush();
                return Ok(());
            }
            _ => continue,
        };
        let start = Instant::now();
        let observation = codec::unpack(&bytes, &shared.config.limits).and_then(|value| {
            messages::decode_observation(
                &value,
                &shared.config.keys,
                tick,
                tick as f64 / TICK_RATE_HZ,
            )
        });
        let observation = match observation {
            Ok(o) => o,
            Err(e) => return fail(socket, &format!("ValueError: bad observation: {e}")),
        };
        let policy_start = Instant::now();
        let result = catch_unwind(AssertUnwindSafe(|| lock(shared).infer(&observation)));
        let policy_ms = policy_start.elapsed().as_secs_f64() * 1e3;
        let chunk = match result {
            Ok(Ok(chunk)) => chunk,
            Ok(Err(e)) => return fail(socket, &format!("{}: {e}", error_name(&e))),
            Err(_) => return fail(socket, "PanicException: the policy panicked"),
        };
        let timing = Timing {
            policy_infer_ms: Some(policy_ms),
            server_infer_ms: Some(start.elapsed().as_secs_f64() * 1e3),
            prev_total_ms,
        };
        let reply = match messages::encode_reply(&chunk.actions, shared.config.reply_dtype, &timing)
        {
            Ok(r) => r,
            Err(e) => return fail(socket, &format!("ValueError: cannot encode actions: {e}")),
        };
        shared.requests.fetch_add(1, Ordering::SeqCst);
        socket.send(Message::Binary(reply.into())).map_err(to_io)?;
        prev_total_ms = Some(start.elapsed().as_secs_f64() * 1e3);
        tick += 1;
    }
}

fn lock(shared: &Shared) -> std::sync::MutexGuard<'_, Box<dyn Policy>> {
    // A policy that panicked is still the only policy we have; the panic was reported.
    shared
        .policy
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn error_name(e: &PolicyError) -> &'static str {
    match e {
        PolicyError::Shape(_) => "ShapeError",
        PolicyError::NonFinite { .. } | PolicyError::Magnitude { .. } => "ValueError",
        PolicyError::Convention(_) => "ConventionError",
        PolicyError::Deadline { .. } => "TimeoutError",
        PolicyError::Failed(_) => "PolicyError",
    }
}

/// Sends a traceback-style text frame, then closes with 1011, as the openpi server does.
fn fail(socket: &mut WebSocket<ServerStream>, error: &str) -> io::Result<()> {
    tracing::warn!(%error, "policy request failed; closing the connection with 1011");
    let traceback = format!(
        "Traceback (most recent call last):\n  File \"usvla policy serve\", in infer\n{error}\n"
    );
    let _ = socket.send(Message::Text(traceback.into()));
    let _ = socket.close(Some(CloseFrame {
        code: CloseCode::Error,
        reason: "Internal server error. Traceback included in previous frame.".into(),
    }));
    // Wait briefly for the client's close acknowledgement.
    let until = Instant::now() + Duration::from_secs(1);
    while Instant::now() < until {
        match socket.read() {
            Ok(_) => {}
            Err(tungstenite::Error::Io(e)) if is_timeout(&e) => {}
            Err(_) => break,
        }
    }
    Ok(())
}
