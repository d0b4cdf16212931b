//! SigLIP vision towers and their connectors, as SmolVLA and π0.5 use them.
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
//! The config uses HF `SiglipVisionConfig` names, so a `flashvla.json` `"vision"` object or an HF
//! `config.json` maps onto it field for field.

use super::HostWeights;
use crate::error::{Error, Result};
use crate::kernels::attention::{
    attention_ref, AttentionCpu, AttentionShape, SuffixKeys, ViewCpu, HEAD_DIMS,
};
use crate::kernels::embed::{im2col_ref, pixel_shuffle_ref};
use crate::kernels::linear::{linear_ref, Epilogue};
use crate::kernels::norm::{norm_ref, NormKind, WeightMode};
use serde::{Deserialize, Serialize};

fn default_ln_eps() -> f32 {
    1e-6
}

/// How the tower's patch features become prefix tokens.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Connector {
    /// SmolVLA: pixel shuffle ×`scale`, then `vision.connector.weight` `[out_dim, D·scale²]`.
    PixelShuffle { scale: usize, out_dim: usize },
    /// π0.5: `vision.connector.{weight,bias}` `[out_dim, D]`.
    Linear { out_dim: usize },
}

impl Connector {
    pub fn out_dim(&self) -> usize {
        match *self {
            Connector::PixelShuffle { out_dim, .. } | Connector::Linear { out_dim } => out_dim,
        }
    }

    /// The factor the family applies to image tokens in the prefix (√width for SmolVLA, 1 for π0.5).
    pub fn output_scale(&self) -> f32 {
        match *self {
            Connector::PixelShuffle { out_dim, .. } => (out_dim as f32).sqrt(),
            Connector::Linear { .. } => 1.0,
        }
    }
}

/// A SigLIP tower plus its connector.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub patch_size: usize,
    pub image_size: usize,
    #[serde(default = "default_ln_eps")]
    pub layer_norm_eps: f32,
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
            connector: Connector::Linear { out_dim: 2048 },
        }
    }

    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    pub fn patches(&self) -> usize {
        self.grid() * self.grid()
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    /// Prefix tokens per camera.
    pub fn tokens(&self) -> usize {
        match self.connector {
            Connector::PixelShuffle { scale, .. } => self.patches() / (scale * scale),
            Connector::Linear { .. } => self.patches(),
        }
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |f: &str, m: String| Err(Error::Config(format!("vision.{f}: {m}")));
        use super::config::limits;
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
        if self.hidden_size % self.num_attention_heads != 0 {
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
        if self.image_size % self.patch_size != 0 {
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
            if scale == 0 || scale > self.grid() || self.grid() % scale != 0 {
                return bad(
                    "connector.scale",
                    format!("{scale} must divide the patch grid side {}", self.grid()),
                );
            }
        }
        if !(self.layer_norm_eps > 0.0 && self.layer_norm_eps.is_finite()) {
            return bad("layer_norm_eps", "must be positive".into());
        }
        Ok(())
    }

    /// The tensors the tower needs, canonical names under `vision.`.
    pub fn schema(&self) -> Vec<(String, Vec<usize>)> {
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
            Connector::Linear { out_dim } => {
                v.push(("vision.connector.weight".into(), vec![out_dim, d]));
                v.push(("vision.connector.bias".into(), vec![out_dim]));
            }
        }
        v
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

/// The tower + connector on the kernels' CPU twins: `[3, S, S]` → `[tokens, out_dim]`, unscaled.
pub fn encode_ref(cfg: &VisionConfig, w: &HostWeights, image: &[f32]) -> Result<Vec<f32>> {
    check_image(cfg, image)?;
    let (d, inter, n) = (cfg.hidden_size, cfg.intermediate_size, cfg.patches());
    let s = cfg.image_size;
    let lin = |x: &[f32], name: &str, rows: usize, bias: bool, epi: Epilogue, out: &mut [f32]| {
        let wt = w.get(&format!("{name}.weight"));
        let k = wt.len() / rows;
        let b = bias.then(|| w.get(&format!("{name}.bias")));
        linear_ref(x, wt, b, x.len() / k, k, epi, None, None, out);
    };
    let ln = |x: &[f32], name: &str| {
        norm_ref(
            x,
            d,
            NormKind::Layer,
            WeightMode::Plain,
            Some(w.get(&format!("{name}.weight"))),
            Some(w.get(&format!("{name}.bias"))),
            None,
            cfg.layer_norm_eps,
        )
    };
    let cols = im2col_ref(image, 3, s, s, cfg.patch_size);
    // h = position embedding + (patches · Wᵀ + b), in the order the GPU plan adds them.
    let mut h = w.get("vision.position_embedding.weight").to_vec();
    lin(
        &cols,
        "vision.patch_matrix",
        d,
        true,
        Epilogue::Residual,
        &mut h,
    );
    let shape = cfg.attention_shape();
    for l in 0..cfg.num_hidden_layers {
        let pre = format!("vision.layers.{l}");
        let x = ln(&h, &format!("{pre}.layer_norm1"));
        let mut qkv = vec![0.0; n * 3 * d];
        lin(
            &x,
            &format!("{pre}.self_attn.qkv"),
            3 * d,
            true,
            Epilogue::None,
            &mut qkv,
        );
        let view = |off| ViewCpu {
            data: &qkv[..],
            offset: off,
            stride: 3 * d,
        };
        let mut attn = vec![0.0; n * d];
        attention_ref(
            &AttentionCpu {
                q: view(0),
                prefix_k: Some(view(d)),
                prefix_v: Some(view(2 * d)),
                suffix_k: None,
                suffix_v: None,
                shape,
            },
            &mut attn,
        );
        lin(
            &attn,
            &format!("{pre}.self_attn.out_proj"),
            d,
            true,
            Epilogue::Residual,
            &mut h,
        );
        let x = ln(&h, &format!("{pre}.layer_norm2"));
        let mut m = vec![0.0; n * inter];
        lin(
            &x,
            &format!("{pre}.mlp.fc1"),
            inter,
            true,
            Epilogue::GeluTanh,
            &mut m,
        );
        lin(
            &m,
            &format!("{pre}.mlp.fc2"),
            d,
            true,
            Epilogue::Residual,
            &mut h,
        );
    }
    let y = ln(&h, "vision.post_layernorm");
    let out_dim = cfg.connector.out_dim();
    let mut out = vec![0.0; cfg.tokens() * out_dim];
    match cfg.connector {
        Connector::PixelShuffle { scale, .. } => {
            let shuffled = pixel_shuffle_ref(&y, n, d, scale);
            lin(
                &shuffled,
                "vision.connector",
                out_dim,
                false,
                Epilogue::None,
                &mut out,
            );
        }
        Connector::Linear { .. } => lin(
            &y,
            "vision.connector",
            out_dim,
            true,
            Epilogue::None,
            &mut out,
        ),
    }
    Ok(out)
}
