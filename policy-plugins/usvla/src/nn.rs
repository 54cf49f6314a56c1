//! Building blocks shared by every tower: the weight source, linear layers, norms,
//! activations, rotary embedding and attention.
//!
//! Every block is built from a [`Source`], so the same code either loads a checkpoint
//! ([`crate::checkpoint::Loader`]) or draws random weights ([`crate::checkpoint::RandomInit`]).

use candle_core::{D, DType, Device, Tensor};

use crate::NetError;

/// How a freshly initialised tensor is filled.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// Independent normal draws.
    Normal {
        /// Mean.
        mean: f32,
        /// Standard deviation.
        std: f32,
    },
    /// All zeros.
    Zeros,
}

/// Random weights for a linear kernel.
pub const WEIGHT: Init = Init::Normal {
    mean: 0.0,
    std: 0.05,
};
/// Random weights for biases and norm offsets (small, non-zero so that tests see them).
pub const SMALL: Init = Init::Normal {
    mean: 0.0,
    std: 0.02,
};
/// LayerNorm gains around one.
pub const GAIN: Init = Init::Normal {
    mean: 1.0,
    std: 0.02,
};

/// Where the tensors of a network come from.
pub trait Source {
    /// The tensor called `name` with exactly `shape`, in the compute dtype.
    fn tensor(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Tensor, NetError>;
    /// The device tensors live on.
    fn device(&self) -> &Device;
    /// The dtype activations are computed in.
    fn dtype(&self) -> DType;
}

/// A dense layer `y = x W^T + b` with the PyTorch `[out, in]` weight layout.
#[derive(Clone, Debug)]
pub struct Linear {
    weight_t: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// Loads `{prefix}.weight` (`[out, in]`) and, with `bias`, `{prefix}.bias`.
    pub fn new(
        src: &mut dyn Source,
        prefix: &str,
        input: usize,
        output: usize,
        bias: bool,
    ) -> Result<Self, NetError> {
        Self::with_init(src, prefix, input, output, bias, WEIGHT)
    }

    /// As [`Linear::new`] with a chosen weight initialisation (e.g. zeros).
    pub fn with_init(
        src: &mut dyn Source,
        prefix: &str,
        input: usize,
        output: usize,
        bias: bool,
        init: Init,
    ) -> Result<Self, NetError> {
        let weight = src.tensor(&format!("{prefix}.weight"), &[output, input], init)?;
        let bias_init = if init == Init::Zeros {
            Init::Zeros
        } else {
            SMALL
        };
        let bias = if bias {
            Some(src.tensor(&format!("{prefix}.bias"), &[output], bias_init)?)
        } else {
            None
        };
        Ok(Self {
            weight_t: weight.t()?.contiguous()?,
            bias,
        })
    }

    /// A layer from an `[out, in]` weight and optional bias already in hand.
    pub fn from_parts(weight: Tensor, bias: Option<Tensor>) -> Result<Self, NetError> {
        Ok(Self::from_transposed(weight.t()?.contiguous()?, bias))
    }

    /// A layer from an `[in, out]` kernel and optional bias.
    pub fn from_transposed(weight_t: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight_t, bias }
    }

    /// The bias, if the layer has one.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// The same kernel without its bias.
    pub fn without_bias(&self) -> Self {
        Self {
            weight_t: self.weight_t.clone(),
            bias: None,
        }
    }

    /// Applies the layer over the last dimension of `x` (`[..., in]`).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, NetError> {
        let dims = x.dims().to_vec();
        let input = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let y = x.reshape((rows, input))?.matmul(&self.weight_t)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out = dims;
        let last = out.len() - 1;
        out[last] = self.weight_t.dim(1)?;
        Ok(y.reshape(out)?)
    }
}

/// The dtype norms, rotary embedding and softmax are computed in: f64 stays f64 (the
/// finite-difference checks of training run there), every narrower dtype is widened to f32.
pub fn accumulate_dtype(dtype: DType) -> DType {
    if dtype == DType::F64 {
        DType::F64
    } else {
        DType::F32
    }
}

/// `x * rsqrt(mean(x^2) + eps)` over the last dimension, in [`accumulate_dtype`].
pub fn rms(x: &Tensor, eps: f64) -> Result<Tensor, NetError> {
    let x = x.to_dtype(accumulate_dtype(x.dtype()))?;
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
    Ok(x.broadcast_div(&(ms + eps)?.sqrt()?)?)
}

/// Gemma RMSNorm: `rms(x) * (1 + w)`, eps 1e-6.
#[derive(Clone, Debug)]
pub struct RmsNorm {
    one_plus_w: Tensor,
}

impl RmsNorm {
    /// Loads `{prefix}.weight`.
    pub fn new(src: &mut dyn Source, prefix: &str, dim: usize) -> Result<Self, NetError> {
        let w = src.tensor(&format!("{prefix}.weight"), &[dim], SMALL)?;
        Ok(Self {
            one_plus_w: (w.to_dtype(accumulate_dtype(w.dtype()))? + 1.0)?,
        })
    }

    /// Normalises the last dimension.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, NetError> {
        let y = rms(x, 1e-6)?.broadcast_mul(&self.one_plus_w)?;
        Ok(y.to_dtype(x.dtype())?)
    }
}

/// LayerNorm with gain and bias over the last dimension, computed in [`accumulate_dtype`].
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// Loads `{prefix}.weight` and `{prefix}.bias`.
    pub fn new(src: &mut dyn Source, prefix: &str, dim: usize, eps: f64) -> Result<Self, NetError> {
        let weight = src.tensor(&format!("{prefix}.weight"), &[dim], GAIN)?;
        let bias = src.tensor(&format!("{prefix}.bias"), &[dim], SMALL)?;
        let wide = accumulate_dtype(weight.dtype());
        Ok(Self {
            weight: weight.to_dtype(wide)?,
            bias: bias.to_dtype(wide)?,
            eps,
        })
    }

    /// Normalises the last dimension.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, NetError> {
        let dtype = x.dtype();
        let x = x.to_dtype(accumulate_dtype(dtype))?;
        let mean = x.mean_keepdim(D::Minus1)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        let y = centred
            .broadcast_div(&(var + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)?;
        Ok(y.to_dtype(dtype)?)
    }
}

/// GELU, tanh approximation: `0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))`.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor, NetError> {
    Ok(x.gelu()?)
}

/// GELU with the exact error function (PyTorch `nn.GELU()` default).
pub fn gelu_erf(x: &Tensor) -> Result<Tensor, NetError> {
    Ok(x.gelu_erf()?)
}

/// Rotary embedding in the split-half layout, theta 10000.
///
/// `x` is `[heads, seq, head_dim]`, `positions` gives each token's position.
pub fn rope(x: &Tensor, positions: &[i64]) -> Result<Tensor, NetError> {
    let (_, seq, head_dim) = x.dims3()?;
    let half = head_dim / 2;
    let mut cos = Vec::with_capacity(seq * half);
    let mut sin = Vec::with_capacity(seq * half);
    for &p in positions {
        for i in 0..half {
            let inv_freq = 1.0f32 / 10000f32.powf((2 * i) as f32 / head_dim as f32);
            let angle = p as f32 * inv_freq;
            cos.push(angle.cos());
            sin.push(angle.sin());
        }
    }
    let device = x.device();
    let dtype = x.dtype();
    let wide = accumulate_dtype(dtype);
    let cos = Tensor::from_vec(cos, (1, seq, half), device)?.to_dtype(wide)?;
    let sin = Tensor::from_vec(sin, (1, seq, half), device)?.to_dtype(wide)?;
    let xf = x.to_dtype(wide)?;
    let x1 = xf.narrow(2, 0, half)?;
    let x2 = xf.narrow(2, half, half)?;
    let lo = (x1.broadcast_mul(&cos)? - x2.broadcast_mul(&sin)?)?;
    let hi = (x2.broadcast_mul(&cos)? + x1.broadcast_mul(&sin)?)?;
    Ok(Tensor::cat(&[lo, hi], 2)?.to_dtype(dtype)?)
}

/// Large negative value added to masked attention logits.
pub const MASKED: f32 = -2.381_976_3e38;

/// Scaled dot-product attention with grouped key/value heads.
///
/// `q` is `[heads, sq, d]`, `k` and `v` are `[kv_heads, sk, d]`; `mask` (`[sq, sk]`, true
/// where a query may see a key) becomes an additive bias; `bias` (`[heads, sq, sk]`) is added
/// to the logits (relative position bias). Softmax runs in [`accumulate_dtype`] and is the
/// composed one, which records its gradient (candle's fused `softmax_last_dim` records none).
/// Returns `[heads, sq, d]`.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    bias: Option<&Tensor>,
) -> Result<Tensor, NetError> {
    let (heads, sq, d) = q.dims3()?;
    let (kv_heads, sk, _) = k.dims3()?;
    let group = heads / kv_heads;
    let dtype = q.dtype();
    let wide = accumulate_dtype(dtype);
    // [kv_heads, group * sq, d]: query heads sharing one key head are stacked.
    let qg = q.reshape((kv_heads, group * sq, d))?;
    let scale = (d as f64).powf(-0.5);
    let logits = (qg.matmul(&k.t()?)?.to_dtype(wide)? * scale)?;
    let mut logits = logits.reshape((heads, sq, sk))?;
    if let Some(b) = bias {
        logits = logits.broadcast_add(&b.to_dtype(wide)?)?;
    }
    if let Some(m) = mask {
        let additive = m
            .where_cond(
                &Tensor::zeros((sq, sk), DType::F32, q.device())?,
                &Tensor::full(MASKED, (sq, sk), q.device())?,
            )?
            .to_dtype(wide)?;
        logits = logits.broadcast_add(&additive)?;
    }
    let probs = candle_nn::ops::softmax(&logits, D::Minus1)?.to_dtype(dtype)?;
    let probs = probs.reshape((kv_heads, group * sq, sk))?;
    Ok(probs.matmul(v)?.reshape((heads, sq, d))?)
}

/// `[seq, heads * d]` to `[heads, seq, d]`.
pub fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor, NetError> {
    let (seq, width) = x.dims2()?;
    Ok(x.reshape((seq, heads, width / heads))?
        .transpose(0, 1)?
        .contiguous()?)
}

/// `[heads, seq, d]` to `[seq, heads * d]`.
pub fn merge_heads(x: &Tensor) -> Result<Tensor, NetError> {
    let (heads, seq, d) = x.dims3()?;
    Ok(x.transpose(0, 1)?.contiguous()?.reshape((seq, heads * d))?)
}

/// Cuts a `[3, H, W]` image into `p x p` patches in row-major order, each flattened as
/// `(channel, row, column)` to match a PyTorch `Conv2d` kernel: `[(H/p) (W/p), 3 p p]`.
pub fn patchify(image: &Tensor, p: usize) -> Result<Tensor, NetError> {
    let (c, h, w) = image.dims3()?;
    let (gh, gw) = (h / p, w / p);
    Ok(image
        .reshape((c, gh, p, gw, p))?
        .permute((1, 3, 0, 2, 4))?
        .contiguous()?
        .reshape((gh * gw, c * p * p))?)
}
