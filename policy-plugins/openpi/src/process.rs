//! Process plugins: a policy server the supervisor spawns from a manifest's `command`, waits for
//! (`/healthz`), connects to, watches and stops.
//!
//! The child's stdout and stderr are captured line by line (for the audit log) into a bounded
//! buffer, numbered in capture order; [`Policy::drain_output`] hands them over, and a line the
//! full buffer had to drop is counted on the next line kept, so none is lost silently. A child that exits, never becomes healthy or stops answering is a clean error: no
//! call here waits longer than the manifest's start-up timeout or request deadline. The child
//! runs in its own process group, which is terminated (TERM, then KILL) on stop or drop.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub use policy_api::OutputStream;
use policy_api::{
    ActionChunk, Observation, PluginKind, PluginManifest, PluginOutputLine, Policy, PolicyError,
    PolicyInfo,
};
use thiserror::Error;

use crate::client::{ClientConfig, ClientError, OpenpiClient};
use crate::transport;

/// Lines of child output kept in memory.
const MAX_LINES: usize = 2000;
/// Longest captured line, bytes; longer lines are cut.
const MAX_LINE_BYTES: usize = 4096;

/// One captured line of the child's output (numbered, with the count of dropped lines before
/// it).
pub type OutputLine = PluginOutputLine;

/// Why a process plugin could not start or stopped working; one line each.
#[derive(Debug, Error)]
pub enum ProcessError {
    /// The manifest is not a process manifest.
    #[error("manifest: {0}")]
    Manifest(String),
    /// The command could not be started.
    #[error("cannot spawn {program:?}: {reason}")]
    Spawn {
        /// Program name.
        program: String,
        /// OS error.
        reason: String,
    },
    /// The child exited during start-up.
    #[error("plugin exited during start-up ({status}); last output: {last_output}")]
    ExitedDuringStartup {
        /// Exit status.
        status: String,
        /// Its last output line.
        last_output: String,
    },
    /// `/healthz` never answered 200 in time.
    #[error("plugin not healthy after {timeout_s} s ({reason}); last output: {last_output}")]
    NotHealthy {
        /// The start-up timeout.
        timeout_s: f64,
        /// The last health-check failure.
        reason: String,
        /// Its last output line.
        last_output: String,
    },
    /// Healthy but the WebSocket connection failed.
    #[error("plugin is healthy but the connection failed: {0}")]
    Connect(#[from] ClientError),
}

#[derive(Default)]
struct OutputLog {
    lines: VecDeque<OutputLine>,
    /// Sequence number of the next line captured.
    next_seq: u64,
    /// Dropped lines not yet counted on a kept line (only while the buffer is empty).
    pending_dropped: u64,
    /// The last line captured, kept for error messages after the buffer was drained.
    last: Option<String>,
}

impl OutputLog {
    fn push(&mut self, stream: OutputStream, elapsed_s: f64, text: String, capacity: usize) {
        if self.lines.len() >= capacity.max(1)
            && let Some(old) = self.lines.pop_front()
        {
            let lost = old.dropped_before + 1;
            match self.lines.front_mut() {
                Some(next) => next.dropped_before += lost,
                None => self.pending_dropped += lost,
            }
        }
        self.last = Some(text.chars().take(300).collect());
        self.lines.push_back(OutputLine {
            seq: self.next_seq,
            dropped_before: std::mem::take(&mut self.pending_dropped),
            stream,
            elapsed_s,
            text,
        });
        self.next_seq += 1;
    }
}

/// A running process plugin; a [`Policy`] that forwards to its server.
pub struct ProcessPlugin {
    child: Child,
    client: OpenpiClient,
    log: Arc<Mutex<OutputLog>>,
    exited: Option<ExitStatus>,
}

fn capture<R: Read + Send + 'static>(
    pipe: R,
    stream: OutputStream,
    log: Arc<Mutex<OutputLog>>,
    start: Instant,
    name: String,
) {
    let spawned = std::thread::Builder::new()
        .name(format!("plugin-{stream:?}"))
        .spawn(move || {
            let mut reader = BufReader::new(pipe);
            let mut line = Vec::new();
            loop {
                line.clear();
                let read = (&mut reader)
                    .take(MAX_LINE_BYTES as u64)
                    .read_until(b'\n', &mut line);
                match read {
                    Ok(0) | Err(_) => break,
                    Ok(_) => {
                        let text = String::from_utf8_lossy(&line)
                            .trim_end_matches(['\n', '\r'])
                            .to_string();
                        match stream {
                            OutputStream::Stdout => {
                                tracing::info!(target: "policy_plugin", plugin = %name, "{text}")
                            }
                            OutputStream::Stderr => {
                                tracing::warn!(target: "policy_plugin", plugin = %name, "{text}")
                            }
                        }
                        let mut log = log.lock().unwrap_or_else(|p| p.into_inner());
                        log.push(stream, start.elapsed().as_secs_f64(), text, MAX_LINES);
                    }
                }
            }
        });
    if let Err(e) = spawned {
        tracing::warn!(error = %e, "cannot start the output capture thread");
    }
}

fn last_line(log: &Mutex<OutputLog>) -> String {
    let log = log.lock().unwrap_or_else(|p| p.into_inner());
    log.last.clone().unwrap_or_else(|| "(none)".to_string())
}

/// Terminates the child's process group: TERM, up to `grace` to exit, then KILL.
fn terminate(child: &mut Child, grace: Duration) -> Option<ExitStatus> {
    if let Ok(Some(status)) = child.try_wait() {
        return Some(status);
    }
    let group = format!("-{}", child.id());
    let signal = |sig: &str| {
        let _ = Command::new("kill")
            .args([sig, "--", &group])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status();
    };
    signal("-TERM");
    let until = Instant::now() + grace;
    while Instant::now() < until {
        if let Ok(Some(status)) = child.try_wait() {
            signal("-KILL");
            return Some(status);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    signal("-KILL");
    let _ = child.kill();
    child.wait().ok()
}

impl ProcessPlugin {
    /// Spawns the manifest's command, waits until `/healthz` answers 200 (at most
    /// `startup_timeout_s`), and connects.
    pub fn spawn(manifest: &PluginManifest) -> Result<Self, ProcessError> {
        if manifest.kind != PluginKind::Process {
            return Err(ProcessError::Manifest(format!(
                "kind is {:?}, not process",
                manifest.kind
            )));
        }
        manifest
            .validate()
            .map_err(|e| ProcessError::Manifest(e.to_string()))?;
        let command = manifest.command.as_deref().unwrap_or_default();
        let (program, args) = command
            .split_first()
            .ok_or_else(|| ProcessError::Manifest("empty command".into()))?;
        let config = ClientConfig::from_manifest(manifest)?;
        let start = Instant::now();
        let mut cmd = Command::new(program);
        cmd.args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        #[cfg(unix)]
        {
            use std::os::unix::process::CommandExt;
            cmd.process_group(0);
        }
        let mut child = cmd.spawn().map_err(|e| ProcessError::Spawn {
            program: program.clone(),
            reason: e.to_string(),
        })?;
        tracing::info!(plugin = %manifest.name, pid = child.id(), "spawned policy plugin");
        let log = Arc::new(Mutex::new(OutputLog::default()));
        if let Some(out) = child.stdout.take() {
            capture(
                out,
                OutputStream::Stdout,
                Arc::clone(&log),
                start,
                manifest.name.clone(),
            );
        }
        if let Some(err) = child.stderr.take() {
            capture(
                err,
                OutputStream::Stderr,
                Arc::clone(&log),
                start,
                manifest.name.clone(),
            );
        }
        let timeout = Duration::from_secs_f64(manifest.startup_timeout_s);
        let mut reason = String::from("no answer yet");
        loop {
            if let Ok(Some(status)) = child.try_wait() {
                // Give the capture threads a moment to read the last words.
                std::thread::sleep(Duration::from_millis(50));
                return Err(ProcessError::ExitedDuringStartup {
                    status: status.to_string(),
                    last_output: last_line(&log),
                });
            }
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                terminate(&mut child, Duration::from_secs(2));
                return Err(ProcessError::NotHealthy {
                    timeout_s: manifest.startup_timeout_s,
                    reason,
                    last_output: last_line(&log),
                });
            }
            match transport::health_check(
                &config.endpoint,
                &config.tls,
                left.min(Duration::from_millis(500)),
            ) {
                Ok(()) => break,
                Err(e) => reason = e,
            }
            std::thread::sleep(
                Duration::from_millis(50).min(timeout.saturating_sub(start.elapsed())),
            );
        }
        match OpenpiClient::connect(config) {
            Ok(client) => Ok(Self {
                child,
                client,
                log,
                exited: None,
            }),
            Err(e) => {
                terminate(&mut child, Duration::from_secs(2));
                Err(ProcessError::Connect(e))
            }
        }
    }

    /// Operating-system id of the child.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The connected client.
    pub fn client(&self) -> &OpenpiClient {
        &self.client
    }

    /// Takes the output captured since the last call, and how many lines were dropped
    /// because the buffer was full (the sum of the lines' `dropped_before`).
    pub fn take_output(&self) -> (Vec<OutputLine>, u64) {
        let mut log = self.log.lock().unwrap_or_else(|p| p.into_inner());
        let lines: Vec<OutputLine> = log.lines.drain(..).collect();
        let dropped = lines.iter().map(|l| l.dropped_before).sum();
        (lines, dropped)
    }

    /// The child's exit status if it has exited.
    pub fn exit_status(&mut self) -> Option<ExitStatus> {
        if self.exited.is_none() {
            self.exited = self.child.try_wait().ok().flatten();
        }
        self.exited
    }

    /// The exit status if the child exits within `wait` (a dying child closes its sockets a
    /// moment before it can be reaped).
    fn exit_status_within(&mut self, wait: Duration) -> Option<ExitStatus> {
        let until = Instant::now() + wait;
        loop {
            if let Some(status) = self.exit_status() {
                return Some(status);
            }
            if Instant::now() >= until {
                return None;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Stops the child (TERM, then KILL after `grace`) and returns its exit status.
    pub fn stop(&mut self, grace: Duration) -> Option<ExitStatus> {
        if self.exited.is_none() {
            self.exited = terminate(&mut self.child, grace);
        }
        self.exited
    }
}

impl Policy for ProcessPlugin {
    fn info(&self) -> PolicyInfo {
        self.client.info()
    }

    fn reset(&mut self) -> Result<(), PolicyError> {
        self.client.reset()
    }

    fn drain_output(&mut self) -> Vec<PluginOutputLine> {
        self.take_output().0
    }

    fn infer(&mut self, observation: &Observation) -> Result<ActionChunk, PolicyError> {
        if let Some(status) = self.exit_status() {
            return Err(PolicyError::Failed(format!(
                "plugin process exited ({status}); last output: {}",
                last_line(&self.log)
            )));
        }
        match self.client.infer(observation) {
            Ok(chunk) => Ok(chunk),
            Err(e) => match self.exit_status_within(Duration::from_millis(200)) {
                Some(status) => Err(PolicyError::Failed(format!(
                    "plugin process exited ({status}); last output: {}",
                    last_line(&self.log)
                ))),
                None => Err(e),
            },
        }
    }
}

impl Drop for ProcessPlugin {
    fn drop(&mut self) {
        self.stop(Duration::from_secs(2));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_buffer_counts_what_it_drops_on_the_next_line_kept() {
        let mut log = OutputLog::default();
        for i in 0..10 {
            log.push(OutputStream::Stdout, 0.0, format!("l{i}"), 3);
        }
        let kept: Vec<(u64, u64)> = log
            .lines
            .iter()
            .map(|l| (l.seq, l.dropped_before))
            .collect();
        assert_eq!(kept, vec![(7, 7), (8, 0), (9, 0)]);
        log.lines.clear();
        // Capacity 1: a dropped line is carried until the next one is kept.
        for i in 0..3 {
            log.push(OutputStream::Stderr, 0.0, format!("e{i}"), 1);
        }
        let kept: Vec<(u64, u64)> = log
            .lines
            .iter()
            .map(|l| (l.seq, l.dropped_before))
            .collect();
        assert_eq!(kept, vec![(12, 2)]);
        assert_eq!(log.last.as_deref(), Some("e2"));
    }
}
