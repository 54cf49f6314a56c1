//! The twin's RTDE server: negotiation, recipes (`NOT_FOUND`, `IN_USE`), start/pause, data
//! packages both ways, text messages.

use std::collections::HashMap;
use std::io::Write;
use std::net::TcpStream;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::robot::Robot;
use super::{Clock, Shared};
use ur7e_model::rtde::protocol::{
    ClientMessage, FieldType, MessageLevel, PacketReader, RtdeError, ServerMessage, SetupEntry,
    TextMessage, decode_values, frame,
};

struct OutRecipe {
    id: u8,
    names: Vec<String>,
    types: Vec<FieldType>,
    every_cycles: u64,
}

struct InRecipe {
    id: u8,
    names: Vec<String>,
    types: Vec<FieldType>,
}

struct Client {
    id: u64,
    writer: Arc<Mutex<TcpStream>>,
    version: u16,
    outputs: Vec<OutRecipe>,
    inputs: Vec<InRecipe>,
    started: bool,
    next_recipe: u8,
    dead: bool,
}

/// Every connected RTDE client and who owns which input.
#[derive(Default)]
pub(crate) struct Clients {
    list: Vec<Client>,
    input_owner: HashMap<String, u64>,
    next_id: u64,
}

impl Clients {
    fn get(&mut self, id: u64) -> Option<&mut Client> {
        self.list.iter_mut().find(|c| c.id == id)
    }

    pub(crate) fn close_all(&mut self) {
        for c in &self.list {
            let w = c.writer.lock().unwrap_or_else(|p| p.into_inner());
            let _ = w.shutdown(std::net::Shutdown::Both);
        }
    }

    fn remove(&mut self, id: u64) {
        self.list.retain(|c| c.id != id);
        self.input_owner.retain(|_, owner| *owner != id);
    }
}

fn send(writer: &Mutex<TcpStream>, version: u16, m: &ServerMessage) -> Result<(), RtdeError> {
    let (k, p) = m.encode(version);
    let bytes = frame(k, &p)?;
    let mut w = writer.lock().unwrap_or_else(|p| p.into_inner());
    w.write_all(&bytes)?;
    Ok(())
}

fn data_package(robot: &Robot, version: u16, r: &OutRecipe) -> Result<Vec<u8>, RtdeError> {
    let mut payload = Vec::with_capacity(1 + r.types.len() * 8);
    if version >= 2 {
        payload.push(r.id);
    }
    for n in &r.names {
        robot.output_value(n).encode(&mut payload);
    }
    frame(ur7e_model::rtde::protocol::kind::DATA_PACKAGE, &payload)
}

fn text(level: MessageLevel, message: String) -> ServerMessage {
    ServerMessage::Text(TextMessage {
        level,
        message,
        source: "UR7e twin".into(),
    })
}

/// Send every started client the packages due this cycle and any queued text messages.
pub(crate) fn publish(shared: &Shared, robot: &mut Robot) {
    let messages = robot.take_messages();
    let mut clients = shared.clients.lock().unwrap_or_else(|p| p.into_inner());
    for c in clients.list.iter_mut() {
        for m in &messages {
            if send(&c.writer, c.version, &text(MessageLevel::Error, m.clone())).is_err() {
                c.dead = true;
            }
        }
        if !c.started {
            continue;
        }
        for r in &c.outputs {
            let due =
                shared.cfg.clock == Clock::LockStep || robot.cycle.is_multiple_of(r.every_cycles);
            if !due {
                continue;
            }
            let ok = data_package(robot, c.version, r).and_then(|bytes| {
                let mut w = c.writer.lock().unwrap_or_else(|p| p.into_inner());
                w.write_all(&bytes).map_err(RtdeError::from)
            });
            if ok.is_err() {
                c.dead = true;
            }
        }
    }
    let dead: Vec<u64> = clients
        .list
        .iter()
        .filter(|c| c.dead)
        .map(|c| c.id)
        .collect();
    for id in dead {
        if let Some(c) = clients.get(id) {
            let w = c.writer.lock().unwrap_or_else(|p| p.into_inner());
            let _ = w.shutdown(std::net::Shutdown::Both);
        }
        clients.remove(id);
    }
}

/// Serve one RTDE connection until it closes, fails, or the twin stops.
pub(crate) fn serve(shared: Arc<Shared>, stream: TcpStream) {
    let peer = stream.peer_addr().ok();
    let _ = stream.set_read_timeout(Some(Duration::from_millis(100)));
    // A client that stops reading is dropped after 50 ms rather than stalling the robot loop.
    let _ = stream.set_write_timeout(Some(Duration::from_millis(50)));
    let Ok(writer) = stream.try_clone() else {
        return;
    };
    let writer = Arc::new(Mutex::new(writer));
    let id = {
        let mut clients = shared.clients.lock().unwrap_or_else(|p| p.into_inner());
        clients.next_id += 1;
        let id = clients.next_id;
        clients.list.push(Client {
            id,
            writer: writer.clone(),
            version: 1,
            outputs: Vec::new(),
            inputs: Vec::new(),
            started: false,
            next_recipe: 1,
            dead: false,
        });
        id
    };
    tracing::debug!(?peer, id, "RTDE client connected");
    let mut reader = PacketReader::new(stream);
    while !shared.stopping() {
        let (k, payload) = match reader.read_packet(Duration::from_millis(100)) {
            Ok(p) => p,
            Err(RtdeError::Timeout(_)) => {
                let gone = shared
                    .clients
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .get(id)
                    .is_none();
                if gone {
                    break;
                }
                continue;
            }
            Err(e) => {
                tracing::debug!(?peer, error = %e, "RTDE client dropped");
                break;
            }
        };
        if let Err(e) = handle(&shared, id, &writer, k, &payload) {
            tracing::debug!(?peer, error = %e, "RTDE client error");
            if matches!(e, RtdeError::Io(_)) {
                break;
            }
        }
    }
    let mut clients = shared.clients.lock().unwrap_or_else(|p| p.into_inner());
    clients.remove(id);
}

fn handle(
    shared: &Shared,
    id: u64,
    writer: &Mutex<TcpStream>,
    k: u8,
    payload: &[u8],
) -> Result<(), RtdeError> {
    let version = {
        let mut clients = shared.clients.lock().unwrap_or_else(|p| p.into_inner());
        clients.get(id).map(|c| c.version).unwrap_or(1)
    };
    let msg = match ClientMessage::decode(k, payload, version) {
        Ok(m) => m,
        Err(e) => {
            send(
                writer,
                version,
                &text(MessageLevel::Error, format!("invalid packet: {e}")),
            )?;
            return Err(e);
        }
    };
    match msg {
        ClientMessage::RequestProtocolVersion(v) => {
            let ok = v >= 1 && v <= shared.cfg.max_protocol_version;
            // The answer goes out in the version the client asked for.
            if ok {
                let mut clients = shared.clients.lock().unwrap_or_else(|p| p.into_inner());
                if let Some(c) = clients.get(id) {
                    c.version = v;
                }
            }
            send(writer, v, &ServerMessage::ProtocolVersionAccepted(ok))
        }
        ClientMessage::GetControllerVersion => {
            let [major, minor, bugfix, build] = shared.cfg.controller_version;
            send(
                writer,
                version,
                &ServerMessage::ControllerVersion {
                    major,
                    minor,
                    bugfix,
                    build,
                },
            )
        }
        ClientMessage::Text(t) => {
            tracing::info!(message = %t.message, source = %t.source, "RTDE client text");
            Ok(())
        }
        ClientMessage::SetupOutputs {
            frequency_hz,
            names,
        } => {
            let frequency = frequency_hz.unwrap_or(125.0);
            let entries: Vec<SetupEntry> = names
                .iter()
                .map(|n| {
                    Robot::output_type(n)
                        .map(SetupEntry::Type)
                        .unwrap_or(SetupEntry::NotFound)
                })
                .collect();
            let valid_freq =
                frequency.is_finite() && frequency > 0.0 && frequency <= shared.cfg.frequency_hz;
            let all_found =
                !names.is_empty() && entries.iter().all(|e| matches!(e, SetupEntry::Type(_)));
            let mut clients = shared.clients.lock().unwrap_or_else(|p| p.into_inner());
            let Some(c) = clients.get(id) else {
                return Ok(());
            };
            let mut recipe_id = 0;
            if valid_freq && all_found && !c.started && c.next_recipe < 255 {
                recipe_id = c.next_recipe;
                c.next_recipe += 1;
                let every_cycles = (shared.cfg.frequency_hz / frequency).round().max(1.0) as u64;
                let types = entries
                    .iter()
                    .filter_map(|e| match e {
                        SetupEntry::Type(t) => Some(*t),
                        _ => None,
                    })
                    .collect();
                c.outputs.push(OutRecipe {
                    id: recipe_id,
                    names,
                    types,
                    every_cycles,
                });
            } else if !valid_freq {
                send(
                    writer,
                    version,
                    &text(
                        MessageLevel::Error,
                        format!("invalid output frequency {frequency} Hz"),
                    ),
                )?;
            }
            send(
                writer,
                version,
                &ServerMessage::OutputsSetup {
                    recipe_id: Some(recipe_id),
                    entries,
                },
            )
        }
        ClientMessage::SetupInputs(names) => {
            let mut clients = shared.clients.lock().unwrap_or_else(|p| p.into_inner());
            let entries: Vec<SetupEntry> = names
                .iter()
                .map(|n| match Robot::input_type(n) {
                    None => SetupEntry::NotFound,
                    Some(_) if clients.input_owner.get(n).is_some_and(|o| *o != id) => {
                        SetupEntry::InUse
                    }
                    Some(t) => SetupEntry::Type(t),
                })
                .collect();
            let all_ok =
                !names.is_empty() && entries.iter().all(|e| matches!(e, SetupEntry::Type(_)));
            let mut recipe_id = 0;
            if all_ok {
                for n in &names {
                    clients.input_owner.insert(n.clone(), id);
                }
                if let Some(c) = clients.get(id)
                    && c.next_recipe < 255
                {
                    recipe_id = c.next_recipe;
                    c.next_recipe += 1;
                    let types = entries
                        .iter()
                        .filter_map(|e| match e {
                            SetupEntry::Type(t) => Some(*t),
                            _ => None,
                        })
                        .collect();
                    c.inputs.push(InRecipe {
                        id: recipe_id,
                        names,
                        types,
                    });
                }
            }
            drop(clients);
            send(
                writer,
                version,
                &ServerMessage::InputsSetup { recipe_id, entries },
            )
        }
        ClientMessage::Start => {
            let robot = shared.robot();
            {
                let mut clients = shared.clients.lock().unwrap_or_else(|p| p.into_inner());
                if let Some(c) = clients.get(id) {
                    c.started = true;
                }
            }
            send(writer, version, &ServerMessage::StartAccepted(true))?;
            if shared.cfg.clock == Clock::LockStep {
                // The first package, so that a lock-step client has a state to answer.
                let clients = shared.clients.lock().unwrap_or_else(|p| p.into_inner());
                if let Some(c) = clients.list.iter().find(|c| c.id == id) {
                    for r in &c.outputs {
                        let bytes = data_package(&robot, c.version, r)?;
                        writer
                            .lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .write_all(&bytes)?;
                    }
                }
            }
            Ok(())
        }
        ClientMessage::Pause => {
            let mut clients = shared.clients.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(c) = clients.get(id) {
                c.started = false;
            }
            drop(clients);
            send(writer, version, &ServerMessage::PauseAccepted(true))
        }
        ClientMessage::Data { recipe_id, payload } => {
            let mut robot = shared.robot();
            let decoded = {
                let mut clients = shared.clients.lock().unwrap_or_else(|p| p.into_inner());
                let c = clients.get(id).ok_or(RtdeError::Closed)?;
                let recipe = match recipe_id {
                    Some(rid) => c.inputs.iter().find(|r| r.id == rid),
                    None => c.inputs.last(),
                };
                match recipe {
                    None => Err(RtdeError::Unexpected(format!(
                        "input package for unknown recipe {recipe_id:?}"
                    ))),
                    Some(r) => {
                        decode_values(r.id, &r.types, &payload).map(|v| (r.names.clone(), v))
                    }
                }
            };
            match decoded {
                Ok((names, values)) => robot.set_inputs(&names, &values),
                Err(e) => {
                    drop(robot);
                    send(
                        writer,
                        version,
                        &text(MessageLevel::Error, format!("invalid input package: {e}")),
                    )?;
                    return Err(e);
                }
            }
            if shared.cfg.clock == Clock::LockStep {
                robot.step();
                publish(shared, &mut robot);
            }
            Ok(())
        }
    }
}
