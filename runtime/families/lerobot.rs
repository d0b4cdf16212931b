//! What the LeRobot and openpi translations of every family share.
//!
//! A LeRobot policy directory (`config.json` with a `"type"`, `model.safetensors`, processor
//! files) is recognised by its config. Its draccus config is translated into a
//! [`PolicyConfig`] (dims from the VLM's HF config that `vlm_model_name` names, or from a
//! built-in table for the public variants), and every stored tensor name is rewritten to the
//! canonical one by [`super::canonical_name`], so strict coverage checking works unchanged.
//!
//! Supported: LeRobot `smolvla` (cross-attention mode) and `pi05` (also openpi's PyTorch
//! conversions, whose names lack the `model.` prefix), and FlashVLA's streaming fine-tunes of
//! both (`smolvla-flashvla`, `pi05-flashvla`): the same layouts, plus the buffer settings and
//! SmolVLA-FlashVLA's time MLP and FiLM layers.

use super::processor;
pub(super) use super::processor::field;
use crate::config::vision::VisionConfig;
use crate::config::*;
use crate::error::{Error, Result};
use crate::fsio;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// What the translation learnt beyond the model config: how prompts are built.
#[derive(Clone, Debug, Default)]
pub struct PromptInfo {
    /// Longest prompt in tokens.
    pub tokenizer_max_length: usize,
    /// The VLM's name or local directory (where a `tokenizer.json` may be).
    pub vlm_dir: Option<PathBuf>,
}

pub(super) fn bad(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Checkpoint {
        path: path.display().to_string(),
        message: msg.to_string(),
    }
}

pub(super) fn get_usize(v: &Value, key: &str, path: &Path) -> Result<usize> {
    v[key]
        .as_u64()
        .map(|x| x as usize)
        .ok_or_else(|| bad(path, format!("`{key}` is missing or not a count")))
}

/// [`field`] in an HF config, which writes an unset value as `null`.
pub(super) fn hf_field<T: serde::de::DeserializeOwned>(
    v: &Value,
    key: &str,
    path: &Path,
) -> Result<Option<T>> {
    Ok(field::<Option<T>>(v, key, path)?.flatten())
}

pub(super) fn features(v: &Value, kind: &str) -> Vec<(String, Vec<usize>)> {
    let mut out = Vec::new();
    for key in ["input_features", "output_features"] {
        if let Some(m) = v[key].as_object() {
            for (name, spec) in m {
                if spec["type"] == kind {
                    let shape = spec["shape"]
                        .as_array()
                        .map(|a| {
                            a.iter()
                                .filter_map(|x| x.as_u64())
                                .map(|x| x as usize)
                                .collect()
                        })
                        .unwrap_or_default();
                    out.push((name.clone(), shape));
                }
            }
        }
    }
    out
}

/// `<dir>/flashvla.json`'s `"architecture"` object, if the checkpoint carries one.
pub(super) fn architecture(dir: &Path) -> Result<Option<Value>> {
    let f = dir.join("flashvla.json");
    // `exists`, not `is_file`: a FIFO or device there is refused by the read, not ignored.
    if !f.exists() {
        return Ok(None);
    }
    let text = fsio::read_to_string(&f, fsio::Kind::ConfigJson)?;
    let v: Value = serde_json::from_str(&text).map_err(|e| bad(&f, format!("not JSON: {e}")))?;
    match v.get("architecture") {
        Some(a) if a.is_object() => Ok(Some(a.clone())),
        Some(_) => Err(bad(&f, "`architecture` must be an object")),
        None => Ok(None),
    }
}

/// openpi's gemma names (flashvla.json) → HF text-config names.
pub(super) const GEMMA_TO_HF: [(&str, &str); 9] = [
    ("width", "hidden_size"),
    ("depth", "num_hidden_layers"),
    ("mlp_dim", "intermediate_size"),
    ("num_heads", "num_attention_heads"),
    ("num_kv_heads", "num_key_value_heads"),
    ("head_dim", "head_dim"),
    ("vocab_size", "vocab_size"),
    ("rms_norm_eps", "rms_norm_eps"),
    ("rope_theta", "rope_theta"),
];

/// flashvla.json `architecture.vision` keys: HF SiglipVisionConfig names.
pub(super) const SIGLIP: [(&str, &str); 7] = [
    ("hidden_size", "hidden_size"),
    ("intermediate_size", "intermediate_size"),
    ("num_hidden_layers", "num_hidden_layers"),
    ("num_attention_heads", "num_attention_heads"),
    ("patch_size", "patch_size"),
    ("image_size", "image_size"),
    ("layer_norm_eps", "layer_norm_eps"),
];

pub(super) fn merge_into(
    target: &mut Value,
    over: &Value,
    names: &[(&str, &str)],
    path: &Path,
    what: &str,
) -> Result<()> {
    let Some(o) = over.as_object() else {
        return Err(bad(
            path,
            format!("flashvla.json architecture.{what} must be an object"),
        ));
    };
    if !target.is_object() {
        *target = Value::Object(Default::default());
    }
    for (k, val) in o {
        let key = names
            .iter()
            .find(|(from, _)| from == k)
            .map(|(_, to)| *to)
            .ok_or_else(|| {
                bad(
                    path,
                    format!("flashvla.json architecture.{what}: unknown key {k:?}"),
                )
            })?;
        target[key] = val.clone();
    }
    Ok(())
}

/// The robot-facing part every LeRobot config shares: real state/action dims, cameras (in the
/// config's order, which is the prefix order), the normalisation from the processor files.
pub(super) struct RobotSide {
    pub(super) action_dim: usize,
    pub(super) state_dim: usize,
    pub(super) cameras: Vec<String>,
    pub(super) empty_cameras: usize,
    pub(super) state_norm: NormStats,
    pub(super) action_norm: NormStats,
}

/// What differs between the families' translations; [`assemble`] adds the shared rest.
pub(super) struct FamilyParts {
    pub(super) family: Family,
    pub(super) vlm: StackConfig,
    pub(super) vocab_size: usize,
    pub(super) expert: StackConfig,
    pub(super) coupling: Coupling,
    pub(super) time_conditioning: TimeConditioning,
    pub(super) state_token: bool,
    pub(super) vision: VisionConfig,
    /// The config key of the isolated decoder's step count.
    pub(super) steps_key: &'static str,
}

/// The canonical config from a family's parts and the LeRobot fields every family shares:
/// padded dims, chunk size and steps, FlashVLA's stream settings, time-embedding periods.
pub(super) fn assemble(
    v: &Value,
    cfg_path: &Path,
    robot: RobotSide,
    f: FamilyParts,
) -> Result<PolicyConfig> {
    let chunk = get_usize(v, "chunk_size", cfg_path)?;
    let streaming = flashvla_stream(v, cfg_path)?;
    Ok(PolicyConfig {
        family: f.family,
        vlm: f.vlm,
        vocab_size: f.vocab_size,
        expert: f.expert,
        coupling: f.coupling,
        time_conditioning: f.time_conditioning,
        action_dim: robot.action_dim,
        state_dim: robot.state_dim,
        max_action_dim: get_usize(v, "max_action_dim", cfg_path)?,
        max_state_dim: get_usize(v, "max_state_dim", cfg_path)?,
        state_token: f.state_token,
        streaming: streaming.is_some(),
        stream: streaming
            .as_ref()
            .map(|s| s.0.clone())
            .unwrap_or(StreamConfig {
                chunk_size: chunk,
                num_slots: 2,
                chunk_causal: true,
            }),
        isolated: IsolatedConfig {
            chunk_size: chunk,
            num_steps: get_usize(v, f.steps_key, cfg_path)?,
        },
        cold_start: streaming.as_ref().map_or(ColdStartHold::ZeroDelta, |s| s.1),
        action_norm: robot.action_norm,
        state_norm: robot.state_norm,
        min_period: field(v, "min_period", cfg_path)?.unwrap_or(4e-3),
        max_period: field(v, "max_period", cfg_path)?.unwrap_or(4.0),
        vision: Some(f.vision),
        cameras: robot.cameras,
        empty_cameras: robot.empty_cameras,
    })
}

pub(super) fn is_placeholder_camera(name: &str) -> bool {
    name.strip_prefix("observation.images.empty_camera_")
        .is_some_and(|i| !i.is_empty() && i.bytes().all(|b| b.is_ascii_digit()))
}

pub(super) fn robot_side(dir: &Path, v: &Value) -> Result<RobotSide> {
    let cfg_path = dir.join("config.json");
    let dim = |kind: &str| -> Result<usize> {
        features(v, kind)
            .first()
            .and_then(|(_, s)| s.first().copied())
            .ok_or_else(|| bad(&cfg_path, format!("no {kind} feature in the config")))
    };
    let (state_norm, action_norm) = match processor::load_lerobot(dir)? {
        Some(n) => (n.state, n.action),
        None => (NormStats::identity(), NormStats::identity()),
    };
    Ok(RobotSide {
        action_dim: dim("ACTION")?,
        state_dim: dim("STATE")?,
        // LeRobot lists `empty_cameras` placeholders (`…empty_camera_<i>`) among the features;
        // they are never sent and add no tokens, so they are not cameras here.
        cameras: features(v, "VISUAL")
            .into_iter()
            .map(|(n, _)| n)
            .filter(|n| !is_placeholder_camera(n))
            .collect(),
        empty_cameras: field(v, "empty_cameras", &cfg_path)?.unwrap_or(0),
        state_norm,
        action_norm,
    })
}

/// FlashVLA's streaming settings from a `*-flashvla` config: `num_buffer_slots` N (chunk size C
/// is `chunk_size`), `cold_start_mode`, and `chunk_causal` (flashvla's own field: false for a
/// checkpoint fine-tuned with block-diagonal attention between chunks, the causal-mask ablation;
/// absent means chunk-wise causal, as FlashVLA trains). `None` for stock checkpoints.
pub(super) fn flashvla_stream(
    v: &Value,
    path: &Path,
) -> Result<Option<(StreamConfig, ColdStartHold)>> {
    let kind = v["type"].as_str().unwrap_or("");
    if !kind.ends_with("-flashvla") {
        return Ok(None);
    }
    let slots = field(v, "num_buffer_slots", path)?.unwrap_or(5);
    let cold_mode: Option<String> = field(v, "cold_start_mode", path)?;
    let cold = match cold_mode.as_deref().unwrap_or("zero_delta") {
        "zero_delta" => ColdStartHold::ZeroDelta,
        "current_state" => ColdStartHold::CurrentState,
        other => {
            return Err(bad(
                path,
                format!("cold_start_mode {other:?} is not one of zero_delta, current_state"),
            ))
        }
    };
    let chunk_causal = field(v, "chunk_causal", path)?.unwrap_or(true);
    let stream = StreamConfig {
        chunk_size: get_usize(v, "chunk_size", path)?,
        num_slots: slots,
        chunk_causal,
    };
    Ok(Some((stream, cold)))
}

/// The tokenizer the preprocessor names (`tokenizer_processor.tokenizer_name`), if any, as a
/// directory inside the checkpoint that may hold its `tokenizer.json` (a hub name such as
/// `google/paligemma-3b-pt-224` is looked for there too). A name leading out of the checkpoint
/// is ignored with a warning: `--tokenizer` names one outside.
pub(super) fn tokenizer_dir(dir: &Path) -> Option<PathBuf> {
    let f = std::fs::read_dir(dir).ok()?.flatten().find(|e| {
        let n = e.file_name().to_string_lossy().to_string();
        n.starts_with("policy_preprocessor") && n.ends_with(".json")
    })?;
    let text = fsio::read_to_string(&f.path(), fsio::Kind::ProcessorJson).ok()?;
    let v: Value = serde_json::from_str(&text).ok()?;
    let name = v["steps"]
        .as_array()?
        .iter()
        .find(|s| s["registry_name"] == "tokenizer_processor")?["config"]["tokenizer_name"]
        .as_str()?;
    fsio::inside(dir, name, "tokenizer_name")
        .map_err(|e| tracing::warn!("{e}"))
        .ok()
}

pub(super) fn rename(n: &str, rules: &[(&str, &str)], top: &[&str]) -> Option<String> {
    for (from, to) in rules {
        if let Some(rest) = n.strip_prefix(from) {
            return Some(format!("{to}{rest}"));
        }
    }
    top.iter().any(|p| n.starts_with(p)).then(|| n.to_string())
}
