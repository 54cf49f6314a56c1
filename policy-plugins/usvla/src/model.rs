//! The network: SigLIP tower and projector (`vision.rs`), Gemma prefix and pi0.5 action
//! expert (`gemma.rs`), USFM encoder and ultrasound fusion block (`ultrasound.rs`); here, the
//! whole network, its conditioning and 10-step Euler flow-matching sampling.
//!
//! Batch size is one (the supervisor asks for one chunk at a time); tensors carry no batch axis.

mod gemma;
mod ultrasound;
mod vision;

use candle_core::{DType, Device, Tensor};

pub use gemma::{
    ActionExpert, GemmaPrefix, PrefixCache, positions_from_valid, sincos_time_embedding,
};
pub use ultrasound::{Fusion, Usfm, bilinear_weights, relative_position_index};
pub use vision::Siglip;

use crate::NetError;
use crate::config::NetConfig;
use crate::nn::{Init, Source};

/// Tensor-name prefix of the PaliGemma backbone (openpi PyTorch port).
pub const PALIGEMMA: &str = "paligemma_with_expert.paligemma.model";
/// Tensor-name prefix of the action expert.
pub const EXPERT: &str = "paligemma_with_expert.gemma_expert.model";

/// Preprocessed network inputs for one observation.
#[derive(Clone, Debug)]
pub struct NetInputs {
    /// One `[3, 224, 224]` image in [-1, 1] per camera (all -1 where missing).
    pub images: Vec<Tensor>,
    /// Whether each camera image is real.
    pub image_valid: Vec<bool>,
    /// Prompt token ids, padded to `max_token_len`.
    pub tokens: Vec<u32>,
    /// Validity of each prompt token.
    pub token_valid: Vec<bool>,
    /// `[3, 224, 224]` ultrasound image in [-1, 1], if any.
    pub ultrasound: Option<Tensor>,
}

/// What one observation contributes to every velocity evaluation: the prefix's keys and values
/// and, where the ultrasound branch runs, the fusion output for the chunk's positions.
pub struct Conditioning {
    /// The prefix KV cache.
    pub cache: PrefixCache,
    /// `[chunk, expert width]` added to the expert's output, if the fusion ran.
    pub fused: Option<Tensor>,
}

/// The whole US-VLA network.
pub struct UsvlaNet {
    cfg: NetConfig,
    siglip: Siglip,
    prefix: GemmaPrefix,
    expert: ActionExpert,
    usfm: Usfm,
    fusion: Fusion,
    device: Device,
    dtype: DType,
}

impl UsvlaNet {
    /// Builds every component from `src` (loading or initialising).
    pub fn new(cfg: &NetConfig, src: &mut dyn Source, fusion_out: Init) -> Result<Self, NetError> {
        cfg.validate()?;
        Ok(Self {
            siglip: Siglip::new(cfg, src)?,
            prefix: GemmaPrefix::new(cfg, src)?,
            expert: ActionExpert::new(cfg, src)?,
            usfm: Usfm::new(cfg, src)?,
            fusion: Fusion::new(cfg, src, fusion_out)?,
            cfg: cfg.clone(),
            device: src.device().clone(),
            dtype: src.dtype(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &NetConfig {
        &self.cfg
    }

    /// The device.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The compute dtype.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The prefix embeddings `[image 0, image 1, text]` and their validity.
    pub fn embed_prefix(&self, inputs: &NetInputs) -> Result<(Tensor, Vec<bool>), NetError> {
        let per_image = self.cfg.image_tokens();
        let mut parts = Vec::with_capacity(inputs.images.len() + 1);
        let mut valid = Vec::with_capacity(self.cfg.prefix_len());
        for (image, &ok) in inputs.images.iter().zip(&inputs.image_valid) {
            parts.push(self.siglip.forward(&image.to_dtype(self.dtype)?)?);
            valid.extend(std::iter::repeat_n(ok, per_image));
        }
        parts.push(self.prefix.embed_tokens(&inputs.tokens)?);
        valid.extend_from_slice(&inputs.token_valid);
        Ok((Tensor::cat(&parts, 0)?, valid))
    }

    /// Checks input shapes against the configuration.
    fn check_inputs(&self, inputs: &NetInputs, noise: &Tensor) -> Result<(), NetError> {
        let c = &self.cfg;
        if inputs.images.len() != c.num_cameras || inputs.image_valid.len() != c.num_cameras {
            return Err(NetError::Input(format!(
                "{} camera images, expected {}",
                inputs.images.len(),
                c.num_cameras
            )));
        }
        if inputs.tokens.len() != c.max_token_len || inputs.token_valid.len() != c.max_token_len {
            return Err(NetError::Input(format!(
                "{} prompt tokens, expected {}",
                inputs.tokens.len(),
                c.max_token_len
            )));
        }
        if let Some(&bad) = inputs.tokens.iter().find(|&&t| t as usize >= c.vocab_size) {
            return Err(NetError::Input(format!(
                "token id {bad} outside the vocabulary of {}",
                c.vocab_size
            )));
        }
        let side = c.vision.image_size;
        for image in &inputs.images {
            if image.dims() != [3, side, side] {
                return Err(NetError::Input(format!(
                    "camera image shape {:?}, expected [3, {side}, {side}]",
                    image.dims()
                )));
            }
        }
        if let Some(us) = &inputs.ultrasound {
            let side = c.usfm.image_size;
            if us.dims() != [3, side, side] {
                return Err(NetError::Input(format!(
                    "ultrasound shape {:?}, expected [3, {side}, {side}]",
                    us.dims()
                )));
            }
        }
        if noise.dims() != [c.chunk_length, c.max_action_dim] {
            return Err(NetError::Input(format!(
                "noise shape {:?}, expected [{}, {}]",
                noise.dims(),
                c.chunk_length,
                c.max_action_dim
            )));
        }
        Ok(())
    }

    /// Runs the prefix once and, with `use_fusion` and an ultrasound image, the USFM encoder
    /// and the fusion block once: everything a velocity evaluation needs besides `x_t` and `t`.
    pub fn condition(
        &self,
        inputs: &NetInputs,
        use_fusion: bool,
    ) -> Result<Conditioning, NetError> {
        let (embeddings, valid) = self.embed_prefix(inputs)?;
        let (prefix_out, cache) = self.prefix.forward(&embeddings, &valid)?;
        let chunk = self.cfg.chunk_length;
        let fused = match (&inputs.ultrasound, use_fusion) {
            (Some(us), true) => {
                let tokens = self.usfm.forward(&us.to_dtype(self.dtype)?)?;
                let f = self.fusion.forward(&prefix_out, &tokens)?;
                let n = f.dim(0)?;
                Some(f.narrow(0, n - chunk, chunk)?)
            }
            _ => None,
        };
        Ok(Conditioning { cache, fused })
    }

    /// The velocity `v(x_t, t)` (`[chunk, max_action_dim]`, compute dtype) under a
    /// conditioning: the expert over the cached prefix, plus the fusion output where there is one,
    /// then the action projection.
    pub fn velocity_given(
        &self,
        conditioning: &Conditioning,
        x_t: &Tensor,
        t: f32,
    ) -> Result<Tensor, NetError> {
        let h = self
            .expert
            .forward(&x_t.to_dtype(self.dtype)?, t, &conditioning.cache)?;
        let h = match &conditioning.fused {
            Some(f) => (h + f)?,
            None => h,
        };
        self.expert.project(&h)
    }

    /// Runs the prefix once, the fusion once, then `num_steps` Euler steps from `noise`
    /// (`[chunk, max_action_dim]`) at t = 1 down to 0. Returns normalised actions
    /// `[chunk, max_action_dim]` in f32. `use_fusion = false` skips the ultrasound branch.
    pub fn sample_actions(
        &self,
        inputs: &NetInputs,
        noise: &Tensor,
        use_fusion: bool,
    ) -> Result<Tensor, NetError> {
        self.check_inputs(inputs, noise)?;
        let conditioning = self.condition(inputs, use_fusion)?;
        let steps = self.cfg.num_steps;
        let dt = -1.0f64 / steps as f64;
        let mut x = noise.to_dtype(DType::F32)?;
        for step in 0..steps {
            let t = (1.0 + step as f64 * dt) as f32;
            let v = self
                .velocity_given(&conditioning, &x, t)?
                .to_dtype(DType::F32)?;
            x = (x + (v * f64::from(dt as f32))?)?;
        }
        Ok(x)
    }

    /// The velocity field at one time (training and parity checks), `[chunk, max_action_dim]`
    /// in the compute dtype.
    pub fn velocity(
        &self,
        inputs: &NetInputs,
        x_t: &Tensor,
        t: f32,
        use_fusion: bool,
    ) -> Result<Tensor, NetError> {
        self.check_inputs(inputs, x_t)?;
        let conditioning = self.condition(inputs, use_fusion)?;
        self.velocity_given(&conditioning, x_t, t)
    }

    /// The SigLIP tower (component tests).
    pub fn siglip(&self) -> &Siglip {
        &self.siglip
    }

    /// The Gemma prefix (component tests).
    pub fn prefix(&self) -> &GemmaPrefix {
        &self.prefix
    }

    /// The USFM encoder (component tests).
    pub fn usfm(&self) -> &Usfm {
        &self.usfm
    }

    /// The fusion block (component tests).
    pub fn fusion(&self) -> &Fusion {
        &self.fusion
    }
}
