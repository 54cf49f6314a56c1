//! `usvla twin serve [--config FILE] [--session FILE]`: the UR7e twin on loopback (RTDE 30004,
//! secondary 30002, dashboard 29999 unless the config says otherwise). With `--session` the twin
//! holds the session's virtual patient as its environment and starts the arm at the session's
//! ready pose, so that `usvla run --config` on the same file (with `connect = "tcp"`) scans it.
//! With `--igtl PORT` it also streams that patient's ultrasound and camera images over
//! OpenIGTLink (and answers depth requests), as a clinic's PlusServer would.

use std::path::PathBuf;

use anyhow::Context;
use std::sync::Arc;

use supervisor::twin_frames::{PoseSource, TwinFrames};
use ur7e_twin::{Twin, TwinConfig};

/// `usvla twin ...`
#[derive(clap::Args)]
pub struct TwinArgs {
    #[command(subcommand)]
    command: TwinCommand,
}

#[derive(clap::Subcommand)]
enum TwinCommand {
    /// Serve the twin until interrupted. Prints one JSON line with the bound addresses.
    Serve {
        /// Twin config (TOML, see ur7e_twin::TwinConfig); defaults when absent.
        #[arg(long)]
        config: Option<PathBuf>,
        /// A session config (`usvla run` format): its subject lies on the bed and the arm
        /// starts above its task's scan pose.
        #[arg(long)]
        session: Option<PathBuf>,
        /// Also serve the patient's images over OpenIGTLink on this loopback port (needs
        /// `--session`; 0 picks a free port).
        #[arg(long, value_name = "PORT")]
        igtl: Option<u16>,
        /// Frames per second of the pushed OpenIGTLink streams.
        #[arg(long, default_value_t = 15.0, requires = "igtl")]
        igtl_fps: f64,
    },
}

/// Run a `usvla twin` command.
pub fn run(args: TwinArgs) -> anyhow::Result<std::process::ExitCode> {
    match args.command {
        TwinCommand::Serve {
            config,
            session,
            igtl,
            igtl_fps,
        } => serve(config, session, igtl.map(|port| (port, igtl_fps)))
            .map(|()| std::process::ExitCode::SUCCESS),
    }
}

fn serve(
    config: Option<PathBuf>,
    session: Option<PathBuf>,
    igtl: Option<(u16, f64)>,
) -> anyhow::Result<()> {
    let mut cfg = match &config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            TwinConfig::from_toml(&text).with_context(|| format!("in {}", path.display()))?
        }
        None => TwinConfig::default(),
    };
    if igtl.is_some() && session.is_none() {
        anyhow::bail!("--igtl needs --session: the frames show that session's patient");
    }
    let (twin, patient) = match &session {
        Some(path) => {
            let session = supervisor::config::SessionConfig::from_file(path)?;
            let scene = supervisor::scene::Scene::from_config(&session, &cfg.tool)?;
            cfg.initial_q_rad = scene.ready_q_rad;
            let patient = scene.patient.clone();
            (Twin::start(cfg, Box::new(scene.patient))?, Some(patient))
        }
        None => (Twin::start_configured(cfg)?, None),
    };
    let twin = Arc::new(twin);
    let frames = match (igtl, patient) {
        (Some((port, fps)), Some(patient)) => {
            let pose_twin = twin.clone();
            let pose: PoseSource = Arc::new(move || {
                let s = pose_twin.snapshot();
                (s.tcp_pose, s.time_s)
            });
            Some(
                TwinFrames::start(&format!("127.0.0.1:{port}"), patient, pose, fps)
                    .with_context(|| format!("OpenIGTLink on port {port}"))?,
            )
        }
        _ => None,
    };
    let mut ready = serde_json::json!({
        "rtde": twin.rtde_addr().to_string(),
        "secondary": twin.secondary_addr().to_string(),
        "dashboard": twin.dashboard_addr().to_string(),
        "clock": twin.config().clock,
    });
    if let Some(f) = &frames {
        ready["igtl"] = f.local_addr().to_string().into();
    }
    println!("{ready}");
    twin.wait();
    Ok(())
}
