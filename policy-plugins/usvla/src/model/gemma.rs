//! The Gemma prefix over images and prompt, and the pi0.5 action expert that attends to its
//! keys and values, time-conditioned through adaptive RMSNorms.

use candle_core::{D, DType, Device, Tensor};

use crate::NetError;
use crate::config::{GemmaConfig, NetConfig};
use crate::nn::{
    Linear, RmsNorm, Source, attention, gelu_tanh, merge_heads, rms, rope, split_heads,
};

use super::{EXPERT, PALIGEMMA};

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
