//! The SigLIP tower and its single-linear projector into the prefix width.

use candle_core::Tensor;

use crate::NetError;
use crate::config::NetConfig;
use crate::nn::{
    LayerNorm, Linear, SMALL, Source, attention, gelu_tanh, merge_heads, patchify, split_heads,
};

use super::PALIGEMMA;

/// SigLIP encoder layer (pre-LayerNorm, eps 1e-6, GELU-tanh MLP).
struct SiglipLayer {
    ln1: LayerNorm,
    ln2: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    fc1: Linear,
    fc2: Linear,
    heads: usize,
}

/// The SigLIP tower followed by the single-linear image projector.
pub struct Siglip {
    patch: Linear,
    patch_size: usize,
    position: Tensor,
    layers: Vec<SiglipLayer>,
    post_ln: LayerNorm,
    projector: Linear,
}

impl Siglip {
    /// Builds the tower from `{PALIGEMMA}.vision_tower.vision_model` and the projector.
    pub fn new(cfg: &NetConfig, src: &mut dyn Source) -> Result<Self, NetError> {
        let v = &cfg.vision;
        let p = format!("{PALIGEMMA}.vision_tower.vision_model");
        let kernel = src.tensor(
            &format!("{p}.embeddings.patch_embedding.weight"),
            &[v.width, 3, v.patch_size, v.patch_size],
            crate::nn::WEIGHT,
        )?;
        let bias = src.tensor(
            &format!("{p}.embeddings.patch_embedding.bias"),
            &[v.width],
            SMALL,
        )?;
        let patch = Linear::from_parts(
            kernel.reshape((v.width, 3 * v.patch_size * v.patch_size))?,
            Some(bias),
        )?;
        let position = src.tensor(
            &format!("{p}.embeddings.position_embedding.weight"),
            &[cfg.image_tokens(), v.width],
            SMALL,
        )?;
        let mut layers = Vec::with_capacity(v.depth);
        for i in 0..v.depth {
            let l = format!("{p}.encoder.layers.{i}");
            layers.push(SiglipLayer {
                ln1: LayerNorm::new(src, &format!("{l}.layer_norm1"), v.width, 1e-6)?,
                ln2: LayerNorm::new(src, &format!("{l}.layer_norm2"), v.width, 1e-6)?,
                q: Linear::new(
                    src,
                    &format!("{l}.self_attn.q_proj"),
                    v.width,
                    v.width,
                    true,
                )?,
                k: Linear::new(
                    src,
                    &format!("{l}.self_attn.k_proj"),
                    v.width,
                    v.width,
                    true,
                )?,
                v: Linear::new(
                    src,
                    &format!("{l}.self_attn.v_proj"),
                    v.width,
                    v.width,
                    true,
                )?,
                o: Linear::new(
                    src,
                    &format!("{l}.self_attn.out_proj"),
                    v.width,
                    v.width,
                    true,
                )?,
                fc1: Linear::new(src, &format!("{l}.mlp.fc1"), v.width, v.mlp_dim, true)?,
                fc2: Linear::new(src, &format!("{l}.mlp.fc2"), v.mlp_dim, v.width, true)?,
                heads: v.heads,
            });
        }
        let post_ln = LayerNorm::new(src, &format!("{p}.post_layernorm"), v.width, 1e-6)?;
        let projector = Linear::new(
            src,
            &format!("{PALIGEMMA}.multi_modal_projector.linear"),
            v.width,
            cfg.prefix.width,
            true,
        )?;
        Ok(Self {
            patch,
            patch_size: v.patch_size,
            position,
            layers,
            post_ln,
            projector,
        })
    }

    /// `[3, H, W]` image in [-1, 1] to `[tokens, prefix width]` (not scaled).
    pub fn forward(&self, image: &Tensor) -> Result<Tensor, NetError> {
        let patches = patchify(image, self.patch_size)?;
        let mut x = self
            .patch
            .forward(&patches)?
            .broadcast_add(&self.position)?;
        for l in &self.layers {
            let h = l.ln1.forward(&x)?;
            let q = split_heads(&l.q.forward(&h)?, l.heads)?;
            let k = split_heads(&l.k.forward(&h)?, l.heads)?;
            let v = split_heads(&l.v.forward(&h)?, l.heads)?;
            let a = merge_heads(&attention(&q, &k, &v, None, None)?)?;
            x = (x + l.o.forward(&a)?)?;
            let h = l.ln2.forward(&x)?;
            x = (x + l.fc2.forward(&gelu_tanh(&l.fc1.forward(&h)?)?)?)?;
        }
        self.projector.forward(&self.post_ln.forward(&x)?)
    }
}
