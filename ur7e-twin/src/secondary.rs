//! The twin's secondary interface (30002): accepts our control program and nothing else, and
//! streams the robot state.
//!
//! A client sends URScript text. A complete program (a `def` line, then a line `end` in column
//! 0) that is exactly `urscript/usvla_servo.script` replaces any running program and starts;
//! anything else is refused with a text message (a primary-protocol robot message on this socket,
//! and an RTDE text message to every RTDE client).
//!
//! Every connection also receives a robot state message (primary-protocol type 16) at 10 Hz with
//! three sub-packages: robot mode data (0), joint data (1) and cartesian info (4). It goes out
//! only after a read found nothing pending, so a client that sends a script and closes has it
//! read in full first (writing to a socket its peer has closed resets it, and a reset drops the
//! data not yet read).

use std::io::{ErrorKind, Read, Write};
use std::net::TcpStream;
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::Shared;
use super::robot::{Robot, robot_mode, safety_mode};
use ur7e_model::contract;
use ur7e_model::kinematics::pose_to_ur;
use ur7e_model::rtde::protocol::Value;

/// Largest script accepted, bytes.
const MAX_SCRIPT: usize = 256 * 1024;
/// Period of the robot state stream.
const STATE_PERIOD: Duration = Duration::from_millis(100);
/// Primary-protocol message type of a robot state message.
const ROBOT_STATE: u8 = 16;

/// Append a sub-package: `i32` length (header included), `u8` type, then `body`.
fn sub_package(out: &mut Vec<u8>, kind: u8, body: &[u8]) {
    out.extend_from_slice(&((body.len() + 5) as i32).to_be_bytes());
    out.push(kind);
    out.extend_from_slice(body);
}

/// A robot state message: robot mode data, joint data and cartesian info, from the values the
/// twin serves over RTDE.
fn robot_state_message(robot: &Robot, tcp_offset: [f64; 6]) -> Vec<u8> {
    let v6 = |name: &str| match robot.output_value(name) {
        Value::Vector6d(v) => v,
        _ => [0.0; 6],
    };
    let d = |name: &str| robot.output_value(name).as_f64().unwrap_or(0.0);
    let mut mode = Vec::with_capacity(42);
    mode.extend_from_slice(&((robot.time_s * 1e6) as u64).to_be_bytes());
    let powered = robot.robot_mode >= robot_mode::IDLE;
    let running = robot.program_running();
    // Real robot connected and enabled, power, emergency stop, protective stop, program running
    // and paused.
    mode.extend([
        1,
        1,
        u8::from(powered),
        0,
        u8::from(robot.safety_mode == safety_mode::PROTECTIVE_STOP),
        u8::from(running),
        0,
    ]);
    // Robot mode, control mode (0: position).
    mode.extend([u8::try_from(robot.robot_mode).unwrap_or(0), 0]);
    for x in [d("target_speed_fraction"), d("speed_scaling"), 1.0] {
        mode.extend_from_slice(&x.to_be_bytes());
    }
    mode.push(0); // reserved
    let (q, target, qd) = (v6("actual_q"), v6("target_q"), v6("actual_qd"));
    let (current, voltage, temperature) = (
        v6("actual_current"),
        v6("actual_joint_voltage"),
        v6("joint_temperatures"),
    );
    let joint_mode = match robot.output_value("joint_mode") {
        Value::Vector6Int32(m) => m,
        _ => [0; 6],
    };
    let mut joints = Vec::with_capacity(6 * 41);
    for i in 0..6 {
        for x in [q[i], target[i], qd[i]] {
            joints.extend_from_slice(&x.to_be_bytes());
        }
        // Current, voltage, motor and (deprecated) micro temperature as f32.
        for x in [current[i], voltage[i], temperature[i], temperature[i]] {
            joints.extend_from_slice(&(x as f32).to_be_bytes());
        }
        joints.push(u8::try_from(joint_mode[i]).unwrap_or(0));
    }
    let mut cartesian = Vec::with_capacity(96);
    for x in v6("actual_TCP_pose").iter().chain(&tcp_offset) {
        cartesian.extend_from_slice(&x.to_be_bytes());
    }
    let mut packages = Vec::new();
    sub_package(&mut packages, 0, &mode);
    sub_package(&mut packages, 1, &joints);
    sub_package(&mut packages, 4, &cartesian);
    let mut out = ((packages.len() + 5) as i32).to_be_bytes().to_vec();
    out.push(ROBOT_STATE);
    out.extend(packages);
    out
}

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
    let _ = stream.set_read_timeout(Some(Duration::from_millis(20)));
    // A client that stops reading the state stream is dropped.
    let _ = stream.set_write_timeout(Some(Duration::from_millis(200)));
    let tcp_offset = pose_to_ur(&shared.cfg.tool.flange_to_tcp());
    let mut buf: Vec<u8> = Vec::new();
    let mut tmp = [0u8; 8192];
    let mut next_state = Instant::now() + STATE_PERIOD;
    while !shared.stopping() {
        match stream.read(&mut tmp) {
            Ok(0) => break,
            Ok(n) => buf.extend_from_slice(&tmp[..n]),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                let now = Instant::now();
                if now >= next_state {
                    let message = robot_state_message(&shared.robot(), tcp_offset);
                    if stream.write_all(&message).is_err() {
                        break;
                    }
                    // On schedule, without a burst after a stall.
                    next_state = (next_state + STATE_PERIOD).max(now);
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
