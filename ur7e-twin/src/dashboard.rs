//! The twin's dashboard server subset (29999): one command per line, one answer per line.
//!
//! Commands: `robotmode`, `safetystatus`, `safetymode`, `power on`, `power off`,
//! `brake release`, `unlock protective stop`, `play`, `stop`, `pause`, `running`,
//! `programState`, `PolyscopeVersion`, `quit`. Anything else: `Could not understand: '...'`.

use std::io::{BufRead, BufReader, ErrorKind, Write};
use std::net::TcpStream;
use std::sync::Arc;
use std::time::Duration;

use super::Shared;
use super::robot::{Robot, robot_mode, safety_mode};

fn robot_mode_name(m: i32) -> &'static str {
    match m {
        robot_mode::POWER_OFF => "POWER_OFF",
        robot_mode::IDLE => "IDLE",
        robot_mode::RUNNING => "RUNNING",
        4 => "POWER_ON",
        _ => "BOOTING",
    }
}

fn safety_name(m: i32) -> &'static str {
    match m {
        safety_mode::NORMAL => "NORMAL",
        safety_mode::PROTECTIVE_STOP => "PROTECTIVE_STOP",
        _ => "FAULT",
    }
}

/// The answer to one dashboard command.
pub(crate) fn answer(robot: &mut Robot, line: &str) -> String {
    let cmd = line.trim();
    match cmd {
        "robotmode" => format!("Robotmode: {}", robot_mode_name(robot.robot_mode)),
        "safetystatus" => format!("Safetystatus: {}", safety_name(robot.safety_mode)),
        "safetymode" => format!("Safetymode: {}", safety_name(robot.safety_mode)),
        "power on" => {
            robot.power_on();
            "Powering on".into()
        }
        "power off" => {
            robot.power_off();
            "Powering off".into()
        }
        "brake release" => {
            if robot.brake_release() {
                "Brake releasing".into()
            } else {
                "Brake release failed: robot is powered off".into()
            }
        }
        "unlock protective stop" => match robot.unlock_protective_stop() {
            Ok(()) => "Protective stop releasing".into(),
            Err(why) => why,
        },
        "play" => {
            if !robot.program_loaded {
                "Failed to execute: Play".into()
            } else if robot.program_running() {
                "Starting program".into()
            } else {
                match robot.start_program() {
                    Ok(()) => "Starting program".into(),
                    Err(_) => "Failed to execute: Play".into(),
                }
            }
        }
        "stop" => {
            robot.stop_program("dashboard stop");
            "Stopped".into()
        }
        "pause" => {
            robot.stop_program("dashboard pause");
            "Pausing program".into()
        }
        "running" => format!("Program running: {}", robot.program_running()),
        "programState" => {
            if robot.program_running() {
                "PLAYING usvla_servo".into()
            } else {
                "STOPPED usvla_servo".into()
            }
        }
        "PolyscopeVersion" => "URSoftware 5.21.0 (twin)".into(),
        "quit" => "Disconnected".into(),
        other => format!(
            "Could not understand: '{}'",
            other.chars().take(80).collect::<String>()
        ),
    }
}

/// Serve one dashboard connection.
pub(crate) fn serve(shared: Arc<Shared>, stream: TcpStream) {
    let _ = stream.set_read_timeout(Some(Duration::from_millis(100)));
    let _ = stream.set_write_timeout(Some(Duration::from_millis(200)));
    let Ok(mut writer) = stream.try_clone() else {
        return;
    };
    if writer
        .write_all(b"Connected: Universal Robots Dashboard Server\n")
        .is_err()
    {
        return;
    }
    let mut reader = BufReader::new(stream);
    let mut line = Vec::new();
    while !shared.stopping() {
        match reader.read_until(b'\n', &mut line) {
            Ok(0) => break,
            Ok(_) if !line.ends_with(b"\n") => break,
            Ok(_) => {}
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                if line.len() > 4096 {
                    break;
                }
                continue;
            }
            Err(_) => break,
        }
        let text = String::from_utf8_lossy(&line).into_owned();
        line.clear();
        let reply = {
            let mut robot = shared.robot();
            answer(&mut robot, &text)
        };
        if writer.write_all(format!("{reply}\n").as_bytes()).is_err() || text.trim() == "quit" {
            break;
        }
    }
}
