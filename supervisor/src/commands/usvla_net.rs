//! `usvla policy init` and `usvla policy infer`, and the `usvla:DIR` policy spec: the native
//! US-VLA network (crate `usvla-net`).
//!
//! `--obs FILE` is the JSON form of `policy_api::Observation`:
//! `{"tick": 0, "robot_time_s": 0.0, "prompt": "...", "state": [x, y, z, roll, pitch, yaw],
//! "side_camera": IMAGE | null, "wrist_camera": IMAGE | null, "ultrasound": IMAGE | null,
//! "wrench": [fx, fy, fz, tx, ty, tz]}` with `IMAGE = {"height": H, "width": W,
//! "channels": 1 | 3 | 4, "data": [H * W * C bytes, row-major, interleaved]}`.
//! `--noise FILE` is a JSON array of `chunk_length` rows of `max_action_dim` numbers
//! (50 x 32 for both presets), the flow-matching start at t = 1.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, ValueEnum};
use policy_api::{Observation, Policy};
use serde_json::json;
use usvla_net::candle_core::DType;
use usvla_net::checkpoint::SamplingChange;
use usvla_net::nn::{Init, WEIGHT};
use usvla_net::{InitOptions, NetConfig, UsvlaPolicy, init_checkpoint};

/// Storage or compute precision.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Precision {
    /// 32-bit floats.
    F32,
    /// bfloat16.
    Bf16,
}

impl Precision {
    fn dtype(self) -> DType {
        match self {
            Self::F32 => DType::F32,
            Self::Bf16 => DType::BF16,
        }
    }
}

/// Arguments of `usvla policy init`.
#[derive(Args, Debug)]
pub struct InitArgs {
    /// Preset: tiny or full.
    #[arg(long, default_value = "tiny")]
    config: String,
    /// Seed of the weight stream.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory (created).
    #[arg(long)]
    out: PathBuf,
    /// Storage precision of model.safetensors.
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    dtype: Precision,
    /// Draw the fusion output projection at random instead of zeros (the paper's init), so
    /// that the ultrasound image moves the actions.
    #[arg(long)]
    live_fusion: bool,
}

/// Arguments of `usvla policy infer`.
#[derive(Args, Debug)]
pub struct InferArgs {
    /// Policy spec (usvla:DIR, hold, openpis://HOST:PORT, openpi://HOST:PORT, ...).
    #[arg(long)]
    policy: String,
    /// Observation JSON (see the module documentation).
    #[arg(long)]
    obs: PathBuf,
    /// Flow-matching noise JSON (usvla:DIR only).
    #[arg(long)]
    noise: Option<PathBuf>,
}

/// Arguments of `usvla policy export`.
#[derive(Args, Debug)]
pub struct ExportArgs {
    /// A `usvla train --out` checkpoint.
    #[arg(long)]
    from: PathBuf,
    /// The new directory: weights, config, statistics, tokenizer, provenance and loss curve
    /// under a fresh manifest.
    #[arg(long)]
    out: PathBuf,
    /// Sample the exported policy from starting noise of this standard deviation, 0 to 1
    /// (0: the most likely chunk, the same for the same observation; default: as the source)
    #[arg(long)]
    noise_scale: Option<f64>,
    /// Low-pass the exported policy's chunks: keep the first N cosine components of each
    /// value over the chunk's rows (0: off; default: as the source)
    #[arg(long)]
    low_pass: Option<usize>,
}

/// Runs `usvla policy export`: everything but the optimiser's moments and the trainer's
/// state, each file checked against the source's manifest.
pub fn export(args: &ExportArgs) -> Result<()> {
    let manifest = usvla_net::checkpoint::export(
        &args.from,
        &args.out,
        &[
            usvla_net::train::OPTIMISER_FILE,
            usvla_net::train::TRAINER_FILE,
        ],
        SamplingChange {
            noise_scale: args.noise_scale,
            low_pass_components: args.low_pass,
        },
    )
    .map_err(|e| anyhow!("{e}"))?;
    let bytes: u64 = manifest
        .files
        .keys()
        .filter_map(|name| std::fs::metadata(args.out.join(name)).ok())
        .map(|m| m.len())
        .sum();
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "out": args.out.display().to_string(),
            "files": manifest.files,
            "bytes": bytes,
        }))?
    );
    Ok(())
}

/// Loads `usvla:DIR` (the part after `usvla:`) on the default device in f32.
pub fn load_policy(dir: &str) -> Result<Box<dyn Policy>> {
    Ok(Box::new(load(Path::new(dir))?))
}

fn load(dir: &Path) -> Result<UsvlaPolicy> {
    UsvlaPolicy::load(dir, &usvla_net::default_device(), DType::F32)
        .map_err(|e| anyhow!("usvla:{}: {e}", dir.display()))
}

/// Runs `usvla policy init`.
pub fn init(args: InitArgs) -> Result<()> {
    let config = NetConfig::preset(&args.config).map_err(|e| anyhow!("{e}"))?;
    let options = InitOptions {
        seed: args.seed,
        dtype: args.dtype.dtype(),
        fusion_out: if args.live_fusion {
            WEIGHT
        } else {
            Init::Zeros
        },
    };
    let counts = config.parameter_counts();
    eprintln!(
        "usvla policy init: {} config, {} parameters, writing {}",
        config.name,
        counts.total(),
        args.out.display()
    );
    let manifest = init_checkpoint(&config, &options, &args.out).map_err(|e| anyhow!("{e}"))?;
    let report = json!({
        "out": args.out.display().to_string(),
        "config": config.name,
        "parameters": counts.total(),
        "parameter_counts": counts,
        "bf16_weight_bytes": counts.bf16_bytes(),
        "files": manifest.files,
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path, what: &str) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| anyhow!("{what} {}: {e}", path.display()))
}

/// Runs `usvla policy infer`.
pub fn infer(args: InferArgs) -> Result<()> {
    let observation: Observation = read_json(&args.obs, "observation")?;
    let (info, tick, actions) = match (&args.noise, args.policy.strip_prefix("usvla:")) {
        (Some(noise), Some(dir)) => {
            let noise: Vec<Vec<f32>> = read_json(noise, "noise")?;
            let policy = load(Path::new(dir))?;
            let actions = policy
                .infer_with_noise(&observation, &noise)
                .map_err(|e| anyhow!("{e}"))?;
            (policy.info(), observation.tick, actions)
        }
        (Some(_), None) => bail!("--noise is only accepted with a usvla:DIR policy"),
        (None, _) => {
            let mut policy = super::policy::policy_from_spec(&args.policy)?;
            let chunk = policy.infer(&observation).map_err(|e| anyhow!("{e}"))?;
            (policy.info(), chunk.observation_tick, chunk.actions)
        }
    };
    let report = json!({
        "policy": info.name,
        "weights_sha256": info.weights_sha256,
        "observation_tick": tick,
        "rows": actions.len(),
        "cols": actions.first().map_or(0, Vec::len),
        "actions": actions,
    });
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
