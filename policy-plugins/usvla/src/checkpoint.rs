//! Checkpoint directories: layout, loading with shape checks, random initialisation and the
//! SHA-256 manifest.
//!
//! # Layout
//! ```text
//! DIR/config.json        NetConfig (see crate::config)
//! DIR/model.safetensors  every weight, f32 or bf16
//! DIR/norm_stats.json    openpi layout: {"norm_stats": {"state": {...}, "actions": {...}}}
//! DIR/tokenizer.json     Hugging Face `tokenizers` file
//! DIR/manifest.json      {"format": "usvla-checkpoint/1", "files": {NAME: SHA-256 hex}}
//! ```
//!
//! # Tensor names
//! Backbone tensors follow the openpi PyTorch port (LeRobot checkpoints add a `model.` prefix,
//! which the loader strips):
//! ```text
//! paligemma_with_expert.paligemma.model.vision_tower.vision_model.
//!     embeddings.patch_embedding.{weight [W,3,14,14], bias}
//!     embeddings.position_embedding.weight [256, W]
//!     encoder.layers.N.{layer_norm1, layer_norm2}.{weight, bias}
//!     encoder.layers.N.self_attn.{q_proj, k_proj, v_proj, out_proj}.{weight, bias}
//!     encoder.layers.N.mlp.{fc1, fc2}.{weight, bias}
//!     post_layernorm.{weight, bias}
//! paligemma_with_expert.paligemma.model.multi_modal_projector.linear.{weight, bias}
//! paligemma_with_expert.paligemma.model.language_model.
//!     embed_tokens.weight [vocab, D]
//!     layers.N.self_attn.{q_proj, k_proj, v_proj, o_proj}.weight
//!     layers.N.mlp.{gate_proj, up_proj, down_proj}.weight
//!     layers.N.{input_layernorm, post_attention_layernorm}.weight
//!     norm.weight
//! paligemma_with_expert.gemma_expert.model.
//!     layers.N.self_attn.{q_proj, k_proj, v_proj, o_proj}.weight
//!     layers.N.mlp.{gate_proj, up_proj, down_proj}.weight
//!     layers.N.{input_layernorm, post_attention_layernorm}.dense.{weight [3E, E], bias}
//!     norm.dense.{weight, bias}
//! action_in_proj, action_out_proj, time_mlp_in, time_mlp_out .{weight, bias}
//! ```
//! Weights are `[out, in]` as in PyTorch. The ultrasound branch uses names of ours (USFM
//! follows BEiT / timm):
//! ```text
//! usfm.patch_embed.proj.{weight [U,3,16,16], bias}
//! usfm.cls_token [1,1,U]
//! usfm.pos_embed [1,197,U]                       (plain-ViT variant only)
//! usfm.blocks.N.{norm1, norm2}.{weight, bias}     (LayerNorm, eps 1e-6)
//! usfm.blocks.N.attn.qkv.weight [3U, U]           (+ .bias in the plain-ViT variant)
//! usfm.blocks.N.attn.{q_bias, v_bias} [U]         (BEiT variant; the k bias is zero)
//! usfm.blocks.N.attn.relative_position_bias_table [(2*14-1)^2+3, heads]   (BEiT variant)
//! usfm.blocks.N.attn.proj.{weight, bias}
//! usfm.blocks.N.mlp.{fc1, fc2}.{weight, bias}     (exact-erf GELU)
//! usfm.blocks.N.{gamma_1, gamma_2} [U]            (layer scale, BEiT variant)
//! usfm.norm.{weight, bias}
//! us_proj.{weight [D, U], bias}                   (ultrasound tokens to the prefix width)
//! fusion.{norm_q, norm_kv, norm_out}.{weight, bias}              (LayerNorm, eps 1e-5)
//! fusion.attn.{q_proj, k_proj, v_proj, o_proj}.{weight [D, D], bias}
//! fusion.ffn.{fc1 [F, D], fc2 [D, F]}.{weight, bias}              (exact-erf GELU)
//! fusion.out_proj.{weight [E, D], bias}                           (zero-initialised)
//! ```

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::NetError;
use crate::config::{NetConfig, SamplingConfig};
use crate::nn::{Init, Source};

/// File names inside a checkpoint directory.
pub const CONFIG_FILE: &str = "config.json";
/// Weights file.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// Normalisation statistics.
pub const NORM_STATS_FILE: &str = "norm_stats.json";
/// Tokenizer.
pub const TOKENIZER_FILE: &str = "tokenizer.json";
/// SHA-256 manifest.
pub const MANIFEST_FILE: &str = "manifest.json";
/// Manifest format tag.
pub const MANIFEST_FORMAT: &str = "usvla-checkpoint/1";

/// Loads tensors from a safetensors buffer, checking names and shapes.
pub struct Loader {
    tensors: HashMap<String, Tensor>,
    device: Device,
    dtype: DType,
    used: usize,
}

impl Loader {
    /// Parses a safetensors buffer; tensors are converted to `dtype` as they are taken.
    ///
    /// The file is read, not memory-mapped: mapping needs `unsafe`, which this workspace
    /// forbids.
    pub fn from_bytes(bytes: &[u8], device: &Device, dtype: DType) -> Result<Self, NetError> {
        let raw = candle_core::safetensors::load_buffer(bytes, device)
            .map_err(|e| NetError::Checkpoint(format!("{WEIGHTS_FILE}: {e}")))?;
        let tensors = raw
            .into_iter()
            .map(|(k, v)| (k.strip_prefix("model.").map(str::to_string).unwrap_or(k), v))
            .collect();
        Ok(Self {
            tensors,
            device: device.clone(),
            dtype,
            used: 0,
        })
    }

    /// Every tensor of the file by name (the `model.` prefix removed), in the file's dtype.
    pub fn into_tensors(self) -> HashMap<String, Tensor> {
        self.tensors
    }

    /// Number of tensors in the file that no block asked for.
    pub fn unused(&self) -> usize {
        self.tensors.len().saturating_sub(self.used)
    }
}

impl Source for Loader {
    fn tensor(&mut self, name: &str, shape: &[usize], _init: Init) -> Result<Tensor, NetError> {
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| NetError::MissingTensor {
                name: name.to_string(),
                expected: shape.to_vec(),
            })?;
        if t.dims() != shape {
            return Err(NetError::TensorShape {
                name: name.to_string(),
                expected: shape.to_vec(),
                found: t.dims().to_vec(),
            });
        }
        self.used += 1;
        Ok(t.to_dtype(self.dtype)?)
    }

    fn device(&self) -> &Device {
        &self.device
    }

    fn dtype(&self) -> DType {
        self.dtype
    }
}

/// `shape.iter().product()` values of `init` from `rng` (for the tensor called `name`).
pub fn draw(
    rng: &mut ChaCha8Rng,
    name: &str,
    shape: &[usize],
    init: Init,
) -> Result<Vec<f32>, NetError> {
    let n: usize = shape.iter().product();
    Ok(match init {
        Init::Zeros => vec![0.0; n],
        Init::Normal { mean, std } => {
            let d =
                Normal::new(mean, std).map_err(|e| NetError::Checkpoint(format!("{name}: {e}")))?;
            (0..n).map(|_| d.sample(rng)).collect()
        }
    })
}

/// Draws every tensor from a seeded ChaCha8 stream and keeps it for saving.
pub struct RandomInit {
    rng: ChaCha8Rng,
    device: Device,
    dtype: DType,
    /// Every tensor drawn so far, by name (f32).
    pub tensors: BTreeMap<String, Tensor>,
}

impl RandomInit {
    /// A seeded initialiser computing in `dtype`.
    pub fn new(seed: u64, device: &Device, dtype: DType) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            device: device.clone(),
            dtype,
            tensors: BTreeMap::new(),
        }
    }
}

impl Source for RandomInit {
    fn tensor(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Tensor, NetError> {
        if self.tensors.contains_key(name) {
            return Err(NetError::Checkpoint(format!("tensor {name} defined twice")));
        }
        let t = Tensor::from_vec(draw(&mut self.rng, name, shape, init)?, shape, &self.device)?;
        self.tensors.insert(name.to_string(), t.clone());
        Ok(t.to_dtype(self.dtype)?)
    }

    fn device(&self) -> &Device {
        &self.device
    }

    fn dtype(&self) -> DType {
        self.dtype
    }
}

/// The SHA-256 manifest of a checkpoint directory.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Always [`MANIFEST_FORMAT`].
    pub format: String,
    /// File name to lowercase SHA-256 hex.
    pub files: BTreeMap<String, String>,
}

impl Manifest {
    /// Parses and validates manifest text.
    pub fn from_json(text: &str) -> Result<Self, NetError> {
        let m: Self = serde_json::from_str(text)
            .map_err(|e| NetError::Checkpoint(format!("{MANIFEST_FILE}: {e}")))?;
        if m.format != MANIFEST_FORMAT {
            return Err(NetError::Checkpoint(format!(
                "{MANIFEST_FILE}: format {:?}, expected {MANIFEST_FORMAT:?}",
                m.format
            )));
        }
        for (name, hash) in &m.files {
            let plain =
                !name.is_empty() && !name.contains(['/', '\\']) && name != "." && name != "..";
            if !plain {
                return Err(NetError::Checkpoint(format!(
                    "{MANIFEST_FILE}: file name {name:?} is not a plain name"
                )));
            }
            if hash.len() != 64 || !hash.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(NetError::Checkpoint(format!(
                    "{MANIFEST_FILE}: hash of {name} is not 64 hex digits"
                )));
            }
        }
        for required in [CONFIG_FILE, WEIGHTS_FILE, NORM_STATS_FILE, TOKENIZER_FILE] {
            if !m.files.contains_key(required) {
                return Err(NetError::Checkpoint(format!(
                    "{MANIFEST_FILE}: no entry for {required}"
                )));
            }
        }
        Ok(m)
    }

    /// Serialises as pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

/// Lowercase SHA-256 hex of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The files of a checkpoint directory, read and checked against its manifest.
pub struct CheckpointFiles {
    /// Directory.
    pub dir: PathBuf,
    /// Parsed configuration.
    pub config: NetConfig,
    /// Raw weights.
    pub weights: Vec<u8>,
    /// `norm_stats.json` text.
    pub norm_stats: String,
    /// `tokenizer.json` bytes.
    pub tokenizer: Vec<u8>,
    /// SHA-256 of `model.safetensors`.
    pub weights_sha256: String,
    /// Every other file the manifest lists (a training checkpoint's optimiser state), by name.
    pub extra: BTreeMap<String, Vec<u8>>,
}

fn read(dir: &Path, name: &str) -> Result<Vec<u8>, NetError> {
    let path = dir.join(name);
    std::fs::read(&path).map_err(|e| NetError::Checkpoint(format!("{}: {e}", path.display())))
}

/// The manifest of `dir` and every file it lists, each checked against its SHA-256.
fn read_verified(dir: &Path) -> Result<(Manifest, BTreeMap<String, Vec<u8>>), NetError> {
    let manifest_bytes = read(dir, MANIFEST_FILE)?;
    let manifest = Manifest::from_json(&String::from_utf8_lossy(&manifest_bytes))?;
    let mut contents = BTreeMap::new();
    for (name, expected) in &manifest.files {
        let bytes = read(dir, name)?;
        let found = sha256_hex(&bytes);
        if !found.eq_ignore_ascii_case(expected) {
            return Err(NetError::Checkpoint(format!(
                "{name}: SHA-256 {found} does not match the manifest's {expected}"
            )));
        }
        contents.insert(name.clone(), bytes);
    }
    Ok((manifest, contents))
}

impl CheckpointFiles {
    /// Reads every file, verifies each SHA-256 from the manifest and parses the config.
    pub fn read(dir: &Path) -> Result<Self, NetError> {
        let (manifest, mut contents) = read_verified(dir)?;
        let mut take = |name: &str| contents.remove(name).unwrap_or_default();
        let config_bytes = take(CONFIG_FILE);
        let config = NetConfig::from_json(&String::from_utf8_lossy(&config_bytes))?;
        let weights = take(WEIGHTS_FILE);
        let norm_stats = String::from_utf8_lossy(&take(NORM_STATS_FILE)).into_owned();
        let tokenizer = take(TOKENIZER_FILE);
        Ok(Self {
            dir: dir.to_path_buf(),
            config,
            weights,
            norm_stats,
            tokenizer,
            weights_sha256: manifest.files[WEIGHTS_FILE].to_ascii_lowercase(),
            extra: contents,
        })
    }
}

/// Writes `files` (name, bytes) into `dir` plus their manifest.
pub fn write_with_manifest(
    dir: &Path,
    files: &[(impl AsRef<str>, impl AsRef<[u8]>)],
) -> Result<Manifest, NetError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| NetError::Checkpoint(format!("{}: {e}", dir.display())))?;
    let mut hashes = BTreeMap::new();
    for (name, bytes) in files {
        let (name, bytes) = (name.as_ref(), bytes.as_ref());
        let path = dir.join(name);
        std::fs::write(&path, bytes)
            .map_err(|e| NetError::Checkpoint(format!("{}: {e}", path.display())))?;
        hashes.insert(name.to_string(), sha256_hex(bytes));
    }
    let manifest = Manifest {
        format: MANIFEST_FORMAT.into(),
        files: hashes,
    };
    let path = dir.join(MANIFEST_FILE);
    std::fs::write(&path, manifest.to_json())
        .map_err(|e| NetError::Checkpoint(format!("{}: {e}", path.display())))?;
    Ok(manifest)
}

/// Sampling settings an export changes ([`SamplingConfig`]); each one left `None` stays as
/// the source has it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SamplingChange {
    /// A new [`SamplingConfig::noise_scale`].
    pub noise_scale: Option<f64>,
    /// A new [`SamplingConfig::low_pass_components`].
    pub low_pass_components: Option<usize>,
}

impl SamplingChange {
    /// `sampling` with the given settings replaced.
    pub fn applied_to(&self, sampling: SamplingConfig) -> SamplingConfig {
        SamplingConfig {
            noise_scale: self.noise_scale.unwrap_or(sampling.noise_scale),
            low_pass_components: self
                .low_pass_components
                .unwrap_or(sampling.low_pass_components),
        }
    }
}

/// Copies the checkpoint in `src` to a new directory `dst` without the files named in
/// `leave_out` (a training checkpoint's optimiser state, for shipping), every file checked
/// against `src`'s manifest first and `dst` given its own. A `sampling` that changes
/// something rewrites the copy's `config.json` with it; nothing else of the network can
/// change. Refuses an existing `dst` and any attempt to leave out a file inference needs.
pub fn export(
    src: &Path,
    dst: &Path,
    leave_out: &[&str],
    sampling: SamplingChange,
) -> Result<Manifest, NetError> {
    if let Some(needed) = leave_out
        .iter()
        .find(|n| [CONFIG_FILE, WEIGHTS_FILE, NORM_STATS_FILE, TOKENIZER_FILE].contains(n))
    {
        return Err(NetError::Checkpoint(format!(
            "{needed} cannot be left out: inference needs it"
        )));
    }
    if dst.exists() {
        return Err(NetError::Checkpoint(format!(
            "{} exists; export into a new directory",
            dst.display()
        )));
    }
    let (_, contents) = read_verified(src)?;
    let mut kept: Vec<(String, Vec<u8>)> = contents
        .into_iter()
        .filter(|(name, _)| !leave_out.contains(&name.as_str()))
        .collect();
    if sampling != SamplingChange::default() {
        for (name, bytes) in &mut kept {
            if name == CONFIG_FILE {
                let text = std::str::from_utf8(bytes)
                    .map_err(|_| NetError::Checkpoint(format!("{CONFIG_FILE} is not UTF-8")))?;
                let mut config = NetConfig::from_json(text)?;
                config.sampling = sampling.applied_to(config.sampling);
                config.validate()?;
                *bytes = config.to_json().into_bytes();
            }
        }
    }
    write_with_manifest(dst, &kept)
}

/// Serialises tensors to safetensors bytes in `dtype` (f32 or bf16).
pub fn safetensors_bytes(
    tensors: &BTreeMap<String, Tensor>,
    dtype: DType,
) -> Result<Vec<u8>, NetError> {
    let converted: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.to_dtype(dtype)?)))
        .collect::<Result<_, candle_core::Error>>()?;
    safetensors::serialize(converted.iter().map(|(k, v)| (k.as_str(), v)), None)
        .map_err(|e| NetError::Checkpoint(format!("serialising weights: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn manifest() -> Manifest {
        let h = "ab".repeat(32);
        Manifest {
            format: MANIFEST_FORMAT.into(),
            files: [CONFIG_FILE, WEIGHTS_FILE, NORM_STATS_FILE, TOKENIZER_FILE]
                .iter()
                .map(|n| (n.to_string(), h.clone()))
                .collect(),
        }
    }

    #[test]
    fn manifest_round_trips_and_refuses_bad_entries() {
        let m = manifest();
        assert_eq!(Manifest::from_json(&m.to_json()).unwrap(), m);
        let mut bad = m.clone();
        bad.files.insert("../etc".into(), "ab".repeat(32));
        assert!(Manifest::from_json(&bad.to_json()).is_err());
        let mut bad = m.clone();
        bad.files.insert(CONFIG_FILE.into(), "xyz".into());
        assert!(Manifest::from_json(&bad.to_json()).is_err());
        let mut bad = m;
        bad.files.remove(TOKENIZER_FILE);
        assert!(Manifest::from_json(&bad.to_json()).is_err());
    }

    #[test]
    fn sha256_of_abc() {
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    proptest! {
        #[test]
        fn manifest_parser_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
            let _ = Manifest::from_json(&String::from_utf8_lossy(&bytes));
        }

        #[test]
        fn mutated_manifest_never_panics(pos in 0usize..4000, byte in any::<u8>()) {
            let mut text = manifest().to_json().into_bytes();
            let i = pos % text.len();
            text[i] = byte;
            let _ = Manifest::from_json(&String::from_utf8_lossy(&text));
        }

        #[test]
        fn safetensors_loader_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
            let _ = Loader::from_bytes(&bytes, &Device::Cpu, DType::F32);
        }
    }
}
