//! `usvla train`'s engine: a LeRobot v3.0 dataset of `usvla record` into flow-matching
//! samples, the seeded training loop of `usvla_net::train` with checkpoints and resume, the
//! loss log and its curve.
//!
//! The dataset stores poses as rotation vectors; the US-VLA policy speaks absolute TCP poses in
//! roll-pitch-yaw, so states and actions are converted here. Where the network's
//! configuration asks for it, the recorded axial contact force follows the pose in the state,
//! and action rows are measured from the state (`usvla_net::config::ActionFrame`). The
//! statistics written into the checkpoint's `norm_stats.json` are the quantiles of the values
//! the network sees (angles centred on their circular mean first, see
//! `usvla_net::observe::centre_angles`).
//!
//! This module must never overwrite a directory it did not write (an existing `--out` is only
//! taken up with `--resume`), and never leave a half-written checkpoint where a complete one
//! was: a checkpoint is written beside the output and renamed over it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use lerobot_dataset::{DatasetError, Frame, RgbImage, read_frames, summarize};
use policy_api::rotation::convert;
use policy_api::{Image, Observation, RotationConvention};
use sha2::{Digest, Sha256};
use thiserror::Error;
use usvla_net::candle_core::{DType, Device};
use usvla_net::norm::{NormStats, Stats};
use usvla_net::observe::{ANGLE_DIMS, ImageInputs, Preprocessor, wrap_near};
use usvla_net::tokenize::tiny_tokenizer_json;
use usvla_net::train::{AdamWConfig, RunSettings, TrainSample, TrainStep, Trainer};
use usvla_net::{NetConfig, NetError};

use crate::plot::{Axis, Figure, PALETTE, Series, Style};

/// The dataset features training reads (`crate::dataset::spec`).
const STATE: &str = "observation.state";
const ACTION: &str = "action";
const SIDE: &str = "observation.images.side";
const WRIST: &str = "observation.images.wrist";
const ULTRASOUND: &str = "observation.images.ultrasound";
const CONTACT_FORCE: &str = "observation.contact_force_n";

/// Why training could not go on.
#[derive(Debug, Error)]
pub enum TrainError {
    /// The dataset could not be read or lacks what training needs.
    #[error("dataset {path}: {reason}")]
    Dataset {
        /// Dataset directory.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The network, the trainer or a checkpoint refused.
    #[error(transparent)]
    Net(#[from] NetError),
    /// A file could not be written or read.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The failure.
        error: std::io::Error,
    },
    /// A bad plan.
    #[error("{0}")]
    Plan(String),
}

impl From<DatasetError> for TrainError {
    fn from(e: DatasetError) -> Self {
        TrainError::Plan(e.to_string())
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |error| TrainError::Io {
        path: path.to_path_buf(),
        error,
    }
}

/// Which inputs the network learns from (the paper's ablations).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Variant {
    /// The full US-VLA: USFM tokens fused into the expert's output.
    Full,
    /// Cameras and language only: the ultrasound branch never runs, so its zero-initialised
    /// output projection stays zero and inference ignores the ultrasound image exactly.
    NoUltrasound,
}

/// Everything one `usvla train` run needs.
#[derive(Clone, Debug)]
pub struct TrainPlan {
    /// The LeRobot dataset directories, read in this order (at least one).
    pub datasets: Vec<PathBuf>,
    /// Network size.
    pub config: NetConfig,
    /// Inputs used.
    pub variant: Variant,
    /// Checkpoint directory.
    pub out: PathBuf,
    /// Optimiser steps to have taken when this invocation ends.
    pub steps: u64,
    /// Step at which the cosine schedule reaches its final rate (a new run's schedule; a
    /// resumed run keeps the one it began with).
    pub schedule_steps: u64,
    /// Samples per step.
    pub batch: usize,
    /// Seed of the weights, the batches and the flow draws.
    pub seed: u64,
    /// Every `frame_stride`-th frame of an episode is a training observation (the action
    /// chunks still use every frame).
    pub frame_stride: usize,
    /// Steps between checkpoints.
    pub checkpoint_every: u64,
    /// Go on from the checkpoint in `out`.
    pub resume: bool,
    /// Peak learning rate.
    pub peak_lr: f64,
    /// Threads a batch's gradient is computed on (fixed for the run).
    pub workers: usize,
    /// Largest random shift of the camera images, px.
    pub shift_px: usize,
    /// The command line, written into the checkpoint's `training.json`.
    pub command: String,
}

/// A progress report after each step.
#[derive(Clone, Copy, Debug)]
pub struct TrainProgress {
    /// Steps done.
    pub step: u64,
    /// Of.
    pub steps: u64,
    /// This step's figures.
    pub figures: TrainStep,
    /// Training samples per second over this run so far.
    pub samples_per_s: f64,
}

/// What a finished run did.
#[derive(Clone, Debug)]
pub struct TrainReport {
    /// Episodes and training observations read.
    pub episodes: usize,
    /// Training observations.
    pub samples: usize,
    /// Parameters.
    pub parameters: usize,
    /// Steps taken in this invocation.
    pub steps_run: u64,
    /// Loss of the first and the last step of this invocation.
    pub first_and_last_loss: Option<(f64, f64)>,
    /// Samples per second.
    pub samples_per_s: f64,
    /// Each dataset and the SHA-256 over its files ([`dataset_sha256`]), in the plan's order.
    pub datasets: Vec<DatasetUsed>,
}

/// A dataset a checkpoint was trained on.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct DatasetUsed {
    /// Its directory.
    pub path: String,
    /// [`dataset_sha256`] of it.
    pub sha256: String,
}

/// One episode's poses in the policy's convention.
#[derive(Default)]
struct EpisodeRows {
    task: String,
    states: Vec<Vec<f64>>,
    actions: Vec<Vec<f64>>,
    /// `(frame, images)` of the frames that become training observations.
    observations: Vec<(usize, ImageInputs)>,
}

fn to_image(rgb: &RgbImage) -> Result<Image, TrainError> {
    Image::new(rgb.height as usize, rgb.width as usize, 3, rgb.data.clone())
        .map_err(|e| TrainError::Plan(e.to_string()))
}

/// Values of a pose: position, then three of rotation.
const POSE_VALUES: usize = 6;

/// Position, then roll-pitch-yaw, from a dataset pose (position, rotation vector).
fn pose_rpy(values: &[f32]) -> Result<Vec<f64>, String> {
    if values.len() != POSE_VALUES {
        return Err(format!(
            "a pose has {} values, expected {POSE_VALUES}",
            values.len()
        ));
    }
    let v: Vec<f64> = values.iter().map(|&x| f64::from(x)).collect();
    let rpy = convert(
        RotationConvention::RotationVector,
        RotationConvention::RollPitchYaw,
        &v[3..],
    )
    .map_err(|e| e.to_string())?;
    Ok([&v[..3], &rpy[..]].concat())
}

/// Reads every episode of every dataset, in order; prepares the images of every `stride`-th
/// frame with `images_only`.
fn read_episodes(
    plan: &TrainPlan,
    images_only: &Preprocessor,
) -> Result<Vec<EpisodeRows>, TrainError> {
    let mut all = Vec::new();
    for dataset in &plan.datasets {
        all.extend(read_dataset(plan, dataset, images_only)?);
    }
    Ok(all)
}

/// The episodes of one dataset, in `episode_index` order.
fn read_dataset(
    plan: &TrainPlan,
    dataset: &Path,
    images_only: &Preprocessor,
) -> Result<Vec<EpisodeRows>, TrainError> {
    let mut episodes: BTreeMap<u64, EpisodeRows> = BTreeMap::new();
    let bad = |reason: String| TrainError::Dataset {
        path: dataset.to_path_buf(),
        reason,
    };
    read_frames::<TrainError>(dataset, |frame: Frame<'_>| {
        let at = |what: &str| {
            bad(format!(
                "episode {} frame {}: {what}",
                frame.episode_index, frame.frame_index
            ))
        };
        let state = pose_rpy(
            frame
                .vector(STATE)
                .ok_or_else(|| at("no observation.state"))?,
        )
        .map_err(|e| at(&e))?;
        let mut state = state[..plan.config.state_dim].to_vec();
        if plan.config.force_in_state {
            match frame.vector(CONTACT_FORCE) {
                Some(&[force]) => state.push(f64::from(force)),
                _ => return Err(at("no observation.contact_force_n")),
            }
        }
        let action =
            pose_rpy(frame.vector(ACTION).ok_or_else(|| at("no action"))?).map_err(|e| at(&e))?;
        let episode = episodes.entry(frame.episode_index).or_default();
        episode.task = frame.task.to_string();
        let index = episode.states.len();
        if index.is_multiple_of(plan.frame_stride) {
            let image = |name: &str| -> Result<Option<Image>, TrainError> {
                frame.image(name).map(to_image).transpose()
            };
            let observation = Observation {
                tick: frame.frame_index,
                robot_time_s: 0.0,
                prompt: frame.task.to_string(),
                state: state.clone(),
                side_camera: image(SIDE)?,
                wrist_camera: image(WRIST)?,
                ultrasound: match plan.variant {
                    Variant::Full => image(ULTRASOUND)?,
                    Variant::NoUltrasound => None,
                },
                wrench: [0.0; 6],
            };
            if observation.side_camera.is_none() || observation.wrist_camera.is_none() {
                return Err(at("a camera image is missing"));
            }
            episode
                .observations
                .push((index, images_only.images(&observation)?));
        }
        episode.states.push(state);
        episode.actions.push(action);
        Ok(())
    })?;
    if episodes.is_empty() {
        return Err(bad("no episodes".into()));
    }
    Ok(episodes.into_values().collect())
}

/// Mean, standard deviation and 1 % / 99 % quantiles of each dimension of `rows` (as the
/// dataset's own `stats.json` computes them), the angles of [`ANGLE_DIMS`] first moved to
/// within half a turn of their circular mean.
fn stats_of(rows: &[&Vec<f64>], dim: usize) -> Stats {
    let mut stats = Stats {
        mean: vec![],
        std: vec![],
        q01: vec![],
        q99: vec![],
    };
    for d in 0..dim {
        let mut values: Vec<f64> = rows.iter().map(|r| r[d]).collect();
        if ANGLE_DIMS.contains(&d) {
            let (s, c) = values
                .iter()
                .fold((0.0, 0.0), |(s, c), a| (s + a.sin(), c + a.cos()));
            let centre = s.atan2(c);
            values.iter_mut().for_each(|a| *a = wrap_near(*a, centre));
        }
        let Some(summary) = summarize(&mut values) else {
            continue;
        };
        stats.mean.push(summary.mean);
        stats.std.push(summary.std);
        stats.q01.push(summary.q01());
        stats.q99.push(summary.q99());
    }
    stats
}

/// The dataset's normalisation statistics in openpi's `norm_stats.json` layout: of the
/// network states, and of the action rows as the network sees them (in its action frame,
/// every row of every frame's chunk measured from that frame's state).
fn norm_stats(episodes: &[EpisodeRows], preprocessor: &Preprocessor) -> NormStats {
    let config = preprocessor.config();
    let states: Vec<&Vec<f64>> = episodes.iter().flat_map(|e| &e.states).collect();
    let network_rows: Vec<Vec<f64>> = episodes
        .iter()
        .flat_map(|e| {
            e.states.iter().enumerate().flat_map(|(frame, state)| {
                let end = (frame + config.chunk_length).min(e.actions.len());
                e.actions[frame..end]
                    .iter()
                    .map(|row| preprocessor.to_network_frame(row, state))
            })
        })
        .collect();
    let actions: Vec<&Vec<f64>> = network_rows.iter().collect();
    NormStats {
        norm_stats: [
            ("state".to_string(), stats_of(&states, config.state_width())),
            ("actions".to_string(), stats_of(&actions, config.action_dim)),
        ]
        .into_iter()
        .collect(),
    }
}

/// SHA-256 over every file of the dataset: the sorted `relative path\0file SHA-256\n` lines.
pub fn dataset_sha256(root: &Path) -> Result<String, TrainError> {
    fn walk(dir: &Path, root: &Path, out: &mut Vec<(String, String)>) -> Result<(), TrainError> {
        for entry in std::fs::read_dir(dir).map_err(io(dir))? {
            let path = entry.map_err(io(dir))?.path();
            if path.is_dir() {
                walk(&path, root, out)?;
            } else {
                let rel = path
                    .strip_prefix(root)
                    .unwrap_or(&path)
                    .display()
                    .to_string();
                out.push((rel, crate::dataset::file_sha256(&path).map_err(io(&path))?));
            }
        }
        Ok(())
    }
    let mut files = Vec::new();
    walk(root, root, &mut files)?;
    files.sort();
    let mut hasher = Sha256::new();
    for (rel, sha) in files {
        hasher.update(format!("{rel}\0{sha}\n"));
    }
    Ok(format!("{:x}", hasher.finalize()))
}

/// Every training sample of the dataset, and the statistics they were normalised with.
fn samples(
    plan: &TrainPlan,
    device: &Device,
) -> Result<(Vec<TrainSample>, NormStats, usize), TrainError> {
    let tokenizer = tiny_tokenizer_json();
    let c = &plan.config;
    let unit = NormStats::unit(c.state_width(), c.action_dim).to_json();
    let images_only = Preprocessor::new(c, &unit, tokenizer.as_bytes(), device)?;
    let episodes = read_episodes(plan, &images_only)?;
    let stats = norm_stats(&episodes, &images_only);
    let preprocessor = Preprocessor::new(c, &stats.to_json(), tokenizer.as_bytes(), device)?;
    let mut out = Vec::new();
    for episode in &episodes {
        for (frame, images) in &episode.observations {
            let end = (frame + c.chunk_length).min(episode.actions.len());
            out.push(TrainSample::new(
                &preprocessor,
                &episode.task,
                &episode.states[*frame],
                images.clone(),
                &episode.actions[*frame..end],
            )?);
        }
    }
    Ok((out, stats, episodes.len()))
}

/// `training.json`: how a checkpoint was made.
#[derive(serde::Serialize)]
struct Provenance<'a> {
    command: &'a str,
    datasets: &'a [DatasetUsed],
    seed: u64,
    variant: Variant,
    steps_taken: u64,
    batch: usize,
    frame_stride: usize,
    samples: usize,
    parameters: usize,
}

/// How the checkpoint was made.
pub const PROVENANCE_FILE: &str = "training.json";
/// The loss log: one `step,loss,grad_norm,learning_rate` line per step.
const LOSS_LOG: &str = "loss.csv";
/// The loss curve drawn from it.
const LOSS_PLOT: &str = "loss.png";

fn read_loss_log(dir: &Path, keep_below: u64) -> Vec<(u64, f64, f64, f64)> {
    let Ok(text) = std::fs::read_to_string(dir.join(LOSS_LOG)) else {
        return Vec::new();
    };
    text.lines()
        .skip(1)
        .filter_map(|line| {
            let mut f = line.split(',');
            let step = f.next()?.parse().ok()?;
            let loss = f.next()?.parse().ok()?;
            let norm = f.next()?.parse().ok()?;
            let lr = f.next()?.parse().ok()?;
            (step < keep_below).then_some((step, loss, norm, lr))
        })
        .collect()
}

/// Steps the loss curve's running mean covers.
const LOSS_MEAN_WINDOW: usize = 50;

/// Each step's batch loss and the mean of the last [`LOSS_MEAN_WINDOW`] steps.
fn loss_figure(log: &[(u64, f64, f64, f64)]) -> Figure {
    let mean = log
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let window = &log[i.saturating_sub(LOSS_MEAN_WINDOW - 1)..=i];
            let m = window.iter().map(|w| w.1).sum::<f64>() / window.len() as f64;
            (r.0 as f64, m)
        })
        .collect();
    Figure {
        title: "US-VLA flow-matching training loss".into(),
        x: Axis::new("optimiser step", ""),
        y: Axis::new("velocity MSE", "normalised"),
        series: vec![
            Series {
                name: "batch loss".into(),
                colour: PALETTE[0],
                style: Style::Line,
                points: log.iter().map(|r| (r.0 as f64, r.1)).collect(),
            },
            Series {
                name: format!("mean of {LOSS_MEAN_WINDOW} steps"),
                colour: PALETTE[1],
                style: Style::Line,
                points: mean,
            },
        ],
        limits: vec![],
    }
}

/// Writes the checkpoint, its provenance, the loss log and curve into `out` by way of a
/// sibling directory renamed over it.
fn write_checkpoint(
    plan: &TrainPlan,
    trainer: &Trainer,
    stats: &NormStats,
    provenance: &Provenance<'_>,
    log: &[(u64, f64, f64, f64)],
) -> Result<(), TrainError> {
    let mut name = plan.out.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    let partial = plan.out.with_file_name(name);
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(io(&partial))?;
    }
    let json =
        serde_json::to_vec_pretty(provenance).map_err(|e| TrainError::Plan(e.to_string()))?;
    let mut csv = String::from("step,loss,grad_norm,learning_rate\n");
    for (step, loss, norm, lr) in log {
        csv.push_str(&format!("{step},{loss},{norm},{lr}\n"));
    }
    let mut extra = vec![(PROVENANCE_FILE, json), (LOSS_LOG, csv.into_bytes())];
    if log.len() >= 2 {
        let png = loss_figure(log)
            .to_canvas(960, 540)
            .to_png()
            .map_err(|e| TrainError::Plan(e.to_string()))?;
        extra.push((LOSS_PLOT, png));
    }
    trainer.save(
        &partial,
        &stats.to_json(),
        tiny_tokenizer_json().as_bytes(),
        &extra,
    )?;
    if plan.out.exists() {
        std::fs::remove_dir_all(&plan.out).map_err(io(&plan.out))?;
    }
    std::fs::rename(&partial, &plan.out).map_err(io(&plan.out))
}

/// Runs the plan: reads the datasets, trains to `plan.steps` (from the checkpoint in `out`
/// with `resume`), writes a checkpoint every `checkpoint_every` steps and at the end.
pub fn train(
    plan: &TrainPlan,
    progress: &mut dyn FnMut(&TrainProgress),
) -> Result<TrainReport, TrainError> {
    if plan.batch == 0 || plan.frame_stride == 0 || plan.checkpoint_every == 0 || plan.workers == 0
    {
        return Err(TrainError::Plan(
            "--batch, --frame-stride, --checkpoint-every and --workers must be at least 1".into(),
        ));
    }
    if plan.datasets.is_empty() {
        return Err(TrainError::Plan("at least one --dataset is needed".into()));
    }
    let (state_dim, action_dim) = (plan.config.state_dim, plan.config.action_dim);
    if state_dim > POSE_VALUES || action_dim != POSE_VALUES {
        return Err(TrainError::Plan(format!(
            "the dataset's poses have {POSE_VALUES} values; the {} network has state_dim \
             {state_dim} and action_dim {action_dim} (need at most {POSE_VALUES} and exactly \
             {POSE_VALUES})",
            plan.config.name
        )));
    }
    let device = Device::Cpu;
    let resuming = plan.resume && plan.out.join("trainer.json").exists();
    if plan.out.exists() && !resuming {
        return Err(TrainError::Plan(format!(
            "{} exists and holds no training checkpoint to resume (pass --resume to go on \
             from one, or choose a new --out)",
            plan.out.display()
        )));
    }
    let mut trainer = if resuming {
        let t = Trainer::resume(&plan.out, &device, DType::F32)?;
        if *t.config() != plan.config || t.settings().seed != plan.seed {
            return Err(TrainError::Plan(format!(
                "the checkpoint in {} was trained with another --config or --seed",
                plan.out.display()
            )));
        }
        t
    } else {
        let settings = RunSettings {
            seed: plan.seed,
            use_fusion: plan.variant == Variant::Full,
            optimiser: AdamWConfig {
                peak_lr: plan.peak_lr,
                final_lr: plan.peak_lr / 10.0,
                warmup_steps: (plan.schedule_steps / 20).clamp(1, 500),
                decay_steps: plan.schedule_steps.max(2),
                ..AdamWConfig::default()
            },
            workers: plan.workers,
            shift_px: plan.shift_px,
        };
        Trainer::new(&plan.config, settings, &device, DType::F32)?
    };
    let datasets = plan
        .datasets
        .iter()
        .map(|path| {
            Ok(DatasetUsed {
                path: path.display().to_string(),
                sha256: dataset_sha256(path)?,
            })
        })
        .collect::<Result<Vec<_>, TrainError>>()?;
    let (samples, stats, episodes) = samples(plan, &device)?;
    if samples.is_empty() {
        return Err(TrainError::Plan(
            "the dataset gives no training samples".into(),
        ));
    }
    let parameters = trainer.store().parameter_count();
    let mut log = read_loss_log(&plan.out, trainer.steps_taken());
    let started = std::time::Instant::now();
    let first_step = trainer.steps_taken();
    let mut first_and_last = None::<(f64, f64)>;
    let provenance = |trainer: &Trainer| Provenance {
        command: &plan.command,
        datasets: &datasets,
        seed: plan.seed,
        variant: plan.variant,
        steps_taken: trainer.steps_taken(),
        batch: plan.batch,
        frame_stride: plan.frame_stride,
        samples: samples.len(),
        parameters,
    };
    while trainer.steps_taken() < plan.steps {
        let step = trainer.steps_taken();
        let batch: Vec<TrainSample> = trainer
            .batch_indices(step, plan.batch, samples.len())
            .into_iter()
            .map(|i| samples[i].clone())
            .collect();
        let figures = trainer.step(&batch)?;
        log.push((
            step,
            figures.loss,
            figures.update.grad_norm,
            figures.update.learning_rate,
        ));
        first_and_last = Some((first_and_last.map_or(figures.loss, |f| f.0), figures.loss));
        let done = trainer.steps_taken();
        let samples_per_s =
            ((done - first_step) as usize * plan.batch) as f64 / started.elapsed().as_secs_f64();
        progress(&TrainProgress {
            step: done,
            steps: plan.steps,
            figures,
            samples_per_s,
        });
        if done.is_multiple_of(plan.checkpoint_every) || done == plan.steps {
            write_checkpoint(plan, &trainer, &stats, &provenance(&trainer), &log)?;
        }
    }
    let steps_run = trainer.steps_taken() - first_step;
    if steps_run == 0 {
        // A resumed run with nothing left to do rewrites its checkpoint, so that its
        // provenance, loss log and curve are those this build writes.
        write_checkpoint(plan, &trainer, &stats, &provenance(&trainer), &log)?;
    }
    Ok(TrainReport {
        episodes,
        samples: samples.len(),
        parameters,
        steps_run,
        first_and_last_loss: first_and_last,
        samples_per_s: (steps_run as usize * plan.batch) as f64
            / started.elapsed().as_secs_f64().max(1e-9),
        datasets,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_interpolate_and_angles_are_centred_on_their_circular_mean() {
        // Positions 0..=100: the quantiles interpolate to 1 and 99.
        let linear: Vec<Vec<f64>> = (0..=100).map(|i| vec![f64::from(i)]).collect();
        let refs: Vec<&Vec<f64>> = linear.iter().collect();
        let stats = stats_of(&refs, 1);
        assert!((stats.q01[0] - 1.0).abs() < 1e-12 && (stats.q99[0] - 99.0).abs() < 1e-12);
        assert!((stats.mean[0] - 50.0).abs() < 1e-12);
        // Rolls on both sides of +-pi: the quantiles stay within 0.1 rad of pi.
        let rows: Vec<Vec<f64>> = (0..50)
            .map(|i| {
                let roll = if i % 2 == 0 { 3.1 } else { -3.1 };
                vec![0.0, 0.0, 0.0, roll, 0.0, 0.0]
            })
            .collect();
        let refs: Vec<&Vec<f64>> = rows.iter().collect();
        let stats = stats_of(&refs, 6);
        let pi = std::f64::consts::PI;
        assert!((stats.q01[3] - 3.1).abs() < 1e-9, "{}", stats.q01[3]);
        assert!(
            (stats.q99[3] - (2.0 * pi - 3.1)).abs() < 1e-9,
            "{}",
            stats.q99[3]
        );
    }

    #[test]
    fn a_network_whose_dimensions_do_not_fit_the_poses_is_refused_before_anything_is_read() {
        let mut config = NetConfig::micro();
        config.action_dim = 3;
        let plan = TrainPlan {
            datasets: vec![PathBuf::from("/nonexistent")],
            config,
            variant: Variant::Full,
            out: PathBuf::from("/nonexistent-out"),
            steps: 1,
            schedule_steps: 1,
            batch: 1,
            seed: 0,
            frame_stride: 1,
            checkpoint_every: 1,
            resume: false,
            peak_lr: 1e-3,
            workers: 1,
            shift_px: 0,
            command: String::new(),
        };
        let err = train(&plan, &mut |_| {}).unwrap_err().to_string();
        assert!(err.contains("action_dim 3"), "{err}");
        assert!(!err.contains('\n'), "{err}");
    }

    #[test]
    fn every_task_prompt_with_a_full_state_fits_the_small_network_untruncated() {
        // The tokenizer truncates at max_token_len; a truncated prompt would lose the state
        // values (they come last), so every task's longest prompt must fit with room left.
        let config = NetConfig::small();
        let unit = NormStats::unit(config.state_width(), config.action_dim).to_json();
        let tokenizer = tiny_tokenizer_json();
        let p = Preprocessor::new(&config, &unit, tokenizer.as_bytes(), &Device::Cpu).unwrap();
        // Unit statistics map -1 to bin 0 and 1 to bin 255: three-digit bins where they exist.
        let state = vec![0.99; config.state_width()];
        for task in sim::tasks::TaskId::ALL {
            let (_, valid) = p.prompt(task.instruction(), &state).unwrap();
            let used = valid.iter().filter(|v| **v).count();
            assert!(
                used < config.max_token_len,
                "{task:?}: {used} of {} tokens",
                config.max_token_len
            );
        }
    }

    #[test]
    fn a_dataset_pose_becomes_position_then_roll_pitch_yaw() {
        // A half turn about x: roll pi (or -pi), no pitch or yaw.
        let pose = pose_rpy(&[0.1, 0.2, 0.3, std::f32::consts::PI, 0.0, 0.0]).unwrap();
        assert_eq!(&pose[..3], &[0.1f32 as f64, 0.2f32 as f64, 0.3f32 as f64]);
        assert!((pose[3].abs() - std::f64::consts::PI).abs() < 1e-6);
        assert!(pose[4].abs() < 1e-6 && pose[5].abs() < 1e-6);
        assert!(pose_rpy(&[0.0; 5]).is_err());
    }
}
