//! Which observation keys of an openpi request feed which policy input.
//!
//! openpi environments name their inputs differently (`robotics-ecosystem.md` §2.4): LIBERO sends
//! flat keys with a slash in the name (`observation/state`), ALOHA nests its cameras under
//! `images`. A [`KeyMap`] lists, for one such key set, the keys concatenated into the state, the
//! image keys with the camera each one feeds, and the prompt key. A key is looked up as written
//! first; if absent and it contains `/`, it is looked up as a path through nested maps, so
//! `images/cam_high` reaches `{"images": {"cam_high": …}}`.
//!
//! Images are checked (u8 or float, `[H, W, 3]` or `[3, H, W]`, floats finite) and then passed
//! over by policies without a vision tower, like the shipped demo; the metadata frame says so.

use super::msgpack::{self, as_number, NdArray};
use crate::control::worker::{InferRequest, PolicyInfo};
use crate::error::{Error, Result};
use crate::model::Observation;
use rmpv::Value;
use serde::{Deserialize, Serialize};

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

/// Longest prompt text accepted, in bytes (a tokenizer must not be handed megabytes).
pub const MAX_PROMPT_BYTES: usize = 16 << 10;

pub use crate::preprocess::MAX_PROMPT_TOKENS;

/// Prompt → token ids with the policy's preprocessor: the checkpoint's tokenizer and prompt
/// format, or (policies that ship no tokenizer, like the demo, whose vocabulary is the 256 byte
/// values) the UTF-8 bytes of `prompt + "\n"` (SmolVLA's task format), cut to
/// [`MAX_PROMPT_TOKENS`].
pub fn encode_prompt(info: &PolicyInfo, prompt: &str, raw_state: &[f32]) -> Result<Vec<u32>> {
    info.preprocessor.tokens(prompt, raw_state)
}

fn numbers(v: &Value, key: &str) -> Result<Vec<f32>> {
    let bad = |m: &str| Error::Request(format!("`{key}`: {m}"));
    let out = if let Some(a) = NdArray::from_value(v, &format!("`{key}`")) {
        a?.to_f32()
    } else if let Some(items) = v.as_array() {
        items
            .iter()
            .map(|x| as_number(x).map(|f| f as f32))
            .collect::<Option<Vec<f32>>>()
            .ok_or_else(|| bad("a list holding a non-number"))?
    } else if let Some(x) = as_number(v) {
        vec![x as f32]
    } else {
        return Err(bad("expected a numeric array, list or number"));
    };
    if let Some(i) = out.iter().position(|x| !x.is_finite()) {
        return Err(bad(&format!("element {i} is {}", out[i])));
    }
    Ok(out)
}

/// A wire image, checked once: an ndarray of u8 or finite floats, `[H, W, 3]` or `[3, H, W]`.
struct WireImage<'a> {
    key: &'a str,
    array: NdArray<'a>,
    chw: bool,
    height: usize,
    width: usize,
}

fn wire_image<'a>(v: &'a Value, key: &'a str) -> Result<WireImage<'a>> {
    let what = format!("image `{key}`");
    let array = NdArray::from_value(v, &what)
        .ok_or_else(|| Error::Request(format!("{what} is not an ndarray")))??;
    let (chw, height, width) = match array.shape[..] {
        [h, w, 3] => (false, h, w),
        [3, h, w] => (true, h, w),
        _ => {
            return Err(Error::Request(format!(
                "{what} has shape {:?}; expected [H, W, 3] or [3, H, W]",
                array.shape
            )))
        }
    };
    if height == 0 || width == 0 {
        return Err(Error::Request(format!("{what} is empty")));
    }
    if array.dtype.is_float() {
        if array.to_f32().iter().any(|x| !x.is_finite()) {
            return Err(Error::Request(format!("{what} holds NaN or Inf")));
        }
    } else if array.dtype != msgpack::NpDtype::U8 {
        return Err(Error::Request(format!(
            "{what} has dtype {}; expected uint8 or float",
            array.dtype.descr()
        )));
    }
    Ok(WireImage {
        key,
        array,
        chw,
        height,
        width,
    })
}

impl WireImage<'_> {
    /// The model-ready `[3, S, S]` input (floats are taken as [0, 1]).
    fn prepare(&self, pre: &crate::preprocess::Preprocessor) -> Result<Vec<f32>> {
        use crate::preprocess::Frame;
        let (a, h, w) = (&self.array, self.height, self.width);
        let err = |e: Error| Error::Request(format!("image `{}`: {e}", self.key));
        if a.dtype == msgpack::NpDtype::U8 {
            let hwc: Vec<u8> = if self.chw {
                (0..h * w)
                    .flat_map(|p| (0..3).map(move |c| (c, p)))
                    .map(|(c, p)| a.data[c * h * w + p])
                    .collect()
            } else {
                a.data.to_vec()
            };
            let f = Frame::U8Hwc {
                height: h,
                width: w,
                data: &hwc,
            };
            return pre.image_input(&f).map_err(err);
        }
        let x = a.to_f32();
        let data: Vec<f32> = if self.chw {
            x
        } else {
            (0..3)
                .flat_map(|c| (0..h * w).map(move |p| (c, p)))
                .map(|(c, p)| x[p * 3 + c])
                .collect()
        };
        let f = Frame::F32Chw {
            height: h,
            width: w,
            data: &data,
        };
        pre.image_input(&f).map_err(err)
    }
}

/// Decodes one observation map into a policy request.
pub fn parse_request(value: &Value, choice: &KeyChoice, info: &PolicyInfo) -> Result<WireRequest> {
    let root = value.as_map().ok_or_else(|| {
        Error::Request("the observation must be a msgpack map of named inputs".into())
    })?;
    let keys = choice.resolve(root)?;
    let mut state = Vec::new();
    for k in &keys.state {
        let v = lookup(root, k).ok_or_else(|| {
            Error::Request(format!(
                "missing key `{k}` (key set {}; the request has: {})",
                keys.name,
                key_names(root)
            ))
        })?;
        state.extend(numbers(v, k)?);
    }
    if state.len() != info.state_dim {
        return Err(Error::Request(format!(
            "the state ({}) has {} values, the policy expects {}",
            keys.state.join(" + "),
            state.len(),
            info.state_dim
        )));
    }
    let prompt = match lookup(root, &keys.prompt) {
        Some(Value::String(s)) if s.as_bytes().len() > MAX_PROMPT_BYTES => {
            return Err(Error::Request(format!(
                "`{}` is {} bytes; at most {MAX_PROMPT_BYTES}",
                keys.prompt,
                s.as_bytes().len()
            )))
        }
        Some(Value::Binary(b)) if b.len() > MAX_PROMPT_BYTES => {
            return Err(Error::Request(format!(
                "`{}` is {} bytes; at most {MAX_PROMPT_BYTES}",
                keys.prompt,
                b.len()
            )))
        }
        Some(Value::String(s)) => s
            .as_str()
            .ok_or_else(|| Error::Request(format!("`{}` is not valid UTF-8", keys.prompt)))?
            .to_string(),
        Some(Value::Binary(b)) => String::from_utf8(b.clone())
            .map_err(|_| Error::Request(format!("`{}` is not valid UTF-8", keys.prompt)))?,
        Some(_) => {
            return Err(Error::Request(format!(
                "`{}` must be a string",
                keys.prompt
            )))
        }
        None => keys.default_prompt.clone().ok_or_else(|| {
            Error::Request(format!(
                "missing key `{}` (the task prompt); the key map has no default_prompt",
                keys.prompt
            ))
        })?,
    };
    let mut images = Vec::new();
    let mut present = Vec::new();
    for ik in &keys.images {
        if let Some(v) = lookup(root, &ik.key) {
            let img = wire_image(v, &ik.key)?;
            images.push(ImageSeen {
                camera: ik.camera.clone(),
                height: img.height,
                width: img.width,
            });
            present.push((ik, img));
        }
    }
    // A policy with cameras: each takes the image whose camera name matches it (in full or after
    // `observation.images.`); when no image names a policy camera, the present images in
    // key-map order. Up to `empty_cameras` may be absent (model::select_cameras).
    let mut model_images = Vec::new();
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
        let mut order = 0;
        model_images = crate::model::select_cameras(&info.cameras, info.empty_cameras, |cam| {
            let found = if named {
                present
                    .iter()
                    .find(|(ik, _)| ik.camera == cam || ik.camera == short(cam))
            } else {
                order += 1;
                present.get(order - 1)
            };
            found
                .map(|(_, img)| img.prepare(&info.preprocessor))
                .transpose()
        })
        .map_err(|e| {
            Error::Request(format!(
                "{e}: the key set {} maps no image onto it (images: {})",
                keys.name,
                keys.images
                    .iter()
                    .map(|i| i.key.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })?;
    }
    let noise = match lookup(root, &keys.noise) {
        None | Some(Value::Nil) => None,
        Some(v) => {
            let what = format!("`{}`", keys.noise);
            let a = NdArray::from_value(v, &what)
                .ok_or_else(|| Error::Request(format!("{what} is not an ndarray")))??;
            let want = [info.chunk_rows, info.max_action_dim];
            if a.shape != want || !a.dtype.is_float() {
                return Err(Error::Request(format!(
                    "{what} is {} {:?}; expected float {want:?}",
                    a.dtype.descr(),
                    a.shape
                )));
            }
            Some(numbers(v, &keys.noise)?)
        }
    };
    let tokens = encode_prompt(info, &prompt, &state)?;
    Ok(WireRequest {
        keys: keys.name,
        request: InferRequest {
            obs: Observation {
                images: model_images,
                tokens,
                state,
            },
            noise,
        },
        images,
    })
}
