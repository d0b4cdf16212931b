//! `flashvla predict`: one observation file in LeRobot's names, one action chunk out.
//!
//! IN (safetensors, batch 1): `observation.images.<camera>` (f32 `[3, H, W]` in [0, 1] or u8
//! `[H, W, 3]`), `observation.state` (f32, raw), either `observation.language.tokens` (i64 `[L]`)
//! with `observation.language.attention_mask` (`[L]`) or the task string in the metadata key
//! `task`, and optionally `noise` (f32 `[chunk, max_action_dim]`: the chunk's noise when isolated,
//! slot 0's at the reset when streaming) and, streaming, `noise.fresh` (f32 `[ticks, C,
//! max_action_dim]`: each tick's fresh slot), so a reference stream is reproduced exactly.
//! OUT: `action` (f32 `[chunk, action_dim]`, un-normalised) and `action.normalized`.

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::guard::{check_chunk, find_fault, BoundsChoice};
use crate::model::Observation;
use crate::preprocess::prompt::{find_tokenizer, PromptTokenizer};
use crate::preprocess::{Frame, Preprocessor};
use crate::{DecodeMode, Device, Policy, StreamOptions};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What `flashvla predict` reads and writes.
pub struct PredictArgs {
    /// The checkpoint directory.
    pub checkpoint: PathBuf,
    /// The observation safetensors.
    pub inputs: PathBuf,
    /// Where the chunk goes.
    pub out: PathBuf,
    /// `None`: streaming for FlashVLA checkpoints, isolated otherwise.
    pub mode: Option<DecodeMode>,
    /// Streaming: ticks to run on the observation (the last one's chunk is written); at least
    /// the cold start plus one.
    pub ticks: Option<usize>,
    /// A tokenizer.json (or its directory) where the checkpoint has none.
    pub tokenizer: Option<PathBuf>,
    /// The noise seed.
    pub seed: u64,
    /// Largest `inputs` file read ([`DEFAULT_MAX_INPUTS_BYTES`]); it is read whole.
    pub max_inputs_bytes: u64,
    /// The bounds the chunk is withheld outside of ([`crate::guard`]; default
    /// [`BoundsChoice::Off`]: NaN/Inf only, so the actions are LeRobot's). Values outside the
    /// default band are reported ([`Prediction::out_of_bounds`]) either way.
    pub action_bounds: BoundsChoice,
}

/// Default cap on the `inputs` file: ample for three 512² f32 cameras and a long `noise.fresh`.
pub const DEFAULT_MAX_INPUTS_BYTES: u64 = 256 << 20;

/// Most streaming ticks one prediction runs.
pub const MAX_TICKS: usize = 100_000;

impl PredictArgs {
    /// The arguments with the defaults for everything but the three paths.
    pub fn new(checkpoint: PathBuf, inputs: PathBuf, out: PathBuf) -> PredictArgs {
        PredictArgs {
            checkpoint,
            inputs,
            out,
            mode: None,
            ticks: None,
            tokenizer: None,
            seed: 0,
            max_inputs_bytes: DEFAULT_MAX_INPUTS_BYTES,
            action_bounds: BoundsChoice::Off,
        }
    }
}

/// What `predict` produced.
pub struct Prediction {
    /// Rows of the chunk.
    pub rows: usize,
    /// Action dims.
    pub action_dim: usize,
    /// `[rows, action_dim]`, un-normalised.
    pub action: Vec<f32>,
    /// The same, normalised (as the model emits it).
    pub action_normalized: Vec<f32>,
    /// How it was decoded.
    pub mode: DecodeMode,
    /// The first value outside the default action band (|z| ≤ [`crate::guard::Z_LIMIT`]) and
    /// how many there are, when any: reported (also in OUT's metadata, `out_of_bounds`), not
    /// withheld.
    pub out_of_bounds: Option<String>,
}

fn bad_input(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Input(format!("{}: {msg}", path.display()))
}

struct InputTensor {
    shape: Vec<usize>,
    dtype: safetensors::Dtype,
    data: Vec<u8>,
}

impl InputTensor {
    fn f32s(&self, name: &str, path: &Path) -> Result<Vec<f32>> {
        crate::weights::decode::decode_floats(self.dtype, &self.data).ok_or_else(|| {
            bad_input(
                path,
                format!("`{name}` is {:?}; expected floats", self.dtype),
            )
        })
    }

    fn ints(&self, name: &str, path: &Path) -> Result<Vec<i64>> {
        match self.dtype {
            safetensors::Dtype::I64 => Ok(self
                .data
                .chunks_exact(8)
                .map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes")))
                .collect()),
            safetensors::Dtype::I32 => Ok(self
                .data
                .chunks_exact(4)
                .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as i64)
                .collect()),
            safetensors::Dtype::BOOL | safetensors::Dtype::U8 => {
                Ok(self.data.iter().map(|&b| b as i64).collect())
            }
            d => Err(bad_input(
                path,
                format!("`{name}` is {d:?}; expected integers"),
            )),
        }
    }
}

/// Reads `path` whole through [`crate::fsio`]: a regular file only (a FIFO must not block, a
/// device not eat the memory), at most `cap` bytes.
pub fn read_capped(path: &Path, cap: u64) -> Result<Vec<u8>> {
    crate::fsio::read_limited(path, crate::fsio::Kind::Inputs, cap)
}

type Inputs = (HashMap<String, InputTensor>, HashMap<String, String>);

fn read_inputs(bytes: &[u8], path: &Path) -> Result<Inputs> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| bad_input(path, format!("not a safetensors file: {e}")))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| bad_input(path, format!("not a safetensors file: {e}")))?;
    let mut m = HashMap::new();
    for (name, t) in st.tensors() {
        m.insert(
            name,
            InputTensor {
                shape: t.shape().to_vec(),
                dtype: t.dtype(),
                data: t.data().to_vec(),
            },
        );
    }
    Ok((m, meta.metadata().clone().unwrap_or_default()))
}

/// What an inputs file holds, checked against the policy.
pub struct PredictInputs {
    /// The model-ready observation.
    pub obs: Observation,
    /// `noise`: the chunk's (isolated) or slot 0's at the reset (streaming).
    pub noise: Option<Vec<f32>>,
    /// `noise.fresh`: each streaming tick's fresh slot, `[ticks, C, max_action_dim]` flat.
    pub fresh: Option<Vec<f32>>,
}

/// Decodes an inputs file's bytes against `policy` (`label` names it in errors; `checkpoint`
/// and `tokenizer` are where a `task` prompt's tokenizer is looked for). The predict-input
/// reader on its own, so it can be tested on hostile bytes.
pub fn read_observation(
    bytes: &[u8],
    label: &Path,
    policy: &Policy,
    checkpoint: &Path,
    tokenizer: Option<&Path>,
) -> Result<PredictInputs> {
    let cfg = policy.config();
    let (inputs, meta) = read_inputs(bytes, label)?;
    let p = label;
    // Cameras as frames, by name; the preprocessor prepares them in the policy's camera order
    // (an unknown camera, or a missing one beyond `empty_cameras`, is an error naming it).
    let mut floats: Vec<(&str, Vec<f32>)> = Vec::new();
    for (name, t) in &inputs {
        if !name.starts_with("observation.images.") {
            continue;
        }
        match (t.dtype, &t.shape[..]) {
            (safetensors::Dtype::U8, &[_, _, 3]) => {}
            (safetensors::Dtype::F32, &[3, _, _]) => floats.push((name, t.f32s(name, p)?)),
            (d, s) => {
                return Err(bad_input(
                    p,
                    format!(
                        "camera `{name}` is {d:?} {s:?}; expected f32 [3, H, W] or u8 [H, W, 3]"
                    ),
                ))
            }
        }
    }
    let mut frames: Vec<(&str, Frame)> = Vec::new();
    for (name, t) in &inputs {
        if let (safetensors::Dtype::U8, &[h, w, 3]) = (t.dtype, &t.shape[..]) {
            let data = &t.data;
            let (height, width) = (h, w);
            frames.push((
                name,
                Frame::U8Hwc {
                    height,
                    width,
                    data,
                },
            ));
        }
    }
    for (name, data) in &floats {
        let t = &inputs[*name];
        let (height, width) = (t.shape[1], t.shape[2]);
        frames.push((
            name,
            Frame::F32Chw {
                height,
                width,
                data,
            },
        ));
    }
    let images = Preprocessor::new(cfg, None)
        .images(frames)
        .map_err(|e| bad_input(p, e))?;
    let state = inputs
        .get("observation.state")
        .ok_or_else(|| bad_input(p, "missing `observation.state`"))?
        .f32s("observation.state", p)?;
    let tokens: Vec<u32> = match inputs.get("observation.language.tokens") {
        Some(t) => {
            let ids = t.ints("observation.language.tokens", p)?;
            let mask = match inputs.get("observation.language.attention_mask") {
                Some(m) => m.ints("observation.language.attention_mask", p)?,
                None => vec![1; ids.len()],
            };
            if mask.len() != ids.len() {
                return Err(bad_input(p, "tokens and attention_mask differ in length"));
            }
            // Padding leaves the prefix: exact, since positions skip pads.
            ids.iter()
                .zip(&mask)
                .filter(|(_, &m)| m != 0)
                .map(|(&t, _)| {
                    u32::try_from(t).map_err(|_| {
                        let why = if t < 0 {
                            "is negative"
                        } else {
                            "does not fit in 32 bits"
                        };
                        bad_input(p, format!("token id {t} {why}"))
                    })
                })
                .collect::<Result<_>>()?
        }
        None => {
            let task = meta.get("task").ok_or_else(|| {
                bad_input(
                    p,
                    "neither `observation.language.tokens` nor a `task` metadata entry",
                )
            })?;
            // The tokenizer is looked for only when the prompt is to be built here.
            let prompt = policy.prompt_info().cloned().unwrap_or_default();
            let path = find_tokenizer(
                checkpoint,
                prompt.vlm_dir.as_deref().and_then(|d| d.to_str()),
                tokenizer,
            )?;
            let tok = PromptTokenizer::load(&path, prompt.tokenizer_max_length.max(1))?;
            Preprocessor::new(cfg, Some(tok)).tokens(task, &state)?
        }
    };
    let noise = inputs
        .get("noise")
        .map(|t| t.f32s("noise", p))
        .transpose()?;
    let fresh = inputs
        .get("noise.fresh")
        .map(|t| t.f32s("noise.fresh", p))
        .transpose()?;
    Ok(PredictInputs {
        obs: Observation {
            images,
            tokens,
            state,
        },
        noise,
        fresh,
    })
}

/// Loads the checkpoint (on `gpu`, or the CPU twins), decodes IN, writes OUT.
pub fn predict(gpu: Option<&Arc<Gpu>>, a: &PredictArgs) -> Result<Prediction> {
    refuse_overwriting_inputs(a)?;
    if let Some(t) = a.ticks {
        if t > MAX_TICKS {
            return Err(Error::Input(format!(
                "--ticks {t} exceeds the limit of {MAX_TICKS}"
            )));
        }
    }
    // One load: the policy carries its config and (LeRobot layouts) its prompt settings.
    let device = gpu.map_or(Device::CpuTwins, |g| Device::Gpu(Arc::clone(g)));
    let mut policy = Policy::builder(&a.checkpoint).device(device).load()?;
    policy.set_action_bounds(&a.action_bounds)?;
    let cfg = policy.config().clone();
    let bytes = read_capped(&a.inputs, a.max_inputs_bytes)?;
    let PredictInputs { obs, noise, fresh } = read_observation(
        &bytes,
        &a.inputs,
        &policy,
        &a.checkpoint,
        a.tokenizer.as_deref(),
    )?;
    drop(bytes);
    let p = &a.inputs;
    let mode = a.mode.unwrap_or(DecodeMode::of(&cfg));
    let (dim, amax) = (cfg.action_dim, cfg.max_action_dim);
    let (rows, action, normalized) = match mode {
        DecodeMode::Isolated => {
            let x = policy
                .isolated_decoder()?
                .decode_normalized(&obs, noise.as_deref(), a.seed)?;
            let rows = cfg.isolated.chunk_size;
            let norm: Vec<f32> = (0..rows)
                .flat_map(|r| x[r * amax..r * amax + dim].to_vec())
                .collect();
            let raw = per_feature(&norm, dim, |i, z| cfg.action_norm.unnormalize(i, z));
            check_chunk(&raw, dim, policy.action_bounds())?;
            (rows, raw, norm)
        }
        DecodeMode::Streaming => {
            if !cfg.streaming {
                return Err(Error::Input(
                    "this is a stock checkpoint: it decodes isolated (--mode isolated)".into(),
                ));
            }
            let n = cfg.stream.num_slots;
            let ticks = a.ticks.unwrap_or(n).max(n);
            let mut s = policy.streamer(StreamOptions { seed: a.seed })?;
            if let Some(z) = &noise {
                s.reset_with_noise(Some(z))?;
            }
            let slot = cfg.stream.chunk_size * amax;
            if let Some(f) = &fresh {
                // Checked: a huge --ticks must not wrap this bound into a small one.
                let need = ticks.saturating_mul(slot);
                if f.len() < need {
                    return Err(bad_input(
                        p,
                        format!(
                            "`noise.fresh` holds {} values; {ticks} ticks of [{}, {amax}] need {}",
                            f.len(),
                            cfg.stream.chunk_size,
                            need
                        ),
                    ));
                }
            }
            let rows = cfg.stream.chunk_size;
            let mut out = vec![0.0; rows * dim];
            for k in 0..ticks {
                if let Some(f) = &fresh {
                    s.set_next_noise(&f[k * slot..(k + 1) * slot])?;
                }
                s.observe(&obs)?;
                s.step_into(&mut out)?;
            }
            let norm = per_feature(&out, dim, |i, x| cfg.action_norm.normalize(i, x));
            (rows, out, norm)
        }
    };
    let band = BoundsChoice::default().resolve(&cfg.action_norm, dim)?;
    let out_of_bounds = find_fault(&action, dim, band.as_ref())?.map(|f| f.to_string());
    write_outputs(
        &a.out,
        rows,
        dim,
        &action,
        &normalized,
        out_of_bounds.as_deref(),
    )?;
    Ok(Prediction {
        rows,
        action_dim: dim,
        action,
        action_normalized: normalized,
        mode,
        out_of_bounds,
    })
}

/// `f(feature, value)` over rows of `dim` features.
fn per_feature(v: &[f32], dim: usize, f: impl Fn(usize, f32) -> f32) -> Vec<f32> {
    v.iter().enumerate().map(|(j, &x)| f(j % dim, x)).collect()
}

/// `--out` must not be `--inputs` (nor the checkpoint's own files): writing would destroy them.
fn refuse_overwriting_inputs(a: &PredictArgs) -> Result<()> {
    let protected = [
        ("--inputs", a.inputs.clone()),
        (
            "the checkpoint's model.safetensors",
            a.checkpoint.join("model.safetensors"),
        ),
        (
            "the checkpoint's config.json",
            a.checkpoint.join("config.json"),
        ),
    ];
    for (what, path) in protected {
        if same_file(&a.out, &path) {
            return Err(Error::Input(format!(
                "--out {} is {what}; refusing to overwrite it",
                a.out.display()
            )));
        }
    }
    Ok(())
}

/// Whether two paths name one existing file (through links and `..`, by device and inode).
fn same_file(a: &Path, b: &Path) -> bool {
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        #[cfg(unix)]
        (Ok(x), Ok(y)) => {
            use std::os::unix::fs::MetadataExt;
            x.dev() == y.dev() && x.ino() == y.ino()
        }
        #[cfg(not(unix))]
        (Ok(_), Ok(_)) => match (a.canonicalize(), b.canonicalize()) {
            (Ok(x), Ok(y)) => x == y,
            _ => false,
        },
        _ => false,
    }
}

/// Writes OUT through [`crate::fsio::write_file`]: a regular file is replaced by a rename, so a
/// failed write never leaves a half-written file under the requested name; a FIFO or a device
/// is written in place, never replaced.
fn write_outputs(
    path: &Path,
    rows: usize,
    dim: usize,
    action: &[f32],
    norm: &[f32],
    out_of_bounds: Option<&str>,
) -> Result<()> {
    let a: Vec<u8> = action.iter().flat_map(|x| x.to_le_bytes()).collect();
    let n: Vec<u8> = norm.iter().flat_map(|x| x.to_le_bytes()).collect();
    fn view(b: &[u8], rows: usize, dim: usize) -> Result<safetensors::tensor::TensorView<'_>> {
        safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![rows, dim], b)
            .map_err(|e| Error::Input(format!("output: {e:?}")))
    }
    let views = vec![
        ("action".to_string(), view(&a, rows, dim)?),
        ("action.normalized".to_string(), view(&n, rows, dim)?),
    ];
    let metadata = out_of_bounds.map(|m| [("out_of_bounds".to_string(), m.to_string())].into());
    let bytes = safetensors::serialize(views, metadata)
        .map_err(|e| Error::Input(format!("cannot write {}: {e:?}", path.display())))?;
    crate::fsio::write_file(path, &bytes)
}
