//! The network: SigLIP tower and projector, Gemma prefix, pi0.5 action expert, USFM encoder,
//! ultrasound fusion block, and 10-step Euler flow-matching sampling.
//!
//! Batch size is one (the supervisor asks for one chunk at a time); tensors carry no batch axis.

use candle_core::{D, DType, Device, IndexOp, Tensor};

use crate::NetError;
use crate::config::{GemmaConfig, NetConfig, UsfmVariant};
use crate::nn::{
    GAIN, Init, LayerNorm, Linear, RmsNorm, SMALL, Source, attention, gelu_erf, gelu_tanh,
    merge_heads, patchify, rms, rope, split_heads,
};

/// Tensor-name prefix of the PaliGemma backbone (openpi PyTorch port).
pub const PALIGEMMA: &str = "paligemma_with_expert.paligemma.model";
/// Tensor-name prefix of the action expert.
pub const EXPERT: &str = "paligemma_with_expert.gemma_expert.model";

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

impl Linear {
    /// A layer from an `[out, in]` weight and optional bias already in hand.
    pub fn from_parts(weight: Tensor, bias: Option<Tensor>) -> Result<Self, NetError> {
        Ok(Self::from_transposed(weight.t()?.contiguous()?, bias))
    }
}

/// Adaptive RMSNorm of the action expert: a dense layer on the time condition gives scale,
/// shift and gate; `rms(x) * (1 + scale) + shift`.
struct AdaNorm {
    dense: Linear,
    width: usize,
}

impl AdaNorm {
    fn new(src: &mut dyn Source, prefix: &str, width: usize) -> Result<Self, NetError> {
        Ok(Self {
            dense: Linear::new(src, &format!("{prefix}.dense"), width, 3 * width, true)?,
            width,
        })
    }

    /// Returns the normalised `x` and the gate (`[1, width]`).
    fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<(Tensor, Tensor), NetError> {
        let m = self
            .dense
            .forward(cond)?
            .to_dtype(crate::nn::accumulate_dtype(x.dtype()))?;
        let scale = m.narrow(D::Minus1, 0, self.width)?;
        let shift = m.narrow(D::Minus1, self.width, self.width)?;
        let gate = m.narrow(D::Minus1, 2 * self.width, self.width)?;
        let y = rms(x, 1e-6)?
            .broadcast_mul(&(scale + 1.0)?)?
            .broadcast_add(&shift)?;
        Ok((y.to_dtype(x.dtype())?, gate.to_dtype(x.dtype())?))
    }
}

/// Attention projections and GELU-tanh MLP of one Gemma layer.
struct GemmaBlock {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    gate: Linear,
    up: Linear,
    down: Linear,
}

impl GemmaBlock {
    fn new(src: &mut dyn Source, l: &str, g: &GemmaConfig) -> Result<Self, NetError> {
        let a = format!("{l}.self_attn");
        let m = format!("{l}.mlp");
        let qd = g.heads * g.head_dim;
        let kvd = g.kv_heads * g.head_dim;
        Ok(Self {
            q: Linear::new(src, &format!("{a}.q_proj"), g.width, qd, false)?,
            k: Linear::new(src, &format!("{a}.k_proj"), g.width, kvd, false)?,
            v: Linear::new(src, &format!("{a}.v_proj"), g.width, kvd, false)?,
            o: Linear::new(src, &format!("{a}.o_proj"), qd, g.width, false)?,
            gate: Linear::new(src, &format!("{m}.gate_proj"), g.width, g.mlp_dim, false)?,
            up: Linear::new(src, &format!("{m}.up_proj"), g.width, g.mlp_dim, false)?,
            down: Linear::new(src, &format!("{m}.down_proj"), g.mlp_dim, g.width, false)?,
        })
    }

    fn mlp(&self, h: &Tensor) -> Result<Tensor, NetError> {
        let g = gelu_tanh(&self.gate.forward(h)?)?;
        self.down.forward(&(g * self.up.forward(h)?)?)
    }

    /// Queries, keys and values after RoPE: `[heads, s, d]`, `[kv_heads, s, d]` twice.
    fn qkv(
        &self,
        h: &Tensor,
        g: &GemmaConfig,
        positions: &[i64],
    ) -> Result<(Tensor, Tensor, Tensor), NetError> {
        let q = rope(&split_heads(&self.q.forward(h)?, g.heads)?, positions)?;
        let k = rope(&split_heads(&self.k.forward(h)?, g.kv_heads)?, positions)?;
        let v = split_heads(&self.v.forward(h)?, g.kv_heads)?;
        Ok((q, k, v))
    }
}

/// The Gemma prefix model (token embedding, decoder layers, final norm).
pub struct GemmaPrefix {
    cfg: GemmaConfig,
    embed: Tensor,
    layers: Vec<(RmsNorm, GemmaBlock, RmsNorm)>,
    norm: RmsNorm,
}

/// Keys (after RoPE) and values of every prefix layer, and which prefix tokens are valid.
pub struct PrefixCache {
    /// Per layer `(keys, values)`, each `[kv_heads, prefix_len, head_dim]`.
    pub layers: Vec<(Tensor, Tensor)>,
    /// Validity of each prefix token.
    pub valid: Vec<bool>,
}

impl GemmaPrefix {
    /// Builds from `{PALIGEMMA}.language_model`.
    pub fn new(cfg: &NetConfig, src: &mut dyn Source) -> Result<Self, NetError> {
        let g = cfg.prefix.clone();
        let p = format!("{PALIGEMMA}.language_model");
        let embed = src.tensor(
            &format!("{p}.embed_tokens.weight"),
            &[cfg.vocab_size, g.width],
            crate::nn::WEIGHT,
        )?;
        let mut layers = Vec::with_capacity(g.depth);
        for i in 0..g.depth {
            let l = format!("{p}.layers.{i}");
            layers.push((
                RmsNorm::new(src, &format!("{l}.input_layernorm"), g.width)?,
                GemmaBlock::new(src, &l, &g)?,
                RmsNorm::new(src, &format!("{l}.post_attention_layernorm"), g.width)?,
            ));
        }
        let norm = RmsNorm::new(src, &format!("{p}.norm"), g.width)?;
        Ok(Self {
            cfg: g,
            embed,
            layers,
            norm,
        })
    }

    /// Token embeddings scaled by `sqrt(width)`: `[n, width]`.
    pub fn embed_tokens(&self, ids: &[u32]) -> Result<Tensor, NetError> {
        let idx = Tensor::from_vec(ids.to_vec(), ids.len(), self.embed.device())?;
        let e = self.embed.index_select(&idx, 0)?;
        Ok((e * (self.cfg.width as f64).sqrt())?)
    }

    /// Runs the prefix (bidirectional among valid tokens) and returns the final-normed output
    /// `[prefix_len, width]` and the KV cache.
    pub fn forward(
        &self,
        embeddings: &Tensor,
        valid: &[bool],
    ) -> Result<(Tensor, PrefixCache), NetError> {
        let n = valid.len();
        let positions = positions_from_valid(valid, 0);
        let mask: Vec<u8> = (0..n * n)
            .map(|i| u8::from(valid[i / n] && valid[i % n]))
            .collect();
        let mask = Tensor::from_vec(mask, (n, n), embeddings.device())?;
        let mut x = embeddings.clone();
        let mut cache = Vec::with_capacity(self.layers.len());
        for (ln1, block, ln2) in &self.layers {
            let h = ln1.forward(&x)?;
            let (q, k, v) = block.qkv(&h, &self.cfg, &positions)?;
            let a = merge_heads(&attention(&q, &k, &v, Some(&mask), None)?)?;
            x = (x + block.o.forward(&a)?)?;
            let h = ln2.forward(&x)?;
            x = (x + block.mlp(&h)?)?;
            cache.push((k, v));
        }
        Ok((
            self.norm.forward(&x)?,
            PrefixCache {
                layers: cache,
                valid: valid.to_vec(),
            },
        ))
    }
}

/// Positions: cumulative count of valid tokens minus one, offset by `start`.
pub fn positions_from_valid(valid: &[bool], start: i64) -> Vec<i64> {
    let mut count = 0i64;
    valid
        .iter()
        .map(|&v| {
            count += i64::from(v);
            start + count - 1
        })
        .collect()
}

/// The pi0.5 action expert with its action projections and time MLP.
pub struct ActionExpert {
    cfg: GemmaConfig,
    layers: Vec<(AdaNorm, GemmaBlock, AdaNorm)>,
    norm: AdaNorm,
    action_in: Linear,
    action_out: Linear,
    time_in: Linear,
    time_out: Linear,
}

impl ActionExpert {
    /// Builds from `{EXPERT}` and the top-level `action_*` / `time_mlp_*` layers.
    pub fn new(cfg: &NetConfig, src: &mut dyn Source) -> Result<Self, NetError> {
        let g = cfg.expert.clone();
        let mut layers = Vec::with_capacity(g.depth);
        for i in 0..g.depth {
            let l = format!("{EXPERT}.layers.{i}");
            layers.push((
                AdaNorm::new(src, &format!("{l}.input_layernorm"), g.width)?,
                GemmaBlock::new(src, &l, &g)?,
                AdaNorm::new(src, &format!("{l}.post_attention_layernorm"), g.width)?,
            ));
        }
        let norm = AdaNorm::new(src, &format!("{EXPERT}.norm"), g.width)?;
        let w = g.width;
        Ok(Self {
            layers,
            norm,
            action_in: Linear::new(src, "action_in_proj", cfg.max_action_dim, w, true)?,
            action_out: Linear::new(src, "action_out_proj", w, cfg.max_action_dim, true)?,
            time_in: Linear::new(src, "time_mlp_in", w, w, true)?,
            time_out: Linear::new(src, "time_mlp_out", w, w, true)?,
            cfg: g,
        })
    }

    /// The time condition `silu(out(silu(in(sincos(t)))))`, `[1, width]`.
    pub fn time_condition(
        &self,
        t: f32,
        device: &Device,
        dtype: DType,
    ) -> Result<Tensor, NetError> {
        let e = sincos_time_embedding(t, self.cfg.width, device)?.to_dtype(dtype)?;
        let h = self.time_in.forward(&e)?.silu()?;
        Ok(self.time_out.forward(&h)?.silu()?)
    }

    /// One velocity evaluation: noisy actions `[chunk, max_action_dim]` at time `t` to the
    /// expert's final-normed output `[chunk, width]` (before the action projection).
    pub fn forward(&self, x_t: &Tensor, t: f32, cache: &PrefixCache) -> Result<Tensor, NetError> {
        let chunk = x_t.dim(0)?;
        let cond = self.time_condition(t, x_t.device(), x_t.dtype())?;
        let n_prefix = cache.valid.len();
        let offset = cache.valid.iter().filter(|&&v| v).count() as i64;
        let positions: Vec<i64> = (0..chunk as i64).map(|i| offset + i).collect();
        let mask: Vec<u8> = (0..chunk)
            .flat_map(|_| {
                cache
                    .valid
                    .iter()
                    .map(|&v| u8::from(v))
                    .chain(std::iter::repeat_n(1, chunk))
            })
            .collect();
        let mask = Tensor::from_vec(mask, (chunk, n_prefix + chunk), x_t.device())?;
        let mut x = self.action_in.forward(x_t)?;
        for ((ln1, block, ln2), (pk, pv)) in self.layers.iter().zip(&cache.layers) {
            let (h, gate) = ln1.forward(&x, &cond)?;
            let (q, k, v) = block.qkv(&h, &self.cfg, &positions)?;
            let k = Tensor::cat(&[pk, &k], 1)?;
            let v = Tensor::cat(&[pv, &v], 1)?;
            let a = merge_heads(&attention(&q, &k, &v, Some(&mask), None)?)?;
            x = (x + block.o.forward(&a)?.broadcast_mul(&gate)?)?;
            let (h, gate) = ln2.forward(&x, &cond)?;
            x = (x + block.mlp(&h)?.broadcast_mul(&gate)?)?;
        }
        Ok(self.norm.forward(&x, &cond)?.0)
    }

    /// The action projection `[chunk, width]` to `[chunk, max_action_dim]`.
    pub fn project(&self, h: &Tensor) -> Result<Tensor, NetError> {
        self.action_out.forward(h)
    }
}

/// `[sin, cos]` of `t * 2 pi / period`, periods `4e-3 * (4 / 4e-3)^f` for `width / 2`
/// fractions `f` from 0 to 1, computed in f64: `[1, width]` f32.
pub fn sincos_time_embedding(t: f32, width: usize, device: &Device) -> Result<Tensor, NetError> {
    let half = width / 2;
    let (min_p, max_p) = (4e-3f64, 4.0f64);
    let mut sin = Vec::with_capacity(half);
    let mut cos = Vec::with_capacity(half);
    for i in 0..half {
        let f = if half > 1 {
            i as f64 / (half - 1) as f64
        } else {
            0.0
        };
        let period = min_p * (max_p / min_p).powf(f);
        let arg = 1.0 / period * 2.0 * std::f64::consts::PI * f64::from(t);
        sin.push(arg.sin() as f32);
        cos.push(arg.cos() as f32);
    }
    sin.extend(cos);
    Ok(Tensor::from_vec(sin, (1, width), device)?)
}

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
