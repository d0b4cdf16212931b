//! Policies: the typed config, the forward pass written once against a small ops interface
//! ([`ops`], [`forward`]), its CPU-twin implementation ([`eager`], the oracle in [`mod@reference`]),
//! the decode schedules, RTC guidance ([`rtc`]) and the precomputed time conditioning.

#[doc(hidden)]
pub mod demo;
pub mod eager;
pub mod forward;
pub mod ops;
pub mod reference;
pub mod rtc;
pub mod schedule;
pub mod time;
pub mod towers;
pub mod windows;

/// The typed config (also [`crate::config`], where it lives: the weights read it too).
pub use crate::config;
/// The vision tower's config.
pub use crate::config::vision;
pub use schedule::{DecodeMode, Schedule};

use crate::config::PolicyConfig;
use crate::error::{Error, Result};
use crate::kernels::{embed, linear};

/// A model-ready observation: prepared camera images, prompt token ids and the raw state (see
/// [`crate::preprocess::Preprocessor`] for the step from camera frames and a task string).
#[derive(Clone, Debug, Default)]
pub struct Observation {
    /// Model-ready camera images, `[3, S, S]` in [−1, 1] each (see [`crate::preprocess::image::prepare`]), of the
    /// cameras present, in the policy's camera order; empty for policies without a vision tower.
    /// Up to `empty_cameras` cameras may be absent ([`select_cameras`]).
    pub images: Vec<Vec<f32>>,
    /// Prompt token ids (see [`crate::Preprocessor::tokens`]).
    pub tokens: Vec<u32>,
    /// The raw (un-normalised) robot state, `[state_dim]`.
    pub state: Vec<f32>,
}

/// Where each part of a prefix goes: the image tokens of the cameras present, then the prompt,
/// then (SmolVLA) the state token. An absent camera's tokens are left out, so the layout follows
/// the observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PrefixLayout {
    /// Cameras present.
    pub cameras: usize,
    /// Image tokens, all cameras.
    pub image_rows: usize,
    /// Prompt tokens.
    pub text_rows: usize,
    /// Prefix tokens in all.
    pub len: usize,
}

impl PrefixLayout {
    /// The layout of an observation with `cameras` images and `text_tokens` prompt tokens.
    pub fn new(cfg: &PolicyConfig, cameras: usize, text_tokens: usize) -> PrefixLayout {
        let image_rows = cfg.vision.as_ref().map_or(0, |v| v.tokens() * cameras);
        PrefixLayout {
            cameras,
            image_rows,
            text_rows: text_tokens,
            len: image_rows + text_tokens + usize::from(cfg.state_token),
        }
    }
}

/// Picks the observation's images in the policy's camera order: `find(camera)` gives a camera's
/// image or `None` when it is absent. Up to `empty_cameras` may be absent: LeRobot fills them
/// with an empty image whose mask is off, so no other token sees its tokens and, as positions
/// skip masked tokens, leaving them out of the prefix is exact. More absent cameras, or none
/// present, is an error naming them.
pub fn select_cameras<T>(
    cameras: &[String],
    empty_cameras: usize,
    mut find: impl FnMut(&str) -> Result<Option<T>>,
) -> Result<Vec<T>> {
    let mut out = Vec::new();
    let mut missing = Vec::new();
    for cam in cameras {
        match find(cam)? {
            Some(x) => out.push(x),
            None => missing.push(cam.as_str()),
        }
    }
    if missing.len() > empty_cameras || out.is_empty() {
        let list = missing
            .iter()
            .map(|c| format!("`{c}`"))
            .collect::<Vec<_>>()
            .join(", ");
        return Err(Error::Input(format!(
            "missing camera {list} (the policy takes {}; {})",
            cameras.join(", "),
            match empty_cameras {
                0 => "every one is required".to_string(),
                k => format!("up to {k} may be absent (empty_cameras), at least one present"),
            }
        )));
    }
    Ok(out)
}

/// The raw state's length and finiteness.
pub fn check_state(state_dim: usize, state: &[f32]) -> Result<()> {
    if state.len() != state_dim {
        return Err(Error::Input(format!(
            "state has {} values, the policy expects {state_dim}",
            state.len()
        )));
    }
    if let Some(i) = state.iter().position(|x| !x.is_finite()) {
        return Err(Error::Input(format!("state[{i}] is {}", state[i])));
    }
    Ok(())
}

/// The state and prompt checks every entry point shares (the policy, the async controller before
/// it launches anything): state length and finiteness, a non-empty in-vocabulary prompt.
pub fn check_state_and_tokens(
    state_dim: usize,
    vocab_size: usize,
    obs: &Observation,
) -> Result<()> {
    check_state(state_dim, &obs.state)?;
    if obs.tokens.is_empty() {
        return Err(Error::Input("the prompt has no tokens".into()));
    }
    if obs.tokens.len() > config::limits::PROMPT_TOKENS {
        return Err(Error::Input(format!(
            "the prompt has {} tokens; flashvla takes at most {}",
            obs.tokens.len(),
            config::limits::PROMPT_TOKENS
        )));
    }
    embed::check_ids(&obs.tokens, vocab_size)
}

/// Largest |normalised state| accepted (see [`prepare_state`]).
pub const MAX_NORMALIZED_STATE: f32 = 1e6;

/// Checks an observation against the config; returns the normalised, zero-padded state.
pub fn prepare_state(cfg: &PolicyConfig, obs: &Observation) -> Result<Vec<f32>> {
    check_state_and_tokens(cfg.state_dim, cfg.vocab_size, obs)?;
    match &cfg.vision {
        None if !obs.images.is_empty() => {
            return Err(Error::Input(format!(
                "{} images given, but this policy has no vision tower",
                obs.images.len()
            )))
        }
        Some(v) => {
            let n = cfg.cameras.len();
            if obs.images.len() > n
                || obs.images.len() + cfg.empty_cameras < n
                || obs.images.is_empty()
            {
                return Err(Error::Input(format!(
                    "{} images given, the policy takes {n} ({}){}",
                    obs.images.len(),
                    cfg.cameras.join(", "),
                    if cfg.empty_cameras > 0 {
                        format!(", of which up to {} may be absent", cfg.empty_cameras)
                    } else {
                        String::new()
                    }
                )));
            }
            for (i, img) in obs.images.iter().enumerate() {
                vision::check_image(v, img).map_err(|e| Error::Input(format!("image {i}: {e}")))?;
            }
        }
        None => {}
    }
    let mut s: Vec<f32> = obs
        .state
        .iter()
        .enumerate()
        .map(|(i, &x)| cfg.state_norm.normalize(i, x))
        .collect();
    // A finite state far outside the statistics (3e38 once turned every action into NaN):
    // refused here, by index. No trained policy has seen a state millions of σ (or ranges) away.
    // NaN fails too: only a comparison that holds passes.
    let within = |z: f32| {
        z.abs().partial_cmp(&MAX_NORMALIZED_STATE) != Some(std::cmp::Ordering::Greater)
            && !z.is_nan()
    };
    if let Some(i) = s.iter().position(|&z| !within(z)) {
        return Err(Error::Input(format!(
            "state[{i}] = {} is {} once normalised with the policy's statistics (at most ±{MAX_NORMALIZED_STATE:e})",
            obs.state[i], s[i]
        )));
    }
    s.resize(cfg.max_state_dim, 0.0);
    Ok(s)
}

impl config::StackConfig {
    /// The gated MLP's epilogue.
    pub fn glu(&self) -> linear::Epilogue {
        match self.activation {
            config::Activation::GeluTanh => linear::Epilogue::GeGlu,
            config::Activation::Silu => linear::Epilogue::SwiGlu,
        }
    }

    /// How this stack's RMSNorm applies its weight.
    pub fn norm_weight_mode(&self) -> crate::kernels::norm::WeightMode {
        match self.norm {
            config::NormStyle::Gemma => crate::kernels::norm::WeightMode::OnePlus,
            config::NormStyle::Llama => crate::kernels::norm::WeightMode::Plain,
        }
    }
}
