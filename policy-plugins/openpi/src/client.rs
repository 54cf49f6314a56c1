//! The openpi client: a [`Policy`] that forwards observations to a remote openpi-compatible
//! server (the official openpi / US-VLA servers, or `usvla policy serve`).
//!
//! Each request has a deadline; a reply that misses it is an error and the connection is
//! dropped (a late reply can never be mistaken for the next one). The next request reconnects
//! with exponential backoff, and refuses a server whose metadata changed in between.
//!
//! An `openpis://` / `wss://` endpoint is only ever reached over TLS with its certificate
//! checked ([`crate::tls`]): a refused certificate or API key (HTTP 401) is a one-line error
//! that is not retried, and there is no fallback to plain.

use std::io;
use std::time::{Duration, Instant};

use policy_api::{
    ActionChunk, ActionConvention, ActionSpace, CertificatePin, Observation, ObservationKeys,
    PluginKind, PluginManifest, Policy, PolicyError, PolicyInfo, RotationConvention,
};
use rmpv::Value;
use thiserror::Error;
use tungstenite::client::IntoClientRequest;
use tungstenite::http::HeaderValue;
use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Message, WebSocket};

use crate::codec::{self, CodecError, Limits};
use crate::messages::{self, Reply, ServerMetadata, Timing};
use crate::tls::TlsOptions;
use crate::transport::{self, Endpoint, OpenError, Stream};

/// Retry policy for (re)connecting.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Backoff {
    /// Wait before the second attempt.
    pub initial: Duration,
    /// Longest wait between attempts.
    pub max: Duration,
    /// Attempts per (re)connection, at least one.
    pub attempts: u32,
}

impl Default for Backoff {
    /// 50 ms doubling to at most 2 s, five attempts.
    fn default() -> Self {
        Self {
            initial: Duration::from_millis(50),
            max: Duration::from_secs(2),
            attempts: 5,
        }
    }
}

/// How to reach and talk to a server.
#[derive(Clone, Debug)]
pub struct ClientConfig {
    /// Server address.
    pub endpoint: Endpoint,
    /// Sent as `Authorization: Api-Key <key>` when set.
    pub api_key: Option<String>,
    /// Wire names of the observation fields.
    pub keys: ObservationKeys,
    /// The convention the plugin declares for its actions.
    pub convention: ActionConvention,
    /// Rows per chunk the plugin declares.
    pub chunk_length: usize,
    /// Per-request deadline, from sending the observation to the decoded reply.
    pub deadline: Duration,
    /// Time allowed for one connection attempt (TCP, TLS, upgrade, metadata).
    pub connect_timeout: Duration,
    /// Reconnection policy.
    pub backoff: Backoff,
    /// Size limits on replies.
    pub limits: Limits,
    /// How a TLS server's certificate is checked ([`ClientConfig::set_tls`]).
    pub tls: TlsOptions,
    /// Name reported when the server does not name its policy.
    pub name: String,
    /// Weights hash declared by the manifest.
    pub weights_sha256: Option<String>,
}

impl ClientConfig {
    /// US-VLA defaults for a URL (`openpi://`, `openpis://`, `ws://`, `wss://`): default
    /// keys, 50 absolute roll-pitch-yaw poses per chunk, 1 s deadline, 5 s connect timeout,
    /// a TLS server checked against the Mozilla roots.
    pub fn new(url: &str) -> Result<Self, ClientError> {
        Ok(Self {
            endpoint: Endpoint::parse(url).map_err(ClientError::Endpoint)?,
            api_key: None,
            keys: ObservationKeys::default(),
            convention: ActionConvention {
                space: ActionSpace::AbsoluteTcpPose,
                rotation: RotationConvention::RollPitchYaw,
            },
            chunk_length: 50,
            deadline: Duration::from_secs(1),
            connect_timeout: Duration::from_secs(5),
            backoff: Backoff::default(),
            limits: Limits::default(),
            tls: TlsOptions::default(),
            name: "openpi".into(),
            weights_sha256: None,
        })
    }

    /// Sets how the server's certificate is checked; refused for a plain endpoint, which has
    /// no certificate to check.
    pub fn set_tls(&mut self, tls: TlsOptions) -> Result<(), ClientError> {
        if tls.is_configured() && !self.endpoint.secure {
            return Err(ClientError::Endpoint(format!(
                "{} is plain: a CA or a pin needs an openpis:// or wss:// endpoint",
                self.endpoint.url()
            )));
        }
        self.tls = tls;
        Ok(())
    }

    /// The configuration a manifest of kind `openpi` or `process` describes; the API key is
    /// read from the manifest's `api_key_env` variable, the CA file of `[tls]` is read here.
    pub fn from_manifest(manifest: &PluginManifest) -> Result<Self, ClientError> {
        if manifest.kind == PluginKind::Builtin {
            return Err(ClientError::Endpoint(
                "a builtin manifest has no endpoint".into(),
            ));
        }
        let url = manifest
            .endpoint
            .as_deref()
            .ok_or_else(|| ClientError::Endpoint("manifest has no endpoint".into()))?;
        let mut config = Self::new(url)?;
        if let Some(var) = &manifest.api_key_env {
            config.api_key = Some(std::env::var(var).map_err(|_| {
                ClientError::Endpoint(format!("API key variable {var} is not set"))
            })?);
        }
        if let Some(tls) = &manifest.tls {
            let options = TlsOptions::load(tls.ca_file.as_deref(), tls.pinned_sha256)
                .map_err(ClientError::Endpoint)?;
            config.set_tls(options)?;
        }
        config.keys = manifest.observation_keys.clone();
        config.convention = manifest.action;
        config.chunk_length = manifest.chunk_length;
        config.deadline = manifest.deadline();
        config.name = manifest.name.clone();
        config.weights_sha256 = manifest.weights_sha256.clone();
        Ok(config)
    }

    fn ws_config(&self) -> WebSocketConfig {
        WebSocketConfig::default()
            .max_message_size(Some(self.limits.max_message_bytes))
            .max_frame_size(Some(self.limits.max_message_bytes))
    }
}

/// Why the client could not get an answer; each displays as one line.
#[derive(Debug, Error)]
pub enum ClientError {
    /// The URL or key configuration is unusable.
    #[error("endpoint: {0}")]
    Endpoint(String),
    /// No connection could be made.
    #[error("cannot connect: {0}")]
    Connect(String),
    /// The TLS configuration or the server's certificate was refused.
    #[error("TLS: {0}")]
    Tls(String),
    /// The server answered the upgrade with 401 to the API key sent.
    #[error("the policy server refused the API key (HTTP 401)")]
    KeyRefused,
    /// The server answered the upgrade with 401 and no API key was configured.
    #[error("the policy server requires an API key (HTTP 401) and none is configured")]
    KeyRequired,
    /// The WebSocket upgrade failed or the server refused it.
    #[error("handshake failed: {0}")]
    Handshake(String),
    /// The server's metadata is unusable or contradicts the manifest.
    #[error("server metadata: {0}")]
    Metadata(String),
    /// The server's metadata changed across a reconnection: a different policy answered.
    #[error("server metadata changed on reconnect; refusing a different policy")]
    MetadataChanged,
    /// The server reported an error (traceback text frame); the last line of it.
    #[error("server error: {0}")]
    Server(String),
    /// The connection closed or broke.
    #[error("connection lost: {0}")]
    Closed(String),
    /// The reply could not be decoded.
    #[error("bad reply: {0}")]
    Codec(#[from] CodecError),
    /// No reply within the deadline.
    #[error("no reply within the {deadline_ms} ms deadline")]
    Deadline {
        /// The deadline, milliseconds.
        deadline_ms: u64,
    },
}

impl From<ClientError> for PolicyError {
    fn from(e: ClientError) -> Self {
        match e {
            ClientError::Deadline { deadline_ms } => PolicyError::Deadline { deadline_ms },
            other => PolicyError::Failed(other.to_string()),
        }
    }
}

/// A connected openpi client.
pub struct OpenpiClient {
    config: ClientConfig,
    socket: Option<WebSocket<Stream>>,
    metadata: Value,
    server: ServerMetadata,
    reconnects: u32,
    last_timing: Timing,
    last_server_error: Option<String>,
}

fn is_timeout(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
    )
}

impl OpenpiClient {
    /// Connects (with the configured backoff), reads the metadata and checks it against the
    /// declared convention and chunk length.
    pub fn connect(config: ClientConfig) -> Result<Self, ClientError> {
        let mut client = Self {
            config,
            socket: None,
            metadata: Value::Nil,
            server: ServerMetadata::default(),
            reconnects: 0,
            last_timing: Timing::default(),
            last_server_error: None,
        };
        let budget = client.config.connect_timeout * client.config.backoff.attempts.max(1)
            + client.config.backoff.max;
        let (socket, metadata) = client.open_with_backoff(Instant::now() + budget)?;
        let server = messages::parse_metadata(&metadata);
        if let Some(convention) = server.convention
            && convention != client.config.convention
        {
            return Err(ClientError::Metadata(format!(
                "server emits {:?}/{:?}, the plugin declares {:?}/{:?}",
                convention.space,
                convention.rotation,
                client.config.convention.space,
                client.config.convention.rotation
            )));
        }
        if let Some(length) = server.chunk_length
            && length != client.config.chunk_length
        {
            return Err(ClientError::Metadata(format!(
                "server sends chunks of {length}, the plugin declares {}",
                client.config.chunk_length
            )));
        }
        client.socket = Some(socket);
        client.metadata = metadata;
        client.server = server;
        Ok(client)
    }

    /// The metadata map the server sent on connect.
    pub fn metadata(&self) -> &Value {
        &self.metadata
    }

    /// The fields of the metadata this project understands.
    pub fn server_metadata(&self) -> &ServerMetadata {
        &self.server
    }

    /// The configuration in use.
    pub fn config(&self) -> &ClientConfig {
        &self.config
    }

    /// How many times the client reconnected.
    pub fn reconnects(&self) -> u32 {
        self.reconnects
    }

    /// Timings the server reported with the last reply.
    pub fn last_timing(&self) -> Timing {
        self.last_timing
    }

    /// The full text of the last server error frame (a traceback), for the audit log.
    pub fn last_server_error(&self) -> Option<&str> {
        self.last_server_error.as_deref()
    }

    /// True while a connection is open.
    pub fn is_connected(&self) -> bool {
        self.socket.is_some()
    }

    /// The pin of the certificate the TLS server presented on the open connection.
    pub fn server_certificate(&self) -> Option<CertificatePin> {
        self.socket.as_ref()?.get_ref().peer_certificate_pin()
    }

    /// `GET /healthz` on the server.
    pub fn health(&self) -> Result<(), ClientError> {
        transport::health_check(
            &self.config.endpoint,
            &self.config.tls,
            self.config.connect_timeout,
        )
        .map_err(ClientError::Connect)
    }

    fn open_once(&self, timeout: Duration) -> Result<(WebSocket<Stream>, Value), ClientError> {
        let deadline = Instant::now() + timeout;
        let left = || deadline.saturating_duration_since(Instant::now());
        let stream = transport::open(&self.config.endpoint, &self.config.tls, timeout).map_err(
            |e| match e {
                OpenError::Connect(reason) => ClientError::Connect(reason),
                OpenError::Tls(reason) => ClientError::Tls(reason),
            },
        )?;
        let _ = stream.set_read_timeout(Some(left()));
        let _ = stream.set_write_timeout(Some(left()));
        let mut request = self
            .config
            .endpoint
            .url()
            .into_client_request()
            .map_err(|e| ClientError::Endpoint(e.to_string()))?;
        if let Some(key) = &self.config.api_key {
            let value = HeaderValue::from_str(&format!("Api-Key {key}")).map_err(|_| {
                ClientError::Endpoint("the API key is not a valid header value".into())
            })?;
            request.headers_mut().insert("Authorization", value);
        }
        let (mut socket, _) =
            tungstenite::client::client_with_config(request, stream, Some(self.config.ws_config()))
                .map_err(|e| match e {
                    tungstenite::HandshakeError::Interrupted(_) => {
                        ClientError::Handshake("timed out".into())
                    }
                    tungstenite::HandshakeError::Failure(tungstenite::Error::Http(response))
                        if response.status() == tungstenite::http::StatusCode::UNAUTHORIZED =>
                    {
                        if self.config.api_key.is_some() {
                            ClientError::KeyRefused
                        } else {
                            ClientError::KeyRequired
                        }
                    }
                    tungstenite::HandshakeError::Failure(tungstenite::Error::Http(response)) => {
                        ClientError::Handshake(format!("server answered {}", response.status()))
                    }
                    // A reset or timeout during the upgrade is worth another attempt.
                    tungstenite::HandshakeError::Failure(tungstenite::Error::Io(e)) => {
                        ClientError::Connect(format!("during the upgrade: {e}"))
                    }
                    tungstenite::HandshakeError::Failure(e) => {
                        ClientError::Handshake(e.to_string())
                    }
                })?;
        loop {
            let _ = socket.get_ref().set_read_timeout(Some(left()));
            match socket.read() {
                Ok(Message::Binary(bytes)) => {
                    let metadata = codec::unpack(&bytes, &self.config.limits)
                        .map_err(|e| ClientError::Metadata(e.to_string()))?;
                    if !matches!(metadata, Value::Map(_)) {
                        return Err(ClientError::Metadata(format!(
                            "expected a map, got {}",
                            codec::kind(&metadata)
                        )));
                    }
                    return Ok((socket, metadata));
                }
                Ok(Message::Text(text)) => return Err(ClientError::Server(last_line(&text))),
                Ok(Message::Close(frame)) => {
                    return Err(ClientError::Closed(close_reason(frame.as_ref())));
                }
                Ok(_) => {}
                Err(tungstenite::Error::Io(e)) if is_timeout(&e) => {
                    return Err(ClientError::Metadata(
                        "no metadata within the connect timeout".into(),
                    ));
                }
                Err(e) => return Err(ClientError::Closed(e.to_string())),
            }
        }
    }

    fn open_with_backoff(
        &self,
        deadline: Instant,
    ) -> Result<(WebSocket<Stream>, Value), ClientError> {
        let backoff = self.config.backoff;
        let mut delay = backoff.initial;
        let mut last = ClientError::Connect("no attempt made".into());
        for attempt in 0..backoff.attempts.max(1) {
            if attempt > 0 {
                let left = deadline.saturating_duration_since(Instant::now());
                if left <= delay {
                    break;
                }
                std::thread::sleep(delay);
                delay = (delay * 2).min(backoff.max);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            match self.open_once(left.min(self.config.connect_timeout)) {
                Ok(open) => return Ok(open),
                // A server that refuses us or is broken will not change its mind.
                Err(
                    e @ (ClientError::Handshake(_)
                    | ClientError::KeyRefused
                    | ClientError::KeyRequired
                    | ClientError::Tls(_)
                    | ClientError::Metadata(_)
                    | ClientError::Endpoint(_)),
                ) => return Err(e),
                Err(e) => {
                    tracing::debug!(attempt, error = %e, "openpi connection attempt failed");
                    last = e;
                }
            }
        }
        Err(last)
    }

    fn ensure_connected(&mut self, deadline: Instant) -> Result<(), ClientError> {
        if self.socket.is_some() {
            return Ok(());
        }
        let (socket, metadata) = self.open_with_backoff(deadline)?;
        if metadata != self.metadata {
            return Err(ClientError::MetadataChanged);
        }
        self.reconnects += 1;
        tracing::info!(endpoint = %self.config.endpoint.url(), reconnects = self.reconnects, "reconnected to the policy server");
        self.socket = Some(socket);
        Ok(())
    }

    /// Sends one request message and waits for its reply map, within the deadline.
    pub fn request(&mut self, message: Vec<u8>) -> Result<Value, ClientError> {
        let message = tungstenite::Bytes::from(message);
        let deadline_ms = u64::try_from(self.config.deadline.as_millis()).unwrap_or(u64::MAX);
        let deadline = Instant::now() + self.config.deadline;
        let mut retried = false;
        loop {
            self.ensure_connected(deadline)?;
            match self.exchange(&message, deadline) {
                Ok(value) => return Ok(value),
                Err(e) => {
                    self.socket = None;
                    match e {
                        Exchange::Timeout => return Err(ClientError::Deadline { deadline_ms }),
                        // The server went away before answering (e.g. it restarted): one retry
                        // on a fresh connection if time remains.
                        Exchange::Broken(reason) if !retried && Instant::now() < deadline => {
                            tracing::warn!(%reason, "policy connection broke; reconnecting");
                            retried = true;
                        }
                        Exchange::Broken(reason) => return Err(ClientError::Closed(reason)),
                        Exchange::Failed(e) => return Err(e),
                    }
                }
            }
        }
    }

    fn exchange(
        &mut self,
        message: &tungstenite::Bytes,
        deadline: Instant,
    ) -> Result<Value, Exchange> {
        let limits = self.config.limits;
        let socket = self
            .socket
            .as_mut()
            .ok_or_else(|| Exchange::Broken("not connected".into()))?;
        let left = || deadline.saturating_duration_since(Instant::now());
        let io_error = |e: tungstenite::Error| match e {
            tungstenite::Error::Io(e) if is_timeout(&e) => Exchange::Timeout,
            tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed => {
                Exchange::Broken("closed".into())
            }
            tungstenite::Error::Io(e) => Exchange::Broken(e.to_string()),
            tungstenite::Error::Capacity(e) => {
                Exchange::Failed(ClientError::Codec(CodecError::Msgpack(e.to_string())))
            }
            other => Exchange::Broken(other.to_string()),
        };
        let _ = socket.get_ref().set_write_timeout(Some(left()));
        socket
            .send(Message::Binary(message.clone()))
            .map_err(io_error)?;
        loop {
            if left().is_zero() {
                return Err(Exchange::Timeout);
            }
            let _ = socket.get_ref().set_read_timeout(Some(left()));
            match socket.read().map_err(io_error)? {
                Message::Binary(bytes) => {
                    return codec::unpack(&bytes, &limits).map_err(|e| Exchange::Failed(e.into()));
                }
                Message::Text(text) => {
                    tracing::warn!(traceback = %text.as_str(), "policy server reported an error");
                    self.last_server_error = Some(text.to_string());
                    return Err(Exchange::Failed(ClientError::Server(last_line(&text))));
                }
                Message::Close(frame) => {
                    return Err(Exchange::Failed(ClientError::Closed(close_reason(
                        frame.as_ref(),
                    ))));
                }
                _ => {}
            }
        }
    }

    /// Sends an observation and decodes the reply.
    pub fn infer_reply(&mut self, observation: &Observation) -> Result<Reply, ClientError> {
        let message = messages::encode_observation(observation, &self.config.keys)?;
        let value = self.request(message)?;
        let reply = messages::decode_reply(&value)?;
        self.last_timing = reply.timing;
        Ok(reply)
    }
}

enum Exchange {
    Timeout,
    Broken(String),
    Failed(ClientError),
}

fn last_line(text: &str) -> String {
    let line = text
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("(empty error frame)")
        .trim();
    line.chars().take(500).collect()
}

fn close_reason(frame: Option<&tungstenite::protocol::CloseFrame>) -> String {
    match frame {
        Some(f) => format!(
            "server closed with code {} ({})",
            u16::from(f.code),
            f.reason.as_str()
        ),
        None => "server closed the connection".into(),
    }
}

impl Policy for OpenpiClient {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: self
                .server
                .name
                .clone()
                .unwrap_or_else(|| self.config.name.clone()),
            version: self
                .server
                .version
                .clone()
                .unwrap_or_else(|| "unknown".into()),
            convention: self.config.convention,
            chunk_length: self.config.chunk_length,
            weights_sha256: self
                .config
                .weights_sha256
                .clone()
                .or_else(|| self.server.weights_sha256.clone()),
        }
    }

    /// openpi has no reset message; a server starts a new episode per connection. Nothing to do.
    fn reset(&mut self) -> Result<(), PolicyError> {
        Ok(())
    }

    fn infer(&mut self, observation: &Observation) -> Result<ActionChunk, PolicyError> {
        let reply = self.infer_reply(observation)?;
        Ok(ActionChunk {
            observation_tick: observation.tick,
            convention: self.config.convention,
            actions: reply.actions,
        })
    }
}
