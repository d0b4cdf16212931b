//! Which observation keys of an openpi request feed which policy input.
//!
//! openpi environments name their inputs differently (`robotics-ecosystem.md` §2.4): LIBERO sends
//! flat keys with a slash in the name (`observation/state`), ALOHA nests its cameras under
//! `images`. A [`KeyMap`] lists, for one such key set, the keys concatenated into the state, the
//! image keys with the camera each one feeds, and the prompt key. A key is looked up as written
//! first; if absent and it contains `/`, it is looked up as a path through nested maps, so
//! `images/cam_high` reaches `{"images": {"cam_high": …}}`.
//!
//! The key map only names the parts; the observation decoder `predict` and the wheel share
//! ([`crate::preprocess::lerobot`]) checks and converts them. Images are checked (u8, integers in
//! 0..=255 or finite floats, `[H, W, 3]` or `[3, H, W]`) and then passed over by policies
//! without a vision tower, like the shipped demo; the metadata frame says so.

use super::msgpack::{self, as_scalar, NdArray};
use crate::control::worker::{InferRequest, PolicyInfo, RtcInputs};
use crate::error::{Error, Result};
use crate::preprocess::lerobot::{Decoded, Expect, Image, Prompt, RawObservation};
use crate::preprocess::raw::{RawArray, Scalar};
use rmpv::Value;
use serde::{Deserialize, Serialize};
use std::borrow::Cow;

/// One image key and the camera it feeds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageKey {
    /// The request key (a `/` path reaches into nested maps).
    pub key: String,
    /// The camera it feeds.
    pub camera: String,
}

/// A key set. Loadable from JSON (`flashvla serve --keys FILE.json`) with these field names;
/// an unknown field is an error (a misspelt `default_prompt` must not silently mean none).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeyMap {
    /// The key set's name (`libero`, `aloha`, `droid`, or a file's).
    pub name: String,
    /// Keys whose values are concatenated, in this order, into the state vector.
    pub state: Vec<String>,
    #[serde(default)]
    /// Image keys and the cameras they feed.
    pub images: Vec<ImageKey>,
    #[serde(default = "default_prompt_key")]
    /// The task prompt's key.
    pub prompt: String,
    /// Used when a request has no prompt; without one a missing prompt is an error.
    #[serde(default)]
    pub default_prompt: Option<String>,
    /// Optional fixed noise, `[rows, max_action_dim]` (openpi's `noise` input).
    #[serde(default = "default_noise_key")]
    pub noise: String,
}

fn default_prompt_key() -> String {
    "prompt".into()
}
fn default_noise_key() -> String {
    "noise".into()
}

fn image(key: &str, camera: &str) -> ImageKey {
    ImageKey {
        key: key.into(),
        camera: camera.into(),
    }
}

impl KeyMap {
    /// openpi's LIBERO client: two 224×224×3 u8 views, an 8-dim state.
    pub fn libero() -> KeyMap {
        KeyMap {
            name: "libero".into(),
            state: vec!["observation/state".into()],
            images: vec![
                image("observation/image", "image"),
                image("observation/wrist_image", "wrist_image"),
            ],
            prompt: default_prompt_key(),
            default_prompt: None,
            noise: default_noise_key(),
        }
    }

    /// openpi's ALOHA clients: four CHW u8 cameras under `images`, a 14-dim state.
    pub fn aloha() -> KeyMap {
        KeyMap {
            name: "aloha".into(),
            state: vec!["state".into()],
            images: ["cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist"]
                .iter()
                .map(|c| image(&format!("images/{c}"), c))
                .collect(),
            prompt: default_prompt_key(),
            default_prompt: None,
            noise: default_noise_key(),
        }
    }

    /// openpi's DROID client: joint (7) and gripper (1) positions, two views.
    pub fn droid() -> KeyMap {
        KeyMap {
            name: "droid".into(),
            state: vec![
                "observation/joint_position".into(),
                "observation/gripper_position".into(),
            ],
            images: vec![
                image("observation/exterior_image_1_left", "exterior_image_1_left"),
                image("observation/wrist_image_left", "wrist_image_left"),
            ],
            prompt: default_prompt_key(),
            default_prompt: None,
            noise: default_noise_key(),
        }
    }

    /// LIBERO, ALOHA and DROID.
    pub fn presets() -> Vec<KeyMap> {
        vec![KeyMap::libero(), KeyMap::aloha(), KeyMap::droid()]
    }
}

/// How a server picks the key map of a request.
#[derive(Clone, Debug, PartialEq)]
pub enum KeyChoice {
    /// Per request, the first preset (LIBERO, ALOHA, DROID) whose state keys are all present.
    Auto,
    /// One key map for every request.
    Fixed(KeyMap),
}

impl KeyChoice {
    /// `auto`, a preset name, or a path to a JSON [`KeyMap`].
    pub fn parse(s: &str) -> Result<KeyChoice> {
        if s == "auto" {
            return Ok(KeyChoice::Auto);
        }
        if let Some(k) = KeyMap::presets().into_iter().find(|k| k.name == s) {
            return Ok(KeyChoice::Fixed(k));
        }
        let file = std::path::Path::new(s);
        let text = crate::fsio::read_to_string(file, crate::fsio::Kind::KeyMap).map_err(|e| {
            Error::Config(format!(
                "--keys {s:?} is neither auto, libero, aloha, droid nor a readable JSON key map: {e}"
            ))
        })?;
        let k: KeyMap =
            serde_json::from_str(&text).map_err(|e| Error::Config(format!("key map {s}: {e}")))?;
        Ok(KeyChoice::Fixed(k))
    }

    /// `auto` or the key map's name.
    pub fn name(&self) -> &str {
        match self {
            KeyChoice::Auto => "auto",
            KeyChoice::Fixed(k) => &k.name,
        }
    }

    fn resolve(&self, root: &[(Value, Value)]) -> Result<KeyMap> {
        match self {
            KeyChoice::Fixed(k) => Ok(k.clone()),
            KeyChoice::Auto => KeyMap::presets()
                .into_iter()
                .find(|k| k.state.iter().all(|s| lookup(root, s).is_some()))
                .ok_or_else(|| {
                    Error::Request(format!(
                        "no known key set matches this observation (keys: {}); expected the state keys of LIBERO (observation/state), ALOHA (state) or DROID (observation/joint_position + observation/gripper_position), or start the server with --keys FILE.json",
                        key_names(root)
                    ))
                }),
        }
    }
}

/// Most request keys an error message lists, and the longest shown in full.
const LISTED_KEYS: usize = 16;
const KEY_CHARS: usize = 48;

/// The request's key names for an error message: client-controlled, so escaped (a `\n` in a key
/// must not forge a log line), each cut to [`KEY_CHARS`], at most [`LISTED_KEYS`] of them.
fn key_names(root: &[(Value, Value)]) -> String {
    let names: Vec<String> = root
        .iter()
        .take(LISTED_KEYS)
        .map(|(k, _)| {
            let raw = match k {
                Value::String(s) => s.as_str().unwrap_or("?").to_string(),
                Value::Binary(b) => String::from_utf8_lossy(b).into_owned(),
                other => other.to_string(),
            };
            super::guard::sanitize(&raw, KEY_CHARS)
        })
        .collect();
    if names.is_empty() {
        return "none".into();
    }
    let mut out = names.join(", ");
    if root.len() > LISTED_KEYS {
        out.push_str(&format!(" … and {} more", root.len() - LISTED_KEYS));
    }
    out
}

/// `key` as written, else as a `/`-separated path through nested maps.
pub fn lookup<'a>(root: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    if let Some(v) = msgpack::get(root, key) {
        return Some(v);
    }
    let mut cur = root;
    let mut parts = key.split('/').peekable();
    while let Some(p) = parts.next() {
        let v = msgpack::get(cur, p)?;
        if parts.peek().is_none() {
            return Some(v);
        }
        cur = v.as_map()?;
    }
    None
}

/// An image the request carried (checked, then passed over by policies without cameras).
#[derive(Clone, Debug, PartialEq)]
pub struct ImageSeen {
    /// The camera it was mapped to.
    pub camera: String,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
}

/// A request decoded against a key map.
#[derive(Clone, Debug)]
pub struct WireRequest {
    /// The key set used.
    pub keys: String,
    /// The inference request.
    pub request: InferRequest,
    /// The images it carried.
    pub images: Vec<ImageSeen>,
}

pub use crate::preprocess::lerobot::MAX_PROMPT_BYTES;

pub use crate::preprocess::MAX_PROMPT_TOKENS;

/// Prompt → token ids with the policy's preprocessor: the checkpoint's tokenizer and prompt
/// format, or (policies that ship no tokenizer, like the demo, whose vocabulary is the 256 byte
/// values) the UTF-8 bytes of `prompt + "\n"` (SmolVLA's task format), cut to
/// [`MAX_PROMPT_TOKENS`].
pub fn encode_prompt(info: &PolicyInfo, prompt: &str, raw_state: &[f32]) -> Result<Vec<u32>> {
    info.preprocessor.tokens(prompt, raw_state)
}

/// A state part as the decoder's raw array: an ndarray in place, or a list (or one number) of
/// msgpack numbers converted one by one by the decoder's exact rule.
fn numbers<'a>(v: &'a Value, key: &str) -> Result<RawArray<'a>> {
    let bad = |m: &str| Error::Request(format!("`{key}`: {m}"));
    if let Some(a) = NdArray::from_value(v, &format!("`{key}`")) {
        return Ok(a?.raw());
    }
    let (items, why) = match v.as_array() {
        Some(items) => (&items[..], "a list holding a non-number"),
        None => (
            std::slice::from_ref(v),
            "expected a numeric array, list or number",
        ),
    };
    let values = items
        .iter()
        .enumerate()
        .map(|(i, x)| as_scalar(x).ok_or_else(|| bad(why))?.to_f32(key, i))
        .collect::<Result<Vec<f32>>>()?;
    Ok(RawArray::from_f32s(&values))
}

/// A wire image, checked once by the decoder (`Image::decode`): an ndarray, u8 or finite
/// floats (or integer pixel values), `[H, W, 3]` or `[3, H, W]`.
fn wire_image<'a>(v: &'a Value, key: &str) -> Result<Image<'a>> {
    let what = format!("image `{key}`");
    let array = NdArray::from_value(v, &what)
        .ok_or_else(|| Error::Request(format!("{what} is not an ndarray")))??;
    Image::decode(key, array.raw())
}

/// The decoder's errors as this surface's (`bad request`), the same message.
fn request(e: Error) -> Error {
    match e {
        Error::Input(m) => Error::Request(m),
        e => e,
    }
}

/// Decodes one observation map into a policy request: the key map names its parts, and the
/// observation decoder shared with `predict` and the wheel ([`crate::preprocess::lerobot`])
/// checks and converts them.
pub fn parse_request(value: &Value, choice: &KeyChoice, info: &PolicyInfo) -> Result<WireRequest> {
    parse(value, choice, info).map_err(request)
}

fn parse(value: &Value, choice: &KeyChoice, info: &PolicyInfo) -> Result<WireRequest> {
    let root = value.as_map().ok_or_else(|| {
        Error::Request("the observation must be a msgpack map of named inputs".into())
    })?;
    let keys = choice.resolve(root)?;
    let mut raw = RawObservation::default();
    for k in &keys.state {
        let v = lookup(root, k).ok_or_else(|| {
            Error::Request(format!(
                "missing key `{k}` (key set {}; the request has: {})",
                keys.name,
                key_names(root)
            ))
        })?;
        raw.state.push((Cow::Borrowed(k.as_str()), numbers(v, k)?));
    }
    let utf8 = || Error::Request(format!("`{}` is not valid UTF-8", keys.prompt));
    let prompt: Cow<'_, str> = match lookup(root, &keys.prompt) {
        Some(Value::String(s)) => s.as_str().ok_or_else(utf8)?.into(),
        Some(Value::Binary(b)) => std::str::from_utf8(b).map_err(|_| utf8())?.into(),
        Some(_) => {
            return Err(Error::Request(format!(
                "`{}` must be a string",
                keys.prompt
            )))
        }
        None => keys
            .default_prompt
            .as_deref()
            .ok_or_else(|| {
                Error::Request(format!(
                    "missing key `{}` (the task prompt); the key map has no default_prompt",
                    keys.prompt
                ))
            })?
            .into(),
    };
    raw.prompt = Some(Prompt::Task {
        key: Cow::Borrowed(keys.prompt.as_str()),
        text: prompt,
    });
    let mut images = Vec::new();
    let mut present = Vec::new();
    for ik in &keys.images {
        if let Some(v) = lookup(root, &ik.key) {
            let img = wire_image(v, &ik.key)?;
            images.push(ImageSeen {
                camera: ik.camera.clone(),
                height: img.height(),
                width: img.width(),
            });
            present.push((ik, img));
        }
    }
    // A policy with cameras: each takes the image whose camera name matches it (in full or after
    // `observation.images.`); when no image names a policy camera, the present images in
    // key-map order. Up to `empty_cameras` may be absent (model::select_cameras, through the
    // decoder); without a vision tower the images are only checked.
    if info.preprocessor.image().is_some() {
        let short = |cam: &str| {
            cam.strip_prefix("observation.images.")
                .unwrap_or(cam)
                .to_string()
        };
        let named = present.iter().any(|(ik, _)| {
            info.cameras
                .iter()
                .any(|c| ik.camera == *c || ik.camera == short(c))
        });
        for (i, cam) in info.cameras.iter().enumerate() {
            let found = if named {
                present
                    .iter()
                    .find(|(ik, _)| ik.camera == *cam || ik.camera == short(cam))
            } else {
                present.get(i)
            };
            if let Some((_, img)) = found {
                raw.cameras.push((Cow::Borrowed(cam.as_str()), img.clone()));
            }
        }
    }
    raw.noise = match lookup(root, &keys.noise) {
        None | Some(Value::Nil) => None,
        Some(v) => {
            let what = format!("`{}`", keys.noise);
            let a = NdArray::from_value(v, &what)
                .ok_or_else(|| Error::Request(format!("{what} is not an ndarray")))??;
            Some((Cow::Borrowed(keys.noise.as_str()), a.raw()))
        }
    };
    let expect = Expect {
        state_dim: info.state_dim,
        noise_shape: Some([info.chunk_rows, info.max_action_dim]),
    };
    let Decoded { obs, noise } = raw
        .decode(&info.preprocessor, &expect)
        .map_err(|e| match e {
            Error::Input(m) if m.starts_with("missing camera") => Error::Request(format!(
                "{m}: the key set {} maps no image onto it (images: {})",
                keys.name,
                keys.images
                    .iter()
                    .map(|i| i.key.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )),
            e => e,
        })?;
    let rtc = rtc_inputs(root, info)?;
    Ok(WireRequest {
        keys: keys.name,
        request: InferRequest { obs, noise, rtc },
        images,
    })
}

/// The request key of RTC's leftover: the previous chunk's rows not yet executed, as served
/// (un-normalised), a float ndarray `[rows, action_dim]` (LeRobot's `prev_chunk_left_over`).
pub const RTC_LEFTOVER_KEY: &str = "prev_chunk_left_over";
/// The request key of RTC's inference delay d (an integer ≥ 0; needed with a leftover).
pub const RTC_DELAY_KEY: &str = "inference_delay";
/// The request key of RTC's execution horizon for this request (optional integer).
pub const RTC_HORIZON_KEY: &str = "execution_horizon";

/// RTC's request keys. Without a leftover (an episode's first request) there is nothing to
/// guide towards, as in LeRobot, and the delay is ignored.
fn rtc_inputs(root: &[(Value, Value)], info: &PolicyInfo) -> Result<Option<RtcInputs>> {
    let left = match msgpack::get(root, RTC_LEFTOVER_KEY) {
        None | Some(Value::Nil) => return Ok(None),
        Some(v) => v,
    };
    if info.rtc.is_none() {
        return Err(Error::Request(format!(
            "`{RTC_LEFTOVER_KEY}` asks for RTC, which is off: start serve with --rtc (isolated mode)"
        )));
    }
    let what = format!("`{RTC_LEFTOVER_KEY}`");
    let a = NdArray::from_value(left, &what)
        .ok_or_else(|| Error::Request(format!("{what} is not an ndarray")))??;
    let dim = info.action_dim;
    let rows_ok = match a.shape[..] {
        [_, d] => d == dim,
        [0] => true,
        _ => false,
    };
    if !rows_ok {
        return Err(Error::Request(format!(
            "{what} has shape {:?}; expected [rows, {dim}] (the un-executed rows of the last chunk)",
            a.shape
        )));
    }
    let count = |key: &str, v: &Value| -> Result<usize> {
        match as_scalar(v) {
            Some(Scalar::Int(i)) if i >= 0 => Ok(i as usize),
            Some(Scalar::UInt(u)) => Ok(u as usize),
            _ => Err(Error::Request(format!(
                "`{key}` must be a non-negative integer"
            ))),
        }
    };
    let inference_delay = match msgpack::get(root, RTC_DELAY_KEY) {
        Some(v) => count(RTC_DELAY_KEY, v)?,
        None => {
            return Err(Error::Request(format!(
                "`{RTC_LEFTOVER_KEY}` needs `{RTC_DELAY_KEY}` (steps executed while this chunk is inferred)"
            )))
        }
    };
    let execution_horizon = match msgpack::get(root, RTC_HORIZON_KEY) {
        None | Some(Value::Nil) => None,
        Some(v) => Some(count(RTC_HORIZON_KEY, v)?),
    };
    Ok(Some(RtcInputs {
        leftover: a.to_f32(),
        inference_delay,
        execution_horizon,
    }))
}
