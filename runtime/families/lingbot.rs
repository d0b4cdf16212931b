//! LingBot-VLA (Robbyant/lingbot-vla; docs/lingbot.md): its config translation, tensor names,
//! prompt and image preparation, and bench presets.
//!
//! A LingBot checkpoint is a LeRobot-style `config.json` of `type: pi0` with LingBot's own fields
//! (`adanorm_time`, `old_adanorm`, `norm_type`, `tokenizer_path`, …) beside `model.safetensors`.
//! LingBot reads the VLM's dims from the Qwen2.5-VL directory `tokenizer_path` names (it holds
//! the tokenizer too; flashvla looks for it inside the checkpoint, `qwen_dir`) and hard-codes
//! the expert's; a `qwen_expert_config` in the config (as
//! LingBot's config class names it) overrides them. Statistics come from `norm_stats.json` in the
//! checkpoint (LingBot's `{"norm_stats": {"observation.state": …, "action": …}}`), applied as
//! `norm_type` says.

use super::lerobot::{
    bad, cold_start_mode, features_of, first_dim, get_usize, hf_field, rename, typed, PromptInfo,
};
use super::processor;
use crate::config::vision::{Connector, Tower, VisionConfig};
use crate::config::*;
use crate::error::Result;
use crate::fsio;
use serde::Deserialize;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// The LingBot-VLA family.
pub struct Lingbot;

/// Fields only LingBot's `pi0` configs carry: LeRobot's own π0 has none of them.
const LINGBOT_FIELDS: [&str; 4] = ["adanorm_time", "old_adanorm", "qwenvl_bos", "norm_type"];

impl super::FamilyModule for Lingbot {
    fn family(&self) -> Family {
        Family::Lingbot
    }
    fn name(&self) -> &'static str {
        "lingbot"
    }
    /// None of its own: its `pi0` is LeRobot's π0's too, so `claims` goes by fields.
    fn lerobot_types(&self) -> &'static [&'static str] {
        &[]
    }
    fn claims(&self, raw: &Value) -> bool {
        raw.get("type").and_then(Value::as_str) == Some("pi0")
            && LINGBOT_FIELDS.iter().any(|f| raw.get(f).is_some())
    }
    fn translate(&self, dir: &Path, raw: &Value) -> Result<(PolicyConfig, PromptInfo)> {
        translate(dir, raw)
    }
    fn canonical_name(&self, stored: &str) -> Option<String> {
        canonical_name(stored)
    }
    /// `resize_with_pad_item`: aspect kept, black padding left and top.
    fn padding(&self) -> super::Padding {
        super::Padding::LeftTop
    }
    fn pixel_norm(&self) -> super::PixelNorm {
        super::PixelNorm::ClipMeanStd
    }
    fn prompt_style(&self) -> super::PromptStyle {
        super::PromptStyle::BosTaskLine
    }
    /// The 50 actions form one bidirectional block (after the state token's own).
    fn isolated_block_len(&self, chunk: usize) -> usize {
        chunk
    }
    fn check(&self, cfg: &PolicyConfig) -> Result<()> {
        let refuse = |m: &str| Err(crate::error::Error::Config(format!("lingbot: {m}")));
        if !cfg.suffix_state || cfg.state_token {
            return refuse("the state is the first suffix token (suffix_state)");
        }
        if cfg.coupling != Coupling::Joint {
            return refuse("coupling is joint");
        }
        if !matches!(
            cfg.time_conditioning,
            TimeConditioning::ConcatEmbeddingFilm | TimeConditioning::Concat
        ) {
            return refuse("time_conditioning is concat_embedding_film (or concat)");
        }
        Ok(())
    }
    /// A bf16 checkpoint runs its Euler loop as LingBot's bf16 deploy does (`use_bf16`, its
    /// default): t and dt rounded to bf16.
    fn with_storage(
        &self,
        mut cfg: PolicyConfig,
        dtype: &dyn Fn(&str) -> Option<crate::gpu::DType>,
    ) -> PolicyConfig {
        cfg.isolated.bf16_times = dtype("action_in_proj.weight") == Some(crate::gpu::DType::Bf16);
        cfg
    }
    /// The expert LingBot hard-codes (768 wide, 36 layers, 16/2 heads of 128, MLP 2752) with
    /// the FiLM norms, chunk 20 × 4 slots (the paper's RoboTwin setting), 75-dim state and action.
    /// `full`: Qwen2.5-VL-3B's tower and text model, 3 views at 224² (64 tokens each); else a
    /// 36-layer VLM shrunk to 256 wide with the same K/V heads.
    fn bench_model(&self, full: bool) -> super::BenchModel {
        let (vlm, vocab_size) = if full {
            (QWEN25_VL_3B, QWEN_VOCAB)
        } else {
            (
                StackConfig {
                    width: 256,
                    num_heads: 2,
                    mlp_dim: 512,
                    ..QWEN25_VL_3B
                },
                512,
            )
        };
        super::BenchModel {
            vlm,
            vocab_size,
            expert: LINGBOT_EXPERT,
            coupling: Coupling::Joint,
            time_conditioning: TimeConditioning::ConcatEmbeddingFilm,
            state_token: false,
            suffix_state: true,
            vision: full.then(qwen25_vl_3b_tower),
            cameras: 3,
            stream_chunk: 20,
            max_dim: 75,
            prompt_scale: PromptScale::One,
        }
    }
}

/// Qwen2.5-VL-3B's text model (LingBot's VLM): its HF config, with LingBot's RoPE base.
const QWEN25_VL_3B: StackConfig = StackConfig {
    width: 2048,
    depth: 36,
    num_heads: 16,
    num_kv_heads: 2,
    head_dim: 128,
    mlp_dim: 11008,
    activation: Activation::Silu,
    norm: NormStyle::Llama,
    rms_norm_eps: 1e-6,
    // LingBot's `apply_rope` runs at 10 000 whatever the VLM config's rope_theta says.
    rope_theta: 10_000.0,
    qkv_bias: true,
};
const QWEN_VOCAB: usize = 151_936;

/// LingBot's expert, hard-coded in its modeling code.
const LINGBOT_EXPERT: StackConfig = StackConfig {
    width: 768,
    mlp_dim: 2752,
    ..QWEN25_VL_3B
};

/// Qwen2.5-VL-3B's vision tower and merger at LingBot's 224² views.
fn qwen25_vl_3b_tower() -> VisionConfig {
    VisionConfig {
        hidden_size: 1280,
        intermediate_size: 3420,
        num_hidden_layers: 32,
        num_attention_heads: 16,
        patch_size: 14,
        image_size: 224,
        layer_norm_eps: 1e-6,
        tower: Tower::Qwen2_5 {
            temporal_patch_size: 2,
            spatial_merge_size: 2,
            window_size: 112,
            fullatt_block_indexes: vec![7, 15, 23, 31],
        },
        connector: Connector::PatchMerger { out_dim: 2048 },
    }
}

/// The fields of a LingBot `config.json` the translation reads, and those it knowingly ignores
/// (training and runtime settings). Switches of features flashvla does not run must be off, and
/// are off when absent; any other field is refused by name.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LingbotConfig {
    #[serde(rename = "type")]
    _kind: String,
    input_features: serde_json::Map<String, Value>,
    output_features: serde_json::Map<String, Value>,
    chunk_size: usize,
    max_state_dim: usize,
    max_action_dim: usize,
    num_steps: usize,
    resize_imgs_with_padding: [usize; 2],
    empty_cameras: usize,
    tokenizer_max_length: usize,
    tokenizer_path: String,
    norm_type: String,
    adanorm_time: bool,
    old_adanorm: bool,
    #[serde(default)]
    qwen_expert_config: Option<Value>,
    #[serde(default)]
    proj_width: Option<usize>,
    #[serde(default)]
    action_dim: Option<usize>,
    // Switches of variants flashvla does not implement.
    #[serde(default)]
    split_gate_liner: bool,
    #[serde(default)]
    nosplit_gate_liner: bool,
    #[serde(default)]
    separate_time_proj: bool,
    #[serde(default)]
    final_norm_adanorm: bool,
    #[serde(default)]
    norm_qkv: bool,
    #[serde(default)]
    enable_expert_vision: bool,
    #[serde(default)]
    vlm_causal: bool,
    #[serde(default)]
    qwenvl_bos: bool,
    // FlashVLA's streaming fine-tunes: N slots of `chunk_size` / N actions.
    #[serde(default)]
    num_buffer_slots: Option<usize>,
    #[serde(default)]
    cold_start_mode: Option<String>,
    #[serde(default)]
    chunk_causal: Option<bool>,
    // Training, loading and runtime settings: nothing here changes the arithmetic.
    #[serde(default, rename = "n_obs_steps")]
    _n_obs_steps: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "n_action_steps")]
    _n_action_steps: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "use_cache")]
    _use_cache: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "attention_implementation")]
    _attention_implementation: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "freeze_vision_encoder")]
    _freeze_vision_encoder: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "train_expert_only")]
    _train_expert_only: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "train_state_proj")]
    _train_state_proj: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "normalization_mapping")]
    _normalization_mapping: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "vocab_size")]
    _vocab_size: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "use_lm_head")]
    _use_lm_head: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "expert_vision_type")]
    _expert_vision_type: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "align_params")]
    _align_params: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "loss_type")]
    _loss_type: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "device")]
    _device: Option<serde::de::IgnoredAny>,
    #[serde(default, rename = "use_amp")]
    _use_amp: Option<serde::de::IgnoredAny>,
}

/// The Qwen2.5-VL directory `tokenizer_path` names, inside the checkpoint: the path itself when
/// it stays inside, else its last component there. LingBot writes the absolute path of the
/// user's own Qwen2.5-VL-3B-Instruct; flashvla reads nothing outside a checkpoint, so a copy of
/// that directory (its `config.json` and `tokenizer.json`) goes beside the weights.
fn qwen_dir(dir: &Path, name: &str) -> Result<PathBuf> {
    match fsio::inside(dir, name, "tokenizer_path") {
        Ok(d) => Ok(d),
        Err(e) => match Path::new(name).file_name().and_then(|n| n.to_str()) {
            Some(last) => fsio::inside(dir, last, "tokenizer_path"),
            None => Err(e),
        },
    }
}

/// The VLM config: `config.json` in [`qwen_dir`], or Qwen2.5-VL-3B-Instruct's own (LingBot's
/// only VLM) when the name says so and no copy is there.
fn qwen_config(dir: &Path, name: &str) -> Result<(Value, PathBuf, PathBuf)> {
    let qdir = qwen_dir(dir, name)?;
    let qpath = qdir.join("config.json");
    if qpath.exists() {
        return Ok((read_json(&qpath)?, qpath, qdir));
    }
    if name.contains("Qwen2.5-VL-3B") {
        let v = serde_json::json!({
            "hidden_size": 2048, "num_hidden_layers": 36, "num_attention_heads": 16,
            "num_key_value_heads": 2, "intermediate_size": 11008, "vocab_size": QWEN_VOCAB,
            "rms_norm_eps": 1e-6, "hidden_act": "silu",
            "vision_config": {"depth": 32, "hidden_size": 1280, "intermediate_size": 3420,
                "num_heads": 16, "patch_size": 14, "temporal_patch_size": 2,
                "spatial_merge_size": 2, "window_size": 112, "out_hidden_size": 2048,
                "fullatt_block_indexes": [7, 15, 23, 31], "hidden_act": "silu", "in_channels": 3},
        });
        return Ok((v, dir.join("config.json"), qdir));
    }
    Err(bad(
        &dir.join("config.json"),
        format!(
            "tokenizer_path {name:?}: LingBot reads the VLM's dims from its Qwen2.5-VL \
             config.json, and there is none at {}; copy that directory there",
            qpath.display()
        ),
    ))
}

fn read_json(path: &Path) -> Result<Value> {
    let text = fsio::read_to_string(path, fsio::Kind::ConfigJson)?;
    serde_json::from_str(&text).map_err(|e| bad(path, format!("not JSON: {e}")))
}

/// A Qwen2 stack from an HF config (`text`: Qwen2.5-VL's top level, or `qwen_expert_config`).
fn qwen_stack(v: &Value, path: &Path) -> Result<StackConfig> {
    let width = get_usize(v, "hidden_size", path)?;
    let heads = get_usize(v, "num_attention_heads", path)?;
    if heads == 0 {
        return Err(bad(path, "`num_attention_heads` must be positive"));
    }
    let act: Option<String> = hf_field(v, "hidden_act", path)?;
    if act.as_deref().is_some_and(|a| a != "silu") {
        return Err(bad(path, format!("hidden_act {act:?} is not silu")));
    }
    Ok(StackConfig {
        width,
        depth: get_usize(v, "num_hidden_layers", path)?,
        num_heads: heads,
        num_kv_heads: hf_field(v, "num_key_value_heads", path)?.unwrap_or(heads),
        head_dim: hf_field(v, "head_dim", path)?.unwrap_or(width / heads),
        mlp_dim: get_usize(v, "intermediate_size", path)?,
        rms_norm_eps: hf_field::<f64>(v, "rms_norm_eps", path)?.unwrap_or(1e-6) as f32,
        ..QWEN25_VL_3B
    })
}

/// Qwen2.5-VL's `vision_config` at LingBot's view size.
fn qwen_tower(v: &Value, image_size: usize, out_dim: usize, path: &Path) -> Result<VisionConfig> {
    let act: Option<String> = hf_field(v, "hidden_act", path)?;
    if act.as_deref().is_some_and(|a| a != "silu") {
        return Err(bad(
            path,
            format!("vision_config.hidden_act {act:?} is not silu"),
        ));
    }
    let channels: Option<usize> = hf_field(v, "in_channels", path)?;
    if channels.is_some_and(|c| c != 3) {
        return Err(bad(path, "vision_config.in_channels must be 3"));
    }
    let merged_out = get_usize(v, "out_hidden_size", path)?;
    if merged_out != out_dim {
        return Err(bad(
            path,
            format!(
                "vision_config.out_hidden_size {merged_out} differs from the text width {out_dim}"
            ),
        ));
    }
    Ok(VisionConfig {
        hidden_size: get_usize(v, "hidden_size", path)?,
        intermediate_size: get_usize(v, "intermediate_size", path)?,
        num_hidden_layers: get_usize(v, "depth", path)?,
        num_attention_heads: get_usize(v, "num_heads", path)?,
        patch_size: get_usize(v, "patch_size", path)?,
        image_size,
        // Qwen2.5-VL's vision norms hard-code 1e-6.
        layer_norm_eps: 1e-6,
        tower: Tower::Qwen2_5 {
            temporal_patch_size: get_usize(v, "temporal_patch_size", path)?,
            spatial_merge_size: get_usize(v, "spatial_merge_size", path)?,
            window_size: get_usize(v, "window_size", path)?,
            fullatt_block_indexes: hf_field(v, "fullatt_block_indexes", path)?
                .ok_or_else(|| bad(path, "vision_config.fullatt_block_indexes is missing"))?,
        },
        connector: Connector::PatchMerger { out_dim },
    })
}

fn translate(dir: &Path, raw: &Value) -> Result<(PolicyConfig, PromptInfo)> {
    let cfg_path = dir.join("config.json");
    let c: LingbotConfig = typed(raw, &cfg_path)?;
    for (on, name) in [
        (c.split_gate_liner, "split_gate_liner"),
        (c.nosplit_gate_liner, "nosplit_gate_liner"),
        (c.separate_time_proj, "separate_time_proj"),
        (c.final_norm_adanorm, "final_norm_adanorm"),
        (c.norm_qkv, "norm_qkv"),
        (c.enable_expert_vision, "enable_expert_vision"),
        (c.vlm_causal, "vlm_causal"),
        (c.qwenvl_bos, "qwenvl_bos"),
    ] {
        if on {
            return Err(bad(
                &cfg_path,
                format!("`{name}` is on; flashvla does not run that variant"),
            ));
        }
    }
    let time_conditioning = match (c.adanorm_time, c.old_adanorm) {
        (true, true) => TimeConditioning::ConcatEmbeddingFilm,
        (false, _) => TimeConditioning::Concat,
        (true, false) => {
            return Err(bad(
                &cfg_path,
                "adanorm_time without old_adanorm (the gated adaRMS variant) is not supported",
            ))
        }
    };
    let (q, qpath, qdir) = qwen_config(dir, &c.tokenizer_path)?;
    // transformers 4.51 writes the text fields at the top level; later versions nest them.
    let text = q.get("text_config").filter(|t| t.is_object()).unwrap_or(&q);
    let vlm = qwen_stack(text, &qpath)?;
    let expert = match &c.qwen_expert_config {
        Some(e) => StackConfig {
            depth: get_usize(e, "num_hidden_layers", &cfg_path)?,
            ..qwen_stack(e, &cfg_path)?
        },
        None => StackConfig {
            depth: vlm.depth,
            ..LINGBOT_EXPERT
        },
    };
    if let Some(w) = c.proj_width.filter(|&w| w != expert.width) {
        return Err(bad(
            &cfg_path,
            format!(
                "proj_width {w} differs from the expert width {}",
                expert.width
            ),
        ));
    }
    let [h, w] = c.resize_imgs_with_padding;
    if h != w {
        return Err(bad(
            &cfg_path,
            format!("views are {h}×{w}; flashvla's towers take squares"),
        ));
    }
    let vision = qwen_tower(&q["vision_config"], h, vlm.width, &qpath)?;
    let feature =
        |kind: &str| features_of([&c.input_features, &c.output_features], kind, &cfg_path);
    let dim = |kind: &str| first_dim(&feature(kind)?, kind, &cfg_path);
    let action_dim = dim("ACTION")?;
    if let Some(a) = c.action_dim.filter(|&a| a != action_dim) {
        return Err(bad(
            &cfg_path,
            format!("action_dim {a} differs from the action feature's {action_dim}"),
        ));
    }
    let norm = normalisation(dir, &c.norm_type)?;
    let (streaming, stream, cold_start) = stream(&c, &cfg_path)?;
    let cameras: Vec<String> = feature("VISUAL")?.into_iter().map(|(n, _)| n).collect();
    // LingBot masks out a view the robot lacks (its tokens unseen, its positions not counted):
    // any view but one may be absent, whatever LeRobot's `empty_cameras` placeholders say.
    let empty_cameras = cameras.len().saturating_sub(1).max(c.empty_cameras);
    let config = PolicyConfig {
        family: Family::Lingbot,
        vocab_size: get_usize(text, "vocab_size", &qpath)?,
        vlm,
        expert,
        coupling: Coupling::Joint,
        time_conditioning,
        action_dim,
        state_dim: dim("STATE")?,
        max_action_dim: c.max_action_dim,
        max_state_dim: c.max_state_dim,
        state_token: false,
        suffix_state: true,
        prompt_scale: PromptScale::One,
        streaming,
        stream,
        isolated: IsolatedConfig {
            chunk_size: c.chunk_size,
            num_steps: c.num_steps,
            bf16_times: false,
        },
        cold_start,
        action_norm: norm.action,
        state_norm: norm.state,
        // LingBot's `embed_suffix`: periods 4e-3 to 4.
        min_period: 4e-3,
        max_period: 4.0,
        vision: Some(vision),
        cameras,
        empty_cameras,
    };
    super::validate(&config)?;
    let prompt = PromptInfo {
        tokenizer_max_length: c.tokenizer_max_length,
        vlm_dir: Some(qdir),
    };
    Ok((config, prompt))
}

/// `norm_stats.json` in the checkpoint under `norm_type`; identity when there is none (as for
/// LeRobot checkpoints without processor files).
fn normalisation(dir: &Path, norm_type: &str) -> Result<processor::Normalization> {
    let path = dir.join("norm_stats.json");
    let mode = match norm_type {
        "bounds_99_woclip" => NormMode::QuantileBounds,
        "meanstd" => NormMode::MeanStd,
        "identity" => NormMode::Identity,
        other => {
            return Err(bad(
                &dir.join("config.json"),
                format!("norm_type {other:?} is not one of bounds_99_woclip, meanstd, identity"),
            ))
        }
    };
    if mode == NormMode::Identity || !path.exists() {
        return Ok(processor::Normalization {
            state: NormStats::identity(),
            action: NormStats::identity(),
        });
    }
    // LingBot adds 1e-6 to the range (bounds) or the std (meanstd).
    processor::load_stats_json(&path, mode, ["observation.state", "action"], 1e-6)
}

/// FlashVLA's stream on LingBot, as its `*-flashvla` configs write it for the other families:
/// `num_buffer_slots` N chunks of `chunk_size` C actions, with `cold_start_mode`; stock without
/// them.
fn stream(c: &LingbotConfig, path: &Path) -> Result<(bool, StreamConfig, ColdStartHold)> {
    let Some(n) = c.num_buffer_slots else {
        if c.cold_start_mode.is_some() || c.chunk_causal.is_some() {
            return Err(bad(
                path,
                "cold_start_mode / chunk_causal without num_buffer_slots",
            ));
        }
        let stock = StreamConfig {
            chunk_size: c.chunk_size,
            num_slots: 2,
            chunk_causal: true,
        };
        return Ok((false, stock, ColdStartHold::ZeroDelta));
    };
    let mode = c.cold_start_mode.as_deref();
    let cold = cold_start_mode(
        mode.ok_or_else(|| bad(path, "num_buffer_slots needs `cold_start_mode`"))?,
        path,
    )?;
    let s = StreamConfig {
        chunk_size: c.chunk_size,
        num_slots: n,
        chunk_causal: c.chunk_causal.unwrap_or(true),
    };
    Ok((true, s, cold))
}

/// LingBot's state-dict names → canonical.
pub(super) fn canonical_name(stored: &str) -> Option<String> {
    let n = stored.strip_prefix("model.")?;
    let rules: [(&str, &str); 7] = [
        (
            "qwenvl_with_expert.qwenvl.visual.patch_embed.proj.",
            "vision.patch_embed.",
        ),
        ("qwenvl_with_expert.qwenvl.visual.blocks.", "vision.layers."),
        ("qwenvl_with_expert.qwenvl.visual.merger.", "vision.merger."),
        (
            "qwenvl_with_expert.qwenvl.model.embed_tokens.",
            "vlm.embed_tokens.",
        ),
        ("qwenvl_with_expert.qwenvl.model.layers.", "vlm.layers."),
        ("qwenvl_with_expert.qwenvl.model.norm.", "vlm.norm."),
        ("qwenvl_with_expert.qwen_expert.model.", "expert."),
    ];
    const TOP: [&str; 5] = [
        "state_proj.",
        "action_in_proj.",
        "action_out_proj.",
        "action_time_mlp_in.",
        "action_time_mlp_out.",
    ];
    rename(n, &rules, &TOP)
}
