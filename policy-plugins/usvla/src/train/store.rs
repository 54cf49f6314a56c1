//! The trainable parameters: a [`Source`] whose tensors are `candle` [`Var`]s.
//!
//! The network keeps derived copies of its weights (transposed kernels, `1 + w` norm gains,
//! the gathered relative-position table), and `Var::set` writes in place, so a network built
//! once would keep computing with the initial values. The trainer therefore builds the network
//! from the store on every step ([`ParamStore::build`]): the derivations then sit in the graph
//! and every gradient reaches its `Var`.

use std::collections::{BTreeMap, BTreeSet};

use candle_core::{DType, Device, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::NetError;
use crate::checkpoint::{Loader, draw, safetensors_bytes};
use crate::config::NetConfig;
use crate::model::UsvlaNet;
use crate::nn::{Init, Source, WEIGHT};

/// Named trainable tensors, drawn on first request or loaded from a checkpoint.
pub struct ParamStore {
    vars: BTreeMap<String, Var>,
    requested: BTreeSet<String>,
    /// `Some` while new tensors may still be drawn; `None` once the set is fixed.
    rng: Option<ChaCha8Rng>,
    device: Device,
    dtype: DType,
}

impl ParamStore {
    /// An empty store that draws each tensor from a seeded ChaCha8 stream the first time a
    /// block asks for it. Kernels asked for with [`WEIGHT`] get LeCun-normal weights
    /// (standard deviation `1 / sqrt(fan_in)`, `fan_in` the product of every axis after the
    /// first) so that activations keep unit scale through the depth at any width; every other
    /// tensor is drawn as the block asks (zeros for the fusion's output projection).
    pub fn fresh(seed: u64, device: &Device, dtype: DType) -> Self {
        Self {
            vars: BTreeMap::new(),
            requested: BTreeSet::new(),
            rng: Some(ChaCha8Rng::seed_from_u64(seed)),
            device: device.clone(),
            dtype,
        }
    }

    /// A store holding exactly the tensors of a safetensors file, named as
    /// [`Loader`] names them, converted to `dtype`.
    pub fn from_safetensors(bytes: &[u8], device: &Device, dtype: DType) -> Result<Self, NetError> {
        let vars = Loader::from_bytes(bytes, device, dtype)?
            .into_tensors()
            .into_iter()
            .map(|(name, t)| Ok((name, Var::from_tensor(&t.to_dtype(dtype)?)?)))
            .collect::<Result<_, NetError>>()?;
        Ok(Self {
            vars,
            requested: BTreeSet::new(),
            rng: None,
            device: device.clone(),
            dtype,
        })
    }

    /// Builds the network from the current values. The first build of a fresh store draws
    /// every tensor and fixes the set; later builds (and every build of a loaded store) must
    /// ask for exactly the stored tensors. `fusion_out` fills the fusion's output projection
    /// when it is drawn (zeros, as the paper initialises it).
    pub fn build(&mut self, config: &NetConfig, fusion_out: Init) -> Result<UsvlaNet, NetError> {
        self.requested.clear();
        let net = UsvlaNet::new(config, self, fusion_out)?;
        self.rng = None;
        if let Some(unused) = self.vars.keys().find(|k| !self.requested.contains(*k)) {
            return Err(NetError::Checkpoint(format!(
                "tensor {unused} is not part of the {} network",
                config.name
            )));
        }
        Ok(net)
    }

    /// Every parameter by name.
    pub fn vars(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    /// Number of scalar parameters.
    pub fn parameter_count(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    /// The parameters as safetensors bytes stored in `dtype` (f32 or bf16).
    pub fn to_safetensors(&self, dtype: DType) -> Result<Vec<u8>, NetError> {
        let tensors: BTreeMap<String, Tensor> = self
            .vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        safetensors_bytes(&tensors, dtype)
    }

    fn initial_value(
        &mut self,
        name: &str,
        shape: &[usize],
        init: Init,
    ) -> Result<Tensor, NetError> {
        let Some(rng) = self.rng.as_mut() else {
            return Err(NetError::MissingTensor {
                name: name.to_string(),
                expected: shape.to_vec(),
            });
        };
        let init = match init {
            w if w == WEIGHT && shape.len() >= 2 => {
                let fan_in: usize = shape[1..].iter().product();
                Init::Normal {
                    mean: 0.0,
                    std: (fan_in.max(1) as f32).powf(-0.5),
                }
            }
            other => other,
        };
        let values = draw(rng, name, shape, init)?;
        Ok(Tensor::from_vec(values, shape, &self.device)?.to_dtype(self.dtype)?)
    }
}

impl Source for ParamStore {
    fn tensor(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Tensor, NetError> {
        if !self.requested.insert(name.to_string()) {
            return Err(NetError::Checkpoint(format!("tensor {name} defined twice")));
        }
        if let Some(var) = self.vars.get(name) {
            if var.dims() != shape {
                return Err(NetError::TensorShape {
                    name: name.to_string(),
                    expected: shape.to_vec(),
                    found: var.dims().to_vec(),
                });
            }
            return Ok(var.as_tensor().clone());
        }
        let drawn = self.initial_value(name, shape, init)?;
        let var = Var::from_tensor(&drawn)?;
        let t = var.as_tensor().clone();
        self.vars.insert(name.to_string(), var);
        Ok(t)
    }

    fn device(&self) -> &Device {
        &self.device
    }

    fn dtype(&self) -> DType {
        self.dtype
    }
}
