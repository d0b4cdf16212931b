//! The public API: a [`Policy`] (owned, `Send`, cheap to clone), its FlashVLA [`Streamer`] and
//! the stock [`IsolatedDecoder`].
//!
//! The buffer holds N slots × C actions × max_action_dim, slot 0 cleanest. A steady tick runs one
//! expert pass over all N·C tokens (slot i at t = (i+1)/N, chunk-wise causal attention), Euler
//! `x ← x − v/N`, pops slot 0 as the executable chunk, shifts left and puts fresh noise in slot
//! N−1. After `reset()` come N−1 cold ticks in which only the first k+1 slots are real (slot i at
//! t = (N−k+i)/N), nothing is popped, and slot k+1 receives fresh noise; each returns the hold
//! action. Both tick kinds are the same computation driven by a different per-tick state.
//!
//! Noise comes from Philox keyed by (seed, tick, element): `reset()` fills slot 0 at tick 0 and the
//! k-th step after it draws at tick k + 1, so the same seed gives the same stream.

mod decoder;
mod isolated;
mod streamer;

pub use isolated::IsolatedDecoder;
pub use streamer::{PendingStep, Streamer};

use crate::config::PolicyConfig;
use crate::error::{Error, Result};
use crate::families::PromptInfo;
use crate::gpu::Gpu;
use crate::guard::{ActionBounds, BoundsChoice};
use crate::model::reference::Oracle;
use crate::plan::GpuModel;
use crate::preprocess::Preprocessor;
use crate::weights::{Checkpoint, WeightSource};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Un-normalised actions, `[chunk][action_dim]`.
pub type Chunk = Vec<Vec<f32>>;

/// What one streaming tick produced.
#[derive(Clone, Debug, PartialEq)]
pub enum Step {
    /// Cold start: the hold action, repeated for the chunk.
    Hold(Chunk),
    /// An executable chunk.
    Chunk(Chunk),
}

impl Step {
    /// The chunk's rows, hold or not.
    pub fn actions(&self) -> &Chunk {
        match self {
            Step::Hold(c) | Step::Chunk(c) => c,
        }
    }
    /// Whether this is the cold start's hold action.
    pub fn is_hold(&self) -> bool {
        matches!(self, Step::Hold(_))
    }
}

/// Stream settings chosen by the caller.
#[derive(Clone, Copy, Debug, Default)]
pub struct StreamOptions {
    /// Seed of the stream's Philox noise.
    pub seed: u64,
}

/// Which kernels run a policy.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum Backend {
    /// The GPU when wgpu finds an adapter, else the CPU twins with a one-line notice (see
    /// [`Device::Auto`]). A loaded policy reports `Gpu` or `Cpu`, never `Auto`.
    #[default]
    Auto,
    /// The replayed GPU step plan; an error without an adapter.
    Gpu,
    /// The kernels' CPU twins: exact, no GPU needed; slower than a GPU on large models.
    Cpu,
}

impl Backend {
    /// `auto`, `gpu` or `cpu`.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Auto => "auto",
            Backend::Gpu => "gpu",
            Backend::Cpu => "cpu",
        }
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Where a policy runs.
#[derive(Clone, Default)]
pub enum Device {
    /// The adapter [`GpuOptions::from_env`](crate::GpuOptions::from_env) picks; where wgpu finds
    /// none and no `FLASHVLA_BACKEND` / `FLASHVLA_ADAPTER` asks for one, the CPU twins, with a
    /// one-line `tracing` warning. A machine with only a Rust toolchain runs every policy this way.
    #[default]
    Auto,
    /// The adapter [`GpuOptions::from_env`](crate::GpuOptions::from_env) picks, and an error
    /// ([`Error::NoAdapter`]) without one: the GPU asked for explicitly (`--backend gpu`).
    AnyGpu,
    /// The kernels' CPU twins: exact, no GPU needed.
    CpuTwins,
    /// A device the application opened ([`Gpu::new`], [`Gpu::from_wgpu`]).
    Gpu(Arc<Gpu>),
}

impl From<Backend> for Device {
    fn from(b: Backend) -> Device {
        match b {
            Backend::Auto => Device::Auto,
            Backend::Gpu => Device::AnyGpu,
            Backend::Cpu => Device::CpuTwins,
        }
    }
}

/// The notice [`Device::Auto`] logs when it falls back to the CPU twins.
#[cfg(not(target_arch = "wasm32"))]
const CPU_FALLBACK_NOTICE: &str = "no GPU adapter found: running on the CPU twins (exact; \
     a GPU driver, or Mesa's software Vulkan device `apt-get install mesa-vulkan-drivers`, is \
     faster on large models; `--backend gpu` / FLASHVLA_BACKEND requires a GPU)";

impl Device {
    /// Opens what this names: `None` for the CPU twins.
    pub fn open(&self) -> Result<Option<Arc<Gpu>>> {
        match self {
            #[cfg(not(target_arch = "wasm32"))]
            Device::Auto => {
                let opts = crate::GpuOptions::from_env()?;
                match Gpu::new(&opts) {
                    Ok(gpu) => Ok(Some(tuned(gpu, opts.tune)?)),
                    // Only "no adapter at all": a named adapter or API that is missing, or a
                    // device that fails to open, stays an error.
                    Err(Error::NoAdapter(why)) if opts.adapter.is_none() && opts.api.is_none() => {
                        tracing::debug!("{why}");
                        tracing::warn!("{CPU_FALLBACK_NOTICE}");
                        Ok(None)
                    }
                    Err(e) => Err(e),
                }
            }
            #[cfg(not(target_arch = "wasm32"))]
            Device::AnyGpu => {
                let opts = crate::GpuOptions::from_env()?;
                Ok(Some(tuned(Gpu::new(&opts)?, opts.tune)?))
            }
            // Opening a device is a promise in the browser: the page awaits Gpu::request.
            #[cfg(target_arch = "wasm32")]
            Device::Auto | Device::AnyGpu => Err(Error::Device(
                "in the browser, open the device with `Gpu::request(..).await` and pass \
                 Device::Gpu"
                    .into(),
            )),
            Device::CpuTwins => Ok(None),
            Device::Gpu(g) => Ok(Some(Arc::clone(g))),
        }
    }
}

/// A device opened by [`Device::open`], its kernel variants from the tuning cache or measured
/// (`FLASHVLA_TUNE`, [`crate::tune::prepare`]).
#[cfg(not(target_arch = "wasm32"))]
fn tuned(gpu: Gpu, mode: crate::gpu::TuneMode) -> Result<Arc<Gpu>> {
    match crate::tune::prepare(&gpu, mode)? {
        crate::tune::Source::Measured => {
            tracing::info!("kernel variants: {}", gpu.tuning().describe())
        }
        s => tracing::debug!("kernel variants ({s:?}): {}", gpu.tuning().describe()),
    }
    Ok(Arc::new(gpu))
}

/// How far a load has come: tensors read so far out of all of them.
#[derive(Clone, Copy, Debug)]
pub struct LoadProgress<'a> {
    /// Tensors read so far.
    pub done: usize,
    /// Tensors in all.
    pub total: usize,
    /// The tensor just read.
    pub tensor: &'a str,
}

/// A load-progress callback.
type ProgressFn = Box<dyn FnMut(LoadProgress) + Send>;

/// Chooses the device and loads a policy; see [`Policy::builder`].
pub struct PolicyBuilder {
    source: Source,
    device: Device,
    progress: Option<ProgressFn>,
}

/// Where a builder's checkpoint comes from.
enum Source {
    Dir(PathBuf),
    /// A canonical `config.json`'s text and the `model.safetensors` bytes.
    Bytes {
        config: String,
        weights: Vec<u8>,
    },
}

impl PolicyBuilder {
    /// Where the policy runs (default [`Device::Auto`]).
    pub fn device(mut self, device: impl Into<Device>) -> Self {
        self.device = device.into();
        self
    }

    /// Called after each tensor is read and placed.
    pub fn on_progress(mut self, f: impl FnMut(LoadProgress) + Send + 'static) -> Self {
        self.progress = Some(Box::new(f));
        self
    }

    /// Opens the checkpoint (flashvla's canonical layout, LeRobot's or openpi's) and loads it.
    pub fn load(self) -> Result<Policy> {
        let (ck, from_dir) = match self.source {
            Source::Dir(dir) => (Checkpoint::open(dir)?, true),
            Source::Bytes { config, weights } => (Checkpoint::from_bytes(&config, weights)?, false),
        };
        let gpu = self.device.open()?;
        let mut progress = self.progress;
        let total = crate::weights::schema(&ck.config).len();
        let mut done = 0;
        let mut report = |name: &str| {
            done += 1;
            if let Some(f) = &mut progress {
                f(LoadProgress {
                    done: done.min(total),
                    total,
                    tensor: name,
                });
            }
        };
        let mut p = Policy::build(gpu, ck.config.clone(), &ck, &mut report)?;
        let inner = Arc::get_mut(&mut p.inner).expect("not shared yet");
        if from_dir {
            inner.source = Some((ck.dir.clone(), ck.prompt.clone()));
        }
        Ok(p)
    }
}

/// How a policy computes.
/// A policy's loaded weights: what its decoders ([`decoder::Decoder`]) are built from.
pub(crate) enum Engine {
    /// Shared with every CPU-twin decoder built from it.
    Cpu(Arc<Oracle>),
    Gpu {
        gpu: Arc<Gpu>,
        model: Arc<GpuModel>,
    },
}

pub(crate) struct Inner {
    pub config: PolicyConfig,
    /// Where it was loaded from, and (LeRobot layouts) how its prompts are built.
    pub source: Option<(PathBuf, Option<PromptInfo>)>,
    pub engine: Engine,
}

/// A loaded policy, on the GPU (the replayed step plan) or on the kernels' CPU twins (slow,
/// exact, the GPU path's oracle). Owned and `Send`; clones share the loaded weights.
#[derive(Clone)]
pub struct Policy {
    pub(crate) inner: Arc<Inner>,
    /// What every chunk must stay inside ([`crate::guard`]); `None`: finiteness only. Per handle:
    /// streamers and decoders take the bounds of the handle that made them.
    /// (Shared: cloning a policy, as every tick may, allocates nothing.)
    pub(crate) bounds: Option<Arc<ActionBounds>>,
}

const _: () = {
    const fn assert_send<T: Send>() {}
    assert_send::<Policy>();
    assert_send::<Streamer>();
    assert_send::<IsolatedDecoder>();
    assert_send::<Gpu>();
};

impl Policy {
    /// A builder for the checkpoint in `dir`: choose the device and a progress callback.
    pub fn builder(dir: impl AsRef<Path>) -> PolicyBuilder {
        PolicyBuilder {
            source: Source::Dir(dir.as_ref().to_path_buf()),
            device: Device::Auto,
            progress: None,
        }
    }

    /// A builder for a checkpoint already in memory: a canonical `config.json`'s text and the
    /// `model.safetensors` bytes (what a web page fetched). LeRobot and openpi layouts load from
    /// their directory only ([`crate::weights::Checkpoint::from_bytes`]).
    pub fn from_bytes(config_json: impl Into<String>, safetensors: Vec<u8>) -> PolicyBuilder {
        PolicyBuilder {
            source: Source::Bytes {
                config: config_json.into(),
                weights: safetensors,
            },
            device: Device::Auto,
            progress: None,
        }
    }

    /// Loads `dir` on the adapter [`GpuOptions::from_env`](crate::GpuOptions::from_env) picks.
    pub fn load(dir: impl AsRef<Path>) -> Result<Policy> {
        Policy::builder(dir).load()
    }

    /// Loads `dir` for the CPU-twin backend.
    pub fn load_cpu(dir: impl AsRef<Path>) -> Result<Policy> {
        Policy::builder(dir).device(Device::CpuTwins).load()
    }

    /// Loads `dir` onto `gpu`: weights streamed from the mapped file and uploaded once, matrices
    /// in their stored precision; the host keeps only the time conditioning and token table.
    pub fn load_on(gpu: &Arc<Gpu>, dir: impl AsRef<Path>) -> Result<Policy> {
        Policy::builder(dir)
            .device(Device::Gpu(Arc::clone(gpu)))
            .load()
    }

    /// A policy whose weights come from `src` one tensor at a time, on `gpu` or (None) the CPU
    /// twins.
    pub fn from_source(
        gpu: Option<Arc<Gpu>>,
        config: PolicyConfig,
        src: &dyn WeightSource,
    ) -> Result<Policy> {
        Policy::build(gpu, config, src, &mut |_| {})
    }

    fn build(
        gpu: Option<Arc<Gpu>>,
        config: PolicyConfig,
        src: &dyn WeightSource,
        progress: &mut dyn FnMut(&str),
    ) -> Result<Policy> {
        crate::families::validate(&config)?;
        let engine = match gpu {
            Some(gpu) => {
                let model = GpuModel::upload_with_progress(&gpu, &config, src, progress)?;
                Engine::Gpu {
                    gpu,
                    model: Arc::new(model),
                }
            }
            None => Engine::Cpu(Arc::new(Oracle::with_progress(&config, src, progress)?)),
        };
        Ok(Policy {
            bounds: BoundsChoice::default()
                .resolve(&config.action_norm, config.action_dim)?
                .map(Arc::new),
            inner: Arc::new(Inner {
                config,
                source: None,
                engine,
            }),
        })
    }

    /// The action bounds every chunk is checked against (`None`: finiteness only). By default
    /// they come from the checkpoint's statistics ([`BoundsChoice::default`]).
    pub fn action_bounds(&self) -> Option<&ActionBounds> {
        self.bounds.as_deref()
    }

    /// Chooses the action bounds (before making streamers or decoders: they take them then).
    pub fn set_action_bounds(&mut self, choice: &BoundsChoice) -> Result<()> {
        let cfg = &self.inner.config;
        self.bounds = choice
            .resolve(&cfg.action_norm, cfg.action_dim)?
            .map(Arc::new);
        Ok(())
    }

    /// The policy's config.
    pub fn config(&self) -> &PolicyConfig {
        &self.inner.config
    }

    /// Where it was loaded from (None: built from in-memory weights).
    pub fn source_dir(&self) -> Option<&Path> {
        self.inner.source.as_ref().map(|(d, _)| d.as_path())
    }

    /// For LeRobot layouts: how the checkpoint's prompts are built.
    pub fn prompt_info(&self) -> Option<&PromptInfo> {
        self.inner.source.as_ref().and_then(|(_, p)| p.as_ref())
    }

    /// The device the policy runs on (None: the CPU twins).
    pub fn gpu(&self) -> Option<&Arc<Gpu>> {
        match &self.inner.engine {
            Engine::Gpu { gpu, .. } => Some(gpu),
            Engine::Cpu(_) => None,
        }
    }

    /// Bytes of weights on the GPU (0 on the CPU backend).
    pub fn gpu_weight_bytes(&self) -> u64 {
        match &self.inner.engine {
            Engine::Gpu { model, .. } => model.bytes(),
            Engine::Cpu(_) => 0,
        }
    }

    /// Which kernels run it.
    pub fn backend(&self) -> Backend {
        match &self.inner.engine {
            Engine::Gpu { .. } => Backend::Gpu,
            Engine::Cpu(_) => Backend::Cpu,
        }
    }

    /// The policy's preprocessing (cameras, image size, prompt format, tokenizer); `tokenizer`
    /// names a `tokenizer.json` (or a directory holding one) where the checkpoint has none.
    pub fn preprocessor(&self, tokenizer: Option<&Path>) -> Result<Preprocessor> {
        match &self.inner.source {
            Some((dir, prompt)) => {
                Preprocessor::for_checkpoint(dir, self.config(), prompt.as_ref(), tokenizer)
            }
            None => Ok(Preprocessor::new(self.config(), None)),
        }
    }

    /// A streaming decoder for one episode (its plan is built here, not per tick). A stock
    /// checkpoint (`streaming: false`) was not fine-tuned for the staggered buffer and is refused;
    /// [`Policy::stock_streamer`] streams it anyway.
    pub fn streamer(&self, opts: StreamOptions) -> Result<Streamer> {
        if !self.config().streaming {
            return Err(Error::Config(
                "streaming needs a FlashVLA checkpoint (`streaming: true`); this stock policy \
                 decodes isolated (Policy::isolated_decoder, or Policy::stock_streamer to stream \
                 it anyway)"
                    .into(),
            ));
        }
        Streamer::new(self.clone(), opts)
    }

    /// [`Policy::streamer`] on any checkpoint, stock ones included: an explicit opt-in for
    /// experiments (a stock policy's chunks from a staggered buffer are not what it learnt).
    pub fn stock_streamer(&self, opts: StreamOptions) -> Result<Streamer> {
        Streamer::new(self.clone(), opts)
    }

    /// The stock decoder for one observation; see [`IsolatedDecoder::decode`].
    pub fn decode_isolated(
        &self,
        obs: &crate::model::Observation,
        noise: Option<&[f32]>,
        seed: u64,
    ) -> Result<Chunk> {
        self.isolated_decoder()?.decode(obs, noise, seed)
    }

    /// A reusable isolated decoder (its GPU plan is built once).
    pub fn isolated_decoder(&self) -> Result<IsolatedDecoder> {
        IsolatedDecoder::new(self.clone())
    }

    pub(crate) fn un_normalize(&self, rows: &[f32]) -> Chunk {
        let cfg = self.config();
        let (a, dim) = (cfg.max_action_dim, cfg.action_dim);
        rows.chunks(a)
            .map(|r| {
                (0..dim)
                    .map(|i| cfg.action_norm.unnormalize(i, r[i]))
                    .collect()
            })
            .collect()
    }
}

/// Largest |value| accepted in caller noise: it is standard normal, which never comes near 100 σ
/// (noise of 1e30 gave actions of 1e30).
pub const MAX_NOISE: f32 = 100.0;

pub(crate) fn check_noise(n: &[f32], len: usize) -> Result<&[f32]> {
    if n.len() != len {
        return Err(Error::Input(format!(
            "noise has {} values, expected {len}",
            n.len()
        )));
    }
    if n.iter().any(|v| !v.is_finite()) {
        return Err(Error::Input("noise contains NaN or Inf".into()));
    }
    if let Some(i) = n.iter().position(|v| v.abs() > MAX_NOISE) {
        return Err(Error::Input(format!(
            "noise[{i}] = {} is not standard normal noise (|noise| ≤ {MAX_NOISE})",
            n[i]
        )));
    }
    Ok(n)
}
