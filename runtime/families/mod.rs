//! The published policy families, one module each ([`smolvla`], [`pi05`], [`lingbot`]), behind
//! one trait.
//!
//! A family module owns what is particular to its family: translating its LeRobot (or openpi)
//! configs into a [`PolicyConfig`], its stored tensor names, its prompt format and image padding,
//! the attention among one isolated chunk's actions, the rules a config of it must satisfy, and
//! its bench presets. Everything else (the schema, the forward pass, the kernels) chooses its
//! building blocks by capability: the config's coupling, time conditioning, norm style, vision
//! tower and stack dims, never the family's name. [`of`] is the one place a [`Family`] is
//! matched (`tests/architecture.rs` holds the crate to that), so adding a family is one module
//! here, one arm in [`of`] and [`ALL`], and whatever kernels it needs.
//!
//! Shared by the translations: [`lerobot`] (what every LeRobot config has) and [`processor`]
//! (LeRobot's normaliser files and openpi's `norm_stats.json`).

pub mod lerobot;
pub mod lingbot;
pub mod pi05;
pub mod processor;
pub mod smolvla;

pub use lerobot::PromptInfo;

use crate::config::vision::VisionConfig;
use crate::config::{Coupling, Family, PolicyConfig, StackConfig, TimeConditioning};
use crate::error::{Error, Result};
use serde_json::Value;
use std::path::Path;

/// Where a camera frame's padding goes when it is resized to the tower's square.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Padding {
    /// The image sits in the bottom-right corner (LeRobot SmolVLA's `resize_with_pad`, LingBot's
    /// `resize_with_pad_item`).
    LeftTop,
    /// The image is centred, an odd remainder going right/bottom (openpi, LeRobot π0.5).
    Centered,
}

/// How resized pixels in [0, 1] become the tower's input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelNorm {
    /// `2x − 1` (SigLIP, as LeRobot and openpi feed it).
    SignedUnit,
    /// `(x − mean) / std` per channel with OpenAI CLIP's statistics (Qwen2.5-VL's processor).
    ClipMeanStd,
}

/// How a task (and the state) becomes prompt text.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PromptStyle {
    /// `task + "\n"`.
    TaskLine,
    /// `Task: …, State: <256 bins of the normalised state>;\nAction: `.
    TaskAndStateBins,
    /// `"<bos>" + task + "\n"`, the `<bos>` as literal text (LingBot-VLA).
    BosTaskLine,
}

/// The model a bench preset times: random weights at these dims.
#[derive(Clone, Debug)]
pub struct BenchModel {
    /// The VLM's text stack.
    pub vlm: StackConfig,
    /// Its vocabulary.
    pub vocab_size: usize,
    /// The action expert.
    pub expert: StackConfig,
    /// How the expert reads the VLM.
    pub coupling: Coupling,
    /// How the noise level reaches the expert.
    pub time_conditioning: TimeConditioning,
    /// Whether the state is a prefix token.
    pub state_token: bool,
    /// Whether the state is the first suffix token.
    pub suffix_state: bool,
    /// The vision tower (`full` presets only).
    pub vision: Option<VisionConfig>,
    /// Cameras the `full` preset feeds.
    pub cameras: usize,
    /// Actions per streaming slot (4 slots), as the family's FlashVLA recipe sets it.
    pub stream_chunk: usize,
    /// Padded state and action dims.
    pub max_dim: usize,
    /// The prompt embeddings' factor.
    pub prompt_scale: crate::config::PromptScale,
}

/// What one family module provides.
pub trait FamilyModule: Sync {
    /// The family.
    fn family(&self) -> Family;
    /// Its name, as presets and messages spell it.
    fn name(&self) -> &'static str;
    /// The LeRobot `type`s its checkpoints carry.
    fn lerobot_types(&self) -> &'static [&'static str];
    /// Whether a config is this family's by its fields, before (or without) its `type`: openpi's
    /// untyped π0.5 configs, LingBot-VLA's `pi0`-typed ones.
    fn claims(&self, _raw: &Value) -> bool {
        false
    }
    /// `dir`'s config (`raw`, already parsed) → the canonical config and how prompts are built.
    fn translate(&self, dir: &Path, raw: &Value) -> Result<(PolicyConfig, PromptInfo)>;
    /// A stored tensor name → the canonical one (`None`: unknown, reported as unexpected).
    fn canonical_name(&self, stored: &str) -> Option<String>;
    /// Where camera frames are padded.
    fn padding(&self) -> Padding;
    /// How resized pixels become the tower's input.
    fn pixel_norm(&self) -> PixelNorm {
        PixelNorm::SignedUnit
    }
    /// How prompts are written.
    fn prompt_style(&self) -> PromptStyle;
    /// The isolated decoder's attention among one chunk's `chunk` action tokens, as a block
    /// length: 1 is causal, `chunk` bidirectional.
    fn isolated_block_len(&self, chunk: usize) -> usize;
    /// Rules a config of this family must satisfy beyond [`PolicyConfig::validate`].
    fn check(&self, cfg: &PolicyConfig) -> Result<()>;
    /// The config once the checkpoint's tensors are known: `dtype` gives a canonical tensor's
    /// stored precision (a family whose arithmetic follows it, LingBot-VLA's bf16 Euler loop).
    fn with_storage(
        &self,
        cfg: PolicyConfig,
        _dtype: &dyn Fn(&str) -> Option<crate::gpu::DType>,
    ) -> PolicyConfig {
        cfg
    }
    /// The bench preset at the family's real expert dims (`full`: the whole policy, vision
    /// tower and full-size VLM included; else a shrunk VLM of the same K/V width).
    fn bench_model(&self, full: bool) -> BenchModel;
}

/// Every family, in the order messages list them.
pub const ALL: [&dyn FamilyModule; 3] = [&smolvla::SmolVla, &pi05::Pi05, &lingbot::Lingbot];

/// The module of `family`.
pub fn of(family: Family) -> &'static dyn FamilyModule {
    match family {
        Family::Smolvla => &smolvla::SmolVla,
        Family::Pi05 => &pi05::Pi05,
        Family::Lingbot => &lingbot::Lingbot,
    }
}

/// [`PolicyConfig::validate`] and the family's own rules.
pub fn validate(cfg: &PolicyConfig) -> Result<()> {
    cfg.validate()?;
    of(cfg.family).check(cfg)
}

/// Which stored naming a checkpoint uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// flashvla's own names.
    Canonical,
    /// A family's LeRobot / openpi names.
    Family(Family),
}

/// A stored tensor name → the canonical name (`None`: a name flashvla does not know, reported
/// as unexpected).
pub fn canonical_name(layout: Layout, stored: &str) -> Option<String> {
    match layout {
        Layout::Canonical => Some(stored.to_string()),
        Layout::Family(f) => of(f).canonical_name(stored),
    }
}

/// A checkpoint's `config.json` (`text`, parsed as `raw`) → its canonical config, how its prompts
/// are built (translated layouts) and its stored naming. LeRobot's draccus configs carry a
/// `type`; flashvla's canonical ones a `family`.
pub fn open_config(
    dir: &Path,
    text: &str,
    raw: &Value,
) -> Result<(PolicyConfig, Option<PromptInfo>, Layout)> {
    let translate = |m: &dyn FamilyModule| {
        let (c, p) = m.translate(dir, raw)?;
        Ok((c, Some(p), Layout::Family(m.family())))
    };
    if let Some(m) = ALL.iter().find(|m| m.claims(raw)) {
        return translate(*m);
    }
    match raw.get("type").and_then(|t| t.as_str()) {
        Some(t) => match ALL.iter().find(|m| m.lerobot_types().contains(&t)) {
            Some(m) => translate(*m),
            None => {
                let known: Vec<&str> = ALL
                    .iter()
                    .flat_map(|m| m.lerobot_types())
                    .copied()
                    .collect();
                Err(Error::Checkpoint {
                    path: dir.join("config.json").display().to_string(),
                    message: format!(
                        "policy type {t:?} is not supported ({}, or flashvla's canonical config)",
                        known.join(", ")
                    ),
                })
            }
        },
        None => canonical(text),
    }
}

fn canonical(text: &str) -> Result<(PolicyConfig, Option<PromptInfo>, Layout)> {
    let c = PolicyConfig::from_json(text)?;
    of(c.family).check(&c)?;
    Ok((c, None, Layout::Canonical))
}

#[cfg(test)]
mod tests {
    /// `of` and `ALL` agree: each module is the one its family names, every family once.
    #[test]
    fn every_module_is_its_familys() {
        let mut seen = std::collections::BTreeSet::new();
        for m in super::ALL {
            assert_eq!(super::of(m.family()).name(), m.name());
            assert!(seen.insert(m.name()), "{} listed twice", m.name());
        }
    }
}
