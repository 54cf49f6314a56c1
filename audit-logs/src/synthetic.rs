//! Deterministic synthetic session content, for tests, benchmarks and the external-reader check
//! (`examples/write_session.rs`). Every record is a well-formed instance of its real type; the
//! values follow a simple scripted scan (approach, contact, scan, retract) so that summaries
//! have something to report.

use std::collections::BTreeMap;

use crate::records::*;
use crate::writer::{AttachmentData, SessionWriter};
use crate::{AuditError, LogError};

/// Robot time of tick `tick` at 15 Hz, ns.
pub fn tick_time_ns(tick: u64) -> u64 {
    tick * 1_000_000_000 / 15
}

/// A plausible tick record: the filter limits the force late in the scan and falls back every
/// 50th tick.
pub fn tick_record(tick: u64) -> TickRecord {
    let t = tick_time_ns(tick);
    let phase = tick as f64 / 15.0;
    let force_n = 8.0 + 4.0 * (phase * 0.7).sin();
    let fallback = tick % 50 == 49;
    let mut interventions = Vec::new();
    if force_n > 11.0 {
        interventions.push("contact_force".to_string());
    }
    if tick.is_multiple_of(7) {
        interventions.push("speed".to_string());
    }
    let target = [
        0.4 + 0.001 * phase,
        -0.1,
        0.25 - 0.0005 * phase,
        3.1,
        0.05,
        0.0,
    ];
    TickRecord {
        tick,
        robot_time_ns: t,
        supervisor_state: if tick < 30 { "approach" } else { "scanning" }.to_string(),
        request: serde_json::json!({
            "state": {"tcp_pose": target, "force_n": force_n},
            "limits": {"f_max_n": 20.0, "v_max_m_s": 0.05},
            "nominal": [0.001, 0.0, -0.0005, 0.0, 0.0, 0.0],
        }),
        decision: if fallback {
            serde_json::Value::Null
        } else {
            serde_json::json!({"u": [0.001, 0.0, -0.0004, 0.0, 0.0, 0.0], "status": "solved"})
        },
        verifier: VerifierVerdict {
            passed: !fallback,
            violations: Vec::new(),
        },
        interventions,
        outcome: if fallback {
            TickOutcome::Fallback {
                fallback: "hold".into(),
                reason: "qp_timeout".into(),
                target_pose: None,
            }
        } else {
            TickOutcome::Command {
                target_pose: target,
            }
        },
        plan_target: (!fallback).then_some(target),
        measured: TickMeasurements {
            force_n,
            surface_distance_m: Some(-0.002 - 0.001 * (phase * 0.3).cos()),
            tilt_rad: 0.2 + 0.1 * (phase * 0.2).sin(),
        },
    }
}

/// A robot state package at robot time `t_ns`.
pub fn robot_state(t_ns: u64) -> RobotStateRecord {
    let s = t_ns as f64 * 1e-9;
    RobotStateRecord {
        robot_time_ns: t_ns,
        q_rad: [0.1 * s.sin(), -1.2, 1.5, -1.8, -1.57, 0.01 * s],
        qd_rad_s: [0.1 * s.cos(), 0.0, 0.0, 0.0, 0.0, 0.01],
        tcp_pose: [0.4, -0.1, 0.25, 3.1, 0.05, 0.0],
        tcp_wrench: [0.1, -0.2, 8.0 + s.sin(), 0.01, 0.0, 0.0],
        robot_mode: 7,
        safety_mode: 1,
    }
}

/// A chunk record for chunk `index` from the observation at `obs_tick`.
pub fn chunk_record(index: u64, obs_tick: u64) -> ChunkRecord {
    let mut digests = BTreeMap::new();
    for name in ["side_camera", "wrist_camera", "ultrasound_camera", "state"] {
        digests.insert(
            name.to_string(),
            crate::chain::to_hex(&crate::chain::sha256(
                format!("{name}{obs_tick}").as_bytes(),
            )),
        );
    }
    ChunkRecord {
        chunk_index: index,
        obs_tick,
        robot_time_ns: tick_time_ns(obs_tick) + 150_000_000,
        observation_digests: digests,
        raw_actions: (0..50)
            .map(|k| vec![0.4 + 1e-4 * k as f64, -0.1, 0.25, 3.1, 0.05, 0.0])
            .collect(),
        request: serde_json::json!({"steps": 50}),
        decision: serde_json::json!({"status": "solved"}),
        accepted: index % 10 != 9,
        rejection: (index % 10 == 9).then(|| "non-finite action".to_string()),
    }
}

/// A deterministic image with `channels` (1: mono8, 3: rgb8) of speckle-like bytes.
pub fn image(
    width: u32,
    height: u32,
    channels: u32,
    t_ns: u64,
    frame: &str,
    seed: u64,
) -> RawImage {
    let n = (width * height * channels) as usize;
    let mut data = Vec::with_capacity(n);
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ t_ns;
    for i in 0..n {
        // xorshift64*, then fold in a smooth gradient so the bytes compress a little.
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        let noise = (x.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 58) as u8;
        data.push(((i / channels as usize) % width as usize) as u8 / 2 + noise);
    }
    RawImage {
        timestamp: Time::from_ns(t_ns),
        frame_id: frame.to_string(),
        width,
        height,
        encoding: if channels == 1 { "mono8" } else { "rgb8" }.to_string(),
        step: width * channels,
        data,
    }
}

/// Sizes of the scripted session.
#[derive(Debug, Clone)]
pub struct Script {
    /// Ticks at 15 Hz.
    pub ticks: u64,
    /// Robot state packages per tick (500 Hz is about 33).
    pub states_per_tick: u64,
    /// Ultrasound image (width, height, channels), or none.
    pub ultrasound: Option<(u32, u32, u32)>,
    /// Side and wrist camera size (width, height), or none.
    pub cameras: Option<(u32, u32)>,
}

impl Script {
    /// A small session of `ticks` ticks with small images.
    pub fn small(ticks: u64) -> Self {
        Script {
            ticks,
            states_per_tick: 4,
            ultrasound: Some((32, 24, 1)),
            cameras: Some((16, 12)),
        }
    }
}

/// Attaches the usual files (config, manifest, URDF, control program, limits) with small
/// synthetic content.
pub fn attach_standard(w: &SessionWriter) -> Result<(), LogError> {
    for (name, media, text) in [
        ("config.toml", "application/toml", "[session]\ntask = 4\n"),
        (
            "policy-manifest.toml",
            "application/toml",
            "kind = \"expert\"\nchunk = 50\n",
        ),
        ("ur7e.urdf", "application/xml", "<robot name=\"ur7e\"/>\n"),
        (
            "control.script",
            "text/plain",
            "def usvla_control():\n  sync()\nend\n",
        ),
        (
            "limits.toml",
            "application/toml",
            "f_max_n = 20.0\nv_max_m_s = 0.05\n",
        ),
    ] {
        w.attach(AttachmentData {
            name: name.into(),
            media_type: media.into(),
            data: text.as_bytes().to_vec(),
        })?;
    }
    Ok(())
}

/// Logs the scripted records of tick `tick` (state transitions, robot states, images, pose,
/// transform, chunk, tick, log line, an operator action and a fault now and then).
pub fn log_tick(w: &SessionWriter, script: &Script, tick: u64) -> Result<(), LogError> {
    let t = tick_time_ns(tick);
    if tick == 0 {
        w.log_wait(OperatorAction {
            robot_time_ns: t,
            operator: "op-1".into(),
            action: "start".into(),
            detail: String::new(),
        })?;
        w.log_wait(StateTransition {
            robot_time_ns: t,
            from: "idle".into(),
            to: "approach".into(),
            reason: "operator start".into(),
        })?;
    }
    if tick == 30 {
        w.log_wait(StateTransition {
            robot_time_ns: t,
            from: "approach".into(),
            to: "scanning".into(),
            reason: "contact".into(),
        })?;
    }
    for k in 0..script.states_per_tick {
        w.log_wait(robot_state(
            t + k * tick_time_ns(1) / script.states_per_tick.max(1),
        ))?;
    }
    if let Some((wd, ht, ch)) = script.ultrasound {
        w.log_wait(crate::Entry::Image {
            topic: topics::ULTRASOUND.into(),
            image: image(wd, ht, ch, t, "ultrasound", 1),
        })?;
    }
    if let Some((wd, ht)) = script.cameras {
        w.log_wait(crate::Entry::Image {
            topic: topics::SIDE_CAMERA.into(),
            image: image(wd, ht, 3, t, "side_camera", 2),
        })?;
        w.log_wait(crate::Entry::Image {
            topic: topics::WRIST_CAMERA.into(),
            image: image(wd, ht, 3, t, "wrist_camera", 3),
        })?;
    }
    let pose = Pose {
        position: Vector3 {
            x: 0.4,
            y: -0.1,
            z: 0.25,
        },
        orientation: Quaternion {
            x: 1.0,
            y: 0.0,
            z: 0.0,
            w: 0.0,
        },
    };
    w.log_wait(crate::Entry::Pose {
        topic: "/probe/pose".into(),
        pose: PoseInFrame {
            timestamp: Time::from_ns(t),
            frame_id: "base".into(),
            pose,
        },
    })?;
    w.log_wait(crate::Entry::Transform {
        topic: "/tf".into(),
        transform: FrameTransform {
            timestamp: Time::from_ns(t),
            parent_frame_id: "base".into(),
            child_frame_id: "tcp".into(),
            translation: pose.position,
            rotation: pose.orientation,
        },
    })?;
    if tick.is_multiple_of(10) {
        w.log_wait(chunk_record(tick / 10, tick))?;
    }
    w.log_wait(tick_record(tick))?;
    if tick.is_multiple_of(15) {
        w.log_wait(LogLine {
            timestamp: Time::from_ns(t),
            level: log_level::INFO,
            message: format!("tick {tick}"),
            name: "supervisor".into(),
            file: "control.rs".into(),
            line: 1,
        })?;
    }
    if tick % 100 == 99 {
        w.log_wait(FaultRecord {
            robot_time_ns: t,
            source: "driver".into(),
            code: "stale_state".into(),
            message: "state 12 ms old".into(),
        })?;
    }
    Ok(())
}

/// Writes a whole scripted session to `path` (signed with `key`), finishing it.
pub fn write_session(
    path: &std::path::Path,
    key: ed25519_dalek::SigningKey,
    script: &Script,
    options: crate::WriterOptions,
) -> Result<crate::SessionStats, AuditError> {
    let mut info = crate::SessionInfo::new("synthetic-session", "subject-0001");
    info.policy = Some(PolicyIdentity {
        name: "expert".into(),
        version: "1".into(),
        weights_sha256: None,
    });
    info.limits_sha256 = Some(crate::chain::to_hex(&crate::chain::sha256(
        b"f_max_n = 20.0\nv_max_m_s = 0.05\n",
    )));
    let w = SessionWriter::create(path, info, key, options)?;
    let log_err = |e: LogError| AuditError::Writer(e.to_string());
    attach_standard(&w).map_err(log_err)?;
    for tick in 0..script.ticks {
        log_tick(&w, script, tick).map_err(log_err)?;
    }
    w.finish("scripted end", tick_time_ns(script.ticks))
}
