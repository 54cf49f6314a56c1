//! `usvla train`: flow-matching behaviour cloning of the US-VLA network on a `usvla record`
//! dataset, with checkpoints, resume, a progress bar and a loss curve.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, ValueEnum};
use serde_json::json;
use supervisor::training::{self, TrainPlan, Variant};
use usvla_net::NetConfig;

/// The inputs the network learns from.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum VariantArg {
    /// USFM ultrasound tokens fused into the action expert (the full US-VLA).
    Full,
    /// Cameras and language only.
    NoUs,
}

/// Options of `usvla train`.
#[derive(Args)]
pub struct TrainArgs {
    /// A LeRobot v3.0 dataset directory (`usvla record --out`); repeat to train on several,
    /// read in the order given.
    #[arg(long, required = true)]
    pub dataset: Vec<PathBuf>,
    /// Network preset: small (trains on a CPU), tiny (tests) or full.
    #[arg(long, default_value = "small")]
    pub config: String,
    /// Which inputs the network uses.
    #[arg(long, value_enum, default_value_t = VariantArg::Full)]
    pub variant: VariantArg,
    /// Checkpoint directory (`usvla demo --policy usvla:DIR` loads it); must not exist unless
    /// --resume.
    #[arg(long)]
    pub out: PathBuf,
    /// Optimiser steps to have taken when the command ends (with --resume: in all).
    #[arg(long, default_value_t = 6000)]
    pub steps: u64,
    /// Length of the learning-rate schedule in steps (default: --steps); train part of a run
    /// now and --resume it later with the same schedule.
    #[arg(long)]
    pub schedule_steps: Option<u64>,
    /// Samples per step.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Seed of the weights, batches and flow-matching draws.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Every N-th frame of an episode is a training observation.
    #[arg(long, default_value_t = 3)]
    pub frame_stride: usize,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 200)]
    pub checkpoint_every: u64,
    /// Peak learning rate (linear warm-up over 5 % of the schedule, cosine decay to a tenth).
    #[arg(long, default_value_t = 3e-4)]
    pub lr: f64,
    /// Threads each batch's gradient is computed on; part of the run's settings, so the
    /// numbers do not depend on the machine.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Largest random shift of the camera images in pixels (augmentation; 0: none).
    #[arg(long, default_value_t = 4)]
    pub shift_px: usize,
    /// Go on from the checkpoint in --out (the same steps as an unbroken run).
    #[arg(long)]
    pub resume: bool,
}

/// Runs this command again with candle's pool single-threaded where it is not yet
/// (`usvla_net::train::single_threaded_pool_command` says why), and gives its exit code.
fn rerun_with_a_single_threaded_pool() -> anyhow::Result<Option<ExitCode>> {
    let Some(mut command) = usvla_net::train::single_threaded_pool_command()? else {
        return Ok(None);
    };
    let status = command.status()?;
    Ok(Some(match status.code() {
        Some(0) => ExitCode::SUCCESS,
        Some(code) => ExitCode::from(u8::try_from(code).unwrap_or(1)),
        None => ExitCode::FAILURE,
    }))
}

/// Trains.
pub fn run(args: &TrainArgs) -> anyhow::Result<ExitCode> {
    if let Some(code) = rerun_with_a_single_threaded_pool()? {
        return Ok(code);
    }
    let plan = TrainPlan {
        datasets: args.dataset.clone(),
        config: NetConfig::preset(&args.config)?,
        variant: match args.variant {
            VariantArg::Full => Variant::Full,
            VariantArg::NoUs => Variant::NoUltrasound,
        },
        out: args.out.clone(),
        steps: args.steps,
        schedule_steps: args.schedule_steps.unwrap_or(args.steps),
        batch: args.batch,
        seed: args.seed,
        frame_stride: args.frame_stride,
        checkpoint_every: args.checkpoint_every,
        resume: args.resume,
        peak_lr: args.lr,
        workers: args.workers,
        shift_px: args.shift_px,
        command: std::env::args().collect::<Vec<_>>().join(" "),
    };
    let bar = super::progress_bar(args.steps as usize, "steps");
    let report = training::train(&plan, &mut |p| {
        bar.set_position(p.step);
        bar.set_message(format!(
            "loss {:.4}, grad norm {:.3}, lr {:.2e}, {:.1} samples/s",
            p.figures.loss,
            p.figures.update.grad_norm,
            p.figures.update.learning_rate,
            p.samples_per_s
        ));
    })?;
    bar.finish_and_clear();
    super::print_json(&json!({
        "out": plan.out.display().to_string(),
        "episodes": report.episodes,
        "samples": report.samples,
        "parameters": report.parameters,
        "steps_run": report.steps_run,
        "first_loss": report.first_and_last_loss.map(|l| l.0),
        "last_loss": report.first_and_last_loss.map(|l| l.1),
        "samples_per_s": report.samples_per_s,
        "datasets": report.datasets,
    }))?;
    Ok(ExitCode::SUCCESS)
}
