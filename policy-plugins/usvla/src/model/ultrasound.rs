//! The ultrasound branch: the USFM encoder (BEiT-style or plain ViT) and the fusion block
//! that adds its tokens to the expert's output.

use candle_core::{IndexOp, Tensor};

use crate::NetError;
use crate::config::{NetConfig, UsfmVariant};
use crate::nn::{
    GAIN, Init, LayerNorm, Linear, SMALL, Source, attention, gelu_erf, merge_heads, patchify,
    split_heads,
};

/// One USFM block (BEiT-style or plain ViT).
struct UsfmBlock {
    norm1: LayerNorm,
    norm2: LayerNorm,
    qkv: Linear,
    qkv_bias: Tensor,
    rel_bias: Option<Tensor>,
    proj: Linear,
    fc1: Linear,
    fc2: Linear,
    gammas: Option<(Tensor, Tensor)>,
}

/// The USFM ultrasound encoder: 196 patch tokens resized to a 16 x 16 grid.
pub struct Usfm {
    patch: Linear,
    patch_size: usize,
    cls: Tensor,
    pos: Option<Tensor>,
    blocks: Vec<UsfmBlock>,
    norm: LayerNorm,
    heads: usize,
    resize: Tensor,
}

/// BEiT relative position index for a `grid x grid` patch grid plus the class token:
/// `(n + 1)^2` entries into a table of `(2 grid - 1)^2 + 3` rows.
pub fn relative_position_index(grid: usize) -> Vec<u32> {
    let n = grid * grid;
    let num_rel = (2 * grid - 1) * (2 * grid - 1) + 3;
    let mut index = vec![0u32; (n + 1) * (n + 1)];
    for i in 0..n {
        for j in 0..n {
            let dy = (i / grid) as i64 - (j / grid) as i64 + grid as i64 - 1;
            let dx = (i % grid) as i64 - (j % grid) as i64 + grid as i64 - 1;
            index[(i + 1) * (n + 1) + j + 1] = (dy * (2 * grid as i64 - 1) + dx) as u32;
        }
    }
    for slot in index.iter_mut().take(n + 1) {
        *slot = (num_rel - 3) as u32;
    }
    for i in 0..=n {
        index[i * (n + 1)] = (num_rel - 2) as u32;
    }
    index[0] = (num_rel - 1) as u32;
    index
}

/// Bilinear resampling weights (PyTorch `interpolate`, `align_corners=False`) from `input` to
/// `output` samples: row-major `[output, input]`.
pub fn bilinear_weights(input: usize, output: usize) -> Vec<f32> {
    let mut w = vec![0f32; output * input];
    let scale = input as f64 / output as f64;
    for o in 0..output {
        let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(input - 1);
        let i1 = (i0 + 1).min(input - 1);
        let frac = (src - i0 as f64) as f32;
        w[o * input + i0] += 1.0 - frac;
        w[o * input + i1] += frac;
    }
    w
}

impl Usfm {
    /// Builds from the `usfm.` tensors (names as in BEiT / timm).
    pub fn new(cfg: &NetConfig, src: &mut dyn Source) -> Result<Self, NetError> {
        let u = &cfg.usfm;
        let grid = u.image_size / u.patch_size;
        let n = grid * grid + 1;
        let kernel = src.tensor(
            "usfm.patch_embed.proj.weight",
            &[u.width, 3, u.patch_size, u.patch_size],
            crate::nn::WEIGHT,
        )?;
        let bias = src.tensor("usfm.patch_embed.proj.bias", &[u.width], SMALL)?;
        let patch = Linear::from_parts(
            kernel.reshape((u.width, 3 * u.patch_size * u.patch_size))?,
            Some(bias),
        )?;
        let cls = src.tensor("usfm.cls_token", &[1, 1, u.width], SMALL)?;
        let pos = match u.variant {
            UsfmVariant::Vit => Some(src.tensor("usfm.pos_embed", &[1, n, u.width], SMALL)?),
            UsfmVariant::Beit => None,
        };
        let index = relative_position_index(grid);
        let num_rel = (2 * grid - 1) * (2 * grid - 1) + 3;
        let mut blocks = Vec::with_capacity(u.depth);
        for i in 0..u.depth {
            let b = format!("usfm.blocks.{i}");
            let beit = u.variant == UsfmVariant::Beit;
            let qkv = Linear::new(src, &format!("{b}.attn.qkv"), u.width, 3 * u.width, !beit)?;
            let (qkv, qkv_bias, rel_bias, gammas) = if beit {
                let qb = src.tensor(&format!("{b}.attn.q_bias"), &[u.width], SMALL)?;
                let vb = src.tensor(&format!("{b}.attn.v_bias"), &[u.width], SMALL)?;
                let bias = Tensor::cat(&[&qb, &qb.zeros_like()?, &vb], 0)?;
                let table = src.tensor(
                    &format!("{b}.attn.relative_position_bias_table"),
                    &[num_rel, u.heads],
                    SMALL,
                )?;
                let idx = Tensor::from_vec(index.clone(), index.len(), table.device())?;
                let rel = table
                    .index_select(&idx, 0)?
                    .reshape((n, n, u.heads))?
                    .permute((2, 0, 1))?
                    .contiguous()?;
                let g1 = src.tensor(&format!("{b}.gamma_1"), &[u.width], GAIN)?;
                let g2 = src.tensor(&format!("{b}.gamma_2"), &[u.width], GAIN)?;
                (qkv, bias, Some(rel), Some((g1, g2)))
            } else {
                let bias = qkv
                    .bias()
                    .cloned()
                    .ok_or(NetError::Config("plain ViT qkv needs a bias".into()))?;
                (qkv.without_bias(), bias, None, None)
            };
            blocks.push(UsfmBlock {
                norm1: LayerNorm::new(src, &format!("{b}.norm1"), u.width, 1e-6)?,
                norm2: LayerNorm::new(src, &format!("{b}.norm2"), u.width, 1e-6)?,
                qkv,
                qkv_bias,
                rel_bias,
                proj: Linear::new(src, &format!("{b}.attn.proj"), u.width, u.width, true)?,
                fc1: Linear::new(src, &format!("{b}.mlp.fc1"), u.width, u.mlp_dim, true)?,
                fc2: Linear::new(src, &format!("{b}.mlp.fc2"), u.mlp_dim, u.width, true)?,
                gammas,
            });
        }
        let norm = LayerNorm::new(src, "usfm.norm", u.width, 1e-6)?;
        let ry = bilinear_weights(grid, u.token_grid);
        let t = u.token_grid;
        let gg = grid * grid;
        let mut kron = vec![0f32; t * t * gg];
        for oy in 0..t {
            for ox in 0..t {
                for iy in 0..grid {
                    for ix in 0..grid {
                        kron[(oy * t + ox) * gg + iy * grid + ix] =
                            ry[oy * grid + iy] * ry[ox * grid + ix];
                    }
                }
            }
        }
        let resize = Tensor::from_vec(kron, (t * t, gg), src.device())?.to_dtype(src.dtype())?;
        Ok(Self {
            patch,
            patch_size: u.patch_size,
            cls,
            pos,
            blocks,
            norm,
            heads: u.heads,
            resize,
        })
    }

    /// `[3, 224, 224]` ultrasound image to `[token_grid^2, width]` tokens.
    pub fn forward(&self, image: &Tensor) -> Result<Tensor, NetError> {
        let patches = patchify(image, self.patch_size)?;
        let tokens = self.patch.forward(&patches)?;
        let width = tokens.dim(1)?;
        let mut x = Tensor::cat(&[&self.cls.reshape((1, width))?, &tokens], 0)?;
        if let Some(pos) = &self.pos {
            x = x.broadcast_add(&pos.i(0)?)?;
        }
        for b in &self.blocks {
            let h = b.norm1.forward(&x)?;
            let qkv = b.qkv.forward(&h)?.broadcast_add(&b.qkv_bias)?;
            let q = split_heads(&qkv.narrow(1, 0, width)?.contiguous()?, self.heads)?;
            let k = split_heads(&qkv.narrow(1, width, width)?.contiguous()?, self.heads)?;
            let v = split_heads(&qkv.narrow(1, 2 * width, width)?.contiguous()?, self.heads)?;
            let a = merge_heads(&attention(&q, &k, &v, None, b.rel_bias.as_ref())?)?;
            let a = b.proj.forward(&a)?;
            let a = match &b.gammas {
                Some((g1, _)) => a.broadcast_mul(g1)?,
                None => a,
            };
            x = (x + a)?;
            let m = b
                .fc2
                .forward(&gelu_erf(&b.fc1.forward(&b.norm2.forward(&x)?)?)?)?;
            let m = match &b.gammas {
                Some((_, g2)) => m.broadcast_mul(g2)?,
                None => m,
            };
            x = (x + m)?;
        }
        let x = self.norm.forward(&x)?;
        let patches = x.narrow(0, 1, x.dim(0)? - 1)?;
        Ok(self.resize.matmul(&patches)?)
    }
}

/// The ultrasound fusion block (DESIGN.md section 5), computed once per inference:
///
/// ```text
/// u   = us_proj(usfm_tokens)                       [256, D]
/// h   = p + MHA(norm_q(p), norm_kv(u))             p: final-normed prefix output [P, D]
/// h   = h + fc2(gelu_erf(fc1(h)))
/// out = out_proj(norm_out(h))                      [P, E], zero-initialised projection
/// ```
/// and `out[P - 50..P]` is added to the expert's last 50 outputs before `action_out_proj`.
/// LayerNorms use eps 1e-5; the attention has `fusion.heads` heads of `D / heads` with biases.
pub struct Fusion {
    us_proj: Linear,
    norm_q: LayerNorm,
    norm_kv: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    fc1: Linear,
    fc2: Linear,
    norm_out: LayerNorm,
    out_proj: Linear,
    heads: usize,
}

impl Fusion {
    /// Builds from the `us_proj.` and `fusion.` tensors; `out_init` fills `fusion.out_proj`
    /// when initialising (zeros in the paper).
    pub fn new(cfg: &NetConfig, src: &mut dyn Source, out_init: Init) -> Result<Self, NetError> {
        let d = cfg.prefix.width;
        let f = cfg.fusion.ffn_dim;
        Ok(Self {
            us_proj: Linear::new(src, "us_proj", cfg.usfm.width, d, true)?,
            norm_q: LayerNorm::new(src, "fusion.norm_q", d, 1e-5)?,
            norm_kv: LayerNorm::new(src, "fusion.norm_kv", d, 1e-5)?,
            q: Linear::new(src, "fusion.attn.q_proj", d, d, true)?,
            k: Linear::new(src, "fusion.attn.k_proj", d, d, true)?,
            v: Linear::new(src, "fusion.attn.v_proj", d, d, true)?,
            o: Linear::new(src, "fusion.attn.o_proj", d, d, true)?,
            fc1: Linear::new(src, "fusion.ffn.fc1", d, f, true)?,
            fc2: Linear::new(src, "fusion.ffn.fc2", f, d, true)?,
            norm_out: LayerNorm::new(src, "fusion.norm_out", d, 1e-5)?,
            out_proj: Linear::with_init(
                src,
                "fusion.out_proj",
                d,
                cfg.expert.width,
                true,
                out_init,
            )?,
            heads: cfg.fusion.heads,
        })
    }

    /// Prefix output `[P, d]` and USFM tokens `[256, usfm width]` to `[P, expert width]`.
    pub fn forward(&self, prefix_out: &Tensor, us_tokens: &Tensor) -> Result<Tensor, NetError> {
        let kv = self.us_proj.forward(us_tokens)?;
        let qn = self.norm_q.forward(prefix_out)?;
        let kvn = self.norm_kv.forward(&kv)?;
        let q = split_heads(&self.q.forward(&qn)?, self.heads)?;
        let k = split_heads(&self.k.forward(&kvn)?, self.heads)?;
        let v = split_heads(&self.v.forward(&kvn)?, self.heads)?;
        let a = self
            .o
            .forward(&merge_heads(&attention(&q, &k, &v, None, None)?)?)?;
        let h = (prefix_out + a)?;
        let h = (&h + self.fc2.forward(&gelu_erf(&self.fc1.forward(&h)?)?)?)?;
        self.out_proj.forward(&self.norm_out.forward(&h)?)
    }
}
