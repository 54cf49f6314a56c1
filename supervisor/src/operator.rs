//! The operator: the terminal console of `usvla run`, and scripted operators for the demo,
//! evaluation and tests. Every command is logged by the session with its UTC time.

use crate::state::SupervisorState;
use std::io::BufRead;
use std::sync::mpsc::{Receiver, TryRecvError};

/// What an operator can ask for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum OperatorCommand {
    /// Begin the session (Idle to Preflight).
    Start,
    /// Hold the probe where it is and stop asking the policy (Scan to Hold).
    Pause,
    /// Give control back to the policy (Hold to Scan).
    Resume,
    /// End the session: retract and finish.
    Abort,
    /// The view is acquired: hold, then retract.
    Finish,
    /// Acknowledge a safe stop (re-arm, then retract).
    Acknowledge,
    /// Mark the current frame in the log, with a note.
    MarkFrame(String),
}

impl OperatorCommand {
    /// Name as logged.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Start => "start",
            Self::Pause => "pause",
            Self::Resume => "resume",
            Self::Abort => "abort",
            Self::Finish => "finish",
            Self::Acknowledge => "acknowledge",
            Self::MarkFrame(_) => "mark_frame",
        }
    }

    /// Parses one console line (`start`, `pause`, `resume`, `abort`, `finish`, `ack`,
    /// `mark [note]`).
    pub fn parse(line: &str) -> Result<Self, String> {
        let line = line.trim();
        let (word, rest) = line.split_once(char::is_whitespace).unwrap_or((line, ""));
        Ok(match word.to_ascii_lowercase().as_str() {
            "start" | "s" => Self::Start,
            "pause" | "p" => Self::Pause,
            "resume" | "r" => Self::Resume,
            "abort" | "a" | "stop" => Self::Abort,
            "finish" | "done" | "f" => Self::Finish,
            "ack" | "acknowledge" | "k" => Self::Acknowledge,
            "mark" | "m" => Self::MarkFrame(rest.trim().chars().take(200).collect()),
            other => {
                return Err(format!(
                    "unknown command {:?}: start, pause, resume, abort, finish, ack, mark [note]",
                    other.chars().take(40).collect::<String>()
                ));
            }
        })
    }
}

/// What the operator sees each status period.
#[derive(Clone, Debug, PartialEq)]
pub struct StatusView {
    /// Current state.
    pub state: SupervisorState,
    /// Robot time, s.
    pub robot_time_s: f64,
    /// Axial contact force, N.
    pub force_n: f64,
    /// Probe tilt from its reference axis, degrees.
    pub tilt_deg: f64,
    /// Age of the chunk executing, s.
    pub chunk_age_s: Option<f64>,
    /// Ticks where the filter changed the nominal step.
    pub interventions: u64,
    /// Ticks decided.
    pub ticks: u64,
    /// Latest fault, if any.
    pub fault: Option<String>,
}

impl StatusView {
    /// The one-line console rendering.
    pub fn line(&self) -> String {
        format!(
            "t={:7.2}s {:<9} force {:5.2} N  tilt {:5.1} deg  chunk age {}  interventions {}/{}{}",
            self.robot_time_s,
            self.state.name(),
            self.force_n,
            self.tilt_deg,
            self.chunk_age_s
                .map_or_else(|| "  -  ".to_string(), |a| format!("{a:4.2}s")),
            self.interventions,
            self.ticks,
            self.fault
                .as_ref()
                .map_or_else(String::new, |f| format!("  FAULT: {f}"))
        )
    }
}

/// An operator the session polls once per tick.
pub trait Operator: Send {
    /// Commands given since the last poll.
    fn poll(&mut self, view: &StatusView) -> Vec<OperatorCommand>;
    /// Shows the live status (called every status period).
    fn show(&mut self, view: &StatusView);
    /// Shows a message (transitions, faults, refused commands).
    fn notify(&mut self, message: &str);
}

/// The terminal console: commands from standard input, one per line; status on standard error.
pub struct Console {
    lines: Receiver<String>,
    auto: ScriptedOperator,
}

impl Console {
    /// Starts reading standard input on its own thread. With `auto_start` the session starts
    /// without waiting for `start`; with `auto_acknowledge_s` safe stops are acknowledged after
    /// that delay (unattended simulation only).
    pub fn stdin(auto_start: bool, auto_acknowledge_s: Option<f64>) -> Self {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::Builder::new()
            .name("console".into())
            .spawn(move || {
                for line in std::io::stdin().lock().lines() {
                    let Ok(line) = line else { break };
                    if tx.send(line).is_err() {
                        break;
                    }
                }
            })
            .ok();
        eprintln!("console: start, pause, resume, abort, finish, ack, mark [note]");
        let mut auto = ScriptedOperator::new(auto_acknowledge_s);
        auto.started = !auto_start;
        Self { lines: rx, auto }
    }
}

impl Operator for Console {
    fn poll(&mut self, view: &StatusView) -> Vec<OperatorCommand> {
        let mut out = self.auto.poll(view);
        loop {
            match self.lines.try_recv() {
                Ok(line) if line.trim().is_empty() => {}
                Ok(line) => match OperatorCommand::parse(&line) {
                    Ok(c) => out.push(c),
                    Err(e) => eprintln!("console: {e}"),
                },
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
            }
        }
        out
    }

    fn show(&mut self, view: &StatusView) {
        eprintln!("{}", view.line());
    }

    fn notify(&mut self, message: &str) {
        eprintln!("usvla: {message}");
    }
}

/// An unattended operator: starts at once, finishes when the session's scorer says the view is
/// reached (the session tells it), acknowledges safe stops after a delay, and gives scheduled
/// commands at robot times (tests).
#[derive(Clone, Debug, Default)]
pub struct ScriptedOperator {
    /// Acknowledge a safe stop this long after it began, s (absent: never).
    pub acknowledge_after_s: Option<f64>,
    /// Commands to give at robot times, s.
    pub schedule: Vec<(f64, OperatorCommand)>,
    /// Print the status and messages to standard error.
    pub verbose: bool,
    started: bool,
    safe_stop_since_s: Option<f64>,
}

impl ScriptedOperator {
    /// Starts at once; acknowledges safe stops after `acknowledge_after_s`.
    pub fn new(acknowledge_after_s: Option<f64>) -> Self {
        Self {
            acknowledge_after_s,
            ..Self::default()
        }
    }
}

impl Operator for ScriptedOperator {
    fn poll(&mut self, view: &StatusView) -> Vec<OperatorCommand> {
        let mut out = Vec::new();
        if !self.started {
            self.started = true;
            out.push(OperatorCommand::Start);
        }
        let (due, later): (Vec<_>, Vec<_>) = std::mem::take(&mut self.schedule)
            .into_iter()
            .partition(|(t, _)| *t <= view.robot_time_s);
        self.schedule = later;
        out.extend(due.into_iter().map(|(_, c)| c));
        if view.state == SupervisorState::SafeStop {
            let since = *self.safe_stop_since_s.get_or_insert(view.robot_time_s);
            if self
                .acknowledge_after_s
                .is_some_and(|d| view.robot_time_s - since >= d)
            {
                self.safe_stop_since_s = None;
                out.push(OperatorCommand::Acknowledge);
            }
        } else {
            self.safe_stop_since_s = None;
        }
        out
    }

    fn show(&mut self, view: &StatusView) {
        if self.verbose {
            eprintln!("{}", view.line());
        }
    }

    fn notify(&mut self, message: &str) {
        if self.verbose {
            eprintln!("usvla: {message}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn console_words_parse() {
        assert_eq!(
            OperatorCommand::parse(" start "),
            Ok(OperatorCommand::Start)
        );
        assert_eq!(
            OperatorCommand::parse("ACK"),
            Ok(OperatorCommand::Acknowledge)
        );
        assert_eq!(
            OperatorCommand::parse("mark kidney  upper pole"),
            Ok(OperatorCommand::MarkFrame("kidney  upper pole".into()))
        );
        assert!(OperatorCommand::parse("launch").is_err());
    }

    #[test]
    fn the_scripted_operator_starts_and_acknowledges() {
        let mut op = ScriptedOperator::new(Some(1.0));
        let mut view = StatusView {
            state: SupervisorState::Idle,
            robot_time_s: 0.0,
            force_n: 0.0,
            tilt_deg: 0.0,
            chunk_age_s: None,
            interventions: 0,
            ticks: 0,
            fault: None,
        };
        assert_eq!(op.poll(&view), vec![OperatorCommand::Start]);
        view.state = SupervisorState::SafeStop;
        view.robot_time_s = 5.0;
        assert!(op.poll(&view).is_empty());
        view.robot_time_s = 6.0;
        assert_eq!(op.poll(&view), vec![OperatorCommand::Acknowledge]);
    }

    proptest! {
        #[test]
        fn any_line_parses_or_errs_in_one_line(line in ".{0,300}") {
            if let Err(e) = OperatorCommand::parse(&line) {
                prop_assert!(!e.contains('\n'));
            }
        }
    }
}
