//! The typed policy description, read from a checkpoint's `config.json` (serde JSON).
//!
//! One schema covers both families: a VLM prefix language model whose per-layer K/V the action
//! expert attends to, the expert and its coupling, the time conditioning, padded dims, the stream
//! settings and the normalisation statistics. Every field is checked by [`PolicyConfig::validate`]
//! so a bad config fails at load with the field's name.

mod norm;
pub mod vision;

pub use norm::{NormMode, NormStats};

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// Which published model family the checkpoint follows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Family {
    /// π0.5: Gemma VLM + Gemma expert, joint attention in every layer, adaRMS time conditioning.
    Pi05,
    /// SmolVLA: SmolVLM text model + a narrower expert, cross/self attention, concat time MLP.
    Smolvla,
    /// LingBot-VLA: Qwen2.5-VL + a Qwen2 expert, joint attention in every layer, concat time MLP
    /// and FiLM of the time embedding in every expert norm, the state a suffix token.
    Lingbot,
}

/// The factor the prompt's token embeddings are multiplied by in the prefix.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PromptScale {
    /// √width (SmolVLA and π0.5, as LeRobot and openpi build the prefix).
    #[default]
    SqrtWidth,
    /// 1 (LingBot-VLA, as Qwen2.5-VL embeds text).
    One,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
/// The gated MLP's activation.
pub enum Activation {
    /// GeGLU with tanh-approximated GELU (Gemma).
    GeluTanh,
    /// SwiGLU (Llama / SmolVLM).
    Silu,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
/// How an RMSNorm applies its gain.
pub enum NormStyle {
    /// `(1 + w) · x̂` (Gemma).
    Gemma,
    /// `w · x̂` (Llama / SmolVLM).
    Llama,
}

/// A decoder-only transformer stack (the VLM text model or the action expert).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StackConfig {
    /// Hidden width.
    pub width: usize,
    /// Layers.
    pub depth: usize,
    /// Query heads.
    pub num_heads: usize,
    /// Key/value heads.
    pub num_kv_heads: usize,
    /// Elements per head.
    pub head_dim: usize,
    /// MLP hidden width.
    pub mlp_dim: usize,
    /// The gated MLP's activation.
    pub activation: Activation,
    /// The norms' weight convention.
    pub norm: NormStyle,
    /// RMSNorm epsilon.
    pub rms_norm_eps: f32,
    /// RoPE base.
    pub rope_theta: f32,
    /// Whether the q/k/v projections carry biases (Qwen2; Gemma and SmolVLM have none).
    #[serde(default, skip_serializing_if = "is_false")]
    pub qkv_bias: bool,
}

fn is_false(b: &bool) -> bool {
    !*b
}

/// How the expert reads the VLM.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Coupling {
    /// π0.5: every expert layer attends to [VLM layer prefix K/V ; suffix K/V].
    Joint,
    /// SmolVLA: layers with `index % self_attn_every_n == 0` attend to [prefix K/V ; suffix K/V];
    /// the others attend to the prefix only, through the expert's own k/v projections of the VLM's
    /// cached K/V.
    Cross {
        /// Every `self_attn_every_n`-th layer (from 0) is a self/joint layer.
        self_attn_every_n: usize,
    },
}

/// How the noise level reaches the expert.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeConditioning {
    /// π0.5: cond = SiLU(time_mlp_out(SiLU(time_mlp_in(emb(t))))); each expert norm is adaRMS
    /// `x̂·(1+scale)+shift` with `[scale, shift, gate] = dense(cond)` and a gated residual.
    AdaRms,
    /// SmolVLA: the action token is `action_time_mlp_out(SiLU(action_time_mlp_in([a ‖ emb(t)])))`.
    Concat,
    /// SmolVLA-FlashVLA: `Concat`, plus FiLM in every expert norm: `[scale, shift] = dense(cond)`
    /// from the same time MLP as π0.5, no gate.
    ConcatFilm,
    /// LingBot-VLA (`adanorm_time` + `old_adanorm`): `Concat`, plus FiLM in every expert *layer*
    /// norm, `(1 + γ(e)) · (w · x̂) + β(e)`, with `γ` and `β` two linears of the raw sinusoidal
    /// embedding `e` (no time MLP, no gate); the final norm is not modulated.
    ConcatEmbeddingFilm,
}

impl TimeConditioning {
    /// Modulation vectors each expert norm's `dense` makes of the condition: adaRMS's scale,
    /// shift and gate, FiLM's scale and shift; `None`: the norms are not conditioned.
    pub fn norm_modulations(self) -> Option<usize> {
        match self {
            TimeConditioning::AdaRms => Some(3),
            TimeConditioning::ConcatFilm | TimeConditioning::ConcatEmbeddingFilm => Some(2),
            TimeConditioning::Concat => None,
        }
    }

    /// Whether the norms' condition is the time MLP of the embedding (`time_mlp_in/out`), not
    /// the embedding itself.
    pub fn time_mlp(self) -> bool {
        matches!(
            self,
            TimeConditioning::AdaRms | TimeConditioning::ConcatFilm
        )
    }

    /// Whether the expert's final norm is modulated too (it is wherever the layer norms are,
    /// except LingBot-VLA's).
    pub fn final_norm_modulated(self) -> bool {
        self.norm_modulations().is_some() && self != TimeConditioning::ConcatEmbeddingFilm
    }

    /// Whether the expert's norms carry a gain: adaRMS's `1 + scale` takes its place (openpi's
    /// conditioned norm has no weight); FiLM modulates a gained norm.
    pub fn expert_norm_gain(self) -> bool {
        self != TimeConditioning::AdaRms
    }

    /// Whether the action token is `action_time_mlp_*` of `[a ‖ emb(t)]` (the concat kinds).
    pub fn action_time_mlp(self) -> bool {
        self != TimeConditioning::AdaRms
    }
}

/// Hold action returned during the cold start.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ColdStartHold {
    /// The normalised action that un-normalises to zero.
    ZeroDelta,
    /// The current state mapped into action space.
    CurrentState,
}

/// The streaming buffer: `num_slots` chunks of `chunk_size` actions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamConfig {
    /// Actions per chunk (C).
    pub chunk_size: usize,
    /// Chunks in the buffer (N).
    pub num_slots: usize,
    /// The buffer's mask between chunks: chunk-wise causal (FlashVLA: a noisier chunk sees the
    /// cleaner ones), or, when false, block-diagonal (the paper's causal-mask ablation: every
    /// chunk sees the prefix and itself only). A checkpoint says which it was trained with.
    #[serde(default = "chunk_causal_default")]
    pub chunk_causal: bool,
}

fn chunk_causal_default() -> bool {
    true
}

impl StreamConfig {
    /// What a streaming pass's suffix queries see of the buffer.
    pub fn suffix_keys(&self) -> crate::kernels::attention::SuffixKeys {
        use crate::kernels::attention::SuffixKeys;
        if self.chunk_causal {
            SuffixKeys::UpToOwnBlock
        } else {
            SuffixKeys::OwnBlock
        }
    }
}

/// The isolated (baseline) decoder: one `chunk_size` chunk, `num_steps` Euler steps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IsolatedConfig {
    /// Actions per chunk (H).
    pub chunk_size: usize,
    /// Euler steps (S).
    pub num_steps: usize,
    /// The Euler loop as a bf16 deployment computes it (LingBot-VLA's `use_bf16`): dt and every
    /// step's t rounded to bf16, `t ← bf16(t + dt)`.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub bf16_times: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
/// The typed description of a policy, read from a checkpoint's `config.json` (or translated from a LeRobot / openpi one).
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Which published family it follows.
    pub family: Family,
    /// The VLM's text model.
    pub vlm: StackConfig,
    /// Prompt vocabulary.
    pub vocab_size: usize,
    /// The action expert.
    pub expert: StackConfig,
    /// How the expert reads the VLM.
    pub coupling: Coupling,
    /// How the noise level reaches the expert.
    pub time_conditioning: TimeConditioning,
    /// Real dims of the robot's action and state.
    pub action_dim: usize,
    /// See `action_dim`.
    pub state_dim: usize,
    /// Padded dims the model computes in (32 in released checkpoints; never assumed).
    pub max_action_dim: usize,
    /// See `max_action_dim`.
    pub max_state_dim: usize,
    /// SmolVLA: the state is a prefix token (`state_proj`) in its own block after the prompt.
    pub state_token: bool,
    /// LingBot-VLA (π0's layout): the state is the first *suffix* token, `state_proj` to the
    /// expert width, in a block of its own that every action token sees; it takes the first
    /// action token's noise level.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub suffix_state: bool,
    /// The prompt embeddings' factor in the prefix.
    #[serde(default, skip_serializing_if = "is_default")]
    pub prompt_scale: PromptScale,
    /// A FlashVLA fine-tune (streams); stock checkpoints run the isolated decoder.
    pub streaming: bool,
    /// The streaming buffer.
    pub stream: StreamConfig,
    /// The isolated (stock) decoder.
    pub isolated: IsolatedConfig,
    /// What cold-start ticks return.
    pub cold_start: ColdStartHold,
    /// Action (un)normalisation.
    pub action_norm: NormStats,
    /// State normalisation.
    pub state_norm: NormStats,
    #[serde(default = "default_min_period")]
    /// Shortest period of the time embedding.
    pub min_period: f64,
    #[serde(default = "default_max_period")]
    /// Longest period of the time embedding.
    pub max_period: f64,
    /// The SigLIP tower and connector that turn camera images into prefix tokens (none: a
    /// policy without cameras, like the demo).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vision: Option<vision::VisionConfig>,
    /// The image inputs, in prefix order (LeRobot's `observation.images.*` feature names).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<String>,
    /// How many of `cameras` an observation may leave out (LeRobot's `empty_cameras`); at least
    /// one must be present.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub empty_cameras: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn is_default<T: Default + PartialEq>(x: &T) -> bool {
    *x == T::default()
}

fn default_min_period() -> f64 {
    4e-3
}
fn default_max_period() -> f64 {
    4.0
}

/// The normalised band of the action guard's default bound (`crate::guard`): |z| ≤ 20 (20 σ for
/// mean/std, 9.5 ranges beyond the quantiles or min/max).
pub const Z_LIMIT: f32 = 20.0;

/// No action statistic's band may reach past this raw magnitude: f32 resolves 1 unit there, and
/// no actuator is commanded in such numbers. Stats beyond it are refused at load.
pub const MAX_ACTION_MAGNITUDE: f32 = 1e7;

fn field(name: &str, msg: impl std::fmt::Display) -> Error {
    Error::Config(format!("{name}: {msg}"))
}

/// Upper bounds on config fields. Far above every published model (π0.5: width 2048, 18 layers,
/// a 257,152-token vocabulary; SigLIP So400m: 1152 wide, 27 layers, 256 patches), and low enough
/// that every size derived from them is computed without overflow and no field can make the
/// runtime allocate without bound: a config past one fails at load, naming the field.
pub mod limits {
    /// Stack width, vision width.
    pub const WIDTH: usize = 1 << 15;
    /// Layers.
    pub const DEPTH: usize = 512;
    /// Heads.
    pub const HEADS: usize = 1024;
    /// Elements per head.
    pub const HEAD_DIM: usize = 1024;
    /// MLP width.
    pub const MLP: usize = 1 << 17;
    /// Vocabulary.
    pub const VOCAB: usize = 1 << 22;
    /// `max_action_dim`, `max_state_dim`.
    pub const PADDED_DIM: usize = 1024;
    /// `stream.chunk_size`, `isolated.chunk_size`.
    pub const CHUNK: usize = 1024;
    /// `stream.num_slots`.
    pub const SLOTS: usize = 64;
    /// Tokens of one expert pass: `num_slots · chunk_size` streaming, `chunk_size` isolated.
    pub const SUFFIX_TOKENS: usize = 4096;
    /// `isolated.num_steps`.
    pub const STEPS: usize = 1000;
    /// Elements of any one weight tensor (kernels index with 32-bit integers).
    pub const TENSOR_ELEMENTS: usize = 1 << 31;
    /// Prompt tokens of one observation.
    pub const PROMPT_TOKENS: usize = 2048;
    /// Cameras.
    pub const CAMERAS: usize = 16;
    /// Image side, pixels; also the patch side.
    pub const IMAGE_SIZE: usize = 4096;
    /// Patches of one camera image (attention over them is quadratic).
    pub const PATCHES: usize = 4096;
}

/// `value` ≤ `max`, else an error naming `name`.
pub(crate) fn at_most(name: &str, value: usize, max: usize) -> Result<()> {
    if value > max {
        return Err(field(
            name,
            format!("{value} exceeds flashvla's limit of {max}"),
        ));
    }
    Ok(())
}

/// `a · b`, or an error naming `name` when it overflows.
pub(crate) fn product(name: &str, dims: &[usize]) -> Result<usize> {
    dims.iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| field(name, format!("{dims:?} overflows")))
}

impl StackConfig {
    fn validate(&self, name: &str) -> Result<()> {
        for (f, v, max) in [
            ("width", self.width, limits::WIDTH),
            ("depth", self.depth, limits::DEPTH),
            ("num_heads", self.num_heads, limits::HEADS),
            ("num_kv_heads", self.num_kv_heads, limits::HEADS),
            ("head_dim", self.head_dim, limits::HEAD_DIM),
            ("mlp_dim", self.mlp_dim, limits::MLP),
        ] {
            if v == 0 {
                return Err(field(&format!("{name}.{f}"), "must be positive"));
            }
            at_most(&format!("{name}.{f}"), v, max)?;
        }
        if !self.num_heads.is_multiple_of(self.num_kv_heads) {
            return Err(field(
                &format!("{name}.num_kv_heads"),
                format!(
                    "{} does not divide num_heads {}",
                    self.num_kv_heads, self.num_heads
                ),
            ));
        }
        if !self.head_dim.is_multiple_of(4) {
            return Err(field(
                &format!("{name}.head_dim"),
                "must be a multiple of 4",
            ));
        }
        for (f, v) in [
            ("rms_norm_eps", self.rms_norm_eps),
            ("rope_theta", self.rope_theta),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(field(
                    &format!("{name}.{f}"),
                    format!("{v} must be positive and finite"),
                ));
            }
        }
        Ok(())
    }
}

impl PolicyConfig {
    /// Parses a canonical `config.json`. Unknown fields are errors that name the field with its
    /// path (`vlm.widht`), as `flashvla.json` does: a typo must not silently mean "default".
    pub fn from_json(text: &str) -> Result<Self> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let cfg: PolicyConfig = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            if path == "." {
                Error::Config(format!("config.json: {inner}"))
            } else {
                Error::Config(format!("config.json: {path}: {inner}"))
            }
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The canonical `config.json` text.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("config serialises")
    }

    /// Checks every field; the error names the first bad one. The family's own rules are
    /// [`crate::families::validate`]'s.
    pub fn validate(&self) -> Result<()> {
        self.vlm.validate("vlm")?;
        if self.vision.is_some() && self.cameras.is_empty() {
            return Err(field(
                "cameras",
                "a policy with a vision tower needs at least one camera",
            ));
        }
        if self.vision.is_none() && !self.cameras.is_empty() {
            return Err(field(
                "cameras",
                "cameras listed but there is no vision tower",
            ));
        }
        if let Some(v) = &self.vision {
            v.validate()?;
            if v.connector.out_dim() != self.vlm.width {
                return Err(field(
                    "vision.connector.out_dim",
                    format!(
                        "{} must equal the VLM width {}: image tokens join the text tokens",
                        v.connector.out_dim(),
                        self.vlm.width
                    ),
                ));
            }
        }
        self.expert.validate("expert")?;
        let (v, e) = (&self.vlm, &self.expert);
        if e.num_kv_heads * e.head_dim != v.num_kv_heads * v.head_dim {
            return Err(field(
                "expert.num_kv_heads/head_dim",
                "the expert's K/V width must equal the VLM's, since expert queries attend to VLM keys",
            ));
        }
        if let Coupling::Cross { self_attn_every_n } = self.coupling {
            if self_attn_every_n == 0 {
                return Err(field("coupling.self_attn_every_n", "must be positive"));
            }
            if e.qkv_bias {
                return Err(field(
                    "expert.qkv_bias",
                    "q/k/v biases are supported with joint coupling only",
                ));
            }
        }
        if self.suffix_state && self.state_token {
            return Err(field(
                "suffix_state",
                "the state is a prefix token (state_token) or a suffix token, not both",
            ));
        }
        if self.suffix_state && self.streaming && !self.stream.chunk_causal {
            return Err(field(
                "stream.chunk_causal",
                "a suffix state token needs chunk-causal slots: block-diagonal slots would not see it",
            ));
        }
        if e.depth > v.depth {
            return Err(field(
                "expert.depth",
                format!(
                    "{} exceeds vlm.depth {}: each expert layer reads one VLM layer's K/V",
                    e.depth, v.depth
                ),
            ));
        }
        if self.vocab_size == 0 {
            return Err(field("vocab_size", "must be positive"));
        }
        at_most("vocab_size", self.vocab_size, limits::VOCAB)?;
        at_most("max_action_dim", self.max_action_dim, limits::PADDED_DIM)?;
        at_most("max_state_dim", self.max_state_dim, limits::PADDED_DIM)?;
        at_most("stream.chunk_size", self.stream.chunk_size, limits::CHUNK)?;
        at_most("stream.num_slots", self.stream.num_slots, limits::SLOTS)?;
        at_most(
            "stream.num_slots × stream.chunk_size",
            product("stream", &[self.stream.num_slots, self.stream.chunk_size])?,
            limits::SUFFIX_TOKENS,
        )?;
        at_most(
            "isolated.chunk_size",
            self.isolated.chunk_size,
            limits::CHUNK,
        )?;
        at_most("isolated.num_steps", self.isolated.num_steps, limits::STEPS)?;
        at_most("cameras", self.cameras.len(), limits::CAMERAS)?;
        if self.empty_cameras > self.cameras.len() {
            return Err(field(
                "empty_cameras",
                format!(
                    "{} exceeds the {} cameras",
                    self.empty_cameras,
                    self.cameras.len()
                ),
            ));
        }
        // Sinusoidal time embedding: period = min·(max/min)^f; a zero, negative or infinite
        // period turns every time embedding into NaN.
        let (lo, hi) = (self.min_period, self.max_period);
        if !(lo > 0.0 && lo.is_finite()) {
            return Err(field(
                "min_period",
                format!("{lo} must be positive and finite"),
            ));
        }
        if !(hi >= lo && hi.is_finite() && (hi / lo).is_finite()) {
            return Err(field(
                "max_period",
                format!("{hi} must be finite and ≥ min_period {lo}"),
            ));
        }
        if self.action_dim == 0 || self.action_dim > self.max_action_dim {
            return Err(field(
                "action_dim",
                format!(
                    "{} must be in 1..=max_action_dim ({})",
                    self.action_dim, self.max_action_dim
                ),
            ));
        }
        if self.state_dim > self.max_state_dim {
            return Err(field(
                "state_dim",
                format!(
                    "{} exceeds max_state_dim {}",
                    self.state_dim, self.max_state_dim
                ),
            ));
        }
        if self.stream.chunk_size == 0 || self.stream.num_slots == 0 {
            return Err(field("stream", "chunk_size and num_slots must be positive"));
        }
        if self.isolated.chunk_size == 0 || self.isolated.num_steps == 0 {
            return Err(field(
                "isolated",
                "chunk_size and num_steps must be positive",
            ));
        }
        self.action_norm.validate("action_norm", self.action_dim)?;
        self.action_norm
            .validate_action_band("action_norm", self.action_dim)?;
        self.state_norm.validate("state_norm", self.state_dim)?;
        // The per-tensor size limit is checked with the schema, where the tensors are named
        // (`weights::schema::check_sizes`, at checkpoint open and before any weight is read).
        Ok(())
    }
}
