//! `flashvla_rs._native`: the flashvla runtime as a Python extension module (PyO3, abi3).
//!
//! Everything here owns what it holds ([`Policy`], [`Streamer`], [`Controller`] are `Send`, with
//! no lifetimes), so the Python objects are plain `#[pyclass]`es over a `Mutex`. Three rules run
//! through the file:
//! - the GIL is released (`Python::detach`) around every call into the model, and a class's mutex
//!   is only ever taken after that, without the GIL (a thread holding the GIL while it waits on
//!   the mutex would deadlock the one that holds the mutex and wants the GIL back);
//! - numpy inputs are read in place where their layout allows (C-contiguous, aligned, the right
//!   dtype), while the GIL is held, and turned into owned, model-ready inputs (the images resized)
//!   before the GIL is released, so no Python thread can write to them while Rust reads;
//! - flashvla's errors become exceptions (subclasses of `FlashVLAError`) carrying the same
//!   message `flashvla` itself prints.

use flashvla::control::worker::{PolicySource, PolicyWorker, WorkerOptions};
use flashvla::control::{ActionSource, ControlOptions, Controller as RsController, HoldAction};
use flashvla::model::rtc::{Leftover, PrefixSchedule, RtcConfig, RtcRequest};
use flashvla::preprocess::lerobot::{self, Expect, RawObservation};
use flashvla::preprocess::raw::{Dtype, RawArray};
use flashvla::{
    DecodeMode, Device, Error, Gpu, GpuOptions, IsolatedDecoder, Observation, Policy as RsPolicy,
    Preprocessor, Step as RsStep, StreamOptions, Streamer as RsStreamer,
};
use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyTypeError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyString, PyTuple};
use std::borrow::Cow;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

create_exception!(
    flashvla_rs,
    FlashVLAError,
    PyException,
    "Base of every error flashvla raises; the message is flashvla's own."
);
create_exception!(
    flashvla_rs,
    InputError,
    FlashVLAError,
    "A bad observation, noise or argument (flashvla's `invalid input`)."
);
create_exception!(
    flashvla_rs,
    ConfigError,
    FlashVLAError,
    "A bad policy config, or options the policy cannot serve."
);
create_exception!(
    flashvla_rs,
    CheckpointError,
    FlashVLAError,
    "A checkpoint that cannot be read or does not match its config."
);
create_exception!(
    flashvla_rs,
    GpuError,
    FlashVLAError,
    "No adapter, a device that would not open, or a GPU failure."
);
create_exception!(
    flashvla_rs,
    UnsafeActionError,
    FlashVLAError,
    "A chunk that was not finite or left the action bounds: withheld."
);
create_exception!(
    flashvla_rs,
    WorkerError,
    FlashVLAError,
    "The inference worker behind a Controller failed."
);

/// flashvla's error as the matching Python exception, with the same message.
fn err(e: Error) -> PyErr {
    let msg = e.to_string();
    match e {
        Error::Input(_) | Error::Request(_) => InputError::new_err(msg),
        Error::Config(_) => ConfigError::new_err(msg),
        Error::Checkpoint { .. } => CheckpointError::new_err(msg),
        Error::NoAdapter(_)
        | Error::Device(_)
        | Error::Launch { .. }
        | Error::Gpu { .. }
        | Error::Shader { .. } => GpuError::new_err(msg),
        Error::UnsafeAction(_) => UnsafeActionError::new_err(msg),
        Error::Worker(_) => WorkerError::new_err(msg),
        _ => FlashVLAError::new_err(msg),
    }
}

fn input(msg: impl Into<String>) -> PyErr {
    err(Error::Input(msg.into()))
}

fn lock<T>(m: &Mutex<T>) -> Result<MutexGuard<'_, T>, Error> {
    // Nothing here panics while holding a lock; a poisoned one is reported, never unwrapped.
    m.lock()
        .map_err(|_| Error::Worker("a previous call panicked while holding this object".into()))
}

// ---------------------------------------------------------------------------------------------
// numpy in and out, through `__array_interface__` (the abi3 ABI has no buffer protocol before
// Python 3.11, and numpy's C API is not part of it).

/// A numpy array read in place: `ptr` stays valid while `_keep` (the array) is alive.
struct View<'py> {
    _keep: Bound<'py, PyAny>,
    ptr: usize,
    shape: Vec<usize>,
    len: usize,
    /// Whether `numpy.ascontiguousarray` had to copy or convert the caller's array.
    copied: bool,
}

/// `obj` as a C-contiguous, aligned numpy array of `dtype` (`"float32"`, `"uint8"`, `"int64"`),
/// read in place when it already is one, converted (a copy) otherwise. `what` names it in errors.
fn view<'py>(obj: &Bound<'py, PyAny>, dtype: &str, what: &str) -> PyResult<View<'py>> {
    let py = obj.py();
    let np = py.import("numpy")?;
    let ndarray = np.getattr("ndarray")?;
    let want = np.getattr("dtype")?.call1((dtype,))?;
    let usable = |a: &Bound<'py, PyAny>| -> PyResult<bool> {
        if !a.is_instance(&ndarray)? || !a.getattr("dtype")?.eq(&want)? {
            return Ok(false);
        }
        let flags = a.getattr("flags")?;
        Ok(flags.getattr("c_contiguous")?.extract::<bool>()?
            && flags.getattr("aligned")?.extract::<bool>()?)
    };
    let (arr, copied) = if usable(obj)? {
        (obj.clone(), false)
    } else {
        let a = np
            .call_method1("ascontiguousarray", (obj, dtype))
            .map_err(|e| {
                input(format!(
                    "`{what}` cannot be read as a {dtype} array: {}",
                    e.value(py)
                ))
            })?;
        if !usable(&a)? {
            // ascontiguousarray can hand back an unaligned view; a fresh copy is aligned.
            (np.call_method1("array", (&a, dtype))?, true)
        } else {
            (a, true)
        }
    };
    let iface = arr.getattr("__array_interface__")?;
    let data = iface.get_item("data")?;
    let ptr: usize = data.get_item(0)?.extract()?;
    let shape: Vec<usize> = iface.get_item("shape")?.extract()?;
    let len = shape.iter().product();
    Ok(View {
        _keep: arr,
        ptr,
        shape,
        len,
        copied,
    })
}

/// A new `float32` numpy array of `shape` filled from `data`.
fn to_numpy<'py>(py: Python<'py>, shape: &[usize], data: &[f32]) -> PyResult<Bound<'py, PyAny>> {
    debug_assert_eq!(shape.iter().product::<usize>(), data.len());
    let np = py.import("numpy")?;
    let arr = np.call_method1("empty", (PyTuple::new(py, shape)?, "float32"))?;
    let iface = arr.getattr("__array_interface__")?;
    let ptr: usize = iface.get_item("data")?.get_item(0)?.extract()?;
    if !data.is_empty() {
        // SAFETY: a fresh C-contiguous float32 array of exactly data.len() elements.
        unsafe { std::ptr::copy_nonoverlapping(data.as_ptr(), ptr as *mut f32, data.len()) };
    }
    Ok(arr)
}

/// A numpy array (or anything `numpy.asarray` takes) in its own dtype, for the observation
/// decoder: read in place where it is a C-contiguous, aligned ndarray, converted to the
/// native-order dtype otherwise, and to float32 (as before the decoder) where the decoder has no
/// such dtype. `what` names it in errors.
struct RawView<'py> {
    view: View<'py>,
    dtype: Dtype,
}

fn raw_view<'py>(obj: &Bound<'py, PyAny>, what: &str) -> PyResult<RawView<'py>> {
    let np = obj.py().import("numpy")?;
    let name = np
        .call_method1("asarray", (obj,))
        .and_then(|a| a.getattr("dtype")?.getattr("name")?.extract::<String>())
        .ok();
    Ok(match name.as_deref().and_then(Dtype::from_name) {
        Some(dtype) => RawView {
            view: view(obj, dtype.name(), what)?,
            dtype,
        },
        None => RawView {
            view: view(obj, "float32", what)?,
            dtype: Dtype::F32,
        },
    })
}

impl RawView<'_> {
    /// The decoder's view of the array (numpy's native order is little-endian on every target
    /// the wheel is built for).
    fn raw(&self, what: &str) -> PyResult<RawArray<'_>> {
        let n = self.view.len * self.dtype.size();
        let bytes: &[u8] = if n == 0 {
            &[]
        } else {
            // SAFETY: a live, C-contiguous array of `len` elements of `dtype`.
            unsafe { std::slice::from_raw_parts(self.view.ptr as *const u8, n) }
        };
        RawArray::new(what, self.dtype, self.view.shape.clone(), bytes).map_err(err)
    }
}

/// Flat values (noise, a hold action) of any shape and numeric dtype, converted to f32 by the
/// decoder's exact rule.
fn floats(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<f32>> {
    let v = raw_view(obj, what)?;
    let raw = v.raw(what)?;
    Ok(raw.to_f32(what).map_err(err)?.into_owned())
}

/// A LeRobot-named observation dict → flashvla's model-ready [`Observation`], with the GIL held
/// (the caller's arrays are read in place, then only owned data leaves), by the observation
/// decoder `predict` and `serve` share ([`flashvla::preprocess::lerobot`]).
///
/// Keys: `observation.images.<camera>` (uint8 `[H, W, 3]`, or floats `[3, H, W]` in [0, 1],
/// among the layouts the decoder takes; a batch of 1 allowed), `observation.state` (raw), and
/// either `task` (a string, or a list of one) or `observation.language.tokens` (with an optional
/// `observation.language.attention_mask`). Other keys are ignored: LeRobot batches carry more.
fn observation(
    pre: &Preprocessor,
    expect: &Expect,
    obs: &Bound<'_, PyAny>,
) -> PyResult<Observation> {
    let dict = obs.cast::<PyDict>().map_err(|_| {
        PyTypeError::new_err(format!(
            "an observation is a dict of LeRobot names (observation.images.<camera>, \
             observation.state, task), not {}",
            obs.get_type().name().map_or("?".into(), |n| n.to_string())
        ))
    })?;
    let mut views: Vec<(String, RawView)> = Vec::new();
    for (k, v) in dict.iter() {
        let Ok(key) = k.extract::<String>() else {
            continue;
        };
        if key == lerobot::NOISE || !lerobot::is_input_key(&key) {
            continue;
        }
        let view = raw_view(&v, &key)?;
        views.push((key, view));
    }
    // The task is read only where no token ids are given.
    let task = match dict.get_item(lerobot::TOKENS)? {
        Some(_) => None,
        None => match dict.get_item(lerobot::TASK)? {
            Some(t) => Some(Cow::Owned(task_string(&t)?)),
            None => None,
        },
    };
    let arrays = views
        .iter()
        .map(|(k, v)| Ok((k.as_str(), v.raw(k)?)))
        .collect::<PyResult<Vec<_>>>()?;
    let raw = RawObservation::from_lerobot(arrays, task).map_err(err)?;
    Ok(raw.decode(pre, expect).map_err(err)?.obs)
}

/// `task` as LeRobot passes it: a string, or a batch of one.
fn task_string(task: &Bound<'_, PyAny>) -> PyResult<String> {
    if let Ok(s) = task.cast::<PyString>() {
        return Ok(s.to_string());
    }
    if let Ok(l) = task.cast::<PyList>() {
        if l.len() == 1 {
            if let Ok(s) = l.get_item(0)?.cast::<PyString>() {
                return Ok(s.to_string());
            }
        }
        return Err(input(format!(
            "`task` is a list of {} items; flashvla_rs decodes one observation (one task string) at a time",
            l.len()
        )));
    }
    Err(input("`task` must be a string (or a list of one string)"))
}

/// What the decoder checks an observation against.
fn expect(state_dim: usize) -> Expect {
    Expect {
        state_dim,
        noise_shape: None,
    }
}

/// `"auto"` (the GPU, else the CPU twins), `"gpu"` (the GPU or an error), `"cpu"` (the CPU
/// twins), or a case-insensitive substring of an adapter's name.
fn device(name: &str) -> Result<Device, Error> {
    match name.to_ascii_lowercase().as_str() {
        "auto" => Ok(Device::Auto),
        "gpu" => Ok(Device::AnyGpu),
        "cpu" | "cpu-twins" | "cpu_twins" => Ok(Device::CpuTwins),
        _ => {
            let opts = GpuOptions {
                adapter: Some(name.to_string()),
                ..GpuOptions::from_env()?
            };
            Ok(Device::Gpu(Arc::new(Gpu::new(&opts)?)))
        }
    }
}

/// An RTC leftover: `[rows, action_dim]` (or LeRobot's batch of one, `[1, rows, action_dim]`;
/// an empty array is no rows), flattened.
fn leftover(obj: &Bound<'_, PyAny>, action_dim: usize) -> PyResult<Vec<f32>> {
    let what = "prev_chunk_left_over";
    let v = raw_view(obj, what)?;
    let shape = v.view.shape.clone();
    let ok = match shape[..] {
        [_, d] | [1, _, d] => d == action_dim,
        [0] => true,
        _ => false,
    };
    if !ok {
        return Err(input(format!(
            "{what} has shape {shape:?}; expected [rows, {action_dim}] (the un-executed rows of \
             the last chunk)"
        )));
    }
    floats(obj, what)
}

fn chunk_to_numpy<'py>(
    py: Python<'py>,
    chunk: &[Vec<f32>],
    dim: usize,
) -> PyResult<Bound<'py, PyAny>> {
    to_numpy(py, &[chunk.len(), dim], &chunk.concat())
}

// ---------------------------------------------------------------------------------------------

/// A loaded policy: a checkpoint directory (canonical, LeRobot, openpi or a FlashVLA fine-tune)
/// on a device.
#[pyclass(module = "flashvla_rs", name = "Policy", frozen)]
struct Policy {
    policy: RsPolicy,
    pre: Arc<Preprocessor>,
    /// The isolated decoder, built on first use (its GPU plan is reused across calls).
    isolated: Mutex<Option<IsolatedDecoder>>,
    path: PathBuf,
}

#[pymethods]
impl Policy {
    /// Loads `path` on `device` (`"auto"`: the adapter `FLASHVLA_*` picks, else the CPU twins;
    /// `"gpu"`: that adapter or an error; `"cpu"`: the CPU twins; anything else names an
    /// adapter). `tokenizer` names a
    /// tokenizer.json (or its directory) where the checkpoint has none.
    #[new]
    #[pyo3(signature = (path, device = "auto", tokenizer = None))]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        device: &str,
        tokenizer: Option<PathBuf>,
    ) -> PyResult<Self> {
        let dev = device.to_string();
        let dir = path.clone();
        let (policy, pre) = py
            .detach(move || -> Result<_, Error> {
                let policy = RsPolicy::builder(&dir).device(self::device(&dev)?).load()?;
                let pre = policy.preprocessor(tokenizer.as_deref())?;
                Ok((policy, pre))
            })
            .map_err(err)?;
        Ok(Policy {
            policy,
            pre: Arc::new(pre),
            isolated: Mutex::new(None),
            path,
        })
    }

    /// One isolated chunk, `[chunk_size, action_dim]` float32, un-normalised: S Euler steps
    /// from `noise` (`[chunk_size, max_action_dim]`, standard normal) or from Philox at `seed`.
    ///
    /// Real-Time Chunking (LeRobot's keyword arguments): `prev_chunk_left_over`, the last
    /// chunk's rows not yet executed (`[rows, action_dim]`, or `[1, rows, action_dim]`, as this
    /// method returned them: un-normalised), steers the new chunk towards them over
    /// `inference_delay` rows weighted 1 and up to `execution_horizon` rows falling to 0
    /// (settings: [`Policy::set_rtc`], LeRobot's defaults until set). Dropping the first
    /// `inference_delay` rows of the result is the caller's, as in LeRobot's action queue.
    #[pyo3(signature = (observation, noise = None, seed = 0, inference_delay = None, prev_chunk_left_over = None, execution_horizon = None))]
    #[allow(clippy::too_many_arguments)]
    fn predict_action_chunk<'py>(
        &self,
        py: Python<'py>,
        observation: &Bound<'py, PyAny>,
        noise: Option<&Bound<'py, PyAny>>,
        seed: u64,
        inference_delay: Option<usize>,
        prev_chunk_left_over: Option<&Bound<'py, PyAny>>,
        execution_horizon: Option<usize>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let cfg = self.policy.config();
        let obs = self::observation(&self.pre, &expect(cfg.state_dim), observation)?;
        let noise = noise.map(|n| floats(n, "noise")).transpose()?;
        let leftover = prev_chunk_left_over
            .map(|l| leftover(l, cfg.action_dim))
            .transpose()?;
        if leftover.is_some() && inference_delay.is_none() {
            return Err(input(
                "prev_chunk_left_over needs inference_delay (rows executed while this chunk is \
                 inferred)",
            ));
        }
        let chunk = py
            .detach(|| -> Result<_, Error> {
                let mut slot = lock(&self.isolated)?;
                if slot.is_none() {
                    *slot = Some(self.policy.isolated_decoder()?);
                }
                let dec = slot.as_mut().expect("set above");
                match &leftover {
                    Some(l) => dec.decode_rtc(
                        &obs,
                        noise.as_deref(),
                        seed,
                        &RtcRequest {
                            leftover: Leftover::Raw(l),
                            inference_delay: inference_delay.expect("checked above"),
                            execution_horizon,
                        },
                    ),
                    None => dec.decode(&obs, noise.as_deref(), seed),
                }
            })
            .map_err(err)?;
        chunk_to_numpy(py, &chunk, cfg.action_dim)
    }

    /// Real-Time Chunking's settings for later `predict_action_chunk` calls (LeRobot's
    /// `RTCConfig`): `prefix_attention_schedule` `"zeros"`, `"ones"`, `"linear"` or `"exp"`
    /// (LeRobot's names in any case), the guidance cap and the default execution horizon.
    #[pyo3(signature = (prefix_attention_schedule = "linear", max_guidance_weight = 10.0, execution_horizon = 10))]
    fn set_rtc(
        &self,
        py: Python<'_>,
        prefix_attention_schedule: &str,
        max_guidance_weight: f32,
        execution_horizon: usize,
    ) -> PyResult<()> {
        let cfg = RtcConfig {
            prefix_attention_schedule: PrefixSchedule::parse(prefix_attention_schedule)
                .map_err(err)?,
            max_guidance_weight,
            execution_horizon,
        };
        cfg.validate().map_err(err)?;
        py.detach(|| -> Result<_, Error> {
            let mut slot = lock(&self.isolated)?;
            if slot.is_none() {
                *slot = Some(self.policy.isolated_decoder()?);
            }
            slot.as_mut().expect("set above").set_rtc_config(cfg)
        })
        .map_err(err)
    }

    /// A streaming decoder for one episode at a time (FlashVLA checkpoints; `stock=True`
    /// streams a stock one anyway, as an experiment).
    #[pyo3(signature = (seed = 0, stock = false))]
    fn streamer(&self, py: Python<'_>, seed: u64, stock: bool) -> PyResult<Streamer> {
        let s = py
            .detach(|| {
                let opts = StreamOptions { seed };
                if stock {
                    self.policy.stock_streamer(opts)
                } else {
                    self.policy.streamer(opts)
                }
            })
            .map_err(err)?;
        Ok(Streamer {
            inner: Mutex::new(s),
            pre: Arc::clone(&self.pre),
            rows: self.policy.config().stream.chunk_size,
            dim: self.policy.config().action_dim,
            state_dim: self.policy.config().state_dim,
        })
    }

    /// `smolvla` or `pi05`.
    #[getter]
    fn family(&self) -> String {
        format!("{:?}", self.policy.config().family).to_lowercase()
    }
    /// Whether this is a FlashVLA streaming fine-tune.
    #[getter]
    fn streaming(&self) -> bool {
        self.policy.config().streaming
    }
    /// `gpu` or `cpu`.
    #[getter]
    fn backend(&self) -> &'static str {
        self.policy.backend().name()
    }
    /// The GPU adapter's name (`None` on the CPU twins).
    #[getter]
    fn adapter(&self) -> Option<String> {
        self.policy.gpu().map(|g| g.info().name.clone())
    }
    /// Action dims of a chunk row.
    #[getter]
    fn action_dim(&self) -> usize {
        self.policy.config().action_dim
    }
    /// The padded action width the noise has.
    #[getter]
    fn max_action_dim(&self) -> usize {
        self.policy.config().max_action_dim
    }
    /// Raw state dims.
    #[getter]
    fn state_dim(&self) -> usize {
        self.policy.config().state_dim
    }
    /// Rows of an isolated chunk.
    #[getter]
    fn chunk_size(&self) -> usize {
        self.policy.config().isolated.chunk_size
    }
    /// Isolated denoising steps S.
    #[getter]
    fn num_steps(&self) -> usize {
        self.policy.config().isolated.num_steps
    }
    /// Rows of a streamed chunk (C).
    #[getter]
    fn stream_chunk_size(&self) -> usize {
        self.policy.config().stream.chunk_size
    }
    /// Slots N of the streaming buffer (N − 1 cold ticks hold after a reset).
    #[getter]
    fn num_slots(&self) -> usize {
        self.policy.config().stream.num_slots
    }
    /// Camera names, in prefix order.
    #[getter]
    fn cameras(&self) -> Vec<String> {
        self.policy.config().cameras.clone()
    }
    /// How many cameras may be absent.
    #[getter]
    fn empty_cameras(&self) -> usize {
        self.policy.config().empty_cameras
    }
    /// The checkpoint directory.
    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }

    fn __repr__(&self) -> String {
        format!(
            "Policy({:?}, family={}, streaming={}, backend={})",
            self.path.display().to_string(),
            self.family(),
            self.streaming(),
            self.backend()
        )
    }
}

/// What one streaming tick produced.
#[pyclass(module = "flashvla_rs", name = "Step", frozen)]
struct Step {
    hold: bool,
    actions: Py<PyAny>,
}

#[pymethods]
impl Step {
    /// `"hold"` (the cold start's hold action) or `"chunk"` (an executable chunk).
    #[getter]
    fn kind(&self) -> &'static str {
        if self.hold {
            "hold"
        } else {
            "chunk"
        }
    }
    /// Whether this is the cold start's hold action.
    #[getter]
    fn is_hold(&self) -> bool {
        self.hold
    }
    /// `[rows, action_dim]` float32, un-normalised.
    #[getter]
    fn actions(&self, py: Python<'_>) -> Py<PyAny> {
        self.actions.clone_ref(py)
    }
    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let shape = self.actions.bind(py).getattr("shape")?.repr()?.to_string();
        Ok(format!(
            "Step(kind={:?}, actions shape {shape})",
            self.kind()
        ))
    }
}

/// FlashVLA's streaming decoder for one episode at a time.
#[pyclass(module = "flashvla_rs", name = "Streamer", frozen)]
struct Streamer {
    inner: Mutex<RsStreamer>,
    pre: Arc<Preprocessor>,
    rows: usize,
    dim: usize,
    state_dim: usize,
}

#[pymethods]
impl Streamer {
    /// Starts a new episode: slot 0 gets `noise` (`[C, max_action_dim]`) or the seed's Philox
    /// noise; the next N − 1 ticks are the cold start.
    #[pyo3(signature = (noise = None))]
    fn reset(&self, py: Python<'_>, noise: Option<&Bound<'_, PyAny>>) -> PyResult<()> {
        let noise = noise.map(|n| floats(n, "noise")).transpose()?;
        py.detach(|| lock(&self.inner)?.reset_with_noise(noise.as_deref()))
            .map_err(err)
    }

    /// The fresh slot the next tick puts in the buffer (`[C, max_action_dim]`) instead of Philox.
    fn set_next_noise(&self, py: Python<'_>, noise: &Bound<'_, PyAny>) -> PyResult<()> {
        let noise = floats(noise, "noise")?;
        py.detach(|| lock(&self.inner)?.set_next_noise(&noise))
            .map_err(err)
    }

    /// One tick: `observation` (if given) is encoded first (vision tower and prefill), then one
    /// expert pass; returns the popped chunk or, during the cold start, the hold action.
    #[pyo3(signature = (observation = None))]
    fn step<'py>(
        &self,
        py: Python<'py>,
        observation: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Step> {
        let obs = observation
            .map(|o| self::observation(&self.pre, &expect(self.state_dim), o))
            .transpose()?;
        let step = py
            .detach(|| -> Result<RsStep, Error> {
                let mut s = lock(&self.inner)?;
                if let Some(obs) = &obs {
                    s.observe(obs)?;
                }
                s.step()
            })
            .map_err(err)?;
        let actions = chunk_to_numpy(py, step.actions(), self.dim)?.unbind();
        Ok(Step {
            hold: step.is_hold(),
            actions,
        })
    }

    /// Encodes an observation without ticking (the next `step()` decodes against it).
    fn observe(&self, py: Python<'_>, observation: &Bound<'_, PyAny>) -> PyResult<()> {
        let obs = self::observation(&self.pre, &expect(self.state_dim), observation)?;
        py.detach(|| lock(&self.inner)?.observe(&obs)).map_err(err)
    }

    /// Whether the next tick is still a cold-start tick.
    #[getter]
    fn is_cold(&self, py: Python<'_>) -> PyResult<bool> {
        py.detach(|| lock(&self.inner).map(|s| s.is_cold()))
            .map_err(err)
    }
    /// Rows of a chunk (C).
    #[getter]
    fn chunk_size(&self) -> usize {
        self.rows
    }
}

/// The async controller (horizon E, delay d): inference runs on a worker thread while `act`
/// hands out the current chunk's actions.
#[pyclass(module = "flashvla_rs", name = "Controller", frozen)]
struct Controller {
    inner: Mutex<RsController>,
    pre: Arc<Preprocessor>,
    dim: usize,
    state_dim: usize,
    _worker: Arc<PolicyWorker>,
}

#[pymethods]
impl Controller {
    /// Loads `path` on its own inference worker. `horizon` E actions run from each chunk; the
    /// next inference starts `delay` d actions before the boundary. `period` (seconds) is the
    /// loop's nominal period, for the jitter metric; `hold` a fixed action for deadline misses
    /// (default: repeat the last one); `mode` `"streaming"` or `"isolated"` (default: the
    /// checkpoint's own). `rtc=True` (isolated) sends each launch the current chunk's
    /// un-executed rows as Real-Time Chunking's leftover (LeRobot's default RTC settings) and
    /// runs each new chunk from row d.
    #[new]
    #[pyo3(signature = (path, horizon, delay, device = "auto", skip_stale = false, period = None, seed = 0, hold = None, mode = None, rtc = false))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        horizon: usize,
        delay: usize,
        device: &str,
        skip_stale: bool,
        period: Option<f64>,
        seed: u64,
        hold: Option<&Bound<'_, PyAny>>,
        mode: Option<&str>,
        rtc: bool,
    ) -> PyResult<Self> {
        let hold = hold.map(|h| floats(h, "hold")).transpose()?;
        let mode = match mode {
            None => None,
            Some("streaming") => Some(DecodeMode::Streaming),
            Some("isolated") => Some(DecodeMode::Isolated),
            Some(m) => {
                return Err(input(format!(
                    "mode `{m}`: expected \"streaming\" or \"isolated\""
                )))
            }
        };
        let period = match period {
            Some(p) if !(p.is_finite() && p > 0.0 && p < 3600.0) => {
                return Err(input(format!(
                    "period {p} s: expected a positive number of seconds"
                )))
            }
            p => p.map(Duration::from_secs_f64),
        };
        let dev = device.to_string();
        let (ctl, worker) = py
            .detach(move || -> Result<_, Error> {
                let mut wo = WorkerOptions::new(PolicySource::Dir(path), self::device(&dev)?);
                wo.mode = mode;
                wo.rtc = rtc.then(RtcConfig::default);
                let worker = PolicyWorker::spawn(wo)?;
                let mut opts = ControlOptions::new(horizon, delay);
                opts.skip_stale = skip_stale;
                opts.rtc = rtc;
                opts.period = period;
                opts.seed = seed;
                if let Some(h) = hold {
                    opts.on_miss = HoldAction::Fixed(h);
                }
                let ctl = RsController::new(&worker, opts)?;
                Ok((ctl, worker))
            })
            .map_err(err)?;
        let info = worker.info();
        Ok(Controller {
            pre: Arc::clone(&info.preprocessor),
            dim: info.action_dim,
            state_dim: info.state_dim,
            inner: Mutex::new(ctl),
            _worker: worker,
        })
    }

    /// One control step: `(action [action_dim] float32, source)`, source one of `"policy"`,
    /// `"cold_hold"`, `"deadline_miss"`, `"fault"`. Never waits for an inference (except the
    /// first step of an episode, and every boundary when d = 0, which are synchronous).
    fn act<'py>(
        &self,
        py: Python<'py>,
        observation: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyAny>, &'static str)> {
        let obs = self::observation(&self.pre, &expect(self.state_dim), observation)?;
        let mut out = vec![0.0f32; self.dim];
        let src = py
            .detach(|| lock(&self.inner)?.act_into(&obs, &mut out))
            .map_err(err)?;
        let src = match src {
            ActionSource::Policy => "policy",
            ActionSource::ColdHold => "cold_hold",
            ActionSource::DeadlineMiss => "deadline_miss",
            ActionSource::Fault => "fault",
        };
        Ok((to_numpy(py, &[self.dim], &out)?, src))
    }

    /// Ends the episode (waits for an in-flight inference to end).
    fn reset(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| lock(&self.inner)?.reset()).map_err(err)
    }

    /// Counters and latency percentiles (milliseconds) as a dict.
    fn metrics<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let json = py
            .detach(|| -> Result<String, Error> {
                let r = lock(&self.inner)?.metrics().report();
                serde_json::to_string(&r).map_err(|e| Error::Worker(e.to_string()))
            })
            .map_err(err)?;
        py.import("json")?.call_method1("loads", (json,))
    }

    /// The latest failed inference's message, if any, until taken.
    fn take_error(&self, py: Python<'_>) -> PyResult<Option<String>> {
        py.detach(|| lock(&self.inner).map(|mut c| c.take_error().map(|e| e.to_string())))
            .map_err(err)
    }

    /// Whether an inference is running.
    #[getter]
    fn in_flight(&self, py: Python<'_>) -> PyResult<bool> {
        py.detach(|| lock(&self.inner).map(|c| c.in_flight()))
            .map_err(err)
    }
}

/// Whether the `copied` flag of a read says the input was read in place (for tests): returns
/// `True` when `array` can be read without a copy as `dtype`.
#[pyfunction]
fn _reads_in_place(array: &Bound<'_, PyAny>, dtype: &str) -> PyResult<bool> {
    Ok(!view(array, dtype, "array")?.copied)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_class::<Policy>()?;
    m.add_class::<Streamer>()?;
    m.add_class::<Step>()?;
    m.add_class::<Controller>()?;
    m.add_function(wrap_pyfunction!(_reads_in_place, m)?)?;
    m.add("FlashVLAError", py.get_type::<FlashVLAError>())?;
    m.add("InputError", py.get_type::<InputError>())?;
    m.add("ConfigError", py.get_type::<ConfigError>())?;
    m.add("CheckpointError", py.get_type::<CheckpointError>())?;
    m.add("GpuError", py.get_type::<GpuError>())?;
    m.add("UnsafeActionError", py.get_type::<UnsafeActionError>())?;
    m.add("WorkerError", py.get_type::<WorkerError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
