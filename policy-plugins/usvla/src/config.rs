//! Network configuration (`config.json` in a checkpoint directory), the `full` and `tiny`
//! presets, and parameter counts computed from a configuration.

use serde::{Deserialize, Serialize};

use crate::NetError;

/// SigLIP vision tower dimensions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    /// Input image side, pixels (square).
    pub image_size: usize,
    /// Patch side, pixels (stride equals the patch side).
    pub patch_size: usize,
    /// Token width.
    pub width: usize,
    /// Encoder layers.
    pub depth: usize,
    /// Attention heads.
    pub heads: usize,
    /// MLP hidden width.
    pub mlp_dim: usize,
}

/// One Gemma stack (the prefix language model or the action expert).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GemmaConfig {
    /// Residual width.
    pub width: usize,
    /// Decoder layers.
    pub depth: usize,
    /// Query heads.
    pub heads: usize,
    /// Key/value heads (1: multi-query attention).
    pub kv_heads: usize,
    /// Width of one head.
    pub head_dim: usize,
    /// MLP hidden width.
    pub mlp_dim: usize,
}

/// Which block design the ultrasound encoder uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UsfmVariant {
    /// BEiT-style: relative position bias per block, layer scale, q and v biases (no k bias),
    /// no absolute position embedding.
    Beit,
    /// Plain ViT: learned absolute position embedding, full qkv bias, no layer scale.
    Vit,
}

/// What an action row of the network is measured from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionFrame {
    /// Absolute TCP poses, as pi0.5 predicts them.
    #[default]
    Absolute,
    /// Each row minus the observed pose (positions subtracted, angle differences wrapped to
    /// within half a turn); the policy adds the pose back, so it still emits absolute poses.
    /// Small motions stay resolvable: a 1 mm step is not lost in the span of the workspace.
    RelativeToState,
}

/// USFM ultrasound encoder (ViT-B/16 in `full`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UsfmConfig {
    /// Block design.
    pub variant: UsfmVariant,
    /// Input image side, pixels.
    pub image_size: usize,
    /// Patch side, pixels.
    pub patch_size: usize,
    /// Token width.
    pub width: usize,
    /// Encoder layers.
    pub depth: usize,
    /// Attention heads.
    pub heads: usize,
    /// MLP hidden width.
    pub mlp_dim: usize,
    /// Side of the token grid the patch tokens are resized to (16: 256 tokens).
    pub token_grid: usize,
}

/// The ultrasound fusion block.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionConfig {
    /// Cross-attention heads (the width is the prefix width).
    pub heads: usize,
    /// FFN hidden width.
    pub ffn_dim: usize,
}

/// The whole US-VLA network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NetConfig {
    /// Preset name or a free label.
    pub name: String,
    /// SigLIP tower.
    pub vision: VisionConfig,
    /// Gemma prefix model.
    pub prefix: GemmaConfig,
    /// Action expert.
    pub expert: GemmaConfig,
    /// Ultrasound encoder.
    pub usfm: UsfmConfig,
    /// Fusion block.
    pub fusion: FusionConfig,
    /// Token vocabulary size (rows of `embed_tokens`).
    pub vocab_size: usize,
    /// Prompt length in tokens (padded / truncated).
    pub max_token_len: usize,
    /// Camera images in the prefix (side, wrist).
    pub num_cameras: usize,
    /// Rows per action chunk.
    pub chunk_length: usize,
    /// Action width inside the network (actions are zero-padded to it).
    pub max_action_dim: usize,
    /// Action values the policy emits (6: x, y, z, roll, pitch, yaw).
    pub action_dim: usize,
    /// Pose values read from the observation's state.
    pub state_dim: usize,
    /// Whether the measured contact force along the probe axis follows the pose in the state
    /// (needs the whole 6-value pose, whose orientation gives the axis).
    #[serde(default)]
    pub force_in_state: bool,
    /// What the action rows are measured from.
    #[serde(default)]
    pub action_frame: ActionFrame,
    /// Flow-matching Euler steps.
    pub num_steps: usize,
    /// How a chunk is sampled (inference only; training never reads it).
    #[serde(default)]
    pub sampling: SamplingConfig,
}

/// How the policy samples a chunk from the trained network.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplingConfig {
    /// Scale of the starting noise, in [0, 1]: 1 samples as trained, smaller values start
    /// nearer the origin and so nearer the most likely chunk (0: the same chunk for the same
    /// observation every time).
    pub noise_scale: f64,
    /// Low-pass of a sampled chunk: each action value's rows projected onto the first this
    /// many cosine (DCT-II) components over the chunk, the slowest motions; 0 keeps the chunk
    /// as sampled. A demonstrator's chunk is smooth, so what the projection removes is the
    /// row-to-row scatter of an imperfect sample.
    pub low_pass_components: usize,
}

impl Default for SamplingConfig {
    fn default() -> Self {
        Self {
            noise_scale: 1.0,
            low_pass_components: 0,
        }
    }
}

fn field(ok: bool, what: &str) -> Result<(), NetError> {
    if ok {
        Ok(())
    } else {
        Err(NetError::Config(what.to_string()))
    }
}

impl NetConfig {
    /// The paper's sizes: Gemma 2B prefix, 300M-class expert, SigLIP So400m/14, USFM ViT-B/16.
    pub fn full() -> Self {
        Self {
            name: "full".into(),
            vision: VisionConfig {
                image_size: 224,
                patch_size: 14,
                width: 1152,
                depth: 27,
                heads: 16,
                mlp_dim: 4304,
            },
            prefix: GemmaConfig {
                width: 2048,
                depth: 18,
                heads: 8,
                kv_heads: 1,
                head_dim: 256,
                mlp_dim: 16384,
            },
            expert: GemmaConfig {
                width: 1024,
                depth: 18,
                heads: 8,
                kv_heads: 1,
                head_dim: 256,
                mlp_dim: 4096,
            },
            usfm: UsfmConfig {
                variant: UsfmVariant::Beit,
                image_size: 224,
                patch_size: 16,
                width: 768,
                depth: 12,
                heads: 12,
                mlp_dim: 3072,
                token_grid: 16,
            },
            fusion: FusionConfig {
                heads: 8,
                ffn_dim: 4096,
            },
            vocab_size: 257_152,
            max_token_len: 200,
            num_cameras: 2,
            chunk_length: 50,
            max_action_dim: 32,
            action_dim: 6,
            state_dim: 6,
            force_in_state: false,
            action_frame: ActionFrame::Absolute,
            num_steps: 10,
            sampling: SamplingConfig::default(),
        }
    }

    /// Small dimensions for tests and the demo; the same code paths as [`NetConfig::full`].
    pub fn tiny() -> Self {
        Self {
            name: "tiny".into(),
            vision: VisionConfig {
                image_size: 224,
                patch_size: 14,
                width: 32,
                depth: 2,
                heads: 2,
                mlp_dim: 64,
            },
            prefix: GemmaConfig {
                width: 64,
                depth: 2,
                heads: 2,
                kv_heads: 1,
                head_dim: 16,
                mlp_dim: 128,
            },
            expert: GemmaConfig {
                width: 32,
                depth: 2,
                heads: 2,
                kv_heads: 1,
                head_dim: 16,
                mlp_dim: 64,
            },
            usfm: UsfmConfig {
                variant: UsfmVariant::Beit,
                image_size: 224,
                patch_size: 16,
                width: 32,
                depth: 2,
                heads: 2,
                mlp_dim: 64,
                token_grid: 16,
            },
            fusion: FusionConfig {
                heads: 2,
                ffn_dim: 128,
            },
            vocab_size: crate::tokenize::TINY_VOCAB_SIZE,
            max_token_len: 48,
            num_cameras: 2,
            chunk_length: 50,
            max_action_dim: 32,
            action_dim: 6,
            state_dim: 6,
            force_in_state: false,
            action_frame: ActionFrame::Absolute,
            num_steps: 10,
            sampling: SamplingConfig::default(),
        }
    }

    /// The size trained on a 2-core CPU (`../shared/notes/training.md`, configuration S):
    /// 64 px camera and ultrasound images in 16 px patches (16 tokens each), every tower
    /// width 128 and depth 4 with MLPs of 512, four query heads over one key head of 32,
    /// a 32-token prompt, the tiny word-level vocabulary. Its state ends with the measured
    /// axial force (the scanning force is a success condition, and tissue stiffness varies
    /// tenfold between subjects, so no pose alone tells how hard the probe presses), and its
    /// actions are relative to the observed pose.
    pub fn small() -> Self {
        let gemma = GemmaConfig {
            width: 128,
            depth: 4,
            heads: 4,
            kv_heads: 1,
            head_dim: 32,
            mlp_dim: 512,
        };
        Self {
            name: "small".into(),
            vision: VisionConfig {
                image_size: 64,
                patch_size: 16,
                width: 128,
                depth: 4,
                heads: 4,
                mlp_dim: 512,
            },
            prefix: gemma.clone(),
            expert: gemma,
            usfm: UsfmConfig {
                variant: UsfmVariant::Beit,
                image_size: 64,
                patch_size: 16,
                width: 128,
                depth: 4,
                heads: 4,
                mlp_dim: 512,
                token_grid: 4,
            },
            fusion: FusionConfig {
                heads: 4,
                ffn_dim: 512,
            },
            max_token_len: 32,
            force_in_state: true,
            action_frame: ActionFrame::RelativeToState,
            ..Self::tiny()
        }
    }

    /// Every tower at its smallest (one layer of width 16, 28 px camera images of 4 tokens, a
    /// 4-step chunk): for tests of training that must run in seconds.
    pub fn micro() -> Self {
        let mut c = Self::tiny();
        c.name = "micro".into();
        c.vision.image_size = 28;
        c.vision.width = 16;
        c.vision.depth = 1;
        c.vision.mlp_dim = 32;
        for g in [&mut c.prefix, &mut c.expert] {
            g.width = 16;
            g.depth = 1;
            g.head_dim = 8;
            g.mlp_dim = 32;
        }
        c.usfm.image_size = 32;
        c.usfm.width = 16;
        c.usfm.depth = 1;
        c.usfm.mlp_dim = 32;
        c.usfm.token_grid = 2;
        c.fusion.ffn_dim = 32;
        c.max_token_len = 8;
        c.chunk_length = 4;
        c.max_action_dim = 8;
        c
    }

    /// A preset by name (`full`, `small`, `tiny` or `micro`).
    pub fn preset(name: &str) -> Result<Self, NetError> {
        match name {
            "full" => Ok(Self::full()),
            "small" => Ok(Self::small()),
            "tiny" => Ok(Self::tiny()),
            "micro" => Ok(Self::micro()),
            other => Err(NetError::Config(format!(
                "unknown preset {other:?}: expected full, small, tiny or micro"
            ))),
        }
    }

    /// Parses and validates `config.json` text.
    pub fn from_json(text: &str) -> Result<Self, NetError> {
        let config: Self = serde_json::from_str(text)
            .map_err(|e| NetError::Config(format!("config.json: {e}")))?;
        config.validate()?;
        Ok(config)
    }

    /// Serialises the configuration as pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Checks that every dimension is usable and that the shared attention is consistent.
    pub fn validate(&self) -> Result<(), NetError> {
        const MAX: usize = 1 << 20;
        let dims = [
            self.vision.image_size,
            self.vision.patch_size,
            self.vision.width,
            self.vision.depth,
            self.vision.heads,
            self.vision.mlp_dim,
            self.prefix.width,
            self.prefix.depth,
            self.prefix.heads,
            self.prefix.kv_heads,
            self.prefix.head_dim,
            self.prefix.mlp_dim,
            self.expert.width,
            self.expert.depth,
            self.expert.heads,
            self.expert.kv_heads,
            self.expert.head_dim,
            self.expert.mlp_dim,
            self.usfm.image_size,
            self.usfm.patch_size,
            self.usfm.width,
            self.usfm.depth,
            self.usfm.heads,
            self.usfm.mlp_dim,
            self.usfm.token_grid,
            self.fusion.heads,
            self.fusion.ffn_dim,
            self.vocab_size,
            self.max_token_len,
            self.chunk_length,
            self.max_action_dim,
            self.action_dim,
            self.state_dim,
            self.num_steps,
        ];
        field(
            dims.iter().all(|&d| (1..=MAX).contains(&d)) && self.vocab_size <= 1 << 22,
            "every dimension must be between 1 and 2^20",
        )?;
        field(self.num_cameras <= 8, "num_cameras must be at most 8")?;
        field(
            (0.0..=1.0).contains(&self.sampling.noise_scale),
            "sampling.noise_scale must be between 0 and 1",
        )?;
        field(
            self.sampling.low_pass_components <= self.chunk_length,
            "sampling.low_pass_components must be at most chunk_length",
        )?;
        field(
            self.vision
                .image_size
                .is_multiple_of(self.vision.patch_size)
                && self.usfm.image_size.is_multiple_of(self.usfm.patch_size),
            "image_size must be a multiple of patch_size",
        )?;
        field(
            self.vision.width.is_multiple_of(self.vision.heads)
                && self.usfm.width.is_multiple_of(self.usfm.heads)
                && self.prefix.width.is_multiple_of(self.fusion.heads),
            "widths must be multiples of their head counts",
        )?;
        field(
            self.prefix.heads == self.expert.heads
                && self.prefix.kv_heads == self.expert.kv_heads
                && self.prefix.head_dim == self.expert.head_dim,
            "prefix and expert must share heads, kv_heads and head_dim (joint attention)",
        )?;
        field(
            self.prefix.heads.is_multiple_of(self.prefix.kv_heads),
            "heads must be a multiple of kv_heads",
        )?;
        field(
            self.prefix.head_dim.is_multiple_of(2),
            "head_dim must be even (RoPE)",
        )?;
        field(
            self.expert.width.is_multiple_of(2),
            "expert width must be even (time embedding)",
        )?;
        field(
            self.action_dim <= self.max_action_dim && self.state_dim <= 64,
            "action_dim must be at most max_action_dim, state_dim at most 64",
        )?;
        field(
            !self.force_in_state || self.state_dim == 6,
            "force_in_state needs state_dim 6 (the probe axis comes from the pose's orientation)",
        )?;
        field(
            self.action_frame == ActionFrame::Absolute || self.state_dim >= self.action_dim,
            "relative_to_state actions need a state at least as wide as an action",
        )?;
        field(
            self.prefix_len() >= self.chunk_length,
            "the prefix must be at least chunk_length tokens long (fusion adds its last positions)",
        )?;
        Ok(())
    }

    /// Values of the state the network sees: the pose values, then the axial force where
    /// [`NetConfig::force_in_state`] is set.
    pub fn state_width(&self) -> usize {
        self.state_dim + usize::from(self.force_in_state)
    }

    /// Image tokens per camera.
    pub fn image_tokens(&self) -> usize {
        let side = self.vision.image_size / self.vision.patch_size;
        side * side
    }

    /// Prefix length: camera tokens then prompt tokens.
    pub fn prefix_len(&self) -> usize {
        self.num_cameras * self.image_tokens() + self.max_token_len
    }

    /// Ultrasound tokens after the grid resize.
    pub fn us_tokens(&self) -> usize {
        self.usfm.token_grid * self.usfm.token_grid
    }

    /// Parameter counts per component, computed from the dimensions alone.
    pub fn parameter_counts(&self) -> ParameterCounts {
        let lin = |i: usize, o: usize, bias: bool| i * o + if bias { o } else { 0 };
        let v = &self.vision;
        let patches = self.image_tokens();
        let siglip_layer = 4 * lin(v.width, v.width, true)
            + 2 * (2 * v.width)
            + lin(v.width, v.mlp_dim, true)
            + lin(v.mlp_dim, v.width, true);
        let vision = lin(3 * v.patch_size * v.patch_size, v.width, true)
            + patches * v.width
            + v.depth * siglip_layer
            + 2 * v.width
            + lin(v.width, self.prefix.width, true);
        let gemma_attn = |g: &GemmaConfig| {
            lin(g.width, g.heads * g.head_dim, false)
                + 2 * lin(g.width, g.kv_heads * g.head_dim, false)
                + lin(g.heads * g.head_dim, g.width, false)
        };
        let gemma_mlp = |g: &GemmaConfig| 3 * g.width * g.mlp_dim;
        let p = &self.prefix;
        let prefix = self.vocab_size * p.width
            + p.depth * (gemma_attn(p) + gemma_mlp(p) + 2 * p.width)
            + p.width;
        let e = &self.expert;
        let ada = lin(e.width, 3 * e.width, true);
        let expert = e.depth * (gemma_attn(e) + gemma_mlp(e) + 2 * ada)
            + ada
            + lin(self.max_action_dim, e.width, true)
            + lin(e.width, self.max_action_dim, true)
            + 2 * lin(e.width, e.width, true);
        let u = &self.usfm;
        let grid = u.image_size / u.patch_size;
        let n = grid * grid + 1;
        let rel_table = ((2 * grid - 1) * (2 * grid - 1) + 3) * u.heads;
        let usfm_layer = match u.variant {
            UsfmVariant::Beit => {
                lin(u.width, 3 * u.width, false) + 2 * u.width + rel_table + 2 * u.width
            }
            UsfmVariant::Vit => lin(u.width, 3 * u.width, true),
        } + lin(u.width, u.width, true)
            + 4 * u.width
            + lin(u.width, u.mlp_dim, true)
            + lin(u.mlp_dim, u.width, true);
        let pos = match u.variant {
            UsfmVariant::Beit => 0,
            UsfmVariant::Vit => n * u.width,
        };
        let usfm = lin(3 * u.patch_size * u.patch_size, u.width, true)
            + u.width
            + pos
            + u.depth * usfm_layer
            + 2 * u.width;
        let d = p.width;
        let fusion = lin(u.width, d, true)
            + 3 * (2 * d)
            + 4 * lin(d, d, true)
            + lin(d, self.fusion.ffn_dim, true)
            + lin(self.fusion.ffn_dim, d, true)
            + lin(d, e.width, true);
        ParameterCounts {
            vision,
            prefix,
            expert,
            usfm,
            fusion,
        }
    }
}

/// Parameters per component (the vision count includes the projector, the fusion count the
/// ultrasound token projection).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct ParameterCounts {
    /// SigLIP tower and image projector.
    pub vision: usize,
    /// Gemma prefix model with its token embedding.
    pub prefix: usize,
    /// Action expert, action projections and time MLP.
    pub expert: usize,
    /// USFM encoder.
    pub usfm: usize,
    /// Ultrasound projection and fusion block.
    pub fusion: usize,
}

impl ParameterCounts {
    /// All parameters.
    pub fn total(&self) -> usize {
        self.vision + self.prefix + self.expert + self.usfm + self.fusion
    }

    /// Bytes to hold every weight in bf16 (2 bytes each), activations not included.
    pub fn bf16_bytes(&self) -> usize {
        self.total() * 2
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn presets_validate_and_round_trip() {
        for c in [NetConfig::full(), NetConfig::tiny()] {
            c.validate().unwrap();
            assert_eq!(NetConfig::from_json(&c.to_json()).unwrap(), c);
        }
        assert_eq!(NetConfig::full().us_tokens(), 256);
        assert_eq!(NetConfig::full().image_tokens(), 256);
    }

    #[test]
    fn full_parameter_count_is_pi05_sized() {
        let counts = NetConfig::full().parameter_counts();
        // SigLIP So400m ~0.41 B, Gemma 2B ~2.5 B (with its 257k embedding), expert ~0.43 B.
        assert!(
            (400_000_000..450_000_000).contains(&counts.vision),
            "{counts:?}"
        );
        assert!(
            (2_400_000_000..2_600_000_000).contains(&counts.prefix),
            "{counts:?}"
        );
        assert!(
            (300_000_000..500_000_000).contains(&counts.expert),
            "{counts:?}"
        );
        assert!(
            (85_000_000..88_000_000).contains(&counts.usfm),
            "{counts:?}"
        );
        // Hand count: SigLIP 414,803,696 + Gemma 2,508,531,712 + expert 430,098,464
        // + USFM 85,761,984 + fusion 37,254,144.
        assert_eq!(counts.total(), 3_476_450_000);
        assert_eq!(counts.bf16_bytes(), 2 * counts.total());
    }

    #[test]
    fn inconsistent_configs_are_refused() {
        let mut c = NetConfig::tiny();
        c.expert.head_dim = 8;
        assert!(c.validate().is_err());
        let mut c = NetConfig::tiny();
        c.vision.patch_size = 13;
        assert!(c.validate().is_err());
        let mut c = NetConfig::tiny();
        c.action_dim = 40;
        assert!(c.validate().is_err());
        assert!(NetConfig::preset("huge").is_err());
    }

    proptest! {
        #[test]
        fn config_parser_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
            let text = String::from_utf8_lossy(&bytes);
            let _ = NetConfig::from_json(&text);
        }

        #[test]
        fn mutated_config_never_panics(pos in 0usize..2000, byte in any::<u8>()) {
            let mut text = NetConfig::tiny().to_json().into_bytes();
            let i = pos % text.len();
            text[i] = byte;
            let _ = NetConfig::from_json(&String::from_utf8_lossy(&text));
        }
    }
}
