//! Checkpoint layouts other than flashvla's canonical one, mapped onto the canonical schema.
//!
//! A LeRobot policy directory (`config.json` with a `"type"`, `model.safetensors`, processor
//! files) is recognised by its config. Its draccus config is translated into a
//! [`PolicyConfig`] (dims from the VLM's HF config that `vlm_model_name` names, or from a
//! built-in table for the public variants), and every stored tensor name is rewritten to the
//! canonical one by [`canonical_name`], so strict coverage checking works unchanged.
//!
//! Supported: LeRobot `smolvla` (cross-attention mode) and `pi05` (also openpi's PyTorch
//! conversions, whose names lack the `model.` prefix), and FlashVLA's streaming fine-tunes of
//! both (`smolvla-flashvla`, `pi05-flashvla`): the same layouts, plus the buffer settings and
//! SmolVLA-FlashVLA's time MLP and FiLM layers.

use super::config::*;
use super::processor;
use super::vision::{Connector, VisionConfig};
use crate::error::{Error, Result};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// What the translation learnt beyond the model config: how prompts are built.
#[derive(Clone, Debug, Default)]
pub struct PromptInfo {
    pub tokenizer_max_length: usize,
    /// The VLM's name or local directory (where a `tokenizer.json` may be).
    pub vlm_dir: Option<PathBuf>,
}

fn bad(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Checkpoint {
        path: path.display().to_string(),
        message: msg.to_string(),
    }
}

fn get_usize(v: &Value, key: &str, path: &Path) -> Result<usize> {
    v[key]
        .as_u64()
        .map(|x| x as usize)
        .ok_or_else(|| bad(path, format!("`{key}` is missing or not a count")))
}

/// `int(2·w/3)·4` rounded up to a multiple of 256: LeRobot's expert MLP size. Saturating: the
/// width is not validated yet, and a huge one must fail validation, not overflow here.
fn smolvla_expert_mlp(width: usize) -> usize {
    let h = 4usize.saturating_mul(width.saturating_mul(2) / 3);
    h.div_ceil(256).saturating_mul(256)
}

/// The SmolVLM2 text and vision dims: from `<dir>/config.json` (HF SmolVLM/Idefics3), or the
/// built-in table for the public model.
fn smolvlm_config(ckpt: &Path, name: &str) -> Result<(Value, Option<PathBuf>)> {
    let candidates = [ckpt.join(name), PathBuf::from(name)];
    for d in &candidates {
        let f = d.join("config.json");
        if f.is_file() {
            let text = std::fs::read_to_string(&f)?;
            let v: Value =
                serde_json::from_str(&text).map_err(|e| bad(&f, format!("not JSON: {e}")))?;
            return Ok((v, Some(d.clone())));
        }
    }
    if name == "HuggingFaceTB/SmolVLM2-500M-Video-Instruct" {
        let v = serde_json::json!({
            "scale_factor": 4,
            "text_config": {"hidden_size": 960, "intermediate_size": 2560, "num_hidden_layers": 32,
                "num_attention_heads": 15, "num_key_value_heads": 5, "head_dim": 64,
                "vocab_size": 49280, "rms_norm_eps": 1e-5},
            "vision_config": {"hidden_size": 768, "intermediate_size": 3072, "num_hidden_layers": 12,
                "num_attention_heads": 12, "patch_size": 16, "image_size": 512},
        });
        return Ok((v, None));
    }
    Err(bad(
        ckpt,
        format!(
            "vlm_model_name {name:?} is neither a built-in variant nor a local directory with an HF \
             config.json (looked in {} and {}); put the VLM's config.json there",
            candidates[0].display(),
            candidates[1].display()
        ),
    ))
}

fn features(v: &Value, kind: &str) -> Vec<(String, Vec<usize>)> {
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
fn architecture(dir: &Path) -> Result<Option<Value>> {
    let f = dir.join("flashvla.json");
    if !f.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&f)?;
    let v: Value = serde_json::from_str(&text).map_err(|e| bad(&f, format!("not JSON: {e}")))?;
    match v.get("architecture") {
        Some(a) if a.is_object() => Ok(Some(a.clone())),
        Some(_) => Err(bad(&f, "`architecture` must be an object")),
        None => Ok(None),
    }
}

/// openpi's gemma names (flashvla.json) → HF text-config names.
const GEMMA_TO_HF: [(&str, &str); 9] = [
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
const SIGLIP: [(&str, &str); 7] = [
    ("hidden_size", "hidden_size"),
    ("intermediate_size", "intermediate_size"),
    ("num_hidden_layers", "num_hidden_layers"),
    ("num_attention_heads", "num_attention_heads"),
    ("patch_size", "patch_size"),
    ("image_size", "image_size"),
    ("layer_norm_eps", "layer_norm_eps"),
];

fn merge_into(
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

/// A LeRobot `smolvla` config.json → the canonical config. Dims come from the VLM's HF config
/// (`vlm_model_name`: a local directory, or the built-in SmolVLM2 table), completed or
/// overridden by the checkpoint's `flashvla.json` `"architecture"` (`vlm` and `expert` in
/// openpi's gemma names, `vision` in HF SiglipVisionConfig names).
pub fn lerobot_smolvla(dir: &Path, v: &Value) -> Result<(PolicyConfig, PromptInfo)> {
    let cfg_path = dir.join("config.json");
    let arch_path = dir.join("flashvla.json");
    let name = v["vlm_model_name"]
        .as_str()
        .unwrap_or("HuggingFaceTB/SmolVLM2-500M-Video-Instruct");
    let arch = architecture(dir)?;
    let (mut vlm, vlm_dir) = match (smolvlm_config(dir, name), &arch) {
        (Ok(x), _) => x,
        (Err(_), Some(_)) => (serde_json::json!({}), None),
        (Err(e), None) => return Err(e),
    };
    if let Some(a) = &arch {
        if let Some(o) = a.get("vlm") {
            merge_into(&mut vlm["text_config"], o, &GEMMA_TO_HF, &arch_path, "vlm")?;
        }
        if let Some(o) = a.get("vision") {
            // SmolVLM keeps its pixel-shuffle factor beside the vision config.
            let mut o = o.clone();
            if let Some(sf) = o.as_object_mut().and_then(|m| m.remove("scale_factor")) {
                vlm["scale_factor"] = sf;
            }
            merge_into(&mut vlm["vision_config"], &o, &SIGLIP, &arch_path, "vision")?;
        }
    }
    let tc = &vlm["text_config"];
    let vc = &vlm["vision_config"];
    let width = get_usize(tc, "hidden_size", &cfg_path)?;
    let heads = get_usize(tc, "num_attention_heads", &cfg_path)?;
    if heads == 0 {
        return Err(bad(&cfg_path, "`num_attention_heads` must be positive"));
    }
    let head_dim = tc["head_dim"]
        .as_u64()
        .map(|x| x as usize)
        .unwrap_or(width / heads);
    let kv = tc["num_key_value_heads"]
        .as_u64()
        .map(|x| x as usize)
        .unwrap_or(heads);
    let total_layers = get_usize(tc, "num_hidden_layers", &cfg_path)?;
    let vlm_layers = match v["num_vlm_layers"].as_i64() {
        Some(n) if n > 0 => n as usize,
        _ => total_layers,
    };
    if let Some(n) = v["num_expert_layers"].as_i64() {
        if n > 0 && n as usize != vlm_layers {
            return Err(bad(
                &cfg_path,
                format!("num_expert_layers = {n} differs from num_vlm_layers = {vlm_layers}; only one expert layer per VLM layer is supported"),
            ));
        }
    }
    let mode = v["attention_mode"].as_str().unwrap_or("cross_attn");
    if mode != "cross_attn" {
        return Err(bad(
            &cfg_path,
            format!("attention_mode {mode:?} is not supported (cross_attn only)"),
        ));
    }
    let every = v["self_attn_every_n_layers"].as_i64().unwrap_or(2).max(1) as usize;
    let mult = v["expert_width_multiplier"].as_f64().unwrap_or(0.75);
    let ex_width = (width as f64 * mult) as usize;
    // LeRobot applies its own RoPE with base 10 000 to both stacks, whatever the VLM config says.
    let stack = |w: usize, mlp: usize| StackConfig {
        width: w,
        depth: vlm_layers,
        num_heads: heads,
        num_kv_heads: kv,
        head_dim,
        mlp_dim: mlp,
        activation: Activation::Silu,
        norm: NormStyle::Llama,
        rms_norm_eps: tc["rms_norm_eps"].as_f64().unwrap_or(1e-5) as f32,
        rope_theta: 10000.0,
    };
    let image = v["resize_imgs_with_padding"]
        .as_array()
        .and_then(|a| a.first())
        .and_then(|x| x.as_u64())
        .map(|x| x as usize);
    let vision = VisionConfig {
        hidden_size: get_usize(vc, "hidden_size", &cfg_path)?,
        intermediate_size: get_usize(vc, "intermediate_size", &cfg_path)?,
        num_hidden_layers: get_usize(vc, "num_hidden_layers", &cfg_path)?,
        num_attention_heads: get_usize(vc, "num_attention_heads", &cfg_path)?,
        patch_size: get_usize(vc, "patch_size", &cfg_path)?,
        image_size: get_usize(vc, "image_size", &cfg_path)?,
        layer_norm_eps: vc["layer_norm_eps"].as_f64().unwrap_or(1e-6) as f32,
        connector: Connector::PixelShuffle {
            scale: vlm["scale_factor"].as_u64().unwrap_or(4) as usize,
            out_dim: width,
        },
    };
    if let Some(s) = image {
        if s != vision.image_size {
            return Err(bad(
                &cfg_path,
                format!(
                    "resize_imgs_with_padding {s} differs from the vision tower's image_size {}",
                    vision.image_size
                ),
            ));
        }
    }
    let robot = robot_side(dir, v)?;
    // FlashVLA's SmolVLA adds a time MLP and FiLM in every expert norm.
    let time_conditioning = if v["use_adarms_time_cond"].as_bool() == Some(true) {
        TimeConditioning::ConcatFilm
    } else {
        TimeConditioning::Concat
    };
    let mut config = assemble(
        v,
        &cfg_path,
        robot,
        FamilyParts {
            family: Family::Smolvla,
            vlm: stack(width, get_usize(tc, "intermediate_size", &cfg_path)?),
            vocab_size: get_usize(tc, "vocab_size", &cfg_path)?,
            expert: stack(ex_width, smolvla_expert_mlp(ex_width)),
            coupling: Coupling::Cross {
                self_attn_every_n: every,
            },
            time_conditioning,
            state_token: true,
            vision,
            steps_key: "num_steps",
        },
    )?;
    if let Some(o) = arch.as_ref().and_then(|a| a.get("expert")) {
        let mut e = serde_json::json!({});
        merge_into(&mut e, o, &GEMMA_TO_HF, &arch_path, "expert")?;
        let x = &mut config.expert;
        let set = |f: &mut usize, k: &str| {
            if let Some(n) = e[k].as_u64() {
                *f = n as usize;
            }
        };
        set(&mut x.width, "hidden_size");
        set(&mut x.depth, "num_hidden_layers");
        set(&mut x.mlp_dim, "intermediate_size");
        set(&mut x.num_heads, "num_attention_heads");
        set(&mut x.num_kv_heads, "num_key_value_heads");
        set(&mut x.head_dim, "head_dim");
        if let Some(f) = e["rms_norm_eps"].as_f64() {
            x.rms_norm_eps = f as f32;
        }
    }
    if let Some(t) = arch
        .as_ref()
        .and_then(|a| a.get("vlm"))
        .and_then(|o| o.get("rope_theta"))
        .and_then(|t| t.as_f64())
    {
        config.vlm.rope_theta = t as f32;
        config.expert.rope_theta = t as f32;
    }
    config.validate()?;
    let prompt = PromptInfo {
        tokenizer_max_length: v["tokenizer_max_length"].as_u64().unwrap_or(48) as usize,
        vlm_dir,
    };
    Ok((config, prompt))
}

/// openpi's Gemma variants (`gemma.py: get_config`), in HF text-config names.
fn gemma_variant(name: &str, path: &Path) -> Result<Value> {
    let (w, depth, mlp) = match name {
        "gemma_2b" => (2048, 18, 16384),
        "gemma_300m" => (1024, 18, 4096),
        other => {
            return Err(bad(
                path,
                format!("unknown Gemma variant {other:?} (gemma_2b, gemma_300m)"),
            ))
        }
    };
    Ok(serde_json::json!({
        "hidden_size": w, "num_hidden_layers": depth, "intermediate_size": mlp,
        "num_attention_heads": 8, "num_key_value_heads": 1, "head_dim": 256,
        "vocab_size": 257152, "rms_norm_eps": 1e-6, "rope_theta": 10000.0,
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
        rms_norm_eps: hf["rms_norm_eps"].as_f64().unwrap_or(1e-6) as f32,
        rope_theta: hf["rope_theta"].as_f64().unwrap_or(10000.0) as f32,
    })
}

/// The robot-facing part every LeRobot config shares: real state/action dims, cameras (in the
/// config's order, which is the prefix order), the normalisation from the processor files.
struct RobotSide {
    action_dim: usize,
    state_dim: usize,
    cameras: Vec<String>,
    empty_cameras: usize,
    state_norm: NormStats,
    action_norm: NormStats,
}

/// What differs between the families' translations; [`assemble`] adds the shared rest.
struct FamilyParts {
    family: Family,
    vlm: StackConfig,
    vocab_size: usize,
    expert: StackConfig,
    coupling: Coupling,
    time_conditioning: TimeConditioning,
    state_token: bool,
    vision: VisionConfig,
    /// The config key of the isolated decoder's step count.
    steps_key: &'static str,
}

/// The canonical config from a family's parts and the LeRobot fields every family shares:
/// padded dims, chunk size and steps, FlashVLA's stream settings, time-embedding periods.
fn assemble(v: &Value, cfg_path: &Path, robot: RobotSide, f: FamilyParts) -> Result<PolicyConfig> {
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
        min_period: v["min_period"].as_f64().unwrap_or(4e-3),
        max_period: v["max_period"].as_f64().unwrap_or(4.0),
        vision: Some(f.vision),
        cameras: robot.cameras,
        empty_cameras: robot.empty_cameras,
    })
}

fn is_placeholder_camera(name: &str) -> bool {
    name.strip_prefix("observation.images.empty_camera_")
        .is_some_and(|i| !i.is_empty() && i.bytes().all(|b| b.is_ascii_digit()))
}

fn robot_side(dir: &Path, v: &Value) -> Result<RobotSide> {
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
        empty_cameras: v["empty_cameras"].as_u64().unwrap_or(0) as usize,
        state_norm,
        action_norm,
    })
}

/// FlashVLA's streaming settings from a `*-flashvla` config: `num_buffer_slots` N (chunk size C
/// is `chunk_size`), `cold_start_mode`, and `chunk_causal` (flashvla's own field: false for a
/// checkpoint fine-tuned with block-diagonal attention between chunks, the causal-mask ablation;
/// absent means chunk-wise causal, as FlashVLA trains). `None` for stock checkpoints.
fn flashvla_stream(v: &Value, path: &Path) -> Result<Option<(StreamConfig, ColdStartHold)>> {
    let kind = v["type"].as_str().unwrap_or("");
    if !kind.ends_with("-flashvla") {
        return Ok(None);
    }
    let slots = v["num_buffer_slots"].as_u64().unwrap_or(5) as usize;
    let cold = match v["cold_start_mode"].as_str().unwrap_or("zero_delta") {
        "zero_delta" => ColdStartHold::ZeroDelta,
        "current_state" => ColdStartHold::CurrentState,
        other => {
            return Err(bad(
                path,
                format!("cold_start_mode {other:?} is not one of zero_delta, current_state"),
            ))
        }
    };
    let chunk_causal = match &v["chunk_causal"] {
        Value::Null => true,
        Value::Bool(b) => *b,
        other => {
            return Err(bad(
                path,
                format!("chunk_causal must be true or false, not {other}"),
            ))
        }
    };
    let stream = StreamConfig {
        chunk_size: get_usize(v, "chunk_size", path)?,
        num_slots: slots,
        chunk_causal,
    };
    Ok(Some((stream, cold)))
}

/// A LeRobot `pi05` config.json → the canonical config. The VLM and expert dims come from the
/// named Gemma variants (`paligemma_variant`, `action_expert_variant`), the vision tower is
/// PaliGemma's SigLIP So400m/14 at `image_resolution`; `flashvla.json` `"architecture"`
/// overrides any of them (`vlm`/`expert` in openpi's gemma names, `vision` in SiglipVisionConfig
/// names). π0.5 has no state token: the state reaches the model through the prompt.
pub fn lerobot_pi05(dir: &Path, v: &Value) -> Result<(PolicyConfig, PromptInfo)> {
    pi05_config(dir, v, robot_side(dir, v)?)
}

/// The π0.5 translation shared by LeRobot configs and openpi conversions: `v` in LeRobot's
/// names, the robot side already read.
fn pi05_config(dir: &Path, v: &Value, robot: RobotSide) -> Result<(PolicyConfig, PromptInfo)> {
    let cfg_path = dir.join("config.json");
    let arch_path = dir.join("flashvla.json");
    let arch = architecture(dir)?;
    let variant =
        |key: &str, default: &str| gemma_variant(v[key].as_str().unwrap_or(default), &cfg_path);
    let mut vlm = variant("paligemma_variant", "gemma_2b")?;
    let mut ex = variant("action_expert_variant", "gemma_300m")?;
    let resolution = v["image_resolution"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_u64()).collect::<Vec<_>>())
        .unwrap_or_else(|| vec![224, 224]);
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
        layer_norm_eps: vc["layer_norm_eps"].as_f64().unwrap_or(1e-6) as f32,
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
    if v["use_relative_actions"].as_bool() == Some(true) {
        return Err(bad(
            &cfg_path,
            "use_relative_actions is not supported (actions relative to the state)",
        ));
    }
    if v["state_cond"].as_bool() == Some(true) {
        return Err(bad(
            &cfg_path,
            "state_cond = true (the state added to the time condition) is not supported",
        ));
    }
    let config = assemble(
        v,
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
            steps_key: "num_inference_steps",
        },
    )?;
    config.validate()?;
    let prompt = PromptInfo {
        tokenizer_max_length: v["tokenizer_max_length"].as_u64().unwrap_or(200) as usize,
        vlm_dir: tokenizer_name(dir).map(PathBuf::from),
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
    let over: Value = if fj.is_file() {
        let v: Value = serde_json::from_str(&std::fs::read_to_string(&fj)?)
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
    if v["pi05"].as_bool() == Some(false) {
        return Err(bad(
            &cfg_path,
            "this is an openpi π0 checkpoint; only π0.5 is supported",
        ));
    }
    if v["discrete_state_input"].as_bool() == Some(false) {
        return Err(bad(
            &cfg_path,
            "discrete_state_input = false (a prompt without the state) is not supported",
        ));
    }
    // The statistics: the one assets/*/norm_stats.json, or the one flashvla.json names.
    let stats = match over["norm_stats"].as_str() {
        Some(p) => dir.join(p),
        None => {
            let mut found: Vec<PathBuf> = std::fs::read_dir(dir.join("assets"))
                .map(|rd| {
                    rd.flatten()
                        .map(|e| e.path().join("norm_stats.json"))
                        .filter(|p| p.is_file())
                        .collect()
                })
                .unwrap_or_default();
            if dir.join("norm_stats.json").is_file() {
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
    let empty = over["empty_cameras"]
        .as_u64()
        .map_or(cameras.len().saturating_sub(1), |n| n as usize);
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
    let lerobot_like = serde_json::json!({
        "type": "pi05",
        "paligemma_variant": v["paligemma_variant"].as_str().unwrap_or("gemma_2b"),
        "action_expert_variant": v["action_expert_variant"].as_str().unwrap_or("gemma_300m"),
        "chunk_size": get_usize(v, "action_horizon", &cfg_path)?,
        "max_action_dim": pad,
        "max_state_dim": pad,
        "num_inference_steps": over["num_steps"].as_u64().unwrap_or(10),
        "tokenizer_max_length": v["max_token_len"].as_u64().unwrap_or(200),
        "image_resolution": [side, side],
    });
    let (config, prompt) = pi05_config(dir, &lerobot_like, robot)?;
    Ok((config, prompt))
}

/// The tokenizer the preprocessor names (`tokenizer_processor.tokenizer_name`), if any: a hub
/// name, or a local directory that may hold its `tokenizer.json`.
fn tokenizer_name(dir: &Path) -> Option<String> {
    let f = std::fs::read_dir(dir).ok()?.flatten().find(|e| {
        let n = e.file_name().to_string_lossy().to_string();
        n.starts_with("policy_preprocessor") && n.ends_with(".json")
    })?;
    let v: Value = serde_json::from_str(&std::fs::read_to_string(f.path()).ok()?).ok()?;
    v["steps"]
        .as_array()?
        .iter()
        .find(|s| s["registry_name"] == "tokenizer_processor")?["config"]["tokenizer_name"]
        .as_str()
        .map(str::to_string)
}

/// Which stored naming a checkpoint uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// flashvla's own names.
    Canonical,
    /// LeRobot `smolvla` (and `smolvla-flashvla`).
    LerobotSmolvla,
    /// LeRobot `pi05` / openpi PyTorch conversions (no `model.` prefix) / FlashVLA's newest.
    LerobotPi05,
}

/// A stored tensor name → the canonical name (`None`: a name flashvla does not know, reported
/// as unexpected).
pub fn canonical_name(layout: Layout, stored: &str) -> Option<String> {
    match layout {
        Layout::Canonical => Some(stored.to_string()),
        Layout::LerobotSmolvla => smolvla_name(stored),
        Layout::LerobotPi05 => pi05_name(stored),
    }
}

fn rename(n: &str, rules: &[(&str, &str)], top: &[&str]) -> Option<String> {
    for (from, to) in rules {
        if let Some(rest) = n.strip_prefix(from) {
            return Some(format!("{to}{rest}"));
        }
    }
    top.iter().any(|p| n.starts_with(p)).then(|| n.to_string())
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
fn pi05_name(stored: &str) -> Option<String> {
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

/// LeRobot SmolVLA names.
fn smolvla_name(stored: &str) -> Option<String> {
    let n = stored.strip_prefix("model.").unwrap_or(stored);
    let rules: [(&str, &str); 9] = [
        (
            "vlm_with_expert.vlm.model.vision_model.embeddings.",
            "vision.",
        ),
        (
            "vlm_with_expert.vlm.model.vision_model.encoder.layers.",
            "vision.layers.",
        ),
        (
            "vlm_with_expert.vlm.model.vision_model.post_layernorm.",
            "vision.post_layernorm.",
        ),
        (
            "vlm_with_expert.vlm.model.connector.modality_projection.proj.",
            "vision.connector.",
        ),
        (
            "vlm_with_expert.vlm.model.text_model.embed_tokens.",
            "vlm.embed_tokens.",
        ),
        (
            "vlm_with_expert.vlm.model.text_model.layers.",
            "vlm.layers.",
        ),
        ("vlm_with_expert.vlm.model.text_model.norm.", "vlm.norm."),
        ("vlm_with_expert.vlm.lm_head.", "vlm.lm_head."),
        ("vlm_with_expert.lm_expert.", "expert."),
    ];
    const TOP: [&str; 6] = [
        "state_proj.",
        "action_in_proj.",
        "action_out_proj.",
        "action_time_mlp_in.",
        "action_time_mlp_out.",
        "time_mlp_",
    ];
    rename(n, &rules, &TOP)
}
