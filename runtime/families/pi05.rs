//! π0.5: LeRobot's and openpi's PyTorch config translations and FlashVLA's π0.5 key generations:
//! the tensor names; its prompt, padding and isolated-chunk attention; its bench presets.

use super::lerobot::{
    architecture, assemble, bad, field, get_usize, hf_field, lerobot_config, merge_into,
    robot_side, typed, FamilyParts, PromptInfo, Shared,
};
use super::lerobot::{rename, tokenizer_dir, RobotSide, GEMMA_TO_HF, SIGLIP};
use super::processor;
use crate::config::vision::{Connector, VisionConfig};
use crate::config::*;
use crate::error::Result;
use crate::fsio;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// The π0.5 family.
pub struct Pi05;

impl super::FamilyModule for Pi05 {
    fn family(&self) -> Family {
        Family::Pi05
    }
    fn name(&self) -> &'static str {
        "pi05"
    }
    fn lerobot_types(&self) -> &'static [&'static str] {
        &["pi05", "pi05-flashvla"]
    }
    /// openpi's PyTorch conversions carry a small config of their own, with `action_horizon`
    /// and neither a `type` nor flashvla's `family`.
    fn claims(&self, raw: &Value) -> bool {
        raw.get("type").is_none()
            && raw.get("family").is_none()
            && raw.get("action_horizon").is_some()
    }
    fn translate(&self, dir: &Path, raw: &Value) -> Result<(PolicyConfig, PromptInfo)> {
        if raw.get("type").is_some() {
            lerobot_pi05(dir, raw)
        } else {
            openpi_pi05(dir, raw)
        }
    }
    fn canonical_name(&self, stored: &str) -> Option<String> {
        canonical_name(stored)
    }
    fn padding(&self) -> super::Padding {
        super::Padding::Centered
    }
    fn prompt_style(&self) -> super::PromptStyle {
        super::PromptStyle::TaskAndStateBins
    }
    /// π0.5's action tokens attend bidirectionally within the chunk.
    fn isolated_block_len(&self, chunk: usize) -> usize {
        chunk
    }
    fn check(&self, cfg: &PolicyConfig) -> Result<()> {
        if cfg.time_conditioning != TimeConditioning::AdaRms {
            return Err(crate::error::Error::Config(
                "time_conditioning: pi05 uses ada_rms".into(),
            ));
        }
        Ok(())
    }
    /// The expert: openpi's `gemma_300m` (1024 wide, 18 layers, 8/1 heads of 256, MLP 4096)
    /// with adaRMS. `full`: SigLIP So400m/14 at 224² with PaliGemma's projector (256 tokens per
    /// camera) and `gemma_2b` (2048 wide, MLP 16384, vocabulary 257152); else a 256-wide
    /// 18-layer Gemma VLM with one K/V head of 256.
    fn bench_model(&self, full: bool) -> super::BenchModel {
        let expert = gemma(GEMMA_300M);
        let (vlm, vocab_size) = if full {
            (gemma(GEMMA_2B), GEMMA_VOCAB)
        } else {
            (gemma((256, 18, 512, 1)), 512)
        };
        super::BenchModel {
            vlm,
            vocab_size,
            expert,
            coupling: Coupling::Joint,
            time_conditioning: TimeConditioning::AdaRms,
            state_token: false,
            suffix_state: false,
            vision: full.then(VisionConfig::pi05),
            cameras: 1,
            stream_chunk: 10,
            max_dim: 32,
            prompt_scale: PromptScale::SqrtWidth,
        }
    }
}

/// openpi's Gemma variants (`gemma.py: get_config`): width, depth, MLP, query heads; every one
/// has one K/V head of 256.
const GEMMA_2B: (usize, usize, usize, usize) = (2048, 18, 16384, 8);
const GEMMA_300M: (usize, usize, usize, usize) = (1024, 18, 4096, 8);
const GEMMA_VOCAB: usize = 257152;

/// A Gemma stack of (width, depth, MLP, query heads).
fn gemma((width, depth, mlp_dim, num_heads): (usize, usize, usize, usize)) -> StackConfig {
    StackConfig {
        width,
        depth,
        num_heads,
        num_kv_heads: 1,
        head_dim: 256,
        mlp_dim,
        activation: Activation::GeluTanh,
        norm: NormStyle::Gemma,
        rms_norm_eps: 1e-6,
        rope_theta: 10_000.0,
        qkv_bias: false,
    }
}

/// openpi's Gemma variants by name, in HF text-config names.
fn gemma_variant(name: &str, path: &Path) -> Result<Value> {
    let (w, depth, mlp, heads) = match name {
        "gemma_2b" => GEMMA_2B,
        "gemma_300m" => GEMMA_300M,
        other => {
            return Err(bad(
                path,
                format!("unknown Gemma variant {other:?} (gemma_2b, gemma_300m)"),
            ))
        }
    };
    let g = gemma((w, depth, mlp, heads));
    Ok(serde_json::json!({
        "hidden_size": g.width, "num_hidden_layers": g.depth, "intermediate_size": g.mlp_dim,
        "num_attention_heads": g.num_heads, "num_key_value_heads": g.num_kv_heads,
        "head_dim": g.head_dim, "vocab_size": GEMMA_VOCAB, "rms_norm_eps": g.rms_norm_eps,
        "rope_theta": g.rope_theta,
    }))
}

fn gemma_stack(hf: &Value, path: &Path) -> Result<StackConfig> {
    Ok(StackConfig {
        width: get_usize(hf, "hidden_size", path)?,
        depth: get_usize(hf, "num_hidden_layers", path)?,
        num_heads: get_usize(hf, "num_attention_heads", path)?,
        num_kv_heads: get_usize(hf, "num_key_value_heads", path)?,
        head_dim: get_usize(hf, "head_dim", path)?,
        mlp_dim: get_usize(hf, "intermediate_size", path)?,
        activation: Activation::GeluTanh,
        norm: NormStyle::Gemma,
        rms_norm_eps: hf_field::<f64>(hf, "rms_norm_eps", path)?.unwrap_or(1e-6) as f32,
        rope_theta: hf_field::<f64>(hf, "rope_theta", path)?.unwrap_or(10000.0) as f32,
        qkv_bias: false,
    })
}

/// A LeRobot `pi05` config.json → the canonical config. The VLM and expert dims come from the
/// named Gemma variants (`paligemma_variant`, `action_expert_variant`), the vision tower is
/// PaliGemma's SigLIP So400m/14 at `image_resolution`; `flashvla.json` `"architecture"`
/// overrides any of them (`vlm`/`expert` in openpi's gemma names, `vision` in SiglipVisionConfig
/// names). π0.5 has no state token: the state reaches the model through the prompt.
pub fn lerobot_pi05(dir: &Path, v: &Value) -> Result<(PolicyConfig, PromptInfo)> {
    let cfg_path = dir.join("config.json");
    let c: Pi05Config = typed(v, &cfg_path)?;
    if c.use_relative_actions {
        return Err(bad(
            &cfg_path,
            "use_relative_actions is not supported (actions relative to the state)",
        ));
    }
    if c.state_cond == Some(true) {
        return Err(bad(
            &cfg_path,
            "state_cond = true (the state added to the time condition) is not supported",
        ));
    }
    let shared = c.shared(c.num_inference_steps);
    let robot = robot_side(dir, &shared)?;
    let fields = Pi05Fields {
        paligemma_variant: &c.paligemma_variant,
        action_expert_variant: &c.action_expert_variant,
        image_resolution: &c.image_resolution,
        tokenizer_max_length: c.tokenizer_max_length,
    };
    pi05_config(dir, &fields, &shared, robot)
}

lerobot_config! {
    /// LeRobot's `PI05Config` (`type: pi05`) and FlashVLA's fine-tune of it (`pi05-flashvla`),
    /// as draccus saves them.
    Pi05Config,
    read {
        paligemma_variant: String,
        action_expert_variant: String,
        image_resolution: Vec<u64>,
        num_inference_steps: usize,
        /// Refused when on; absent means off (the config predates the field).
        #[serde(default)]
        use_relative_actions: bool,
        /// FlashVLA's π0.5: the state added to the time condition (refused when true).
        #[serde(default)]
        state_cond: Option<bool>,
    }
    ignored {
        dtype, gradient_checkpointing, relative_exclude_joints, action_feature_names,
        time_sampling_beta_alpha, time_sampling_beta_beta, time_sampling_offset,
        time_sampling_scale,
    }
}

/// What the π0.5 translation reads beyond the shared fields, from a LeRobot config or an openpi
/// conversion.
struct Pi05Fields<'a> {
    paligemma_variant: &'a str,
    action_expert_variant: &'a str,
    image_resolution: &'a [u64],
    tokenizer_max_length: usize,
}

/// The π0.5 translation shared by LeRobot configs and openpi conversions, the robot side
/// already read.
fn pi05_config(
    dir: &Path,
    f: &Pi05Fields,
    shared: &Shared,
    robot: RobotSide,
) -> Result<(PolicyConfig, PromptInfo)> {
    let cfg_path = dir.join("config.json");
    let arch_path = dir.join("flashvla.json");
    let arch = architecture(dir)?;
    let mut vlm = gemma_variant(f.paligemma_variant, &cfg_path)?;
    let mut ex = gemma_variant(f.action_expert_variant, &cfg_path)?;
    let resolution = f.image_resolution;
    if resolution.len() != 2 || resolution[0] != resolution[1] {
        return Err(bad(
            &cfg_path,
            format!("image_resolution {resolution:?} must be square"),
        ));
    }
    let so400m = VisionConfig::pi05();
    let mut vc = serde_json::json!({
        "hidden_size": so400m.hidden_size, "intermediate_size": so400m.intermediate_size,
        "num_hidden_layers": so400m.num_hidden_layers,
        "num_attention_heads": so400m.num_attention_heads, "patch_size": so400m.patch_size,
        "image_size": resolution[0], "layer_norm_eps": so400m.layer_norm_eps,
    });
    if let Some(a) = &arch {
        if let Some(o) = a.get("vlm") {
            merge_into(&mut vlm, o, &GEMMA_TO_HF, &arch_path, "vlm")?;
        }
        if let Some(o) = a.get("expert") {
            merge_into(&mut ex, o, &GEMMA_TO_HF, &arch_path, "expert")?;
        }
        if let Some(o) = a.get("vision") {
            merge_into(&mut vc, o, &SIGLIP, &arch_path, "vision")?;
        }
    }
    let vlm_stack = gemma_stack(&vlm, &arch_path)?;
    let mut ex_stack = gemma_stack(&ex, &arch_path)?;
    // One RoPE table serves the joint attention: the VLM's.
    ex_stack.rope_theta = vlm_stack.rope_theta;
    let vision = VisionConfig {
        hidden_size: get_usize(&vc, "hidden_size", &arch_path)?,
        intermediate_size: get_usize(&vc, "intermediate_size", &arch_path)?,
        num_hidden_layers: get_usize(&vc, "num_hidden_layers", &arch_path)?,
        num_attention_heads: get_usize(&vc, "num_attention_heads", &arch_path)?,
        patch_size: get_usize(&vc, "patch_size", &arch_path)?,
        image_size: get_usize(&vc, "image_size", &arch_path)?,
        layer_norm_eps: hf_field::<f64>(&vc, "layer_norm_eps", &arch_path)?.unwrap_or(1e-6) as f32,
        tower: crate::config::vision::Tower::Siglip,
        connector: Connector::Linear {
            out_dim: vlm_stack.width,
        },
    };
    if vision.image_size as u64 != resolution[0] {
        return Err(bad(
            &cfg_path,
            format!(
                "image_resolution {} differs from the vision tower's image_size {}",
                resolution[0], vision.image_size
            ),
        ));
    }
    if ex_stack.depth != vlm_stack.depth {
        return Err(bad(
            &cfg_path,
            format!(
                "the expert has {} layers and the VLM {}: π0.5 pairs them one to one",
                ex_stack.depth, vlm_stack.depth
            ),
        ));
    }
    let config = assemble(
        shared,
        &cfg_path,
        robot,
        FamilyParts {
            family: Family::Pi05,
            vocab_size: get_usize(&vlm, "vocab_size", &arch_path)?,
            vlm: vlm_stack,
            expert: ex_stack,
            coupling: Coupling::Joint,
            time_conditioning: TimeConditioning::AdaRms,
            state_token: false,
            vision,
        },
    )?;
    super::validate(&config)?;
    let prompt = PromptInfo {
        tokenizer_max_length: f.tokenizer_max_length,
        vlm_dir: tokenizer_dir(dir),
    };
    Ok((config, prompt))
}

/// openpi's PyTorch conversion (`examples/convert_jax_model_to_pytorch.py`): a small
/// `config.json` (`action_dim` — the padded model dim —, `action_horizon`, `paligemma_variant`,
/// `action_expert_variant`, `precision`), `model.safetensors` in LeRobot's names without the
/// `model.` prefix, and `assets/<robot>/norm_stats.json`. openpi's conventions fill the rest:
/// quantile normalisation, the real dims from the statistics, the state binned into the prompt
/// (`discrete_state_input`), 10 steps, prompts up to 200 tokens, cameras `base_0_rgb`,
/// `left_wrist_0_rgb`, `right_wrist_0_rgb` of which any two may be absent. `flashvla.json` may
/// set `"openpi": {"norm_stats", "cameras", "empty_cameras", "num_steps"}` (and
/// `"architecture"`, as for every layout).
pub fn openpi_pi05(dir: &Path, v: &Value) -> Result<(PolicyConfig, PromptInfo)> {
    let cfg_path = dir.join("config.json");
    let fj = dir.join("flashvla.json");
    let over: Value = if fj.exists() {
        let v: Value = serde_json::from_str(&fsio::read_to_string(&fj, fsio::Kind::ConfigJson)?)
            .map_err(|e| bad(&fj, format!("not JSON: {e}")))?;
        v.get("openpi").cloned().unwrap_or(Value::Null)
    } else {
        Value::Null
    };
    if let Some(o) = over.as_object() {
        for k in o.keys() {
            if !["norm_stats", "cameras", "empty_cameras", "num_steps"].contains(&k.as_str()) {
                return Err(bad(&fj, format!("flashvla.json openpi: unknown key {k:?}")));
            }
        }
    }
    if field(v, "pi05", &cfg_path)? == Some(false) {
        return Err(bad(
            &cfg_path,
            "this is an openpi π0 checkpoint; only π0.5 is supported",
        ));
    }
    if field(v, "discrete_state_input", &cfg_path)? == Some(false) {
        return Err(bad(
            &cfg_path,
            "discrete_state_input = false (a prompt without the state) is not supported",
        ));
    }
    // The statistics: the one assets/*/norm_stats.json, or the one flashvla.json names.
    let stats = match field::<String>(&over, "norm_stats", &fj)?.as_deref() {
        Some(p) => fsio::inside(dir, p, "flashvla.json openpi.norm_stats")?,
        None => {
            let mut found: Vec<PathBuf> = std::fs::read_dir(dir.join("assets"))
                .map(|rd| {
                    rd.flatten()
                        .map(|e| e.path().join("norm_stats.json"))
                        .filter(|p| p.exists())
                        .collect()
                })
                .unwrap_or_default();
            if dir.join("norm_stats.json").exists() {
                found.push(dir.join("norm_stats.json"));
            }
            match found.len() {
                1 => found.pop().expect("one"),
                0 => {
                    return Err(bad(
                        dir,
                        "no assets/<robot>/norm_stats.json: openpi checkpoints carry their statistics there",
                    ))
                }
                _ => {
                    return Err(bad(
                        dir,
                        format!(
                            "several statistics files ({}); name one in flashvla.json: {{\"openpi\": {{\"norm_stats\": \"assets/<robot>/norm_stats.json\"}}}}",
                            found
                                .iter()
                                .map(|p| p.display().to_string())
                                .collect::<Vec<_>>()
                                .join(", ")
                        ),
                    ))
                }
            }
        }
    };
    let norm = processor::load_openpi(&stats, NormMode::Quantiles)?;
    let cameras: Vec<String> = match over["cameras"].as_array() {
        Some(a) => a
            .iter()
            .map(|c| c.as_str().map(str::to_string))
            .collect::<Option<_>>()
            .ok_or_else(|| bad(&fj, "openpi.cameras must be a list of names"))?,
        None => ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]
            .iter()
            .map(|c| format!("observation.images.{c}"))
            .collect(),
    };
    let empty = field(&over, "empty_cameras", &fj)?.unwrap_or(cameras.len().saturating_sub(1));
    let robot = RobotSide {
        action_dim: norm.action.q01.len(),
        state_dim: norm.state.q01.len(),
        cameras,
        empty_cameras: empty,
        state_norm: norm.state,
        action_norm: norm.action,
    };
    let pad = get_usize(v, "action_dim", &cfg_path)?;
    // openpi's images are 224²; a shrunken tower in flashvla.json sets its own size.
    let side = architecture(dir)?
        .and_then(|a| a["vision"]["image_size"].as_u64())
        .unwrap_or(224);
    // openpi's conventions where its small config is silent (`pi0_config.py`: the Gemma
    // variants, 10 steps, prompts up to 200 tokens; the default time-embedding periods).
    let text = |key: &str, default: &str| -> Result<String> {
        Ok(field(v, key, &cfg_path)?.unwrap_or_else(|| default.to_string()))
    };
    let (vlm_variant, expert_variant) = (
        text("paligemma_variant", "gemma_2b")?,
        text("action_expert_variant", "gemma_300m")?,
    );
    let no_features = serde_json::Map::new();
    let shared = Shared {
        kind: "pi05",
        input_features: &no_features,
        output_features: &no_features,
        chunk_size: get_usize(v, "action_horizon", &cfg_path)?,
        max_state_dim: pad,
        max_action_dim: pad,
        num_steps: field::<usize>(&over, "num_steps", &fj)?.unwrap_or(10),
        min_period: 4e-3,
        max_period: 4.0,
        empty_cameras: robot.empty_cameras,
        num_buffer_slots: None,
        cold_start_mode: None,
        chunk_causal: None,
    };
    let fields = Pi05Fields {
        paligemma_variant: &vlm_variant,
        action_expert_variant: &expert_variant,
        image_resolution: &[side, side],
        tokenizer_max_length: field::<usize>(v, "max_token_len", &cfg_path)?.unwrap_or(200),
    };
    pi05_config(dir, &fields, &shared, robot)
}

/// π0.5 names, in every generation a checkpoint may use:
/// - LeRobot's tree (`[model.]paligemma_with_expert.…`; openpi conversions lack `model.`), which
///   is also FlashVLA's newest layout. `state_proj` (π0's state token) is dropped as LeRobot
///   drops it.
/// - FlashVLA's alias era: `model.vlm.…`, `model.action_expert.…`, `model.suffix_embedder.…`,
///   with the VLM embedding possibly as `model.prefix_embedder.lang_embedder` and the decoder
///   layers possibly (also) under the joint layers below.
/// - FlashVLA's single-owner era: joint layers `model.layers.N.self_attn.{vlm,action_expert}_
///   attention.…`, `model.layers.N.mlp.{vlm,action_expert}_mlp.…`, norms `….0.` (VLM) and
///   `….1.` (expert); the rest as in the alias era.
///
/// Several stored names may land on one canonical name (aliases of one tensor); the loader
/// requires them to hold the same values.
pub(super) fn canonical_name(stored: &str) -> Option<String> {
    let n = stored.strip_prefix("model.").unwrap_or(stored);
    if n.starts_with("state_proj.") {
        return Some(format!("unused.{n}"));
    }
    if let Some(inner) = n.strip_prefix("paligemma_with_expert.") {
        return rename(
            inner,
            &[("paligemma.", "@vlm."), ("gemma_expert.", "@expert.")],
            &[],
        )
        .and_then(|x| pi05_backbone(&x));
    }
    if let Some(rest) = n.strip_prefix("layers.") {
        return joint_layer(rest);
    }
    if let Some(rest) = n.strip_prefix("suffix_embedder.") {
        let top = ["action_in_proj.", "time_mlp_in.", "time_mlp_out."];
        return rename(rest, &[], &top);
    }
    if n.starts_with("action_expert.model.embed_tokens.") {
        // The alias era's dead expert embedding (the expert reads no tokens).
        return Some(format!("unused.{n}"));
    }
    let native = rename(
        n,
        &[
            ("vlm.", "@vlm."),
            ("action_expert.", "@expert."),
            ("prefix_embedder.lang_embedder.", "vlm.embed_tokens."),
        ],
        &[],
    );
    if let Some(x) = native {
        return if x.starts_with('@') {
            pi05_backbone(&x)
        } else {
            Some(x)
        };
    }
    let top = [
        "action_in_proj.",
        "action_out_proj.",
        "time_mlp_in.",
        "time_mlp_out.",
    ];
    rename(n, &[], &top)
}

/// `@vlm.` / `@expert.` + a PaliGemma / Gemma module path → canonical.
fn pi05_backbone(x: &str) -> Option<String> {
    rename(
        x,
        &[
            (
                "@vlm.model.vision_tower.vision_model.embeddings.",
                "vision.",
            ),
            (
                "@vlm.model.vision_tower.vision_model.encoder.layers.",
                "vision.layers.",
            ),
            (
                "@vlm.model.vision_tower.vision_model.post_layernorm.",
                "vision.post_layernorm.",
            ),
            (
                "@vlm.model.multi_modal_projector.linear.",
                "vision.connector.",
            ),
            ("@vlm.model.language_model.", "vlm."),
            ("@vlm.lm_head.", "vlm.lm_head."),
            ("@expert.model.layers.", "expert.layers."),
            ("@expert.model.norm.", "expert.norm."),
            ("@expert.lm_head.", "expert.lm_head."),
        ],
        &[],
    )
}

/// A FlashVLA joint layer `N.<rest>` → the VLM's or the expert's layer N.
fn joint_layer(rest: &str) -> Option<String> {
    let (layer, rest) = rest.split_once('.')?;
    layer.parse::<usize>().ok()?;
    let (stack, tail) = if let Some(t) = rest.strip_prefix("self_attn.vlm_attention.") {
        ("vlm", format!("self_attn.{t}"))
    } else if let Some(t) = rest.strip_prefix("self_attn.action_expert_attention.") {
        ("expert", format!("self_attn.{t}"))
    } else if let Some(t) = rest.strip_prefix("mlp.vlm_mlp.") {
        ("vlm", format!("mlp.{t}"))
    } else if let Some(t) = rest.strip_prefix("mlp.action_expert_mlp.") {
        ("expert", format!("mlp.{t}"))
    } else {
        let (norm, t) = rest.split_once('.')?;
        if norm != "input_layernorm" && norm != "post_attention_layernorm" {
            return None;
        }
        match t.split_once('.')? {
            ("0", t) => ("vlm", format!("{norm}.{t}")),
            ("1", t) => ("expert", format!("{norm}.{t}")),
            _ => return None,
        }
    };
    Some(format!("{stack}.layers.{layer}.{tail}"))
}
