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

pub(super) fn features(c: &Shared, kind: &str, path: &Path) -> Result<Vec<(String, Vec<usize>)>> {
    features_of([c.input_features, c.output_features], kind, path)
}

/// [`features`] of a config's `input_features` and `output_features` maps.
pub(super) fn features_of(
    [inputs, outputs]: [&serde_json::Map<String, Value>; 2],
    kind: &str,
    path: &Path,
) -> Result<Vec<(String, Vec<usize>)>> {
    let mut out = Vec::new();
    for (key, map) in [("input_features", inputs), ("output_features", outputs)] {
        for (name, spec) in map {
            let f: Feature = serde_json::from_value(spec.clone())
                .map_err(|e| bad(path, format!("{key}.{name}: {e}")))?;
            if f.kind == kind {
                out.push((name.clone(), f.shape));
            }
        }
    }
    Ok(out)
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
}

/// The canonical config from a family's parts and the LeRobot fields every family shares:
/// padded dims, chunk size and steps, FlashVLA's stream settings, time-embedding periods.
pub(super) fn assemble(
    c: &Shared,
    cfg_path: &Path,
    robot: RobotSide,
    f: FamilyParts,
) -> Result<PolicyConfig> {
    let chunk = c.chunk_size;
    let streaming = flashvla_stream(c, cfg_path)?;
    Ok(PolicyConfig {
        family: f.family,
        vlm: f.vlm,
        vocab_size: f.vocab_size,
        expert: f.expert,
        coupling: f.coupling,
        time_conditioning: f.time_conditioning,
        action_dim: robot.action_dim,
        state_dim: robot.state_dim,
        max_action_dim: c.max_action_dim,
        max_state_dim: c.max_state_dim,
        state_token: f.state_token,
        suffix_state: false,
        prompt_scale: PromptScale::SqrtWidth,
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
            num_steps: c.num_steps,
            bf16_times: false,
        },
        cold_start: streaming.as_ref().map_or(ColdStartHold::ZeroDelta, |s| s.1),
        action_norm: robot.action_norm,
        state_norm: robot.state_norm,
        min_period: c.min_period,
        max_period: c.max_period,
        vision: Some(f.vision),
        cameras: robot.cameras,
        empty_cameras: robot.empty_cameras,
    })
}

/// The length of the first of `features` (a config's `kind` features).
pub(super) fn first_dim(
    features: &[(String, Vec<usize>)],
    kind: &str,
    path: &Path,
) -> Result<usize> {
    features
        .first()
        .and_then(|(_, s)| s.first().copied())
        .ok_or_else(|| bad(path, format!("no {kind} feature in the config")))
}

/// FlashVLA's `cold_start_mode`.
pub(super) fn cold_start_mode(mode: &str, path: &Path) -> Result<ColdStartHold> {
    match mode {
        "zero_delta" => Ok(ColdStartHold::ZeroDelta),
        "current_state" => Ok(ColdStartHold::CurrentState),
        other => Err(bad(
            path,
            format!("cold_start_mode {other:?} is not one of zero_delta, current_state"),
        )),
    }
}

pub(super) fn is_placeholder_camera(name: &str) -> bool {
    name.strip_prefix("observation.images.empty_camera_")
        .is_some_and(|i| !i.is_empty() && i.bytes().all(|b| b.is_ascii_digit()))
}

pub(super) fn robot_side(dir: &Path, c: &Shared) -> Result<RobotSide> {
    let cfg_path = dir.join("config.json");
    let dim = |kind: &str| first_dim(&features(c, kind, &cfg_path)?, kind, &cfg_path);
    let (state_norm, action_norm) = match processor::load_lerobot(dir)? {
        Some(n) => (n.state, n.action),
        None => (NormStats::identity(), NormStats::identity()),
    };
    Ok(RobotSide {
        action_dim: dim("ACTION")?,
        state_dim: dim("STATE")?,
        // LeRobot lists `empty_cameras` placeholders (`…empty_camera_<i>`) among the features;
        // they are never sent and add no tokens, so they are not cameras here.
        cameras: features(c, "VISUAL", &cfg_path)?
            .into_iter()
            .map(|(n, _)| n)
            .filter(|n| !is_placeholder_camera(n))
            .collect(),
        empty_cameras: c.empty_cameras,
        state_norm,
        action_norm,
    })
}

/// FlashVLA's streaming settings from a `*-flashvla` config: `num_buffer_slots` N (chunk size C
/// is `chunk_size`) and `cold_start_mode`, both required, and `chunk_causal` (flashvla's own
/// field: false for a checkpoint fine-tuned with block-diagonal attention between chunks, the
/// causal-mask ablation; FlashVLA's released configs lack it and all train chunk-wise causal).
/// `None` for stock checkpoints, which must not carry the streaming fields.
pub(super) fn flashvla_stream(
    c: &Shared,
    path: &Path,
) -> Result<Option<(StreamConfig, ColdStartHold)>> {
    if !c.kind.ends_with("-flashvla") {
        if c.num_buffer_slots.is_some() || c.cold_start_mode.is_some() {
            return Err(bad(
                path,
                format!(
                    "type {:?} is a stock policy but the config has FlashVLA's num_buffer_slots / \
                     cold_start_mode: a streaming fine-tune's type is `{}-flashvla`",
                    c.kind, c.kind
                ),
            ));
        }
        return Ok(None);
    }
    let need = |name: &str| bad(path, format!("type {:?} needs `{name}`", c.kind));
    let slots = c.num_buffer_slots.ok_or_else(|| need("num_buffer_slots"))?;
    let cold = cold_start_mode(
        c.cold_start_mode.ok_or_else(|| need("cold_start_mode"))?,
        path,
    )?;
    let stream = StreamConfig {
        chunk_size: c.chunk_size,
        num_slots: slots,
        chunk_causal: c.chunk_causal.unwrap_or(true),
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

/// One `input_features` / `output_features` entry.
#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct Feature {
    #[serde(rename = "type")]
    pub(super) kind: String,
    pub(super) shape: Vec<usize>,
}

/// The fields every family's LeRobot config carries that the shared translation reads.
pub(super) struct Shared<'a> {
    pub(super) kind: &'a str,
    pub(super) input_features: &'a serde_json::Map<String, Value>,
    pub(super) output_features: &'a serde_json::Map<String, Value>,
    pub(super) chunk_size: usize,
    pub(super) max_state_dim: usize,
    pub(super) max_action_dim: usize,
    pub(super) num_steps: usize,
    pub(super) min_period: f64,
    pub(super) max_period: f64,
    pub(super) empty_cameras: usize,
    pub(super) num_buffer_slots: Option<usize>,
    pub(super) cold_start_mode: Option<&'a str>,
    pub(super) chunk_causal: Option<bool>,
}

/// `v` as the typed config `T`; a missing, unknown or mistyped field is an error that names it.
pub(super) fn typed<T: serde::de::DeserializeOwned>(v: &Value, path: &Path) -> Result<T> {
    serde_path_to_error::deserialize(v).map_err(|e| {
        let at = e.path().to_string();
        let inner = e.into_inner();
        if at == "." {
            bad(path, inner)
        } else {
            // `key`.rest: the top-level key as the config spells it, then where in it.
            let cut = at.find(['.', '[']).unwrap_or(at.len());
            bad(path, format!("`{}`{}: {inner}", &at[..cut], &at[cut..]))
        }
    })
}

/// A field that must be present but may be `null` (`T | None` in LeRobot's dataclasses).
pub(super) fn nullable<'de, D, T>(d: D) -> std::result::Result<Option<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::Deserialize<'de>,
{
    <Option<T> as serde::Deserialize>::deserialize(d)
}

/// Declares a family's LeRobot config: the fields every LeRobot policy config carries, the
/// family's own (`read`: the translation uses them, so they are required), and the ones it
/// knowingly ignores (`ignored`: training, hub and runtime settings, accepted when present). Any
/// other field is refused by name: a field flashvla does not know may change the model.
macro_rules! lerobot_config {
    (
        $(#[$m:meta])* $name:ident,
        read { $($(#[$fm:meta])* $f:ident : $t:ty,)* }
        ignored { $($ig:ident),* $(,)? }
    ) => {
        $(#[$m])*
        #[derive(serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        pub(super) struct $name {
            #[serde(rename = "type")]
            pub(super) kind: String,
            pub(super) input_features: serde_json::Map<String, serde_json::Value>,
            pub(super) output_features: serde_json::Map<String, serde_json::Value>,
            pub(super) chunk_size: usize,
            pub(super) max_state_dim: usize,
            pub(super) max_action_dim: usize,
            pub(super) min_period: f64,
            pub(super) max_period: f64,
            pub(super) empty_cameras: usize,
            pub(super) tokenizer_max_length: usize,
            /// FlashVLA's streaming fine-tunes (`*-flashvla`) only; required there.
            #[serde(default)]
            pub(super) num_buffer_slots: Option<usize>,
            #[serde(default)]
            pub(super) cold_start_mode: Option<String>,
            #[serde(default)]
            pub(super) chunk_causal: Option<bool>,
            $($(#[$fm])* pub(super) $f: $t,)*
            $(
                #[serde(default)]
                #[allow(dead_code)]
                $ig: Option<serde::de::IgnoredAny>,
            )*
            // LeRobot's `PreTrainedConfig`, optimiser and scheduler presets: nothing here
            // changes the model's arithmetic.
            #[serde(default)]
            #[allow(dead_code)]
            n_obs_steps: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            normalization_mapping: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            device: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            use_amp: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            use_peft: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            push_to_hub: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            repo_id: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            private: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            tags: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            license: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            pretrained_path: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            pretrained_revision: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            n_action_steps: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            optimizer_lr: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            optimizer_betas: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            optimizer_eps: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            optimizer_weight_decay: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            optimizer_grad_clip_norm: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            scheduler_warmup_steps: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            scheduler_decay_steps: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            scheduler_decay_lr: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            rtc_config: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            compile_model: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            compile_mode: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            freeze_vision_encoder: Option<serde::de::IgnoredAny>,
            #[serde(default)]
            #[allow(dead_code)]
            train_expert_only: Option<serde::de::IgnoredAny>,
        }

        impl $name {
            /// The shared fields, with the family's step count.
            pub(super) fn shared(&self, num_steps: usize) -> $crate::families::lerobot::Shared<'_> {
                $crate::families::lerobot::Shared {
                    kind: &self.kind,
                    input_features: &self.input_features,
                    output_features: &self.output_features,
                    chunk_size: self.chunk_size,
                    max_state_dim: self.max_state_dim,
                    max_action_dim: self.max_action_dim,
                    num_steps,
                    min_period: self.min_period,
                    max_period: self.max_period,
                    empty_cameras: self.empty_cameras,
                    num_buffer_slots: self.num_buffer_slots,
                    cold_start_mode: self.cold_start_mode.as_deref(),
                    chunk_causal: self.chunk_causal,
                }
            }
        }
    };
}
pub(super) use lerobot_config;

pub(super) fn rename(n: &str, rules: &[(&str, &str)], top: &[&str]) -> Option<String> {
    for (from, to) in rules {
        if let Some(rest) = n.strip_prefix(from) {
            return Some(format!("{to}{rest}"));
        }
    }
    top.iter().any(|p| n.starts_with(p)).then(|| n.to_string())
}
