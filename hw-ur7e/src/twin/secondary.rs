//! The twin's secondary interface (30002): accepts our control program and nothing else.
//!
//! A client sends URScript text. A complete program (a `def` line, then a line `end` in column
//! 0) that is exactly `urscript/usvla_servo.script` replaces any running program and starts;
//! anything else is refused with a text message (a primary-protocol robot message on this socket,
//! and an RTDE text message to every RTDE client).

use std::io::{ErrorKind, Read, Write};
use std::net::TcpStream;
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::Shared;
use crate::contract;

/// Largest script accepted, bytes.
const MAX_SCRIPT: usize = 256 * 1024;

/// A primary-protocol robot message (type 20) of kind text (0).
fn robot_text_message(time_s: f64, text: &str) -> Vec<u8> {
    let mut body = Vec::new();
    body.push(20u8);
    body.extend_from_slice(&((time_s * 1e6) as u64).to_be_bytes());
    body.push(0xfe); // source: controller
    body.push(0); // robot message type: text
    body.extend_from_slice(text.as_bytes());
    let mut out = ((body.len() + 4) as u32).to_be_bytes().to_vec();
    out.extend(body);
    out
}

/// Length of the first complete program or command in `text`, if any.
fn complete_program(text: &str) -> Option<usize> {
    let first = text.lines().find(|l| !l.trim().is_empty())?;
    if !first.starts_with("def ") && !first.starts_with("sec ") {
        // A one-line script command: complete at its newline.
        return text.find('\n').map(|i| i + 1);
    }
    let mut offset = 0;
    for line in text.split_inclusive('\n') {
        offset += line.len();
        if line.trim_end() == "end" && line.ends_with('\n') {
            return Some(offset);
        }
    }
    None
}

fn judge(shared: &Shared, stream: &mut TcpStream, script: &str) {
    let mut robot = shared.robot();
    let reply = if contract::is_our_program(script) {
        robot.stop_program("a new program was uploaded");
        match robot.start_program() {
            Ok(()) => None,
            Err(why) => Some(format!("Program usvla_servo not started: {why}")),
        }
    } else {
        let first = script
            .lines()
            .next()
            .unwrap_or("")
            .chars()
            .take(60)
            .collect::<String>();
        Some(format!(
            "Program refused: only the US-VLA control program usvla_servo is accepted (got `{first}`)"
        ))
    };
    if let Some(msg) = reply {
        robot.message(msg.clone());
        let _ = stream.write_all(&robot_text_message(robot.time_s, &msg));
    }
}

/// Serve one secondary-interface connection.
pub(crate) fn serve(shared: Arc<Shared>, mut stream: TcpStream) {
    let _ = stream.set_read_timeout(Some(Duration::from_millis(100)));
    let _ = stream.set_write_timeout(Some(Duration::from_millis(200)));
    let mut buf: Vec<u8> = Vec::new();
    let mut tmp = [0u8; 8192];
    let mut last_data = Instant::now();
    while !shared.stopping() {
        match stream.read(&mut tmp) {
            Ok(0) => break,
            Ok(n) => {
                buf.extend_from_slice(&tmp[..n]);
                last_data = Instant::now();
            }
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                if last_data.elapsed() > Duration::from_secs(30) {
                    break;
                }
            }
            Err(_) => break,
        }
        if buf.len() > MAX_SCRIPT {
            judge(&shared, &mut stream, "<oversized script>");
            return;
        }
        loop {
            let text = String::from_utf8_lossy(&buf).into_owned();
            let Some(end) = complete_program(&text) else {
                break;
            };
            judge(&shared, &mut stream, &text[..end]);
            let consumed = text[..end].len();
            buf.drain(..consumed.min(buf.len()));
        }
    }
    // A program cut off by the connection closing is judged as it is (and refused).
    let rest = String::from_utf8_lossy(&buf).into_owned();
    if !rest.trim().is_empty() {
        judge(&shared, &mut stream, &rest);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_complete_programs() {
        assert_eq!(complete_program("def a():\n  x = 1\nend\nrest"), Some(21));
        assert_eq!(complete_program("def a():\n  if x:\n  end\n"), None);
        assert_eq!(complete_program("stopj(2)\n"), Some(9));
        assert_eq!(complete_program(""), None);
        assert_eq!(
            complete_program(contract::PROGRAM),
            Some(contract::PROGRAM.len())
        );
    }
}
