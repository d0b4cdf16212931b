//! From what a robot has to what the policy takes: named camera frames (u8 HWC or f32 CHW), a
//! task string and the raw state become an [`Observation`], exactly as LeRobot's preprocessor
//! builds it for the family (resize with padding, [−1, 1]; the prompt format and tokenizer).
//! `predict`, `serve` and the inference worker all go through [`Preprocessor`]; the wheel,
//! `predict` and `serve` hand their arrays to one decoder ([`lerobot`], over [`raw`] arrays).

pub mod image;
pub mod lerobot;
pub mod prompt;
pub mod raw;
pub mod synthetic;

pub use image::{Frame, Padding, PixelNorm};
pub use prompt::{PromptFormat, PromptTokenizer};

use crate::config::PolicyConfig;
use crate::error::{Error, Result};
use crate::families::PromptInfo;
use crate::model::{select_cameras, Observation};
use std::path::Path;
use std::sync::Arc;

/// Longest prompt (in tokens) the byte-level prompt encoding keeps.
pub const MAX_PROMPT_TOKENS: usize = 48;

/// A policy's preprocessing: its cameras and image size, its prompt format and tokenizer.
#[derive(Clone, Debug)]
pub struct Preprocessor {
    cameras: Vec<String>,
    empty_cameras: usize,
    image: Option<(usize, Padding, PixelNorm)>,
    vocab_size: usize,
    prompt: PromptFormat,
    /// The checkpoint's tokenizer; `None`: byte-level prompts (the demo-sized policies, whose
    /// vocabulary is the 256 byte values).
    tokenizer: Option<Arc<PromptTokenizer>>,
}

impl Preprocessor {
    /// Preprocessing for `cfg` with `tokenizer` (`None`: byte-level prompts).
    pub fn new(cfg: &PolicyConfig, tokenizer: Option<PromptTokenizer>) -> Preprocessor {
        let image = cfg.vision.as_ref().map(|v| {
            let f = crate::families::of(cfg.family);
            (v.image_size, f.padding(), f.pixel_norm())
        });
        Preprocessor {
            cameras: cfg.cameras.clone(),
            empty_cameras: cfg.empty_cameras,
            image,
            vocab_size: cfg.vocab_size,
            prompt: PromptFormat::of(cfg),
            tokenizer: tokenizer.map(Arc::new),
        }
    }

    /// A policy without cameras and with byte-level prompts (custom worker backends).
    pub fn bytes_only(vocab_size: usize) -> Preprocessor {
        Preprocessor {
            cameras: Vec::new(),
            empty_cameras: 0,
            image: None,
            vocab_size,
            prompt: PromptFormat::Smolvla,
            tokenizer: None,
        }
    }

    /// The preprocessing of the checkpoint in `dir`: a LeRobot layout's tokenizer is found
    /// beside it (or at `explicit`), as [`prompt::find_tokenizer`] says; flashvla's canonical
    /// checkpoints use byte-level prompts unless `explicit` names a tokenizer.
    pub fn for_checkpoint(
        dir: &Path,
        cfg: &PolicyConfig,
        prompt: Option<&PromptInfo>,
        explicit: Option<&Path>,
    ) -> Result<Preprocessor> {
        let tokenizer = match (prompt, explicit) {
            (None, None) => None,
            (p, explicit) => {
                let max = p.map_or(MAX_PROMPT_TOKENS, |p| p.tokenizer_max_length.max(1));
                let vlm_dir = p
                    .and_then(|p| p.vlm_dir.as_deref())
                    .and_then(|d| d.to_str());
                let path = prompt::find_tokenizer(dir, vlm_dir, explicit)?;
                Some(PromptTokenizer::load(&path, max)?)
            }
        };
        Ok(Preprocessor::new(cfg, tokenizer))
    }

    /// The camera names, in prefix order.
    pub fn cameras(&self) -> &[String] {
        &self.cameras
    }

    /// How many cameras an observation may leave out.
    pub fn empty_cameras(&self) -> usize {
        self.empty_cameras
    }

    /// The side of the square image the vision tower takes, how the family pads to it, and how
    /// it normalises pixels.
    pub fn image(&self) -> Option<(usize, Padding, PixelNorm)> {
        self.image
    }

    /// Whether prompts go through a real tokenizer.
    pub fn has_tokenizer(&self) -> bool {
        self.tokenizer.is_some()
    }

    /// Prompt token ids for `task` with the raw state (π0.5 bins the normalised state into the
    /// prompt), as the family's LeRobot preprocessor builds them; without a tokenizer the UTF-8
    /// bytes of `task + "\n"`, cut to [`MAX_PROMPT_TOKENS`].
    pub fn tokens(&self, task: &str, raw_state: &[f32]) -> Result<Vec<u32>> {
        if let Some(tok) = &self.tokenizer {
            let text = self.prompt.text(task, raw_state)?;
            return tok.encode(&text);
        }
        if self.vocab_size < 256 {
            return Err(Error::Config(format!(
                "this policy has no tokenizer and a {}-token vocabulary, too small for byte-level prompts",
                self.vocab_size
            )));
        }
        let mut t: Vec<u32> = task.bytes().map(u32::from).collect();
        t.push(u32::from(b'\n'));
        t.truncate(MAX_PROMPT_TOKENS);
        Ok(t)
    }

    /// One frame → the tower's model-ready `[3, S, S]` input.
    pub fn image_input(&self, frame: &Frame) -> Result<Vec<f32>> {
        let (size, pad, norm) = self
            .image
            .ok_or_else(|| Error::Input("this policy has no vision tower".into()))?;
        image::prepare(frame, size, pad, norm)
    }

    /// Named frames → model-ready images in the policy's camera order. A frame's name is the
    /// camera's (`observation.images.top`) or its short form (`top`); a name no camera has is an
    /// error, and so is a missing camera beyond `empty_cameras`. A policy without a vision
    /// tower takes no frames.
    pub fn images<'a>(
        &self,
        frames: impl IntoIterator<Item = (&'a str, Frame<'a>)>,
    ) -> Result<Vec<Vec<f32>>> {
        let frames: Vec<(&str, Frame)> = frames.into_iter().collect();
        if self.image.is_none() {
            return match frames.first() {
                None => Ok(Vec::new()),
                Some((name, _)) => Err(Error::Input(format!(
                    "camera `{name}` given, but this policy has no vision tower"
                ))),
            };
        }
        let short = |cam: &str| {
            cam.strip_prefix("observation.images.")
                .unwrap_or(cam)
                .to_string()
        };
        for (name, _) in &frames {
            if !self.cameras.iter().any(|c| c == name || short(c) == *name) {
                return Err(Error::Input(format!(
                    "camera `{name}` is not one this policy knows ({})",
                    self.cameras.join(", ")
                )));
            }
        }
        select_cameras(&self.cameras, self.empty_cameras, |cam| {
            frames
                .iter()
                .find(|(n, _)| *n == cam || *n == short(cam))
                .map(|(_, f)| {
                    self.image_input(f)
                        .map_err(|e| Error::Input(format!("camera `{cam}`: {e}")))
                })
                .transpose()
        })
    }

    /// Named frames, a task and the raw state → an [`Observation`].
    pub fn observation<'a>(
        &self,
        frames: impl IntoIterator<Item = (&'a str, Frame<'a>)>,
        task: &str,
        raw_state: &[f32],
    ) -> Result<Observation> {
        Ok(Observation {
            images: self.images(frames)?,
            tokens: self.tokens(task, raw_state)?,
            state: raw_state.to_vec(),
        })
    }
}
