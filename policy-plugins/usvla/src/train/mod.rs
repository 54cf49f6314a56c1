//! Training the network by flow-matching behaviour cloning, as pi0.5 trains.
//!
//! For each sample, a time `t ~ Beta(1.5, 1) * 0.999 + 0.001` and noise `ε ~ N(0, I)` give
//! `x_t = t ε + (1 − t) a`; the network's velocity at `(x_t, t)` is regressed onto `ε − a`
//! (mean squared error over the real action dimensions of the real chunk steps). Sampling
//! integrates the same field from `t = 1` to `0`, so a perfect fit returns `a`.
//!
//! [`ParamStore`] holds the weights as `Var`s and rebuilds the network each step; [`AdamW`]
//! updates them; [`Trainer`] ties the two to seeded draws and checkpoints that
//! [`crate::UsvlaPolicy::load`] reads. Draws for step `k` come from stream `k` of the run's
//! seed, so a resumed run takes the very steps an unbroken one would.
//!
//! This module must never change weights on a step whose loss or gradient is not finite,
//! and never write a checkpoint the inference loader would read differently.

mod optim;
mod store;

use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Beta, Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

pub use optim::{AdamW, AdamWConfig, StepReport};
pub use store::ParamStore;

use crate::NetError;
use crate::checkpoint::{
    CONFIG_FILE, CheckpointFiles, NORM_STATS_FILE, TOKENIZER_FILE, WEIGHTS_FILE,
    write_with_manifest,
};
use crate::config::NetConfig;
use crate::model::{NetInputs, UsvlaNet};
use crate::nn::Init;
use crate::observe::{ImageInputs, Preprocessor};

/// Optimiser moments in a training checkpoint.
pub const OPTIMISER_FILE: &str = "optimizer.safetensors";
/// Trainer state in a training checkpoint.
pub const TRAINER_FILE: &str = "trainer.json";
/// Format tag of [`TRAINER_FILE`].
pub const TRAINER_FORMAT: &str = "usvla-trainer/1";

/// Key mixed into the seed of the batch-index stream.
pub const BATCH_STREAM_KEY: u64 = 0x0BA7_C4E5;

/// One training example: an observation and the action chunk that followed it.
#[derive(Clone, Debug)]
pub struct TrainSample {
    /// The preprocessed observation.
    pub inputs: NetInputs,
    /// Normalised actions `[chunk, max_action_dim]`, zero beyond `action_dim`.
    pub actions: Tensor,
    /// Per chunk step, whether it is a recorded action (false past the episode's end).
    pub action_valid: Vec<bool>,
}

impl TrainSample {
    /// A sample from a recorded observation: the task and network state
    /// ([`Preprocessor::state`]) written into the prompt, already prepared images, and the
    /// chunk of recorded actions that starts at the observation (up to `chunk_length` rows;
    /// fewer at an episode's end).
    pub fn new(
        preprocessor: &Preprocessor,
        task: &str,
        state: &[f64],
        images: ImageInputs,
        actions: &[Vec<f64>],
    ) -> Result<Self, NetError> {
        let (tokens, token_valid) = preprocessor.prompt(task, state)?;
        let (images, image_valid, ultrasound) = images;
        let (actions, action_valid) = preprocessor.action_target(actions, state)?;
        Ok(Self {
            inputs: NetInputs {
                images,
                image_valid,
                tokens,
                token_valid,
                ultrasound,
            },
            actions,
            action_valid,
        })
    }
}

/// The flow time and noise of one sample.
#[derive(Clone, Debug)]
pub struct FlowDraw {
    /// Flow time in (0, 1]: 1 is pure noise.
    pub time: f32,
    /// `[chunk, max_action_dim]` standard normal noise.
    pub noise: Tensor,
}

impl FlowDraw {
    /// Draws `t ~ Beta(1.5, 1) * 0.999 + 0.001` (openpi's time distribution, weighted
    /// towards noisy times) and standard normal noise.
    pub fn sample(
        rng: &mut impl Rng,
        config: &NetConfig,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, NetError> {
        let beta = Beta::new(1.5f64, 1.0).map_err(|e| NetError::Training(e.to_string()))?;
        let time = (beta.sample(rng) * 0.999 + 0.001) as f32;
        let n = config.chunk_length * config.max_action_dim;
        let noise: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
        let noise = Tensor::from_vec(noise, (config.chunk_length, config.max_action_dim), device)?
            .to_dtype(dtype)?;
        Ok(Self { time, noise })
    }
}

/// The flow-matching loss of `batch` under `draws` (one per sample): the mean over samples of
/// each sample's mean squared velocity error over its recorded chunk steps and the first
/// `action_dim` dimensions (the padding dimensions carry no action). A scalar in the compute
/// dtype, in the graph of every parameter the forward pass used.
pub fn flow_matching_loss(
    net: &UsvlaNet,
    batch: &[TrainSample],
    draws: &[FlowDraw],
    use_fusion: bool,
) -> Result<Tensor, NetError> {
    if batch.is_empty() || batch.len() != draws.len() {
        return Err(NetError::Training(format!(
            "{} samples and {} draws: need one draw per sample and at least one sample",
            batch.len(),
            draws.len()
        )));
    }
    let c = net.config();
    let (chunk, width) = (c.chunk_length, c.max_action_dim);
    let mut total: Option<Tensor> = None;
    for (sample, draw) in batch.iter().zip(draws) {
        if sample.actions.dims() != [chunk, width] || sample.action_valid.len() != chunk {
            return Err(NetError::Input(format!(
                "actions {:?} with {} validity flags, expected [{chunk}, {width}] and {chunk}",
                sample.actions.dims(),
                sample.action_valid.len()
            )));
        }
        let valid_steps = sample.action_valid.iter().filter(|&&v| v).count();
        if valid_steps == 0 {
            return Err(NetError::Input("a sample has no recorded action".into()));
        }
        let mask: Vec<f32> = sample
            .action_valid
            .iter()
            .flat_map(|&v| (0..width).map(move |d| f32::from(u8::from(v && d < c.action_dim))))
            .collect();
        let mask = Tensor::from_vec(mask, (chunk, width), net.device())?.to_dtype(net.dtype())?;
        let actions = sample.actions.to_dtype(net.dtype())?;
        let t = f64::from(draw.time);
        let x_t = ((&draw.noise * t)? + (&actions * (1.0 - t))?)?;
        let target = (&draw.noise - &actions)?;
        let v = net.velocity(&sample.inputs, &x_t, draw.time, use_fusion)?;
        let squared = (v - target)?.sqr()?.mul(&mask)?.sum_all()?;
        let per_sample = (squared / (valid_steps * c.action_dim) as f64)?;
        total = Some(match total {
            Some(sum) => (sum + per_sample)?,
            None => per_sample,
        });
    }
    let total = total.ok_or_else(|| NetError::Training("empty batch".into()))?;
    Ok((total / batch.len() as f64)?)
}

/// The environment variables candle sizes its CPU thread pool by.
pub const POOL_VARIABLES: [&str; 2] = ["CANDLE_NUM_THREADS", "RAYON_NUM_THREADS"];

/// The command that runs this process again with candle's thread pool single-threaded, or
/// `None` where either of [`POOL_VARIABLES`] is already set.
///
/// The trainer spreads a batch over [`RunSettings::workers`] threads itself. candle's own
/// pool serialises its callers and re-reads the CPU topology on every matrix product, so with
/// it sized to the cores the workers wait on each other: on a 2-core machine a `small` step
/// of 8 samples took 0.85 s with the pool at 2 threads and 0.36 s at 1. The pool's size is
/// read from the environment only, and changing the environment of a running process is
/// `unsafe`, which this workspace forbids; so a training process re-runs itself.
pub fn single_threaded_pool_command() -> std::io::Result<Option<std::process::Command>> {
    if POOL_VARIABLES.iter().any(|v| std::env::var_os(v).is_some()) {
        return Ok(None);
    }
    let mut command = std::process::Command::new(std::env::current_exe()?);
    command.args(std::env::args_os().skip(1));
    for variable in POOL_VARIABLES {
        command.env(variable, "1");
    }
    Ok(Some(command))
}

/// `image` (`[channels, H, W]`) moved by `dy` rows and `dx` columns: the output pixel
/// `(y, x)` is the input's `(y + dy, x + dx)`, with the nearest edge pixel where that falls
/// outside. `|dy|` and `|dx|` must not exceed the image's height and width.
pub fn shift_image(image: &Tensor, dy: i64, dx: i64) -> Result<Tensor, NetError> {
    let (_, h, w) = image.dims3()?;
    let pad = dy.unsigned_abs().max(dx.unsigned_abs()) as usize;
    if pad > h || pad > w {
        return Err(NetError::Input(format!(
            "a shift of ({dy}, {dx}) px is larger than the {h}x{w} image"
        )));
    }
    let padded = image
        .pad_with_same(1, pad, pad)?
        .pad_with_same(2, pad, pad)?;
    let top = (pad as i64 + dy) as usize;
    let left = (pad as i64 + dx) as usize;
    Ok(padded.narrow(1, top, h)?.narrow(2, left, w)?.contiguous()?)
}

/// Settings of a training run that its checkpoints carry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSettings {
    /// Seed of the weight initialisation and of every step's draws.
    pub seed: u64,
    /// Whether the ultrasound branch (USFM and fusion) runs.
    pub use_fusion: bool,
    /// Optimiser and schedule.
    pub optimiser: AdamWConfig,
    /// Parts the batch is split into, each part's loss and gradient computed on its own
    /// thread and the gradients summed in part order. Fixed per run (not per machine), so a
    /// run's numbers do not depend on the core count.
    #[serde(default = "default_workers")]
    pub workers: usize,
    /// Largest random shift of the camera images, in pixels, each axis (DrQ's augmentation:
    /// edge-replicated padding, then a crop at a random offset). 0 trains on the images as
    /// recorded. The ultrasound image is never shifted: where the anatomy sits in it is what
    /// the policy must read.
    #[serde(default)]
    pub shift_px: usize,
}

fn default_workers() -> usize {
    2
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrainerState {
    format: String,
    steps_taken: u64,
    settings: RunSettings,
}

/// One step's figures.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainStep {
    /// Loss of the batch before the update.
    pub loss: f64,
    /// The optimiser's report.
    pub update: StepReport,
}

/// A training run: weights, optimiser and the seeded draws.
pub struct Trainer {
    config: NetConfig,
    store: ParamStore,
    optimiser: AdamW,
    settings: RunSettings,
}

impl Trainer {
    /// A run from freshly drawn weights (seeded by `settings.seed`).
    pub fn new(
        config: &NetConfig,
        settings: RunSettings,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, NetError> {
        config.validate()?;
        let mut store = ParamStore::fresh(settings.seed, device, dtype);
        store.build(config, Init::Zeros)?;
        Ok(Self {
            config: config.clone(),
            store,
            optimiser: AdamW::new(settings.optimiser.clone())?,
            settings,
        })
    }

    /// The network configuration.
    pub fn config(&self) -> &NetConfig {
        &self.config
    }

    /// The run's settings.
    pub fn settings(&self) -> &RunSettings {
        &self.settings
    }

    /// Steps taken so far.
    pub fn steps_taken(&self) -> u64 {
        self.optimiser.steps_taken()
    }

    /// The parameters.
    pub fn store(&self) -> &ParamStore {
        &self.store
    }

    /// The network with the current weights.
    pub fn network(&mut self) -> Result<UsvlaNet, NetError> {
        self.store.build(&self.config, Init::Zeros)
    }

    /// The random stream of step `step`: stream `step` of the run's seed.
    pub fn step_rng(&self, step: u64) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::seed_from_u64(self.settings.seed);
        rng.set_stream(step);
        rng
    }

    /// The samples of step `step`'s batch: `batch` indices below `population`, drawn with
    /// replacement from stream `step` of the seed mixed with [`BATCH_STREAM_KEY`] (so that
    /// batches and flow draws never share a stream).
    pub fn batch_indices(&self, step: u64, batch: usize, population: usize) -> Vec<usize> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.settings.seed ^ BATCH_STREAM_KEY);
        rng.set_stream(step);
        (0..batch)
            .map(|_| rng.random_range(0..population.max(1)))
            .collect()
    }

    /// One step: draws a time and noise per sample from this step's stream, computes the loss
    /// and its gradient (the batch split into [`RunSettings::workers`] parts computed in
    /// parallel) and updates. A non-finite loss leaves the weights as they were.
    pub fn step(&mut self, batch: &[TrainSample]) -> Result<TrainStep, NetError> {
        if batch.is_empty() {
            return Err(NetError::Training("an empty batch".into()));
        }
        let net = self.network()?;
        let mut rng = self.step_rng(self.steps_taken());
        let draws = batch
            .iter()
            .map(|_| FlowDraw::sample(&mut rng, &self.config, net.device(), net.dtype()))
            .collect::<Result<Vec<_>, _>>()?;
        let shifted;
        let batch = if self.settings.shift_px == 0 {
            batch
        } else {
            let max = self.settings.shift_px as i64;
            shifted = batch
                .iter()
                .map(|sample| {
                    let mut sample = sample.clone();
                    for image in &mut sample.inputs.images {
                        let dy = rng.random_range(-max..=max);
                        let dx = rng.random_range(-max..=max);
                        *image = shift_image(image, dy, dx)?;
                    }
                    Ok(sample)
                })
                .collect::<Result<Vec<_>, NetError>>()?;
            &shifted[..]
        };
        let part = batch.len().div_ceil(self.settings.workers.max(1));
        let fusion = self.settings.use_fusion;
        let share = |b: &[TrainSample]| b.len() as f64 / batch.len() as f64;
        let parts: Vec<Result<(f64, GradStore), NetError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = batch
                .chunks(part)
                .zip(draws.chunks(part))
                .map(|(b, d)| {
                    let net = &net;
                    scope.spawn(move || {
                        let loss = (flow_matching_loss(net, b, d, fusion)? * share(b))?;
                        let value = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
                        if !value.is_finite() {
                            return Err(NetError::Training(format!("loss is {value}")));
                        }
                        Ok((value, loss.backward()?))
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or_else(|_| Err(NetError::Training("a worker panicked".into())))
                })
                .collect()
        });
        let mut value = 0.0;
        let mut total: Option<GradStore> = None;
        for part in parts {
            let (v, grads) = part.map_err(|e| {
                NetError::Training(format!(
                    "{e} at step {}; the step was not applied",
                    self.steps_taken()
                ))
            })?;
            value += v;
            total = Some(match total {
                None => grads,
                Some(mut sum) => {
                    for var in self.store.vars().values() {
                        if let Some(g) = grads.get(var) {
                            let added = match sum.get(var) {
                                Some(s) => (s + g)?,
                                None => g.clone(),
                            };
                            sum.insert(var, added);
                        }
                    }
                    sum
                }
            });
        }
        let grads = total.ok_or_else(|| NetError::Training("an empty batch".into()))?;
        let update = self.optimiser.step(&self.store, &grads)?;
        Ok(TrainStep {
            loss: value,
            update,
        })
    }

    /// Writes a checkpoint directory that [`crate::UsvlaPolicy::load`] reads (f32 weights,
    /// `norm_stats` and `tokenizer` as given) and from which [`Trainer::resume`] goes on
    /// (optimiser moments and trainer state), with the caller's `extra` files (provenance,
    /// loss log), all under one manifest.
    pub fn save(
        &self,
        dir: &Path,
        norm_stats: &str,
        tokenizer: &[u8],
        extra: &[(&str, Vec<u8>)],
    ) -> Result<(), NetError> {
        let state = TrainerState {
            format: TRAINER_FORMAT.into(),
            steps_taken: self.steps_taken(),
            settings: self.settings.clone(),
        };
        let state = serde_json::to_string_pretty(&state)
            .map_err(|e| NetError::Checkpoint(format!("{TRAINER_FILE}: {e}")))?;
        let mut files = vec![
            (CONFIG_FILE, self.config.to_json().into_bytes()),
            (WEIGHTS_FILE, self.store.to_safetensors(DType::F32)?),
            (NORM_STATS_FILE, norm_stats.as_bytes().to_vec()),
            (TOKENIZER_FILE, tokenizer.to_vec()),
            (OPTIMISER_FILE, self.optimiser.moments_safetensors()?),
            (TRAINER_FILE, state.into_bytes()),
        ];
        files.extend(extra.iter().cloned());
        write_with_manifest(dir, &files)?;
        Ok(())
    }

    /// Goes on from a checkpoint written by [`Trainer::save`], every file checked against its
    /// manifest.
    pub fn resume(dir: &Path, device: &Device, dtype: DType) -> Result<Self, NetError> {
        let files = CheckpointFiles::read(dir)?;
        let extra = |name: &str| {
            files.extra.get(name).ok_or_else(|| {
                NetError::Checkpoint(format!("{name} is missing: not a training checkpoint"))
            })
        };
        let state: TrainerState = serde_json::from_slice(extra(TRAINER_FILE)?)
            .map_err(|e| NetError::Checkpoint(format!("{TRAINER_FILE}: {e}")))?;
        if state.format != TRAINER_FORMAT {
            return Err(NetError::Checkpoint(format!(
                "{TRAINER_FILE}: format {:?}, expected {TRAINER_FORMAT:?}",
                state.format
            )));
        }
        let mut store = ParamStore::from_safetensors(&files.weights, device, dtype)?;
        store.build(&files.config, Init::Zeros)?;
        let optimiser = AdamW::resume(
            state.settings.optimiser.clone(),
            state.steps_taken,
            extra(OPTIMISER_FILE)?,
            &store,
            device,
        )?;
        Ok(Self {
            config: files.config,
            store,
            optimiser,
            settings: state.settings,
        })
    }
}
