//! `usvla-net`: the US-VLA vision-language-action network, native in Rust on candle.
//!
//! pi0.5 (PaliGemma prefix: SigLIP on the side and wrist cameras, Gemma on the prompt with the
//! state written into it as 256-bin integers; an action expert sharing attention with the
//! prefix, time-conditioned through adaptive RMSNorms; 10 Euler steps of flow matching) plus
//! the ultrasound branch (USFM ViT-B/16 tokens fused into the expert's output through a
//! cross-attention block), preprocessing, and checkpoint directories whose backbone tensors use
//! the openpi PyTorch port's names ([`checkpoint`] documents every tensor name). A
//! configuration may add the measured axial force to the state and measure actions from the
//! observed pose ([`config::ActionFrame`]); the policy still emits absolute poses.
//!
//! Entry points: [`UsvlaPolicy`] implements [`policy_api::Policy`]; [`init_checkpoint`] writes
//! a random checkpoint; [`NetConfig::parameter_counts`] sizes a configuration.
//!
//! Everything this crate returns is untrusted policy output: it must never talk to the robot,
//! never bypass the supervisor's validation and safety filter, and never download anything
//! (weights and tokenizer come from the checkpoint directory only).

use thiserror::Error;

pub mod checkpoint;
pub mod config;
pub mod model;
pub mod nn;
pub mod norm;
pub mod observe;
pub mod policy;
pub mod preprocess;
pub mod tokenize;
pub mod train;

/// The tensor library, re-exported so callers name the same `DType` and `Device`.
pub use candle_core;
pub use config::{NetConfig, ParameterCounts, UsfmVariant};
pub use model::{NetInputs, UsvlaNet};
pub use policy::{InitOptions, UsvlaPolicy, default_device, init_checkpoint};

/// Why building, loading or running the network failed.
#[derive(Debug, Error)]
pub enum NetError {
    /// A bad or inconsistent configuration.
    #[error("config: {0}")]
    Config(String),
    /// A checkpoint file is missing, unreadable or does not match its manifest.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// A tensor the network needs is not in the checkpoint.
    #[error("tensor {name} is missing (expected shape {expected:?})")]
    MissingTensor {
        /// Tensor name.
        name: String,
        /// Shape the network needs.
        expected: Vec<usize>,
    },
    /// A tensor has the wrong shape.
    #[error("tensor {name} has shape {found:?}, expected {expected:?}")]
    TensorShape {
        /// Tensor name.
        name: String,
        /// Shape the network needs.
        expected: Vec<usize>,
        /// Shape in the checkpoint.
        found: Vec<usize>,
    },
    /// Bad `norm_stats.json`.
    #[error("norm stats: {0}")]
    NormStats(String),
    /// Bad `tokenizer.json` or prompt.
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    /// An observation or noise the network cannot take.
    #[error("input: {0}")]
    Input(String),
    /// A training step could not be taken (the weights are unchanged).
    #[error("training: {0}")]
    Training(String),
    /// A tensor operation failed.
    #[error("tensor op: {0}")]
    Candle(#[from] candle_core::Error),
}
