//! AdamW with decoupled weight decay, linear warm-up then cosine decay, and clipping of the
//! global gradient norm, over a [`ParamStore`].
//!
//! Written here rather than taken from `candle_nn::AdamW` because the moments must be saved
//! with a checkpoint and restored on resume, and because norms and biases take no decay.

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use super::store::ParamStore;
use crate::NetError;
use crate::checkpoint::safetensors_bytes;

/// Optimiser and schedule settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamWConfig {
    /// Learning rate at the end of the warm-up.
    pub peak_lr: f64,
    /// Learning rate the cosine decays to at `decay_steps`, and keeps after.
    pub final_lr: f64,
    /// Steps of linear warm-up from 0 to `peak_lr`.
    pub warmup_steps: u64,
    /// Step at which the cosine reaches `final_lr`.
    pub decay_steps: u64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator guard.
    pub eps: f64,
    /// Decoupled weight decay for kernels and embeddings (tensors of rank 2 and more);
    /// norm gains, biases and other vectors take none.
    pub weight_decay: f64,
    /// Largest global gradient norm; larger gradients are scaled down to it.
    pub max_grad_norm: f64,
}

impl Default for AdamWConfig {
    /// The paper's β1 0.9, β2 0.95, ε 1e-8, clipping at 1.0 as openpi does; a peak of 3e-4
    /// decaying to 3e-5 suits a network trained from scratch at width 128.
    fn default() -> Self {
        Self {
            peak_lr: 3e-4,
            final_lr: 3e-5,
            warmup_steps: 200,
            decay_steps: 6000,
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 0.01,
            max_grad_norm: 1.0,
        }
    }
}

impl AdamWConfig {
    /// Refuses settings that would make the update meaningless.
    pub fn validate(&self) -> Result<(), NetError> {
        let bad = |why: &str| Err(NetError::Config(format!("optimiser: {why}")));
        let finite = [
            self.peak_lr,
            self.final_lr,
            self.beta1,
            self.beta2,
            self.eps,
            self.weight_decay,
            self.max_grad_norm,
        ];
        if finite.iter().any(|v| !v.is_finite()) {
            return bad("every value must be finite");
        }
        if self.peak_lr <= 0.0 || self.final_lr < 0.0 || self.final_lr > self.peak_lr {
            return bad("need 0 <= final_lr <= peak_lr and peak_lr > 0");
        }
        if !(0.0..1.0).contains(&self.beta1) || !(0.0..1.0).contains(&self.beta2) {
            return bad("beta1 and beta2 must lie in [0, 1)");
        }
        if self.eps <= 0.0 || self.weight_decay < 0.0 || self.max_grad_norm <= 0.0 {
            return bad("need eps > 0, weight_decay >= 0 and max_grad_norm > 0");
        }
        if self.decay_steps <= self.warmup_steps {
            return bad("decay_steps must exceed warmup_steps");
        }
        Ok(())
    }

    /// The learning rate of step `step` (0-based): `peak (step + 1) / warmup` during the
    /// warm-up, then `final + (peak - final) (1 + cos(pi p)) / 2` with `p` the fraction of the
    /// decay done, then `final`.
    pub fn learning_rate(&self, step: u64) -> f64 {
        if step < self.warmup_steps {
            return self.peak_lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = (self.decay_steps - self.warmup_steps) as f64;
        let done = ((step - self.warmup_steps) as f64 / span).min(1.0);
        self.final_lr
            + (self.peak_lr - self.final_lr) * 0.5 * (1.0 + (std::f64::consts::PI * done).cos())
    }
}

/// What one optimiser step did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepReport {
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Learning rate applied.
    pub learning_rate: f64,
}

/// AdamW state: the step count and both moments of every parameter.
pub struct AdamW {
    config: AdamWConfig,
    steps_taken: u64,
    moments: BTreeMap<String, (Tensor, Tensor)>,
}

impl AdamW {
    /// A fresh optimiser (no step taken).
    pub fn new(config: AdamWConfig) -> Result<Self, NetError> {
        config.validate()?;
        Ok(Self {
            config,
            steps_taken: 0,
            moments: BTreeMap::new(),
        })
    }

    /// The settings.
    pub fn config(&self) -> &AdamWConfig {
        &self.config
    }

    /// Steps taken so far.
    pub fn steps_taken(&self) -> u64 {
        self.steps_taken
    }

    /// Clips the gradients of `store`'s parameters to `max_grad_norm` and applies one AdamW
    /// update. A parameter without a gradient (a branch the variant does not run) keeps its
    /// value and moments. A non-finite gradient norm changes nothing and is an error, so one
    /// bad batch cannot poison the weights.
    pub fn step(&mut self, store: &ParamStore, grads: &GradStore) -> Result<StepReport, NetError> {
        let mut square_sum = 0.0f64;
        for var in store.vars().values() {
            if let Some(g) = grads.get(var) {
                square_sum += g
                    .to_dtype(DType::F64)?
                    .sqr()?
                    .sum_all()?
                    .to_scalar::<f64>()?;
            }
        }
        let grad_norm = square_sum.sqrt();
        if !grad_norm.is_finite() {
            return Err(NetError::Training(format!(
                "gradient norm is {grad_norm} at step {}; the step was not applied",
                self.steps_taken
            )));
        }
        let clip = (self.config.max_grad_norm / (grad_norm + 1e-12)).min(1.0);
        let lr = self.config.learning_rate(self.steps_taken);
        let c = &self.config;
        let t = (self.steps_taken + 1) as i32;
        let (bias1, bias2) = (1.0 - c.beta1.powi(t), 1.0 - c.beta2.powi(t));
        for (name, var) in store.vars() {
            let Some(g) = grads.get(var) else { continue };
            let g = (g * clip)?;
            let (m, v) = match self.moments.get(name) {
                Some((m, v)) => (m.clone(), v.clone()),
                None => (g.zeros_like()?, g.zeros_like()?),
            };
            let m = ((m * c.beta1)? + (&g * (1.0 - c.beta1))?)?;
            let v = ((v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let step = ((&m / bias1)? / ((&v / bias2)?.sqrt()? + c.eps)?)?;
            let decay = if var.rank() >= 2 { c.weight_decay } else { 0.0 };
            let updated = ((var.as_tensor() * (1.0 - lr * decay))? - (step * lr)?)?;
            var.set(&updated)?;
            self.moments.insert(name.clone(), (m, v));
        }
        self.steps_taken += 1;
        Ok(StepReport {
            grad_norm,
            learning_rate: lr,
        })
    }

    /// Both moments as safetensors (`{name}.m`, `{name}.v`, f32).
    pub fn moments_safetensors(&self) -> Result<Vec<u8>, NetError> {
        let mut tensors = BTreeMap::new();
        for (name, (m, v)) in &self.moments {
            tensors.insert(format!("{name}.m"), m.clone());
            tensors.insert(format!("{name}.v"), v.clone());
        }
        safetensors_bytes(&tensors, DType::F32)
    }

    /// An optimiser resumed after `steps_taken` steps with the moments of
    /// [`AdamW::moments_safetensors`]. Every moment must belong to a parameter of `store`
    /// and have its shape.
    pub fn resume(
        config: AdamWConfig,
        steps_taken: u64,
        moments: &[u8],
        store: &ParamStore,
        device: &Device,
    ) -> Result<Self, NetError> {
        let mut optimiser = Self::new(config)?;
        optimiser.steps_taken = steps_taken;
        let mut raw = candle_core::safetensors::load_buffer(moments, device)
            .map_err(|e| NetError::Checkpoint(format!("optimiser moments: {e}")))?;
        for (name, var) in store.vars() {
            let m = raw.remove(&format!("{name}.m"));
            let v = raw.remove(&format!("{name}.v"));
            match (m, v) {
                (Some(m), Some(v)) if m.dims() == var.dims() && v.dims() == var.dims() => {
                    let dtype = var.dtype();
                    optimiser
                        .moments
                        .insert(name.clone(), (m.to_dtype(dtype)?, v.to_dtype(dtype)?));
                }
                (None, None) => {}
                _ => {
                    return Err(NetError::Checkpoint(format!(
                        "optimiser moments of {name} are missing one half or have the wrong shape"
                    )));
                }
            }
        }
        if let Some(stray) = raw.keys().next() {
            return Err(NetError::Checkpoint(format!(
                "optimiser moment {stray} belongs to no parameter"
            )));
        }
        Ok(optimiser)
    }
}
