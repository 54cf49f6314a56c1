//! `usvla twin serve [--config FILE] [--session FILE]`: the UR7e twin on loopback (RTDE 30004,
//! secondary 30002, dashboard 29999 unless the config says otherwise). With `--session` the twin
//! holds the session's virtual patient as its environment and starts the arm at the session's
//! ready pose, so that `usvla run --config` on the same file (with `connect = "tcp"`) scans it.

use std::path::PathBuf;

use anyhow::Context;
use hw_ur7e::twin::{Twin, TwinConfig};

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
        /// Twin config (TOML, see hw_ur7e::twin::TwinConfig); defaults when absent.
        #[arg(long)]
        config: Option<PathBuf>,
        /// A session config (`usvla run` format): its subject lies on the bed and the arm
        /// starts above its task's scan pose.
        #[arg(long)]
        session: Option<PathBuf>,
    },
}

/// Run a `usvla twin` command.
pub fn run(args: TwinArgs) -> anyhow::Result<std::process::ExitCode> {
    match args.command {
        TwinCommand::Serve { config, session } => {
            serve(config, session).map(|()| std::process::ExitCode::SUCCESS)
        }
    }
}

fn serve(config: Option<PathBuf>, session: Option<PathBuf>) -> anyhow::Result<()> {
    let mut cfg = match &config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            TwinConfig::from_toml(&text).with_context(|| format!("in {}", path.display()))?
        }
        None => TwinConfig::default(),
    };
    let twin = match &session {
        Some(path) => {
            let session = supervisor::config::SessionConfig::from_file(path)?;
            let scene = supervisor::scene::Scene::from_config(&session, &cfg.tool)?;
            cfg.initial_q_rad = scene.ready_q_rad;
            Twin::start(cfg, Box::new(scene.patient))?
        }
        None => Twin::start_configured(cfg)?,
    };
    let ready = serde_json::json!({
        "rtde": twin.rtde_addr().to_string(),
        "secondary": twin.secondary_addr().to_string(),
        "dashboard": twin.dashboard_addr().to_string(),
        "clock": twin.config().clock,
    });
    println!("{ready}");
    twin.wait();
    Ok(())
}
