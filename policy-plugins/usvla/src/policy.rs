//! The US-VLA network as a [`policy_api::Policy`]: observation in, 50 absolute
//! roll-pitch-yaw TCP poses out.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use policy_api::{
    ActionChunk, ActionConvention, ActionSpace, Observation, Policy, PolicyError, PolicyInfo,
    RotationConvention,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::NetError;
use crate::checkpoint::{
    CONFIG_FILE, CheckpointFiles, Loader, Manifest, NORM_STATS_FILE, RandomInit, TOKENIZER_FILE,
    WEIGHTS_FILE, safetensors_bytes, write_with_manifest,
};
use crate::config::NetConfig;
use crate::model::{NetInputs, UsvlaNet};
use crate::nn::Init;
use crate::norm::NormStats;
use crate::observe::Preprocessor;
use crate::tokenize::tiny_tokenizer_json;

/// Seed of the flow-matching noise stream when none is given.
pub const DEFAULT_NOISE_SEED: u64 = 0;

/// The device the network runs on: CUDA device 0 when built with `cuda` and available,
/// else the CPU.
pub fn default_device() -> Device {
    #[cfg(feature = "cuda")]
    {
        if let Ok(d) = Device::new_cuda(0) {
            return d;
        }
    }
    Device::Cpu
}

/// Options of [`init_checkpoint`].
#[derive(Clone, Copy, Debug)]
pub struct InitOptions {
    /// Seed of the weight stream.
    pub seed: u64,
    /// Storage dtype of `model.safetensors` (f32 or bf16).
    pub dtype: DType,
    /// Initialisation of `fusion.out_proj` (zeros as in the paper, or random for tests).
    pub fusion_out: Init,
}

/// Writes a randomly initialised checkpoint directory in the real layout (config, weights,
/// unit norm stats, the tiny tokenizer, manifest). Returns the manifest.
pub fn init_checkpoint(
    config: &NetConfig,
    options: &InitOptions,
    dir: &Path,
) -> Result<Manifest, NetError> {
    config.validate()?;
    if !matches!(options.dtype, DType::F32 | DType::BF16) {
        return Err(NetError::Config("weights are stored as f32 or bf16".into()));
    }
    let mut init = RandomInit::new(options.seed, &Device::Cpu, DType::F32);
    UsvlaNet::new(config, &mut init, options.fusion_out)?;
    let weights = safetensors_bytes(&init.tensors, options.dtype)?;
    let stats = NormStats::unit(config.state_width(), config.action_dim);
    write_with_manifest(
        dir,
        &[
            (CONFIG_FILE, config.to_json().into_bytes()),
            (WEIGHTS_FILE, weights),
            (NORM_STATS_FILE, stats.to_json().into_bytes()),
            (TOKENIZER_FILE, tiny_tokenizer_json().into_bytes()),
        ],
    )
}

/// The native US-VLA policy.
pub struct UsvlaPolicy {
    net: UsvlaNet,
    preprocessor: Preprocessor,
    weights_sha256: String,
    noise_seed: u64,
    rng: ChaCha8Rng,
}

impl UsvlaPolicy {
    /// Loads a checkpoint directory (manifest-verified) to compute in `dtype`.
    pub fn load(dir: &Path, device: &Device, dtype: DType) -> Result<Self, NetError> {
        let files = CheckpointFiles::read(dir)?;
        let config = files.config.clone();
        let mut loader = Loader::from_bytes(&files.weights, device, dtype)?;
        let net = UsvlaNet::new(&config, &mut loader, Init::Zeros)?;
        if loader.unused() > 0 {
            tracing::debug!(unused = loader.unused(), "checkpoint tensors not used");
        }
        let preprocessor = Preprocessor::new(&config, &files.norm_stats, &files.tokenizer, device)?;
        Ok(Self {
            net,
            preprocessor,
            weights_sha256: files.weights_sha256,
            noise_seed: DEFAULT_NOISE_SEED,
            rng: ChaCha8Rng::seed_from_u64(DEFAULT_NOISE_SEED),
        })
    }

    /// Re-seeds the noise stream (also applied on [`Policy::reset`]).
    pub fn set_noise_seed(&mut self, seed: u64) {
        self.noise_seed = seed;
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// The network.
    pub fn net(&self) -> &UsvlaNet {
        &self.net
    }

    /// Preprocesses an observation into network inputs.
    pub fn prepare(&self, observation: &Observation) -> Result<NetInputs, NetError> {
        self.preprocessor.prepare(observation)
    }

    /// Draws `[chunk, max_action_dim]` normal noise of standard deviation
    /// [`crate::config::SamplingConfig::noise_scale`] from the policy's stream.
    pub fn draw_noise(&mut self) -> Result<Tensor, NetError> {
        let c = self.net.config();
        let n = c.chunk_length * c.max_action_dim;
        let scale = c.sampling.noise_scale as f32;
        let values: Vec<f32> = (0..n)
            .map(|_| {
                let z: f32 = StandardNormal.sample(&mut self.rng);
                scale * z
            })
            .collect();
        Ok(Tensor::from_vec(
            values,
            (c.chunk_length, c.max_action_dim),
            self.net.device(),
        )?)
    }

    /// One inference from caller-provided noise (`chunk x max_action_dim` rows); returns
    /// unnormalised actions, `chunk x action_dim`.
    pub fn infer_with_noise(
        &self,
        observation: &Observation,
        noise: &[Vec<f32>],
    ) -> Result<Vec<Vec<f64>>, NetError> {
        let c = self.net.config();
        if noise.len() != c.chunk_length || noise.iter().any(|r| r.len() != c.max_action_dim) {
            return Err(NetError::Input(format!(
                "noise must be {} rows of {} values",
                c.chunk_length, c.max_action_dim
            )));
        }
        let flat: Vec<f32> = noise.iter().flatten().copied().collect();
        let noise = Tensor::from_vec(flat, (c.chunk_length, c.max_action_dim), self.net.device())?;
        self.run(observation, &noise)
    }

    fn run(&self, observation: &Observation, noise: &Tensor) -> Result<Vec<Vec<f64>>, NetError> {
        let state = self.preprocessor.state(observation)?;
        let inputs = self.preprocessor.inputs(observation, &state)?;
        let x = self.net.sample_actions(&inputs, noise, true)?;
        let rows: Vec<Vec<f32>> = x.to_dtype(DType::F32)?.to_vec2()?;
        let stats = self.preprocessor.stats().actions()?;
        let c = self.net.config();
        let mut actions: Vec<Vec<f64>> = rows
            .iter()
            .map(|r| {
                let row: Vec<f64> = r[..c.action_dim].iter().map(|&v| f64::from(v)).collect();
                self.preprocessor
                    .from_network_frame(&stats.unnormalize(&row), &state)
            })
            .collect();
        if c.sampling.low_pass_components > 0 {
            low_pass(&mut actions, c.sampling.low_pass_components);
        }
        Ok(actions)
    }
}

/// Projects each column of `rows` onto its first `components` orthonormal DCT-II basis
/// vectors over the rows, `phi_j(k) = s_j cos(pi j (k + 1/2) / n)` with `s_0 = sqrt(1/n)`
/// and `s_j = sqrt(2/n)`: the least-squares fit by the slowest cosines. The constant is the
/// first of them, so a still chunk stays still; `components >= n` changes nothing but rounding.
/// The basis is even about both ends, so a ramp is not pulled towards a wrap-around.
pub fn low_pass(rows: &mut [Vec<f64>], components: usize) {
    let n = rows.len();
    let Some(width) = rows.first().map(Vec::len) else {
        return;
    };
    let basis: Vec<Vec<f64>> = (0..components.min(n))
        .map(|j| {
            let s = if j == 0 {
                (1.0 / n as f64).sqrt()
            } else {
                (2.0 / n as f64).sqrt()
            };
            (0..n)
                .map(|k| s * (std::f64::consts::PI * j as f64 * (k as f64 + 0.5) / n as f64).cos())
                .collect()
        })
        .collect();
    for d in 0..width {
        let column: Vec<f64> = rows.iter().map(|r| r[d]).collect();
        let mut fitted = vec![0.0; n];
        for phi in &basis {
            let coefficient: f64 = phi.iter().zip(&column).map(|(p, x)| p * x).sum();
            fitted
                .iter_mut()
                .zip(phi)
                .for_each(|(f, p)| *f += coefficient * p);
        }
        rows.iter_mut().zip(fitted).for_each(|(r, f)| r[d] = f);
    }
}

fn failed(e: NetError) -> PolicyError {
    match e {
        NetError::Input(m) => PolicyError::Shape(m),
        other => PolicyError::Failed(other.to_string()),
    }
}

impl Policy for UsvlaPolicy {
    fn info(&self) -> PolicyInfo {
        PolicyInfo {
            name: "us-vla".into(),
            version: format!(
                "usvla-net {} ({})",
                env!("CARGO_PKG_VERSION"),
                self.net.config().name
            ),
            convention: ActionConvention {
                space: ActionSpace::AbsoluteTcpPose,
                rotation: RotationConvention::RollPitchYaw,
            },
            chunk_length: self.net.config().chunk_length,
            weights_sha256: Some(self.weights_sha256.clone()),
        }
    }

    fn reset(&mut self) -> Result<(), PolicyError> {
        self.rng = ChaCha8Rng::seed_from_u64(self.noise_seed);
        Ok(())
    }

    fn infer(&mut self, observation: &Observation) -> Result<ActionChunk, PolicyError> {
        let noise = self.draw_noise().map_err(failed)?;
        let actions = self.run(observation, &noise).map_err(failed)?;
        Ok(ActionChunk {
            observation_tick: observation.tick,
            convention: self.info().convention,
            actions,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_low_pass_keeps_slow_motion_and_removes_row_to_row_scatter() {
        // A still column stays still and a cosine of the kept band survives; a 1 mm scatter
        // along the fastest cosine, which alternates in sign from row to row, is orthogonal to
        // every kept component and so removed, up to rounding.
        let n = 50;
        let cosine = |j: usize, k: usize| {
            (std::f64::consts::PI * j as f64 * (k as f64 + 0.5) / n as f64).cos()
        };
        let mut rows: Vec<Vec<f64>> = (0..n)
            .map(|k| vec![0.3, 0.1 * cosine(2, k), 0.2 + 1e-3 * cosine(n - 1, k)])
            .collect();
        let kept = rows.clone();
        low_pass(&mut rows, 8);
        for (k, (r, original)) in rows.iter().zip(&kept).enumerate() {
            assert!((r[0] - 0.3).abs() < 1e-12, "{k}");
            assert!((r[1] - original[1]).abs() < 1e-12, "{k}");
            assert!((r[2] - 0.2).abs() < 1e-12, "{k}: {}", r[2]);
            assert!(k % 2 == 1 || original[2] > 0.2, "the scatter alternates");
        }
        // Every component kept: the same rows.
        let mut all = kept.clone();
        low_pass(&mut all, n);
        for (r, original) in all.iter().zip(&kept) {
            for (a, b) in r.iter().zip(original) {
                assert!((a - b).abs() < 1e-12);
            }
        }
    }
}
