//! The one decoder of observations in LeRobot's names, for every surface: the wheel (numpy
//! arrays), `flashvla predict` (a safetensors file) and `serve` (msgpack-numpy, after its key
//! map has named the parts). Each adapts its tensors into [`RawArray`]s and hands them over as a
//! [`RawObservation`]; [`RawObservation::decode`] makes the model-ready [`Observation`].
//!
//! What it takes, each error naming its key:
//! - `observation.images.<camera>`: uint8 (or integers in 0..=255) or floats in [0, 1], as
//!   `[H, W, 3]` or `[3, H, W]`, with an optional batch of 1. Where both layouts fit
//!   (`[3, H, 3]`), bytes are read HWC and floats CHW, as LeRobot stores them.
//! - `observation.state`: any numeric dtype, converted by [`super::raw`]'s exact rule.
//! - `observation.language.tokens` (integer ids, optional `observation.language.attention_mask`)
//!   or the `task` string.
//! - `noise`: floats, checked against the expected shape where the surface has one.

use super::raw::{Dtype, RawArray};
use super::{Frame, Preprocessor};
use crate::error::{Error, Result};
use crate::model::Observation;
use std::borrow::Cow;

/// Prefix of a camera's key.
pub const IMAGE_PREFIX: &str = "observation.images.";
/// The raw state's key.
pub const STATE: &str = "observation.state";
/// The prompt token ids' key.
pub const TOKENS: &str = "observation.language.tokens";
/// The token ids' attention mask (0 marks padding).
pub const MASK: &str = "observation.language.attention_mask";
/// The task string's key.
pub const TASK: &str = "task";
/// The caller's noise.
pub const NOISE: &str = "noise";

/// Longest task text accepted, in bytes (a tokenizer must not be handed megabytes).
pub const MAX_PROMPT_BYTES: usize = 16 << 10;

/// Whether the decoder reads `key` (other keys are ignored: LeRobot batches carry more).
pub fn is_input_key(key: &str) -> bool {
    key.starts_with(IMAGE_PREFIX) || [STATE, TOKENS, MASK, NOISE].contains(&key)
}

/// A camera frame, checked and in the layout [`Frame`] takes (borrowed when it already is).
#[derive(Clone, Debug)]
pub struct Image<'a> {
    height: usize,
    width: usize,
    pixels: Pixels<'a>,
}

#[derive(Clone, Debug)]
enum Pixels<'a> {
    U8Hwc(Cow<'a, [u8]>),
    F32Chw(Cow<'a, [f32]>),
}

impl<'a> Image<'a> {
    /// Checks `raw` as the image `key`: its layout, its type, its values.
    pub fn decode(key: &str, raw: RawArray<'a>) -> Result<Image<'a>> {
        let bad = || {
            Error::Input(format!(
                "camera `{key}` is {} {:?}; expected floats in [0, 1] or uint8, as [H, W, 3] or [3, H, W]",
                raw.dtype.name(),
                raw.shape
            ))
        };
        let float = raw.dtype.is_float();
        let (chw, height, width) = match *raw.unbatched(key, 3)? {
            _ if raw.dtype == Dtype::Bool => return Err(bad()),
            [3, h, w] if float || w != 3 => (true, h, w),
            [h, w, 3] => (false, h, w),
            [3, h, w] => (true, h, w),
            _ => return Err(bad()),
        };
        if height == 0 || width == 0 {
            return Err(Error::Input(format!(
                "camera `{key}` is empty ({:?})",
                raw.shape
            )));
        }
        let hw = height * width;
        let pixels = if float {
            let x = raw.into_f32(key).map_err(|e| {
                Error::Input(format!(
                    "{} (images hold finite values in [0, 1])",
                    strip(e)
                ))
            })?;
            Pixels::F32Chw(if chw {
                x
            } else {
                let mut out = vec![0.0; x.len()];
                for (p, px) in x.chunks_exact(3).enumerate() {
                    for c in 0..3 {
                        out[c * hw + p] = px[c];
                    }
                }
                Cow::Owned(out)
            })
        } else {
            let bytes: Cow<'a, [u8]> = if raw.dtype == Dtype::U8 {
                raw.bytes
            } else {
                // Other integers: pixel values, exactly.
                let px = (0..raw.len())
                    .map(|i| {
                        let v = raw.get(i);
                        v.to_i128()
                            .and_then(|x| u8::try_from(x).ok())
                            .ok_or_else(|| {
                                Error::Input(format!(
                                    "camera `{key}` element {i} is {v}; an integer image holds pixel values 0..=255"
                                ))
                            })
                    })
                    .collect::<Result<Vec<u8>>>()?;
                Cow::Owned(px)
            };
            Pixels::U8Hwc(if chw {
                let mut out = vec![0; bytes.len()];
                for p in 0..hw {
                    for c in 0..3 {
                        out[p * 3 + c] = bytes[c * hw + p];
                    }
                }
                Cow::Owned(out)
            } else {
                bytes
            })
        };
        Ok(Image {
            height,
            width,
            pixels,
        })
    }

    /// Rows.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.width
    }

    /// The frame the preprocessor resizes.
    pub fn frame(&self) -> Frame<'_> {
        let (height, width) = (self.height, self.width);
        match &self.pixels {
            Pixels::U8Hwc(data) => Frame::U8Hwc {
                height,
                width,
                data,
            },
            Pixels::F32Chw(data) => Frame::F32Chw {
                height,
                width,
                data,
            },
        }
    }
}

/// An `Error::Input`'s message without the variant's prefix, to be wrapped again.
fn strip(e: Error) -> String {
    match e {
        Error::Input(m) => m,
        e => e.to_string(),
    }
}

/// How the prompt arrives.
#[derive(Clone, Debug)]
pub enum Prompt<'a> {
    /// Token ids as LeRobot's tokenizer left them, padding marked by the mask.
    Tokens {
        /// The ids.
        ids: RawArray<'a>,
        /// 0 where `ids` is padding.
        mask: Option<RawArray<'a>>,
    },
    /// A task string, tokenised with the policy's preprocessor.
    Task {
        /// Where it came from (`task`, serve's `prompt`).
        key: Cow<'a, str>,
        /// The text.
        text: Cow<'a, str>,
    },
}

/// One observation's parts, named, before decoding.
#[derive(Clone, Debug, Default)]
pub struct RawObservation<'a> {
    /// Checked camera frames by camera name (`observation.images.top` or `top`).
    pub cameras: Vec<(Cow<'a, str>, Image<'a>)>,
    /// The state's parts, concatenated in this order (serve's key sets split it).
    pub state: Vec<(Cow<'a, str>, RawArray<'a>)>,
    /// The prompt, if any.
    pub prompt: Option<Prompt<'a>>,
    /// The caller's noise, if any.
    pub noise: Option<(Cow<'a, str>, RawArray<'a>)>,
}

/// What the policy expects of a decoded observation.
#[derive(Clone, Copy, Debug)]
pub struct Expect {
    /// Raw state dims.
    pub state_dim: usize,
    /// The noise's exact shape, where the surface requires one (serve: `[rows, max_action_dim]`
    /// floats); `None`: any shape, checked by the decoder that takes it.
    pub noise_shape: Option<[usize; 2]>,
}

/// A decoded observation.
#[derive(Clone, Debug)]
pub struct Decoded {
    /// Model-ready.
    pub obs: Observation,
    /// The caller's noise, flat.
    pub noise: Option<Vec<f32>>,
}

impl<'a> RawObservation<'a> {
    /// Picks LeRobot's keys out of named arrays (others are ignored) and `task`; the cameras are
    /// checked here, so a bad image fails by its key before anything else runs.
    pub fn from_lerobot<K: Into<Cow<'a, str>>>(
        named: impl IntoIterator<Item = (K, RawArray<'a>)>,
        task: Option<Cow<'a, str>>,
    ) -> Result<RawObservation<'a>> {
        let mut out = RawObservation::default();
        let (mut ids, mut mask) = (None, None);
        for (key, raw) in named {
            let key: Cow<'a, str> = key.into();
            match &*key {
                k if k.starts_with(IMAGE_PREFIX) => {
                    let img = Image::decode(k, raw)?;
                    out.cameras.push((key, img));
                }
                STATE => out.state = vec![(key, raw)],
                TOKENS => ids = Some(raw),
                MASK => mask = Some(raw),
                NOISE => out.noise = Some((key, raw)),
                _ => {}
            }
        }
        out.prompt = match (ids, task) {
            (Some(ids), _) => Some(Prompt::Tokens { ids, mask }),
            (None, Some(text)) => Some(Prompt::Task {
                key: TASK.into(),
                text,
            }),
            (None, None) => None,
        };
        Ok(out)
    }

    /// Whether decoding tokenises a task string (so the caller must supply a tokenizer).
    pub fn needs_tokenizer(&self) -> bool {
        matches!(self.prompt, Some(Prompt::Task { .. }))
    }

    /// The model-ready observation, with `pre`'s cameras, image size and prompt format.
    pub fn decode(&self, pre: &Preprocessor, expect: &Expect) -> Result<Decoded> {
        let state = self.state()?;
        if state.len() != expect.state_dim {
            return Err(Error::Input(format!(
                "the state ({}) has {} values, the policy expects {}",
                self.state_names(),
                state.len(),
                expect.state_dim
            )));
        }
        let images = pre.images(self.cameras.iter().map(|(n, img)| (&**n, img.frame())))?;
        let tokens = match &self.prompt {
            Some(Prompt::Tokens { ids, mask }) => token_ids(ids, mask.as_ref())?,
            Some(Prompt::Task { key, text }) => {
                if text.len() > MAX_PROMPT_BYTES {
                    return Err(Error::Input(format!(
                        "`{key}` is {} bytes; at most {MAX_PROMPT_BYTES}",
                        text.len()
                    )));
                }
                pre.tokens(text, &state)?
            }
            None => {
                return Err(Error::Input(format!(
                    "the observation has neither `{TASK}` nor `{TOKENS}`"
                )))
            }
        };
        let noise = match &self.noise {
            None => None,
            Some((key, raw)) => {
                if let Some(want) = expect.noise_shape {
                    if raw.shape[..] != want || !raw.dtype.is_float() {
                        return Err(Error::Input(format!(
                            "`{key}` is {} {:?}; expected float {want:?}",
                            raw.dtype.name(),
                            raw.shape
                        )));
                    }
                }
                Some(raw.to_f32(key)?.into_owned())
            }
        };
        Ok(Decoded {
            obs: Observation {
                images,
                tokens,
                state,
            },
            noise,
        })
    }

    fn state_names(&self) -> String {
        let names: Vec<String> = self.state.iter().map(|(k, _)| format!("`{k}`")).collect();
        names.join(" + ")
    }

    /// The state's parts, each without a batch of 1, concatenated.
    fn state(&self) -> Result<Vec<f32>> {
        if self.state.is_empty() {
            return Err(Error::Input(format!("the observation has no `{STATE}`")));
        }
        let mut out = Vec::new();
        for (key, raw) in &self.state {
            raw.unbatched(key, 1)?;
            out.extend_from_slice(&raw.to_f32(key)?);
        }
        Ok(out)
    }
}

/// Prompt ids with their attention mask (LeRobot's tokenizer output): padding leaves the
/// prefix, which is exact, since positions skip pads.
fn token_ids(ids: &RawArray<'_>, mask: Option<&RawArray<'_>>) -> Result<Vec<u32>> {
    ids.unbatched(TOKENS, 1)?;
    let ints = |a: &RawArray<'_>, key: &str| -> Result<Vec<i128>> {
        (0..a.len())
            .map(|i| {
                let v = a.get(i);
                v.to_i128().ok_or_else(|| {
                    Error::Input(format!("`{key}` element {i} is {v}; expected integers"))
                })
            })
            .collect()
    };
    let id = ints(ids, TOKENS)?;
    let keep = match mask {
        Some(m) => ints(m, MASK)?,
        None => vec![1; id.len()],
    };
    if keep.len() != id.len() {
        return Err(Error::Input(format!(
            "{TOKENS} ({}) and attention_mask ({}) differ in length",
            id.len(),
            keep.len()
        )));
    }
    id.iter()
        .zip(&keep)
        .filter(|(_, &m)| m != 0)
        .map(|(&t, _)| {
            u32::try_from(t).map_err(|_| {
                let why = if t < 0 {
                    "is negative"
                } else {
                    "does not fit in 32 bits"
                };
                Error::Input(format!("`{TOKENS}`: token id {t} {why}"))
            })
        })
        .collect()
}
