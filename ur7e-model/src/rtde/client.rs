//! RTDE client over a TCP socket: version negotiation (v2, falling back to v1), controller
//! version, output and input recipes, start and pause, data packages and text messages.
//!
//! Reconnect policy: a connection that fails (closed, stalled, garbage) is never reused for
//! control; [`RtdeClient::reconnect`] opens a fresh socket and replays the same negotiation and
//! recipes, and the caller (the driver) decides whether motion may resume (it never resumes
//! motion on its own).

use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::time::Duration;

use super::protocol::{
    ClientMessage, FieldType, MessageLevel, PacketReader, RtdeError, ServerMessage, SetupEntry,
    TextMessage, Value, decode_values, encode_values, write_packet,
};

/// The controller's software version.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ControllerVersion {
    /// Major (5 for e-Series).
    pub major: u32,
    /// Minor.
    pub minor: u32,
    /// Bugfix.
    pub bugfix: u32,
    /// Build.
    pub build: u32,
}

/// A negotiated recipe.
#[derive(Clone, Debug, PartialEq)]
pub struct Recipe {
    /// Recipe id (v1 outputs: 0).
    pub id: u8,
    /// Variable names in order.
    pub names: Vec<String>,
    /// Their types.
    pub types: Vec<FieldType>,
}

impl Recipe {
    /// Index of a variable.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }

    /// Payload size of one data package.
    pub fn payload_len(&self) -> usize {
        self.types.iter().map(|t| t.size()).sum()
    }
}

/// Something the robot sent once the stream is running.
#[derive(Clone, Debug, PartialEq)]
pub enum Incoming {
    /// An output data package, decoded with its recipe.
    Data {
        /// Recipe id.
        recipe_id: u8,
        /// Values in recipe order.
        values: Vec<Value>,
    },
    /// A text message.
    Text(TextMessage),
}

/// Connection options.
#[derive(Clone, Debug)]
pub struct ClientOptions {
    /// Connect timeout.
    pub connect_timeout: Duration,
    /// Read timeout for each packet; a silent robot gives [`RtdeError::Timeout`].
    pub read_timeout: Duration,
}

impl Default for ClientOptions {
    fn default() -> Self {
        Self {
            connect_timeout: Duration::from_secs(2),
            read_timeout: Duration::from_secs(1),
        }
    }
}

/// An RTDE client.
pub struct RtdeClient {
    addr: SocketAddr,
    options: ClientOptions,
    reader: PacketReader<TcpStream>,
    writer: TcpStream,
    version: u16,
    outputs: Vec<Recipe>,
    inputs: Vec<Recipe>,
    output_frequency_hz: f64,
    texts: Vec<TextMessage>,
    started: bool,
}

fn first_addr(addr: impl ToSocketAddrs) -> Result<SocketAddr, RtdeError> {
    addr.to_socket_addrs()?.next().ok_or_else(|| {
        RtdeError::Io(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "address resolves to nothing",
        ))
    })
}

impl RtdeClient {
    /// Open a socket (no negotiation yet).
    pub fn connect(addr: impl ToSocketAddrs, options: ClientOptions) -> Result<Self, RtdeError> {
        let addr = first_addr(addr)?;
        let stream = TcpStream::connect_timeout(&addr, options.connect_timeout)?;
        stream.set_nodelay(true)?;
        stream.set_read_timeout(Some(options.read_timeout))?;
        stream.set_write_timeout(Some(options.read_timeout))?;
        let writer = stream.try_clone()?;
        Ok(Self {
            addr,
            options,
            reader: PacketReader::new(stream),
            writer,
            version: 1,
            outputs: Vec::new(),
            inputs: Vec::new(),
            output_frequency_hz: 125.0,
            texts: Vec::new(),
            started: false,
        })
    }

    /// Connect and negotiate the protocol version (v2, else v1).
    pub fn connect_negotiated(
        addr: impl ToSocketAddrs,
        options: ClientOptions,
    ) -> Result<Self, RtdeError> {
        let mut c = Self::connect(addr, options)?;
        c.negotiate_protocol()?;
        Ok(c)
    }

    /// Change the read timeout (the driver uses the stale-state limit once streaming).
    pub fn set_read_timeout(&mut self, timeout: Duration) -> Result<(), RtdeError> {
        self.options.read_timeout = timeout;
        self.reader.get_ref().set_read_timeout(Some(timeout))?;
        Ok(())
    }

    /// Protocol version in use.
    pub fn protocol_version(&self) -> u16 {
        self.version
    }

    /// The output recipes set up so far.
    pub fn output_recipes(&self) -> &[Recipe] {
        &self.outputs
    }

    /// Input recipes set up so far.
    pub fn input_recipes(&self) -> &[Recipe] {
        &self.inputs
    }

    /// Text messages received while waiting for answers (drained).
    pub fn take_texts(&mut self) -> Vec<TextMessage> {
        std::mem::take(&mut self.texts)
    }

    fn send(&mut self, m: &ClientMessage) -> Result<(), RtdeError> {
        let (k, p) = m.encode(self.version);
        write_packet(&mut self.writer, k, &p)
    }

    fn recv(&mut self) -> Result<ServerMessage, RtdeError> {
        let (k, p) = self.reader.read_packet(self.options.read_timeout)?;
        ServerMessage::decode(k, &p, self.version)
    }

    /// Wait for the answer to a request of type `kind`, keeping text messages and skipping data
    /// packages that were already in flight.
    fn answer(&mut self, kind: u8) -> Result<ServerMessage, RtdeError> {
        for _ in 0..10_000 {
            let (k, p) = self.reader.read_packet(self.options.read_timeout)?;
            let m = ServerMessage::decode(k, &p, self.version)?;
            match m {
                ServerMessage::Text(t) => {
                    if t.level == MessageLevel::Exception || t.level == MessageLevel::Error {
                        tracing::warn!(message = %t.message, source = %t.source, "RTDE text message");
                    }
                    self.texts.push(t);
                }
                ServerMessage::Data { .. } if k != kind => {}
                other if k == kind => return Ok(other),
                other => {
                    return Err(RtdeError::Unexpected(format!(
                        "{other:?} while waiting for {:?}",
                        kind as char
                    )));
                }
            }
        }
        Err(RtdeError::Unexpected(format!(
            "no answer of type {:?} among 10000 packets",
            kind as char
        )))
    }

    /// Ask for protocol v2, falling back to v1 when the robot refuses.
    pub fn negotiate_protocol(&mut self) -> Result<u16, RtdeError> {
        for v in [2u16, 1] {
            self.send(&ClientMessage::RequestProtocolVersion(v))?;
            match self.answer(super::protocol::kind::REQUEST_PROTOCOL_VERSION)? {
                ServerMessage::ProtocolVersionAccepted(true) => {
                    self.version = v;
                    return Ok(v);
                }
                ServerMessage::ProtocolVersionAccepted(false) => {}
                other => return Err(RtdeError::Unexpected(format!("{other:?}"))),
            }
        }
        Err(RtdeError::Refused(
            "robot accepts neither protocol version 2 nor 1".into(),
        ))
    }

    /// The controller's software version.
    pub fn controller_version(&mut self) -> Result<ControllerVersion, RtdeError> {
        self.send(&ClientMessage::GetControllerVersion)?;
        match self.answer(super::protocol::kind::GET_URCONTROL_VERSION)? {
            ServerMessage::ControllerVersion {
                major,
                minor,
                bugfix,
                build,
            } => Ok(ControllerVersion {
                major,
                minor,
                bugfix,
                build,
            }),
            other => Err(RtdeError::Unexpected(format!("{other:?}"))),
        }
    }

    fn check_entries(
        names: &[String],
        entries: &[SetupEntry],
    ) -> Result<Vec<FieldType>, RtdeError> {
        if entries.len() != names.len() {
            return Err(RtdeError::Unexpected(format!(
                "asked for {} variables, got {} types",
                names.len(),
                entries.len()
            )));
        }
        let pick = |want: &SetupEntry| {
            names
                .iter()
                .zip(entries)
                .filter(|(_, e)| *e == want)
                .map(|(n, _)| n.as_str())
                .collect::<Vec<_>>()
                .join(",")
        };
        let missing = pick(&SetupEntry::NotFound);
        if !missing.is_empty() {
            return Err(RtdeError::NotFound(missing));
        }
        let in_use = pick(&SetupEntry::InUse);
        if !in_use.is_empty() {
            return Err(RtdeError::InUse(in_use));
        }
        Ok(entries
            .iter()
            .filter_map(|e| match e {
                SetupEntry::Type(t) => Some(*t),
                _ => None,
            })
            .collect())
    }

    /// Set up an output recipe at `frequency_hz` (v2; v1 streams at 125 Hz).
    pub fn setup_outputs(
        &mut self,
        names: &[&str],
        frequency_hz: f64,
    ) -> Result<Recipe, RtdeError> {
        let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
        self.output_frequency_hz = frequency_hz;
        self.send(&ClientMessage::SetupOutputs {
            frequency_hz: Some(frequency_hz),
            names: names.clone(),
        })?;
        match self.answer(super::protocol::kind::SETUP_OUTPUTS)? {
            ServerMessage::OutputsSetup { recipe_id, entries } => {
                let types = Self::check_entries(&names, &entries)?;
                let recipe = Recipe {
                    id: recipe_id.unwrap_or(0),
                    names,
                    types,
                };
                self.outputs.retain(|r| r.id != recipe.id);
                self.outputs.push(recipe.clone());
                Ok(recipe)
            }
            other => Err(RtdeError::Unexpected(format!("{other:?}"))),
        }
    }

    /// Set up an input recipe.
    pub fn setup_inputs(&mut self, names: &[&str]) -> Result<Recipe, RtdeError> {
        let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
        self.send(&ClientMessage::SetupInputs(names.clone()))?;
        match self.answer(super::protocol::kind::SETUP_INPUTS)? {
            ServerMessage::InputsSetup { recipe_id, entries } => {
                let types = Self::check_entries(&names, &entries)?;
                if recipe_id == 0 {
                    return Err(RtdeError::Refused("input recipe id 0".into()));
                }
                let recipe = Recipe {
                    id: recipe_id,
                    names,
                    types,
                };
                self.inputs.retain(|r| r.id != recipe.id);
                self.inputs.push(recipe.clone());
                Ok(recipe)
            }
            other => Err(RtdeError::Unexpected(format!("{other:?}"))),
        }
    }

    /// Start the output stream.
    pub fn start(&mut self) -> Result<(), RtdeError> {
        self.send(&ClientMessage::Start)?;
        match self.answer(super::protocol::kind::START)? {
            ServerMessage::StartAccepted(true) => {
                self.started = true;
                Ok(())
            }
            ServerMessage::StartAccepted(false) => Err(RtdeError::Refused("start".into())),
            other => Err(RtdeError::Unexpected(format!("{other:?}"))),
        }
    }

    /// Pause the output stream.
    pub fn pause(&mut self) -> Result<(), RtdeError> {
        self.send(&ClientMessage::Pause)?;
        match self.answer(super::protocol::kind::PAUSE)? {
            ServerMessage::PauseAccepted(true) => {
                self.started = false;
                Ok(())
            }
            ServerMessage::PauseAccepted(false) => Err(RtdeError::Refused("pause".into())),
            other => Err(RtdeError::Unexpected(format!("{other:?}"))),
        }
    }

    /// Send a text message to the robot's log (v2 only).
    pub fn send_text(
        &mut self,
        level: MessageLevel,
        message: &str,
        source: &str,
    ) -> Result<(), RtdeError> {
        if self.version < 2 {
            return Err(RtdeError::Refused(
                "text messages to the robot need protocol v2".into(),
            ));
        }
        self.send(&ClientMessage::Text(TextMessage {
            level,
            message: message.into(),
            source: source.into(),
        }))
    }

    /// Send one input data package for `recipe`.
    pub fn send_inputs(&mut self, recipe: &Recipe, values: &[Value]) -> Result<(), RtdeError> {
        let mut payload = Vec::with_capacity(recipe.payload_len());
        encode_values(&recipe.types, values, &mut payload)?;
        let recipe_id = (self.version >= 2).then_some(recipe.id);
        self.send(&ClientMessage::Data { recipe_id, payload })
    }

    /// Receive the next data package or text message.
    pub fn receive(&mut self) -> Result<Incoming, RtdeError> {
        match self.recv()? {
            ServerMessage::Data { recipe_id, payload } => {
                let id = recipe_id.unwrap_or(0);
                let recipe = if self.version >= 2 {
                    self.outputs.iter().find(|r| r.id == id)
                } else {
                    self.outputs.last()
                }
                .ok_or_else(|| {
                    RtdeError::Unexpected(format!("data package for unknown recipe {id}"))
                })?;
                let values = decode_values(id, &recipe.types, &payload)?;
                Ok(Incoming::Data {
                    recipe_id: id,
                    values,
                })
            }
            ServerMessage::Text(t) => Ok(Incoming::Text(t)),
            other => Err(RtdeError::Unexpected(format!(
                "{other:?} in the data stream"
            ))),
        }
    }

    /// Receive until a data package arrives, collecting text messages (see [`Self::take_texts`]).
    pub fn receive_data(&mut self) -> Result<(u8, Vec<Value>), RtdeError> {
        loop {
            match self.receive()? {
                Incoming::Data { recipe_id, values } => return Ok((recipe_id, values)),
                Incoming::Text(t) => self.texts.push(t),
            }
        }
    }

    /// Open a fresh connection to the same robot and replay negotiation, recipes and start.
    /// The old socket is closed first; input registers it held may stay `IN_USE` until the
    /// robot notices, so input setup is retried for up to about a second.
    pub fn reconnect(&mut self) -> Result<(), RtdeError> {
        self.shutdown();
        let mut fresh = Self::connect(self.addr, self.options.clone())?;
        fresh.negotiate_protocol()?;
        for r in self.outputs.clone() {
            let names: Vec<&str> = r.names.iter().map(String::as_str).collect();
            fresh.setup_outputs(&names, self.output_frequency_hz)?;
        }
        for r in self.inputs.clone() {
            let names: Vec<&str> = r.names.iter().map(String::as_str).collect();
            let mut attempt = 0;
            loop {
                match fresh.setup_inputs(&names) {
                    Err(RtdeError::InUse(_)) if attempt < 20 => {
                        attempt += 1;
                        std::thread::sleep(Duration::from_millis(50));
                    }
                    other => {
                        other?;
                        break;
                    }
                }
            }
        }
        if self.started {
            fresh.start()?;
        }
        *self = fresh;
        Ok(())
    }

    /// Close the socket.
    pub fn shutdown(&self) {
        let _ = self.writer.shutdown(std::net::Shutdown::Both);
    }
}
