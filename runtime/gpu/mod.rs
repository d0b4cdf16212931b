//! Device bring-up: choose an adapter, request what the kernels can use, remember what was granted.
//!
//! Optional features (`SHADER_F16`, `SUBGROUP`, `TIMESTAMP_QUERY`) are requested only when the adapter
//! offers them; every kernel has a path that works without them, and [`Caps`] tells launchers which
//! path they may take.

mod dispatch;
#[doc(hidden)]
#[cfg(vulkan_replay)]
pub mod native;
mod options;
mod pipeline;
mod tensor;
mod timing;
mod tuning;
pub use timing::TimingMethod;
pub use tuning::{
    AttentionPath, AttentionTuning, BlockRows, FewRows, KvSharing, LinearTuning, ManyRows, MidRows,
    NormTuning, NormVariant, SharedTile, TuneMode, Tuning,
};

#[cfg(vulkan_replay)]
pub(crate) use dispatch::Bound;
pub(crate) use dispatch::{build, grid, Bind};
pub use dispatch::{Dispatch, Stage};
pub use options::{Api, GpuOptions, KernelKnobs, ReplayPath};
#[cfg(vulkan_replay)]
pub(crate) use pipeline::parse_wgsl;
#[cfg(test)]
pub(crate) use pipeline::wgsl_struct_layout;
pub(crate) use pipeline::PipelineKey;
pub use pipeline::{
    preprocess, validate_wgsl, Access, Pipeline, ShaderFamily, ShaderParams, ShaderSpec,
};
pub use tensor::{DType, MemoryStats, Tensor, TrackedBuffer, WeightStorage, WeightTexture};

use crate::error::{Error, Result};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// What the device was granted, in the form launchers need.
#[derive(Clone, Debug)]
pub struct Caps {
    /// `SHADER_F16`: f16 weights are read natively.
    pub f16: bool,
    /// `SUBGROUP` operations.
    pub subgroup: bool,
    /// `TIMESTAMP_QUERY` (kernel timing).
    pub timestamp: bool,
    /// The adapter's subgroup size range.
    pub subgroup_min_size: u32,
    /// See `subgroup_min_size`.
    pub subgroup_max_size: u32,
    /// Largest storage binding, bytes.
    pub max_storage_binding: u64,
    /// Workgroup memory, bytes.
    pub max_workgroup_storage: u32,
    /// Invocations per workgroup.
    pub max_invocations: u32,
    /// Workgroups per grid dimension.
    pub max_workgroups_per_dim: u32,
    /// Alignment of storage-buffer binding offsets.
    pub min_storage_offset_alignment: u32,
    /// Texels per side of a 2D texture (staging textures stay within it).
    pub max_texture_dim: u32,
    /// A CPU rasteriser (lavapipe, WARP, SwiftShader): prefer barrier-free kernels.
    pub is_cpu: bool,
    /// `EXPERIMENTAL_COOPERATIVE_MATRIX` granted with 8×8×8 f32 matrices (the only kind wgpu 30
    /// offers): the `coop` GEMM can run.
    pub coop_f32_8x8: bool,
}

/// Whether `adapter` lists 8×8×8 f32 cooperative matrices (what wgpu 30's WGSL can use).
fn offers_coop_f32_8x8(adapter: &wgpu::Adapter) -> bool {
    adapter
        .features()
        .contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX)
        && adapter.cooperative_matrix_properties().iter().any(|p| {
            use wgpu::CooperativeScalarType::F32;
            (p.m_size, p.n_size, p.k_size) == (8, 8, 8) && p.ab_type == F32 && p.cr_type == F32
        })
}

/// An open device and everything the kernels share: queue, pipeline cache, dummy buffers.
///
/// Shared as `Arc<Gpu>`: policies, streamers and the worker hold it; every method takes `&self`.
pub struct Gpu {
    adapter: Option<wgpu::Adapter>,
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    caps: Caps,
    /// Every kernel family's variant on this device (see [`Tuning`]).
    tuning: std::sync::RwLock<Tuning>,
    /// The overrides it was opened with, kept over any tuning set later.
    knobs: (KernelKnobs, Option<WeightStorage>),
    replay: ReplayPath,
    pipelines: Mutex<HashMap<PipelineKey, Arc<Pipeline>>>,
    layouts: Mutex<HashMap<Vec<Access>, pipeline::Layouts>>,
    /// A small zeroed storage buffer bound where a kernel's optional input is absent.
    pub(crate) dummy: wgpu::Buffer,
    /// Storage-tensor bytes held now and at most (see `Gpu::memory`).
    memory: Arc<tensor::MemoryStats>,
    /// In the browser, where error scopes resolve later: the first GPU error a scope caught,
    /// reported by the next awaited readback (see [`Gpu::scoped`]).
    #[cfg(target_arch = "wasm32")]
    deferred: Arc<Mutex<Option<(String, String)>>>,
    /// Held around every queue submission (wgpu's and the native replay's share one queue).
    pub(crate) submit_lock: Mutex<()>,
    /// Set when wgpu may hold uploads not yet submitted (created or written buffers).
    queued_writes: std::sync::atomic::AtomicBool,
    /// The Vulkan device under wgpu, for the native replay (see `native`).
    #[cfg(vulkan_replay)]
    native: std::sync::OnceLock<Option<Arc<native::NativeContext>>>,
    /// Staging textures for activations, by (width, height) in texels (see
    /// [`Gpu::activation_texture`]).
    act_textures: Mutex<HashMap<(&'static str, u32, u32), wgpu::TextureView>>,
    scratch: Mutex<HashMap<&'static str, wgpu::Buffer>>,
}

fn instance(backends: wgpu::Backends) -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends,
        flags: wgpu::InstanceFlags::from_env_or_default(),
        ..wgpu::InstanceDescriptor::new_without_display_handle()
    })
}

const HOW_TO_GET_ONE: &str = "install a GPU driver with Vulkan, Metal, DX12 or GL support; on a machine \
without a GPU, install Mesa's software Vulkan device (`apt-get install mesa-vulkan-drivers`, lavapipe), \
or run on the CPU twins (`--backend cpu`, `Device::CpuTwins`)";

/// Higher is preferred when no adapter is named: discrete > integrated > virtual > cpu > other.
fn type_rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 4,
        wgpu::DeviceType::IntegratedGpu => 3,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 1,
        wgpu::DeviceType::Other => 0,
    }
}

/// Features flashvla uses when offered.
pub fn wanted_features() -> wgpu::Features {
    wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP | wgpu::Features::TIMESTAMP_QUERY
}

/// One line of `flashvla info`.
pub struct AdapterReport {
    /// Name, backend, type, driver.
    pub info: wgpu::AdapterInfo,
    /// Everything the adapter offers.
    pub features: wgpu::Features,
    /// The adapter's limits.
    pub limits: wgpu::Limits,
}

impl Gpu {
    /// Every adapter wgpu can see, for `flashvla info`.
    #[cfg(not(target_arch = "wasm32"))]
    pub fn list_adapters(opts: &GpuOptions) -> Result<Vec<AdapterReport>> {
        let backends = match opts.api {
            Some(a) => a.backends(),
            None => wgpu::Backends::all(),
        };
        let adapters = pollster::block_on(instance(backends).enumerate_adapters(backends));
        Ok(adapters
            .into_iter()
            .map(|a| AdapterReport {
                info: a.get_info(),
                features: a.features(),
                limits: a.limits(),
            })
            .collect())
    }

    /// Opens the adapter [`GpuOptions::from_env`] describes (default: the highest performance
    /// adapter).
    #[cfg(not(target_arch = "wasm32"))]
    pub fn from_env() -> Result<Gpu> {
        Gpu::new(&GpuOptions::from_env()?)
    }

    /// Opens the adapter `opts` describes (blocking; native targets).
    #[cfg(not(target_arch = "wasm32"))]
    pub fn new(opts: &GpuOptions) -> Result<Gpu> {
        pollster::block_on(Gpu::request(opts))
    }

    /// Opens the adapter `opts` describes, awaited: the browser's way (WebGPU's adapter and
    /// device requests are promises), and the same choice as [`Gpu::new`] elsewhere.
    pub async fn request(opts: &GpuOptions) -> Result<Gpu> {
        // Without a named backend, look at the primary APIs first and fall back to GL only when
        // they offer nothing (probing GL/EGL is slow and noisy on headless machines).
        let (backends, adapters) = match opts.api {
            Some(a) => {
                let b = a.backends();
                (b, instance(b).enumerate_adapters(b).await)
            }
            None => {
                let p = wgpu::Backends::PRIMARY;
                let found = instance(p).enumerate_adapters(p).await;
                if found.is_empty() {
                    let all = wgpu::Backends::all();
                    (all, instance(all).enumerate_adapters(all).await)
                } else {
                    (p, found)
                }
            }
        };
        if adapters.is_empty() {
            return Err(Error::NoAdapter(format!(
                "wgpu found no adapter on backends {backends:?}; {HOW_TO_GET_ONE}"
            )));
        }
        let seen: Vec<String> = adapters
            .iter()
            .map(|a| {
                let i = a.get_info();
                format!("{} ({:?})", i.name, i.backend)
            })
            .collect();
        let mut candidates: Vec<wgpu::Adapter> = adapters
            .into_iter()
            .filter(|a| match &opts.adapter {
                Some(want) => a
                    .get_info()
                    .name
                    .to_ascii_lowercase()
                    .contains(&want.to_ascii_lowercase()),
                None => true,
            })
            // Compute needs storage buffers; downlevel GL adapters without them are useless here.
            .filter(|a| {
                a.get_downlevel_capabilities()
                    .flags
                    .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS)
            })
            .collect();
        if candidates.is_empty() {
            return Err(Error::NoAdapter(match &opts.adapter {
                Some(want) => format!(
                    "no compute-capable adapter name contains {want:?} (FLASHVLA_ADAPTER); adapters seen: {}",
                    seen.join(", ")
                ),
                None => format!(
                    "no adapter supports compute shaders; adapters seen: {}; {HOW_TO_GET_ONE}",
                    seen.join(", ")
                ),
            }));
        }
        // Stable choice: best device type, then Vulkan/Metal/DX12 before GL.
        candidates.sort_by_key(|a| {
            let i = a.get_info();
            let backend_rank = match i.backend {
                wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 1,
                _ => 0,
            };
            std::cmp::Reverse((type_rank(i.device_type), backend_rank))
        });
        let adapter = candidates.swap_remove(0);
        Gpu::open(adapter, opts).await
    }

    async fn open(adapter: wgpu::Adapter, opts: &GpuOptions) -> Result<Gpu> {
        let info = adapter.get_info();
        let offered = adapter.features();
        let coop = offers_coop_f32_8x8(&adapter);
        let mut features = offered & wanted_features();
        if coop {
            features |= wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX;
        }
        let al = adapter.limits();
        // Ask for what the adapter has where our kernels can use more than the defaults.
        let limits = wgpu::Limits {
            max_storage_buffer_binding_size: al.max_storage_buffer_binding_size,
            max_buffer_size: al.max_buffer_size,
            max_storage_buffers_per_shader_stage: al.max_storage_buffers_per_shader_stage.min(16),
            max_compute_workgroup_storage_size: al.max_compute_workgroup_storage_size,
            max_compute_invocations_per_workgroup: al.max_compute_invocations_per_workgroup,
            max_compute_workgroup_size_x: al.max_compute_workgroup_size_x,
            max_compute_workgroups_per_dimension: al.max_compute_workgroups_per_dimension,
            max_texture_array_layers: al.max_texture_array_layers,
            ..wgpu::Limits::downlevel_defaults().using_resolution(al.clone())
        };
        let limits = wgpu::Limits {
            max_bind_groups: 4,
            ..limits
        };
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("flashvla"),
                required_features: features,
                required_limits: limits.clone(),
                // SAFETY: only the cooperative-matrix feature is experimental here, and its one
                // user (the `coop` GEMM) must pass its CPU-twin check on this device before the
                // tuner can select it.
                experimental_features: if coop {
                    unsafe { wgpu::ExperimentalFeatures::enabled() }
                } else {
                    wgpu::ExperimentalFeatures::disabled()
                },
                memory_hints: wgpu::MemoryHints::Performance,
                trace: wgpu::Trace::Off,
            })
            .await
            .map_err(|e| Error::Device(format!("{} ({:?}): {e}", info.name, info.backend)))?;
        // Errors are caught with error scopes where they can happen; anything that escapes is
        // logged instead of aborting the process (wgpu's default handler panics).
        device.on_uncaptured_error(Arc::new(|e: wgpu::Error| {
            tracing::error!("uncaptured GPU error: {e}");
        }));
        Gpu::adopt(Some(adapter), info, device, queue, opts)
    }

    /// Adopts a device and queue an application already opened (a renderer's, a simulator's),
    /// so flashvla shares its GPU instead of opening a second device. Kernels use the features
    /// and limits the device was created with: without `SHADER_F16` f16 weights load as f32,
    /// without `SUBGROUP` the subgroup variants are not used. The application's
    /// uncaptured-error handler is left alone (flashvla catches its own errors with error
    /// scopes). Refused when the device cannot run the kernels (no compute, or too few storage
    /// buffers per stage).
    pub fn from_wgpu(
        adapter: &wgpu::Adapter,
        device: wgpu::Device,
        queue: wgpu::Queue,
        opts: &GpuOptions,
    ) -> Result<Gpu> {
        let info = adapter.get_info();
        if !adapter
            .get_downlevel_capabilities()
            .flags
            .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS)
        {
            return Err(Error::Device(format!(
                "{} ({:?}) does not support compute shaders",
                info.name, info.backend
            )));
        }
        let need = 7;
        let have = device.limits().max_storage_buffers_per_shader_stage;
        if have < need {
            return Err(Error::Device(format!(
                "the device allows {have} storage buffers per shader stage; flashvla's kernels \
                 bind up to {need} (request max_storage_buffers_per_shader_stage >= {need})"
            )));
        }
        Gpu::adopt(Some(adapter.clone()), info, device, queue, opts)
    }

    fn adopt(
        adapter: Option<wgpu::Adapter>,
        info: wgpu::AdapterInfo,
        device: wgpu::Device,
        queue: wgpu::Queue,
        opts: &GpuOptions,
    ) -> Result<Gpu> {
        let features = device.features() & wanted_features();
        let granted = device.limits();
        let caps = Caps {
            f16: features.contains(wgpu::Features::SHADER_F16),
            subgroup: features.contains(wgpu::Features::SUBGROUP),
            timestamp: features.contains(wgpu::Features::TIMESTAMP_QUERY),
            subgroup_min_size: info.subgroup_min_size,
            subgroup_max_size: info.subgroup_max_size,
            max_storage_binding: granted.max_storage_buffer_binding_size,
            max_workgroup_storage: granted.max_compute_workgroup_storage_size,
            max_invocations: granted.max_compute_invocations_per_workgroup,
            max_workgroups_per_dim: granted.max_compute_workgroups_per_dimension,
            min_storage_offset_alignment: granted.min_storage_buffer_offset_alignment,
            max_texture_dim: granted.max_texture_dimension_2d,
            is_cpu: info.device_type == wgpu::DeviceType::Cpu,
            coop_f32_8x8: device
                .features()
                .contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX)
                && adapter.as_ref().is_some_and(offers_coop_f32_8x8),
        };
        let dummy = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("flashvla dummy"),
            size: 256,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        let tuning = Tuning::defaults(&caps, info.backend).with_knobs(&opts.kernels, opts.weights);
        Ok(Gpu {
            act_textures: Mutex::default(),
            scratch: Mutex::default(),
            adapter,
            device,
            queue,
            info,
            caps,
            tuning: std::sync::RwLock::new(tuning),
            knobs: (opts.kernels, opts.weights),
            replay: opts.replay,
            pipelines: Mutex::new(HashMap::new()),
            memory: Arc::default(),
            layouts: Mutex::new(HashMap::new()),
            dummy,
            submit_lock: Mutex::new(()),
            #[cfg(target_arch = "wasm32")]
            deferred: Arc::default(),
            queued_writes: Default::default(),
            #[cfg(vulkan_replay)]
            native: Default::default(),
        })
    }

    /// The wgpu device (for applications that share it).
    pub fn device(&self) -> &wgpu::Device {
        &self.device
    }

    /// The wgpu queue. Submit through [`Gpu::submit`] when flashvla's native replay may run on
    /// the same queue (Vulkan wants queue submissions externally synchronised).
    pub fn queue(&self) -> &wgpu::Queue {
        &self.queue
    }

    /// The adapter, when flashvla opened the device itself or was handed it.
    pub fn adapter(&self) -> Option<&wgpu::Adapter> {
        self.adapter.as_ref()
    }

    /// Name, backend, type and driver of the adapter.
    pub fn info(&self) -> &wgpu::AdapterInfo {
        &self.info
    }

    /// What the device was granted.
    pub fn caps(&self) -> &Caps {
        &self.caps
    }

    /// The variant each kernel family runs on this device (a copy: launchers read it once).
    pub fn tuning(&self) -> Tuning {
        *self.tuning.read().unwrap_or_else(|e| e.into_inner())
    }

    /// `t` with the overrides this device was opened with (`FLASHVLA_*` knobs) applied: what a
    /// measured or cached tuning becomes here.
    pub fn knobs_over(&self, t: Tuning) -> Tuning {
        t.with_knobs(&self.knobs.0, self.knobs.1)
    }

    /// Replaces the device's tuning: launches built from now on read it (plans already built
    /// keep their variants, and uploaded weights stay where they are).
    pub fn set_tuning(&self, t: Tuning) {
        *self.tuning.write().unwrap_or_else(|e| e.into_inner()) = t;
    }

    /// How streaming ticks are submitted on this device (see [`ReplayPath`]).
    pub fn replay_path(&self) -> ReplayPath {
        self.replay
    }

    /// Where [`Gpu::upload_weight`] puts weight matrices.
    pub fn weight_storage(&self) -> WeightStorage {
        self.tuning().weights
    }

    /// Storage-tensor bytes held now and at most.
    pub fn memory(&self) -> &MemoryStats {
        &self.memory
    }

    /// A `rgba32float` texture of at least `width × height` texels (height rounded up to a power
    /// of two), shared by every dispatch that stages an activation of that size under the same
    /// `role`: staging and use are back to back in one queue, so sharing is safe and keeps the
    /// memory bounded. Roles keep apart the textures one launch needs at once (attention's Q, K,
    /// V, scores and weights). `None` where it would pass the adapter's texture limits.
    pub(crate) fn activation_texture(
        &self,
        role: &'static str,
        width: u32,
        height: u32,
    ) -> Result<Option<wgpu::TextureView>> {
        let max = self.caps.max_texture_dim;
        let height = height.max(1).next_power_of_two();
        if width == 0 || width > max || height > max {
            return Ok(None);
        }
        let mut cache = self.act_textures.lock().unwrap();
        if let Some(v) = cache.get(&(role, width, height)) {
            return Ok(Some(v.clone()));
        }
        let texture = self.scoped("activation texture", || {
            self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some(role),
                size: wgpu::Extent3d {
                    width,
                    height,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: wgpu::TextureFormat::Rgba32Float,
                usage: wgpu::TextureUsages::STORAGE_BINDING,
                view_formats: &[],
            })
        })?;
        self.settle_storage_texture(&texture, wgpu::TextureUses::STORAGE_WRITE_ONLY);
        self.memory.add(width as u64 * height as u64 * 16);
        let view = texture.create_view(&wgpu::TextureViewDescriptor::default());
        cache.insert((role, width, height), view.clone());
        Ok(Some(view))
    }

    /// A storage buffer of at least `bytes`, shared by every dispatch that needs scratch space
    /// under the same `role` (split-K partial sums): as with [`Gpu::activation_texture`], writer
    /// and reader are back to back in one queue. A larger request replaces the shared buffer;
    /// dispatches built earlier keep theirs alive.
    pub(crate) fn scratch_buffer(&self, role: &'static str, bytes: u64) -> Result<wgpu::Buffer> {
        let bytes = bytes.max(16).next_multiple_of(256);
        if bytes > self.caps.max_storage_binding {
            return Err(Error::Device(format!(
                "{role}: {bytes} bytes of scratch pass the adapter's storage binding limit {}",
                self.caps.max_storage_binding
            )));
        }
        let mut cache = self.scratch.lock().unwrap();
        if let Some(b) = cache.get(role) {
            if b.size() >= bytes {
                return Ok(b.clone());
            }
        }
        let buffer = self.scoped("scratch buffer", || {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(role),
                size: bytes,
                usage: wgpu::BufferUsages::STORAGE,
                mapped_at_creation: false,
            })
        })?;
        self.memory.add(bytes);
        cache.insert(role, buffer.clone());
        Ok(buffer)
    }

    /// Moves a new storage texture into the state kernels use it in (GENERAL on Vulkan), so the
    /// native replay, which binds it outside wgpu's tracking, finds it there.
    pub(crate) fn settle_storage_texture(&self, texture: &wgpu::Texture, state: wgpu::TextureUses) {
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        enc.transition_resources(
            std::iter::empty(),
            std::iter::once(wgpu::TextureTransition {
                texture,
                selector: None,
                state,
            }),
        );
        self.submit([enc.finish()]);
    }

    /// One line naming the adapter, for logs and bench headers.
    pub fn describe(&self) -> String {
        format!(
            "{} ({:?}, {:?}, driver {} {})",
            self.info.name,
            self.info.backend,
            self.info.device_type,
            self.info.driver,
            self.info.driver_info
        )
    }

    /// Runs `f` inside validation + out-of-memory error scopes and turns a captured error into
    /// [`Error::Gpu`], so bad requests surface as errors instead of being logged and ignored.
    #[cfg(not(target_arch = "wasm32"))]
    pub(crate) fn scoped<T>(&self, context: &str, f: impl FnOnce() -> T) -> Result<T> {
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let val = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out = f();
        let v = pollster::block_on(val.pop());
        let o = pollster::block_on(oom.pop());
        match v.or(o) {
            Some(e) => Err(Error::Gpu {
                context: context.to_string(),
                message: e.to_string(),
            }),
            None => Ok(out),
        }
    }

    /// The browser's [`Gpu::scoped`]: nothing may block there, so the scopes' verdicts are
    /// awaited in the background and the first error is reported by the next awaited readback
    /// (or the next scoped call), instead of by this one.
    #[cfg(target_arch = "wasm32")]
    pub(crate) fn scoped<T>(&self, context: &str, f: impl FnOnce() -> T) -> Result<T> {
        self.take_deferred_error()?;
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let val = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out = f();
        let (v, o) = (val.pop(), oom.pop());
        let (slot, context) = (Arc::clone(&self.deferred), context.to_string());
        wasm_bindgen_futures::spawn_local(async move {
            let (v, o) = (v.await, o.await);
            if let Some(e) = v.or(o) {
                slot.lock().unwrap().get_or_insert((context, e.to_string()));
            }
        });
        Ok(out)
    }

    /// The first error a background scope caught since the last call (browser only; native
    /// scopes report at once).
    pub(crate) fn take_deferred_error(&self) -> Result<()> {
        #[cfg(target_arch = "wasm32")]
        if let Some((context, message)) = self.deferred.lock().unwrap().take() {
            return Err(Error::Gpu { context, message });
        }
        Ok(())
    }

    /// Maps `slice` for reading once `submission` (which wrote it) is done, awaited. Native
    /// devices deliver the map callback from a poll, so this waits for the submission there; the
    /// browser's device runs on its own and the future resolves with the promise.
    pub(crate) async fn map_read(
        &self,
        slice: wgpu::BufferSlice<'_>,
        submission: wgpu::SubmissionIndex,
    ) -> Result<()> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait(submission)?;
        let mapped = rx.await.map_err(|e| Error::Gpu {
            context: "readback".into(),
            message: e.to_string(),
        })?;
        self.take_deferred_error()?;
        mapped.map_err(|e| Error::Gpu {
            context: "readback".into(),
            message: e.to_string(),
        })
    }

    /// [`Gpu::map_read`], blocking: native targets only. In the browser blocking would hang the
    /// page's only thread, so it is an error naming the awaited call to use instead.
    pub(crate) fn map_read_blocking(
        &self,
        slice: wgpu::BufferSlice<'_>,
        submission: wgpu::SubmissionIndex,
    ) -> Result<()> {
        #[cfg(not(target_arch = "wasm32"))]
        return pollster::block_on(self.map_read(slice, submission));
        #[cfg(target_arch = "wasm32")]
        {
            let _ = (slice, submission);
            Err(Error::Input(
                "a blocking readback in the browser; use the awaited calls (Streamer::step_async, \
                 Gpu::read_async)"
                    .into(),
            ))
        }
    }

    /// Submits to the queue (under the submit lock); also flushes wgpu's queued uploads.
    pub fn submit(
        &self,
        cmds: impl IntoIterator<Item = wgpu::CommandBuffer>,
    ) -> wgpu::SubmissionIndex {
        let _queue = self.submit_lock.lock().unwrap();
        self.queued_writes
            .store(false, std::sync::atomic::Ordering::SeqCst);
        self.queue.submit(cmds)
    }

    /// `queue.write_buffer`, remembered so the native replay flushes it before its next tick.
    pub fn write_buffer(&self, buffer: &wgpu::Buffer, offset: u64, data: &[u8]) {
        self.queue.write_buffer(buffer, offset, data);
        self.note_queued_write();
    }

    /// Records that wgpu may hold an upload that only its next submission performs (buffers
    /// created with contents are uploaded that way too).
    pub(crate) fn note_queued_write(&self) {
        self.queued_writes
            .store(true, std::sync::atomic::Ordering::SeqCst);
    }

    /// Makes wgpu submit the uploads it still holds (an empty submission), if there may be any.
    pub(crate) fn flush_queued_writes(&self) {
        if self.queued_writes.load(std::sync::atomic::Ordering::SeqCst) {
            self.submit(std::iter::empty());
        }
    }

    /// The native Vulkan replay context, when the device is on Vulkan and the options allow
    /// native replay ([`ReplayPath::Native`]).
    #[cfg(vulkan_replay)]
    pub fn native(&self) -> Option<Arc<native::NativeContext>> {
        self.native
            .get_or_init(|| {
                let off = self.replay == ReplayPath::Wgpu;
                if off || self.info.backend != wgpu::Backend::Vulkan {
                    return None;
                }
                native::NativeContext::new(&self.device, self.caps.subgroup).map(Arc::new)
            })
            .clone()
    }

    /// Encodes `dispatches` into one compute pass, submits once and waits for completion.
    pub fn run(&self, dispatches: &[&Dispatch]) -> Result<()> {
        self.scoped("run", || {
            let mut enc = self
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
                for d in dispatches {
                    d.encode(&mut pass);
                }
            }
            self.submit([enc.finish()])
        })
        .and_then(|idx| self.wait(idx))
    }

    /// Blocks until `submission` has finished on the GPU. In the browser this returns at once:
    /// its queue runs in order on its own, and results are awaited through a mapping.
    pub fn wait(&self, submission: wgpu::SubmissionIndex) -> Result<()> {
        #[cfg(target_arch = "wasm32")]
        {
            let _ = submission;
            Ok(())
        }
        #[cfg(not(target_arch = "wasm32"))]
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(submission),
                timeout: None,
            })
            .map(|_| ())
            .map_err(|e| Error::Gpu {
                context: "waiting for the GPU".into(),
                message: e.to_string(),
            })
    }
}
