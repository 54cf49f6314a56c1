//! Dashboard server client (TCP 29999): one command per line, one answer per line. Used in
//! preflight (robot mode, safety status, power, brakes) and for the operator re-arm after a
//! protective stop.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

/// Longest answer line accepted, bytes.
const MAX_LINE: u64 = 4096;

/// Dashboard errors.
#[derive(Debug, thiserror::Error)]
pub enum DashboardError {
    /// Socket error or timeout.
    #[error("dashboard I/O: {0}")]
    Io(#[from] std::io::Error),
    /// The server said something unexpected.
    #[error("dashboard protocol: {0}")]
    Protocol(String),
    /// The server refused a command.
    #[error("dashboard refused `{command}`: {answer}")]
    Refused {
        /// The command.
        command: String,
        /// The server's answer.
        answer: String,
    },
}

/// A dashboard connection.
pub struct DashboardClient {
    reader: BufReader<TcpStream>,
    writer: TcpStream,
}

impl DashboardClient {
    /// Connect and read the greeting.
    pub fn connect(addr: SocketAddr, timeout: Duration) -> Result<Self, DashboardError> {
        let stream = TcpStream::connect_timeout(&addr, timeout)?;
        stream.set_read_timeout(Some(timeout))?;
        stream.set_write_timeout(Some(timeout))?;
        let writer = stream.try_clone()?;
        let mut c = Self {
            reader: BufReader::new(stream),
            writer,
        };
        let greeting = c.read_line()?;
        if !greeting.starts_with("Connected: Universal Robots Dashboard Server") {
            return Err(DashboardError::Protocol(format!(
                "unexpected greeting `{greeting}`"
            )));
        }
        Ok(c)
    }

    fn read_line(&mut self) -> Result<String, DashboardError> {
        let mut buf = Vec::new();
        (&mut self.reader)
            .take(MAX_LINE)
            .read_until(b'\n', &mut buf)?;
        if buf.is_empty() {
            return Err(DashboardError::Protocol("connection closed".into()));
        }
        if !buf.ends_with(b"\n") {
            return Err(DashboardError::Protocol(
                "answer line too long or cut off".into(),
            ));
        }
        String::from_utf8(buf)
            .map(|s| s.trim_end().to_string())
            .map_err(|_| DashboardError::Protocol("answer is not UTF-8".into()))
    }

    /// Send one command, return the answer line.
    pub fn command(&mut self, command: &str) -> Result<String, DashboardError> {
        if command.contains('\n') {
            return Err(DashboardError::Protocol(
                "command contains a newline".into(),
            ));
        }
        self.writer.write_all(format!("{command}\n").as_bytes())?;
        self.read_line()
    }

    fn expect(&mut self, command: &str, ok_prefix: &str) -> Result<String, DashboardError> {
        let answer = self.command(command)?;
        if answer.starts_with(ok_prefix) {
            Ok(answer)
        } else {
            Err(DashboardError::Refused {
                command: command.into(),
                answer,
            })
        }
    }

    /// Robot mode name (`RUNNING`, `IDLE`, `POWER_OFF`, ...).
    pub fn robot_mode(&mut self) -> Result<String, DashboardError> {
        let a = self.expect("robotmode", "Robotmode: ")?;
        Ok(a["Robotmode: ".len()..].to_string())
    }

    /// Safety status name (`NORMAL`, `PROTECTIVE_STOP`, ...).
    pub fn safety_status(&mut self) -> Result<String, DashboardError> {
        let a = self.expect("safetystatus", "Safetystatus: ")?;
        Ok(a["Safetystatus: ".len()..].to_string())
    }

    /// `power on`.
    pub fn power_on(&mut self) -> Result<(), DashboardError> {
        self.expect("power on", "Powering on").map(|_| ())
    }

    /// `brake release`.
    pub fn brake_release(&mut self) -> Result<(), DashboardError> {
        self.expect("brake release", "Brake releasing").map(|_| ())
    }

    /// `unlock protective stop` (refused by the robot within 5 s of the stop).
    pub fn unlock_protective_stop(&mut self) -> Result<(), DashboardError> {
        self.expect("unlock protective stop", "Protective stop releasing")
            .map(|_| ())
    }

    /// `play`.
    pub fn play(&mut self) -> Result<(), DashboardError> {
        self.expect("play", "Starting program").map(|_| ())
    }

    /// `stop`.
    pub fn stop(&mut self) -> Result<(), DashboardError> {
        self.expect("stop", "Stopped").map(|_| ())
    }
}

/// Send a URScript program to the secondary (30002) or primary (30001) interface.
pub fn upload_program(
    addr: SocketAddr,
    program: &str,
    timeout: Duration,
) -> Result<(), std::io::Error> {
    let mut s = TcpStream::connect_timeout(&addr, timeout)?;
    s.set_write_timeout(Some(timeout))?;
    s.write_all(program.as_bytes())?;
    if !program.ends_with('\n') {
        s.write_all(b"\n")?;
    }
    s.flush()?;
    s.shutdown(std::net::Shutdown::Write)
}
