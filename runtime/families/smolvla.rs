//! SmolVLA (and SmolVLA-FlashVLA): LeRobot's config translation and tensor names, its prompt,
//! padding and isolated-chunk attention, and its bench presets.

use super::lerobot::{
    architecture, assemble, bad, get_usize, hf_field, lerobot_config, merge_into, nullable,
    robot_side, typed, FamilyParts, PromptInfo,
};
use super::lerobot::{rename, GEMMA_TO_HF, SIGLIP};
use crate::config::vision::{Connector, VisionConfig};
use crate::config::*;
use crate::error::Result;
use crate::fsio;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// The SmolVLA family.
pub struct SmolVla;

impl super::FamilyModule for SmolVla {
    fn family(&self) -> Family {
        Family::Smolvla
    }
    fn name(&self) -> &'static str {
        "smolvla"
    }
    fn lerobot_types(&self) -> &'static [&'static str] {
        &["smolvla", "smolvla-flashvla"]
    }
    fn translate(&self, dir: &Path, raw: &Value) -> Result<(PolicyConfig, PromptInfo)> {
        lerobot_smolvla(dir, raw)
    }
    fn canonical_name(&self, stored: &str) -> Option<String> {
        canonical_name(stored)
    }
    fn padding(&self) -> super::Padding {
        super::Padding::LeftTop
    }
    fn prompt_style(&self) -> super::PromptStyle {
        super::PromptStyle::TaskLine
    }
    /// SmolVLA's action tokens attend causally among themselves.
    fn isolated_block_len(&self, _chunk: usize) -> usize {
        1
    }
    fn check(&self, cfg: &PolicyConfig) -> Result<()> {
        if cfg.time_conditioning == TimeConditioning::AdaRms {
            return Err(crate::error::Error::Config(
                "time_conditioning: smolvla uses concat or concat_film".into(),
            ));
        }
        Ok(())
    }
    /// The expert: 720 wide (SmolVLM2's 960 × 0.75), 16 layers, 15/5 heads of 64, LeRobot's MLP
    /// rule (2048), cross-attention every other layer, FiLM. `full`: SigLIP-B/16 at 512² with
    /// the ×4 pixel shuffle (64 tokens per camera) and the 16 kept SmolVLM2 layers (vocabulary
    /// 49280); else a 320-wide VLM with the expert's K/V width (5 × 64).
    fn bench_model(&self, full: bool) -> super::BenchModel {
        let stack = |width, heads, mlp, rope_theta| StackConfig {
            width,
            depth: 16,
            num_heads: heads,
            num_kv_heads: 5,
            head_dim: 64,
            mlp_dim: mlp,
            activation: Activation::Silu,
            norm: NormStyle::Llama,
            rms_norm_eps: 1e-5,
            rope_theta,
            qkv_bias: false,
        };
        let theta = if full { 10_000.0 } else { 100_000.0 };
        let expert = stack(720, 15, smolvla_expert_mlp(720), theta);
        let (vlm, vocab_size) = if full {
            (stack(960, 15, 2560, theta), 49280)
        } else {
            (stack(320, 5, 640, theta), 512)
        };
        super::BenchModel {
            vlm,
            vocab_size,
            expert,
            coupling: Coupling::Cross {
                self_attn_every_n: 2,
            },
            time_conditioning: TimeConditioning::ConcatFilm,
            state_token: true,
            suffix_state: false,
            vision: full.then(VisionConfig::smolvla),
            cameras: 1,
            stream_chunk: 10,
            max_dim: 32,
            prompt_scale: PromptScale::SqrtWidth,
        }
    }
}

lerobot_config! {
    /// LeRobot's `SmolVLAConfig` (`type: smolvla`) and FlashVLA's fine-tune of it
    /// (`smolvla-flashvla`), as draccus saves them.
    SmolvlaConfig,
    read {
        vlm_model_name: String,
        num_vlm_layers: i64,
        num_expert_layers: i64,
        attention_mode: String,
        self_attn_every_n_layers: i64,
        expert_width_multiplier: f64,
        #[serde(deserialize_with = "nullable")]
        resize_imgs_with_padding: Option<Vec<usize>>,
        num_steps: usize,
        // Features flashvla refuses when on. Absent means off: the config predates the field.
        #[serde(default)]
        adapt_to_pi_aloha: bool,
        #[serde(default)]
        use_delta_joint_actions_aloha: bool,
        #[serde(default)]
        add_image_special_tokens: bool,
        /// FlashVLA's time MLP and FiLM in every expert norm (`smolvla-flashvla` only).
        #[serde(default)]
        use_adarms_time_cond: Option<bool>,
    }
    ignored {
        pad_language_to, prefix_length, use_cache, train_state_proj, load_vlm_weights,
    }
}

/// `int(2·w/3)·4` rounded up to a multiple of 256: LeRobot's expert MLP size. Saturating: the
/// width is not validated yet, and a huge one must fail validation, not overflow here.
fn smolvla_expert_mlp(width: usize) -> usize {
    let h = 4usize.saturating_mul(width.saturating_mul(2) / 3);
    h.div_ceil(256).saturating_mul(256)
}

/// The SmolVLM2 text and vision dims: from `<ckpt>/<name>/config.json` (HF SmolVLM/Idefics3;
/// `name` must stay inside the checkpoint), or the built-in table for the public model.
fn smolvlm_config(ckpt: &Path, name: &str) -> Result<(Value, Option<PathBuf>)> {
    let d = fsio::inside(ckpt, name, "vlm_model_name")?;
    let f = d.join("config.json");
    // Whatever sits there (a FIFO, a device) is read through fsio, which refuses it.
    if f.exists() {
        let text = fsio::read_to_string(&f, fsio::Kind::ConfigJson)?;
        let v: Value =
            serde_json::from_str(&text).map_err(|e| bad(&f, format!("not JSON: {e}")))?;
        return Ok((v, Some(d)));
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
            "vlm_model_name {name:?} is neither a built-in variant nor a directory in the \
             checkpoint with an HF config.json (looked at {}); put the VLM's config.json there",
            f.display()
        ),
    ))
}

/// A LeRobot `smolvla` config.json → the canonical config. Dims come from the VLM's HF config
/// (`vlm_model_name`: a local directory, or the built-in SmolVLM2 table), completed or
/// overridden by the checkpoint's `flashvla.json` `"architecture"` (`vlm` and `expert` in
/// openpi's gemma names, `vision` in HF SiglipVisionConfig names).
pub fn lerobot_smolvla(dir: &Path, v: &Value) -> Result<(PolicyConfig, PromptInfo)> {
    let cfg_path = dir.join("config.json");
    let arch_path = dir.join("flashvla.json");
    let c: SmolvlaConfig = typed(v, &cfg_path)?;
    for (flag, on, what) in [
        (
            "adapt_to_pi_aloha",
            c.adapt_to_pi_aloha,
            "Aloha's joint and gripper transforms",
        ),
        (
            "use_delta_joint_actions_aloha",
            c.use_delta_joint_actions_aloha,
            "Aloha's delta joint actions",
        ),
        (
            "add_image_special_tokens",
            c.add_image_special_tokens,
            "image special tokens around each camera's tokens",
        ),
    ] {
        if on {
            return Err(bad(
                &cfg_path,
                format!("{flag} = true ({what}) is not supported"),
            ));
        }
    }
    if c.use_adarms_time_cond.is_some() != c.kind.ends_with("-flashvla") {
        return Err(bad(
            &cfg_path,
            format!(
                "use_adarms_time_cond belongs to smolvla-flashvla configs and only there (type {:?})",
                c.kind
            ),
        ));
    }
    let name = c.vlm_model_name.as_str();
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
    let head_dim = hf_field(tc, "head_dim", &cfg_path)?.unwrap_or(width / heads);
    let kv = hf_field(tc, "num_key_value_heads", &cfg_path)?.unwrap_or(heads);
    let total_layers = get_usize(tc, "num_hidden_layers", &cfg_path)?;
    // LeRobot: a non-positive count keeps every layer (the expert: one per VLM layer).
    let vlm_layers = match c.num_vlm_layers {
        n if n > 0 => n as usize,
        _ => total_layers,
    };
    let n = c.num_expert_layers;
    if n > 0 && n as usize != vlm_layers {
        return Err(bad(
            &cfg_path,
            format!("num_expert_layers = {n} differs from num_vlm_layers = {vlm_layers}; only one expert layer per VLM layer is supported"),
        ));
    }
    let mode = c.attention_mode.as_str();
    if mode != "cross_attn" {
        return Err(bad(
            &cfg_path,
            format!("attention_mode {mode:?} is not supported (cross_attn only)"),
        ));
    }
    let every = c.self_attn_every_n_layers.max(1) as usize;
    let mult = c.expert_width_multiplier;
    if !(mult.is_finite() && mult > 0.0) {
        return Err(bad(
            &cfg_path,
            format!("`expert_width_multiplier` is {mult}; it must be positive"),
        ));
    }
    let rms_norm_eps: f64 = hf_field(tc, "rms_norm_eps", &cfg_path)?.unwrap_or(1e-5);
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
        rms_norm_eps: rms_norm_eps as f32,
        rope_theta: 10000.0,
        qkv_bias: false,
    };
    // LeRobot's `tuple[int, int] | None`: null means no resize.
    let image = c
        .resize_imgs_with_padding
        .as_ref()
        .and_then(|a| a.first().copied());
    let vision = VisionConfig {
        hidden_size: get_usize(vc, "hidden_size", &cfg_path)?,
        intermediate_size: get_usize(vc, "intermediate_size", &cfg_path)?,
        num_hidden_layers: get_usize(vc, "num_hidden_layers", &cfg_path)?,
        num_attention_heads: get_usize(vc, "num_attention_heads", &cfg_path)?,
        patch_size: get_usize(vc, "patch_size", &cfg_path)?,
        image_size: get_usize(vc, "image_size", &cfg_path)?,
        layer_norm_eps: hf_field::<f64>(vc, "layer_norm_eps", &cfg_path)?.unwrap_or(1e-6) as f32,
        tower: crate::config::vision::Tower::Siglip,
        connector: Connector::PixelShuffle {
            scale: hf_field(&vlm, "scale_factor", &cfg_path)?.unwrap_or(4),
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
    let shared = c.shared(c.num_steps);
    let robot = robot_side(dir, &shared)?;
    // FlashVLA's SmolVLA adds a time MLP and FiLM in every expert norm.
    let time_conditioning = if c.use_adarms_time_cond == Some(true) {
        TimeConditioning::ConcatFilm
    } else {
        TimeConditioning::Concat
    };
    let mut config = assemble(
        &shared,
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
    super::validate(&config)?;
    let prompt = PromptInfo {
        tokenizer_max_length: c.tokenizer_max_length,
        vlm_dir,
    };
    Ok((config, prompt))
}

/// LeRobot SmolVLA names.
pub(super) fn canonical_name(stored: &str) -> Option<String> {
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
