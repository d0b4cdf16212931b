//! Vision towers and their connectors: SigLIP, as SmolVLA and π0.5 use it, and Qwen2.5-VL's, as
//! LingBot-VLA uses it ([`Tower::Qwen2_5`]).
//!
//! HF `SiglipVisionModel` semantics: a stride-p patch convolution (here im2col + one GEMM against
//! the conv weight viewed as `[D, 3·p·p]`), a learned absolute position embedding, pre-LayerNorm
//! blocks (bidirectional multi-head attention with biases, GELU-tanh MLP), and a post-LayerNorm.
//! Then the family's connector:
//! - SmolVLA (Idefics3): pixel shuffle ×s (each s×s neighbourhood of patches concatenated), then a
//!   bias-free projection to the text width. LeRobot multiplies the result by √out_dim when it
//!   builds the prefix; [`Connector::output_scale`] says so, and the tower itself does not scale.
//! - π0.5 (PaliGemma): a linear projector with bias to the text width, unscaled.
//!
//! HF `Qwen2_5_VisionTransformerPretrainedModel` semantics: a bias-free Conv3d over
//! `3 × temporal × p × p` values (a still image repeats its frame, so the temporal taps fold into
//! one `[D, 3·p·p]` matrix at load), 2-axis RoPE over (h, w) patch ids instead of a position table,
//! pre-RMSNorm blocks (attention with q/k/v and output biases, SwiGLU with biases) attending within
//! windows except at `fullatt_block_indexes`, then the patch merger ([`Connector::PatchMerger`]).
//! Patches run in window order ([`crate::model::windows::WindowLayout`]); the merger's tokens come
//! out back in merge order.
//!
//! The config uses HF `SiglipVisionConfig` names, so a `flashvla.json` `"vision"` object or an HF
//! `config.json` maps onto it field for field.

use crate::error::{Error, Result};
use crate::kernels::attention::{AttentionShape, SuffixKeys, HEAD_DIMS};
use serde::{Deserialize, Serialize};

fn default_ln_eps() -> f32 {
    1e-6
}

/// How the tower's patch features become prefix tokens.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Connector {
    /// SmolVLA: pixel shuffle ×`scale`, then `vision.connector.weight` `[out_dim, D·scale²]`.
    PixelShuffle {
        /// Neighbourhood side of the shuffle.
        scale: usize,
        /// Output width (the VLM width).
        out_dim: usize,
    },
    /// π0.5: `vision.connector.{weight,bias}` `[out_dim, D]`.
    Linear {
        /// Output width (the VLM width).
        out_dim: usize,
    },
    /// Qwen2.5-VL: RMSNorm `vision.merger.ln_q`, each merge unit's `merge²` patches concatenated,
    /// then `vision.merger.mlp.0` (exact GELU) and `vision.merger.mlp.2` to `out_dim`.
    PatchMerger {
        /// Output width (the VLM width).
        out_dim: usize,
    },
}

/// The tower's block structure.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Tower {
    /// SigLIP: learned absolute positions, pre-LayerNorm blocks, GELU-tanh MLP, post-LayerNorm.
    #[default]
    Siglip,
    /// Qwen2.5-VL: 2-axis RoPE, pre-RMSNorm window-attention blocks, SwiGLU MLP, patch merger.
    /// `layer_norm_eps` is the RMSNorms' epsilon.
    #[serde(rename = "qwen2_5")]
    Qwen2_5 {
        /// Frames per Conv3d patch (a still image repeats its frame).
        temporal_patch_size: usize,
        /// Side of the merge unit, in patches.
        spatial_merge_size: usize,
        /// Side of an attention window, in pixels.
        window_size: usize,
        /// Blocks that attend over the whole image instead of within windows.
        fullatt_block_indexes: Vec<usize>,
    },
}

impl Connector {
    /// The connector's output width.
    pub fn out_dim(&self) -> usize {
        match *self {
            Connector::PixelShuffle { out_dim, .. }
            | Connector::Linear { out_dim }
            | Connector::PatchMerger { out_dim } => out_dim,
        }
    }

    /// The factor the family applies to image tokens in the prefix (√width for SmolVLA, 1 for π0.5).
    pub fn output_scale(&self) -> f32 {
        match *self {
            Connector::PixelShuffle { out_dim, .. } => (out_dim as f32).sqrt(),
            Connector::Linear { .. } | Connector::PatchMerger { .. } => 1.0,
        }
    }
}

/// A SigLIP tower plus its connector.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    /// Patch feature width D.
    pub hidden_size: usize,
    /// MLP hidden width.
    pub intermediate_size: usize,
    /// Blocks.
    pub num_hidden_layers: usize,
    /// Heads.
    pub num_attention_heads: usize,
    /// Patch side in pixels.
    pub patch_size: usize,
    /// Image side in pixels (square).
    pub image_size: usize,
    #[serde(default = "default_ln_eps")]
    /// LayerNorm (SigLIP) or RMSNorm (Qwen2.5-VL) epsilon.
    pub layer_norm_eps: f32,
    /// The block structure; SigLIP when absent.
    #[serde(default)]
    pub tower: Tower,
    /// How patch features become prefix tokens.
    pub connector: Connector,
}

impl VisionConfig {
    /// SigLIP-B/16 at 512² with SmolVLM2's ×4 pixel shuffle to 960 (64 tokens per camera).
    pub fn smolvla() -> VisionConfig {
        VisionConfig {
            hidden_size: 768,
            intermediate_size: 3072,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            patch_size: 16,
            image_size: 512,
            layer_norm_eps: 1e-6,
            tower: Tower::Siglip,
            connector: Connector::PixelShuffle {
                scale: 4,
                out_dim: 960,
            },
        }
    }

    /// SigLIP So400m/14 at 224² with PaliGemma's projector to 2048 (256 tokens per camera).
    pub fn pi05() -> VisionConfig {
        VisionConfig {
            hidden_size: 1152,
            intermediate_size: 4304,
            num_hidden_layers: 27,
            num_attention_heads: 16,
            patch_size: 14,
            image_size: 224,
            layer_norm_eps: 1e-6,
            tower: Tower::Siglip,
            connector: Connector::Linear { out_dim: 2048 },
        }
    }

    /// Patches per image side.
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// Patches per image.
    pub fn patches(&self) -> usize {
        self.grid() * self.grid()
    }

    /// Elements per head.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    /// Prefix tokens per camera.
    pub fn tokens(&self) -> usize {
        match self.connector {
            Connector::PixelShuffle { scale, .. } => self.patches() / (scale * scale),
            Connector::Linear { .. } => self.patches(),
            Connector::PatchMerger { .. } => self.patches() / (self.merge() * self.merge()),
        }
    }

    /// Qwen2.5-VL's merge-unit side in patches; 1 for SigLIP.
    pub fn merge(&self) -> usize {
        match self.tower {
            Tower::Qwen2_5 {
                spatial_merge_size, ..
            } => spatial_merge_size,
            Tower::Siglip => 1,
        }
    }

    /// Qwen2.5-VL's window side in merge units; `None` for SigLIP.
    pub fn window_units(&self) -> Option<usize> {
        match self.tower {
            Tower::Qwen2_5 { window_size, .. } => {
                Some(window_size / (self.patch_size * self.merge()))
            }
            Tower::Siglip => None,
        }
    }

    /// The Qwen2.5-VL-specific checks.
    fn validate_qwen(&self) -> Result<()> {
        let bad = |f: &str, m: String| Err(Error::Config(format!("vision.{f}: {m}")));
        let Tower::Qwen2_5 {
            temporal_patch_size,
            spatial_merge_size: merge,
            window_size,
            ref fullatt_block_indexes,
        } = self.tower
        else {
            return match self.connector {
                Connector::PatchMerger { .. } => bad(
                    "connector",
                    "the patch merger belongs to the qwen2_5 tower".into(),
                ),
                _ => Ok(()),
            };
        };
        if !matches!(self.connector, Connector::PatchMerger { .. }) {
            return bad(
                "connector",
                "the qwen2_5 tower takes the patch_merger connector".into(),
            );
        }
        if !(1..=16).contains(&temporal_patch_size) {
            return bad(
                "tower.temporal_patch_size",
                format!("{temporal_patch_size} must be in 1..=16"),
            );
        }
        if merge == 0 || !self.grid().is_multiple_of(merge) {
            return bad(
                "tower.spatial_merge_size",
                format!("{merge} must divide the patch grid side {}", self.grid()),
            );
        }
        let unit = self.patch_size * merge;
        if window_size == 0 || !window_size.is_multiple_of(unit) {
            return bad(
                "tower.window_size",
                format!("{window_size} px must be a positive multiple of the {unit}-px merge unit"),
            );
        }
        if !self.image_size.is_multiple_of(window_size) {
            return bad(
                "tower.window_size",
                format!(
                    "{window_size} px does not divide image_size {}: flashvla runs equal windows only",
                    self.image_size
                ),
            );
        }
        if let Some(&l) = fullatt_block_indexes
            .iter()
            .find(|&&l| l >= self.num_hidden_layers)
        {
            return bad(
                "tower.fullatt_block_indexes",
                format!(
                    "block {l} is past the tower's {} blocks",
                    self.num_hidden_layers
                ),
            );
        }
        Ok(())
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        let bad = |f: &str, m: String| Err(Error::Config(format!("vision.{f}: {m}")));
        use super::limits;
        for (f, v, max) in [
            ("hidden_size", self.hidden_size, limits::WIDTH),
            ("intermediate_size", self.intermediate_size, limits::MLP),
            ("num_hidden_layers", self.num_hidden_layers, limits::DEPTH),
            (
                "num_attention_heads",
                self.num_attention_heads,
                limits::HEADS,
            ),
            ("patch_size", self.patch_size, limits::IMAGE_SIZE),
            ("image_size", self.image_size, limits::IMAGE_SIZE),
            ("connector.out_dim", self.connector.out_dim(), limits::WIDTH),
        ] {
            if v == 0 {
                return bad(f, "must be positive".into());
            }
            if v > max {
                return bad(f, format!("{v} exceeds flashvla's limit of {max}"));
            }
        }
        if !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            return bad(
                "num_attention_heads",
                format!(
                    "{} does not divide hidden_size {}",
                    self.num_attention_heads, self.hidden_size
                ),
            );
        }
        if !HEAD_DIMS.contains(&self.head_dim()) {
            return bad(
                "num_attention_heads",
                format!(
                    "head_dim {} is not one the attention kernel is built for ({HEAD_DIMS:?})",
                    self.head_dim()
                ),
            );
        }
        if !self.image_size.is_multiple_of(self.patch_size) {
            return bad(
                "patch_size",
                format!(
                    "{} does not divide image_size {}",
                    self.patch_size, self.image_size
                ),
            );
        }
        if self.patches() > limits::PATCHES {
            return bad(
                "image_size",
                format!(
                    "{} patches per image exceed flashvla's limit of {}",
                    self.patches(),
                    limits::PATCHES
                ),
            );
        }
        if let Connector::PixelShuffle { scale, .. } = self.connector {
            if scale == 0 || scale > self.grid() || !self.grid().is_multiple_of(scale) {
                return bad(
                    "connector.scale",
                    format!("{scale} must divide the patch grid side {}", self.grid()),
                );
            }
        }
        if !(self.layer_norm_eps > 0.0 && self.layer_norm_eps.is_finite()) {
            return bad("layer_norm_eps", "must be positive".into());
        }
        self.validate_qwen()
    }

    /// The tensors the tower needs, canonical names under `vision.`.
    pub fn schema(&self) -> Vec<(String, Vec<usize>)> {
        if let Tower::Qwen2_5 {
            temporal_patch_size,
            ..
        } = self.tower
        {
            return self.qwen_schema(temporal_patch_size);
        }
        let (d, i, p) = (self.hidden_size, self.intermediate_size, self.patch_size);
        let mut v: Vec<(String, Vec<usize>)> = vec![
            ("vision.patch_embedding.weight".into(), vec![d, 3, p, p]),
            ("vision.patch_embedding.bias".into(), vec![d]),
            (
                "vision.position_embedding.weight".into(),
                vec![self.patches(), d],
            ),
        ];
        for l in 0..self.num_hidden_layers {
            let pre = format!("vision.layers.{l}");
            for ln in ["layer_norm1", "layer_norm2"] {
                v.push((format!("{pre}.{ln}.weight"), vec![d]));
                v.push((format!("{pre}.{ln}.bias"), vec![d]));
            }
            for x in ["q", "k", "v", "out"] {
                v.push((format!("{pre}.self_attn.{x}_proj.weight"), vec![d, d]));
                v.push((format!("{pre}.self_attn.{x}_proj.bias"), vec![d]));
            }
            v.push((format!("{pre}.mlp.fc1.weight"), vec![i, d]));
            v.push((format!("{pre}.mlp.fc1.bias"), vec![i]));
            v.push((format!("{pre}.mlp.fc2.weight"), vec![d, i]));
            v.push((format!("{pre}.mlp.fc2.bias"), vec![d]));
        }
        v.push(("vision.post_layernorm.weight".into(), vec![d]));
        v.push(("vision.post_layernorm.bias".into(), vec![d]));
        match self.connector {
            Connector::PixelShuffle { scale, out_dim } => v.push((
                "vision.connector.weight".into(),
                vec![out_dim, d * scale * scale],
            )),
            // `validate` refuses a merger on a SigLIP tower; unvalidated, it reads as a linear.
            Connector::Linear { out_dim } | Connector::PatchMerger { out_dim } => {
                v.push(("vision.connector.weight".into(), vec![out_dim, d]));
                v.push(("vision.connector.bias".into(), vec![out_dim]));
            }
        }
        v
    }

    /// Qwen2.5-VL's tensors: HF's names with `visual.` as `vision.` and `blocks.` as `layers.`.
    fn qwen_schema(&self, temporal: usize) -> Vec<(String, Vec<usize>)> {
        let (d, i, p) = (self.hidden_size, self.intermediate_size, self.patch_size);
        let merged = d * self.merge() * self.merge();
        let mut v: Vec<(String, Vec<usize>)> = vec![(
            "vision.patch_embed.weight".into(),
            vec![d, 3, temporal, p, p],
        )];
        let affine = |v: &mut Vec<(String, Vec<usize>)>, name: &str, out: usize, inp: usize| {
            v.push((format!("{name}.weight"), vec![out, inp]));
            v.push((format!("{name}.bias"), vec![out]));
        };
        for l in 0..self.num_hidden_layers {
            let pre = format!("vision.layers.{l}");
            v.push((format!("{pre}.norm1.weight"), vec![d]));
            affine(&mut v, &format!("{pre}.attn.qkv"), 3 * d, d);
            affine(&mut v, &format!("{pre}.attn.proj"), d, d);
            v.push((format!("{pre}.norm2.weight"), vec![d]));
            affine(&mut v, &format!("{pre}.mlp.gate_proj"), i, d);
            affine(&mut v, &format!("{pre}.mlp.up_proj"), i, d);
            affine(&mut v, &format!("{pre}.mlp.down_proj"), d, i);
        }
        let out = self.connector.out_dim();
        v.push(("vision.merger.ln_q.weight".into(), vec![d]));
        affine(&mut v, "vision.merger.mlp.0", merged, merged);
        affine(&mut v, "vision.merger.mlp.2", out, merged);
        v
    }

    /// Qwen2.5-VL's attention in one block: within each window of `window_len` patches (the
    /// whole image for full-attention blocks). The patches are the suffix of an empty prefix,
    /// each window one block that sees only itself.
    pub fn window_attention_shape(&self, window_len: usize) -> AttentionShape {
        let n = self.patches();
        AttentionShape {
            prefix_len: 0,
            prefix_valid: 0,
            suffix_len: n,
            suffix_valid: n,
            block_len: window_len,
            suffix_keys: SuffixKeys::OwnBlock,
            queries_are_prefix: false,
            ..self.attention_shape()
        }
    }

    /// The attention shape of one block: every patch sees every patch.
    pub fn attention_shape(&self) -> AttentionShape {
        let n = self.patches();
        AttentionShape {
            n_heads: self.num_attention_heads,
            n_kv_heads: self.num_attention_heads,
            head_dim: self.head_dim(),
            prefix_len: n,
            prefix_valid: n,
            suffix_len: 0,
            suffix_valid: 0,
            block_len: 1,
            suffix_block_base: 1,
            prefix_tail_block1: false,
            suffix_head: 0,
            suffix_keys: SuffixKeys::UpToOwnBlock,
            queries_are_prefix: true,
            scale: 1.0 / (self.head_dim() as f32).sqrt(),
        }
    }
}

/// Checks a model-ready image: `[3, S, S]` f32, finite (already resized, padded and in [−1, 1]).
pub fn check_image(cfg: &VisionConfig, image: &[f32]) -> Result<()> {
    let s = cfg.image_size;
    if image.len() != 3 * s * s {
        return Err(Error::Input(format!(
            "image has {} values, the vision tower takes [3, {s}, {s}] = {}",
            image.len(),
            3 * s * s
        )));
    }
    if image.iter().any(|v| !v.is_finite()) {
        return Err(Error::Input("image contains NaN or Inf".into()));
    }
    Ok(())
}
