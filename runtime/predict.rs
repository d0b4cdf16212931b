//! `flashvla predict`: one observation file in LeRobot's names, one action chunk out.
//!
//! IN (safetensors, batch 1, decoded by [`crate::preprocess::lerobot`] as the wheel's and
//! `serve`'s observations are): `observation.images.<camera>` (f32 `[3, H, W]` in [0, 1] or u8
//! `[H, W, 3]`, among the layouts it takes), `observation.state` (raw; integers only where f32
//! holds them exactly), either `observation.language.tokens` (integer `[L]`) with
//! `observation.language.attention_mask` (`[L]`) or the task string in the metadata key
//! `task`, and optionally `noise` (f32 `[chunk, max_action_dim]`: the chunk's noise when isolated,
//! slot 0's at the reset when streaming) and, streaming, `noise.fresh` (f32 `[ticks, C,
//! max_action_dim]`: each tick's fresh slot), so a reference stream is reproduced exactly.
//! OUT: `action` (f32 `[chunk, action_dim]`, un-normalised) and `action.normalized`.

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::guard::{check_chunk, find_fault, BoundsChoice};
use crate::model::Observation;
use crate::preprocess::lerobot::{self, Decoded, Expect, RawObservation};
use crate::preprocess::prompt::{find_tokenizer, PromptTokenizer};
use crate::preprocess::raw::{Dtype, RawArray};
use crate::preprocess::Preprocessor;
use crate::{DecodeMode, Device, Policy, StreamOptions};
use std::borrow::Cow;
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

/// Reads `path` whole through [`crate::fsio`]: a regular file only (a FIFO must not block, a
/// device not eat the memory), at most `cap` bytes.
pub fn read_capped(path: &Path, cap: u64) -> Result<Vec<u8>> {
    crate::fsio::read_limited(path, crate::fsio::Kind::Inputs, cap)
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
    let p = label;
    let not_st =
        |e: safetensors::SafeTensorError| bad_input(p, format!("not a safetensors file: {e}"));
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(not_st)?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).map_err(not_st)?;
    let meta = meta.metadata().clone().unwrap_or_default();
    // The file's tensors as raw arrays, in place; the one decoder does the rest
    // (`preprocess::lerobot`). Its errors name the key; here they also name the file.
    let in_file = |e: Error| match e {
        Error::Input(m) => bad_input(p, m),
        e => e,
    };
    let tensors = st.tensors();
    let mut named = Vec::new();
    let mut fresh = None;
    for (name, t) in &tensors {
        if !lerobot::is_input_key(name) && name != "noise.fresh" {
            continue;
        }
        let dtype = dtype_of(t.dtype()).ok_or_else(|| {
            bad_input(
                p,
                format!(
                    "`{name}` is {:?}, a dtype flashvla does not read",
                    t.dtype()
                ),
            )
        })?;
        let raw = RawArray::new(name, dtype, t.shape(), t.data()).map_err(in_file)?;
        if name == "noise.fresh" {
            fresh = Some(raw.to_f32(name).map_err(in_file)?.into_owned());
        } else {
            named.push((name.as_str(), raw));
        }
    }
    let task = meta.get(lerobot::TASK).map(|t| Cow::Borrowed(t.as_str()));
    let raw = RawObservation::from_lerobot(named, task).map_err(in_file)?;
    // The tokenizer is looked for only when the prompt is to be built here.
    let tokenizer = if raw.needs_tokenizer() {
        let prompt = policy.prompt_info().cloned().unwrap_or_default();
        let path = find_tokenizer(
            checkpoint,
            prompt.vlm_dir.as_deref().and_then(|d| d.to_str()),
            tokenizer,
        )?;
        Some(PromptTokenizer::load(
            &path,
            prompt.tokenizer_max_length.max(1),
        )?)
    } else {
        None
    };
    let expect = Expect {
        state_dim: cfg.state_dim,
        noise_shape: None,
    };
    let Decoded { obs, noise } = raw
        .decode(&Preprocessor::new(cfg, tokenizer), &expect)
        .map_err(in_file)?;
    Ok(PredictInputs { obs, noise, fresh })
}

/// safetensors' element types as the decoder's.
fn dtype_of(d: safetensors::Dtype) -> Option<Dtype> {
    use safetensors::Dtype as S;
    Some(match d {
        S::BOOL => Dtype::Bool,
        S::U8 => Dtype::U8,
        S::I8 => Dtype::I8,
        S::U16 => Dtype::U16,
        S::I16 => Dtype::I16,
        S::U32 => Dtype::U32,
        S::I32 => Dtype::I32,
        S::U64 => Dtype::U64,
        S::I64 => Dtype::I64,
        S::F16 => Dtype::F16,
        S::BF16 => Dtype::BF16,
        S::F32 => Dtype::F32,
        S::F64 => Dtype::F64,
        _ => return None,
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
