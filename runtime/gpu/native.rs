//! Native Vulkan replay of a fixed dispatch list: what CUDA graphs are to CUDA.
//!
//! wgpu re-encodes every tick from scratch — command encoder, compute pass, resource tracker,
//! submission — because WebGPU command buffers are single-use and wgpu has no compute bundles.
//! On wgpu 30 that costs ~3 µs of host time and ~3 heap allocations per dispatch, plus ~150 per
//! tick. On the Vulkan backend the step plan instead records each tick variant once into a
//! reusable `VkCommandBuffer` that binds the very buffers wgpu allocated, so a tick is: copy the
//! per-tick inputs into persistently mapped host-visible buffers, one `vkQueueSubmit`, one fence
//! wait, one copy out of a mapped readback buffer — no heap allocation and no per-dispatch host
//! work at all.
//!
//! The kernels are the same preprocessed WGSL, compiled by naga to SPIR-V with the options
//! wgpu-hal uses (same override constants, bounds-check policy and binding layout), so both paths
//! compute the same numbers; `tests/stream.rs` compares them. Metal, DX12 and GL keep the wgpu
//! path, and `FLASHVLA_REPLAY=wgpu` forces it on Vulkan too.
//!
//! Living beside wgpu on one queue: every replayed command buffer starts and ends with a full
//! memory barrier, whose synchronisation scopes reach all earlier and all later submissions (so
//! wgpu's prefill is finished before a replayed tick reads its K/V, and wgpu's next writes wait
//! for the tick); every queue submission in flashvla holds `Gpu::submit_lock`, because Vulkan
//! wants queue submissions externally synchronised; and the uploads wgpu still holds in its
//! pending-write queue are flushed before a replayed tick (see `Gpu::flush_queued_writes`).

use super::pipeline::PipelineSource;
use super::Gpu;
use super::{parse_wgsl, Access, Bound, Dispatch, PipelineKey};
use crate::error::{Error, Result};
use ash::vk;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

fn vk_err(context: &str) -> impl Fn(vk::Result) -> Error + '_ {
    move |e| Error::Gpu {
        context: format!("native replay: {context}"),
        message: format!("{e:?}"),
    }
}

/// The Vulkan device behind a wgpu device, and the kernels compiled for it.
pub struct NativeContext {
    device: ash::Device,
    queue: vk::Queue,
    queue_family: u32,
    memory: vk::PhysicalDeviceMemoryProperties,
    spv: naga::back::spv::Options<'static>,
    stage_flags: vk::PipelineShaderStageCreateFlags,
    cache: Mutex<Cache>,
    /// Keeps the wgpu device, and with it the `VkDevice`, alive while anything here exists.
    _wgpu: wgpu::Device,
}

#[derive(Default)]
struct Cache {
    layouts: HashMap<Vec<Access>, Layout>,
    pipelines: HashMap<PipelineKey, vk::Pipeline>,
}

/// A binding layout: its descriptor set layout and the pipeline layout of that one set.
#[derive(Clone, Copy)]
struct Layout {
    set: vk::DescriptorSetLayout,
    pipeline: vk::PipelineLayout,
}

impl NativeContext {
    /// The context for `device` when it runs on Vulkan; `None` on other backends.
    pub(crate) fn new(device: &wgpu::Device, subgroup: bool) -> Option<NativeContext> {
        // SAFETY: only handles are taken; the `VkDevice` outlives them because `_wgpu` keeps
        // the wgpu device alive, and nothing here destroys an object wgpu owns.
        let hal = unsafe { device.as_hal::<wgpu::hal::api::Vulkan>() }?;
        let raw = hal.raw_device().clone();
        let pd = hal.raw_physical_device();
        let inst = hal.shared_instance().raw_instance();
        let (memory, props, robust2) = unsafe {
            let memory = inst.get_physical_device_memory_properties(pd);
            let props = inst.get_physical_device_properties(pd);
            let has_ext = inst
                .enumerate_device_extension_properties(pd)
                .map(|exts| {
                    exts.iter().any(|e| {
                        e.extension_name_as_c_str()
                            .is_ok_and(|n| n == ash::ext::robustness2::NAME)
                    })
                })
                .unwrap_or(false);
            let mut r2 = vk::PhysicalDeviceRobustness2FeaturesEXT::default();
            if has_ext {
                let mut f2 = vk::PhysicalDeviceFeatures2::default().push_next(&mut r2);
                inst.get_physical_device_features2(pd, &mut f2);
            }
            (
                memory,
                props,
                has_ext && r2.robust_buffer_access2 == vk::TRUE,
            )
        };
        use naga::proc::BoundsCheckPolicy as B;
        // As wgpu-hal sets them (vulkan/adapter.rs): the highest SPIR-V the device takes;
        // indices clamped; buffer accesses left to robustBufferAccess2 where wgpu enabled it.
        let spv = naga::back::spv::Options {
            lang_version: match props.api_version {
                v if v >= vk::API_VERSION_1_3 => (1, 6),
                v if v >= vk::API_VERSION_1_2 => (1, 5),
                v if v >= vk::API_VERSION_1_1 => (1, 3),
                _ => (1, 0),
            },
            flags: naga::back::spv::WriterFlags::empty(),
            // WGSL @group(g) @binding(b) → descriptor set g, binding b: the identity map wgpu-hal
            // builds for plain (non-array) buffer bindings.
            fake_missing_bindings: true,
            capabilities: None,
            bounds_check_policies: naga::proc::BoundsCheckPolicies {
                index: B::Restrict,
                buffer: if robust2 { B::Unchecked } else { B::Restrict },
                image_load: B::Restrict,
                binding_array: B::Unchecked,
            },
            // Our kernels write workgroup memory before reading it (as in `Gpu::pipeline`).
            zero_initialize_workgroup_memory:
                naga::back::spv::ZeroInitializeWorkgroupMemoryMode::None,
            use_storage_input_output_16: false,
            ..Default::default()
        };
        Some(NativeContext {
            device: raw,
            queue: hal.raw_queue(),
            queue_family: hal.queue_family_index(),
            memory,
            spv,
            stage_flags: if subgroup {
                vk::PipelineShaderStageCreateFlags::ALLOW_VARYING_SUBGROUP_SIZE
            } else {
                vk::PipelineShaderStageCreateFlags::empty()
            },
            cache: Mutex::default(),
            _wgpu: device.clone(),
        })
    }

    fn layout(&self, cache: &mut Cache, access: &[Access]) -> Result<Layout> {
        if let Some(l) = cache.layouts.get(access) {
            return Ok(*l);
        }
        let bindings: Vec<vk::DescriptorSetLayoutBinding> = access
            .iter()
            .enumerate()
            .map(|(i, a)| {
                vk::DescriptorSetLayoutBinding::default()
                    .binding(i as u32)
                    .descriptor_type(descriptor_type(*a))
                    .descriptor_count(1)
                    .stage_flags(vk::ShaderStageFlags::COMPUTE)
            })
            .collect();
        let d = &self.device;
        let set = unsafe {
            d.create_descriptor_set_layout(
                &vk::DescriptorSetLayoutCreateInfo::default().bindings(&bindings),
                None,
            )
        }
        .map_err(vk_err("descriptor set layout"))?;
        let pl = unsafe {
            d.create_pipeline_layout(
                &vk::PipelineLayoutCreateInfo::default().set_layouts(std::slice::from_ref(&set)),
                None,
            )
        }
        .map_err(vk_err("pipeline layout"))?;
        let l = Layout { set, pipeline: pl };
        cache.layouts.insert(access.to_vec(), l);
        Ok(l)
    }

    /// The kernel variant `src` compiled for this device (once; cached), and its layout.
    fn pipeline(&self, src: &PipelineSource) -> Result<(vk::Pipeline, Layout)> {
        let mut cache = self.cache.lock().unwrap();
        let layout = self.layout(&mut cache, &src.layout)?;
        if let Some(p) = cache.pipelines.get(&src.key) {
            return Ok((*p, layout));
        }
        let shader_err = |m: String| Error::Shader {
            name: src.name.clone(),
            message: m,
        };
        let (module, info) = parse_wgsl(&src.name, &src.wgsl)?;
        let mut constants = naga::back::PipelineConstants::default();
        for (k, v) in &src.constants {
            constants.insert(k.clone(), *v);
        }
        let (module, info) = naga::back::pipeline_constants::process_overrides(
            &module,
            &info,
            Some((naga::ShaderStage::Compute, src.entry)),
            &constants,
        )
        .map_err(|e| shader_err(e.to_string()))?;
        let words = naga::back::spv::write_vec(
            &module,
            &info,
            &self.spv,
            Some(&naga::back::spv::PipelineOptions {
                shader_stage: naga::ShaderStage::Compute,
                entry_point: src.entry.to_string(),
            }),
        )
        .map_err(|e| shader_err(e.to_string()))?;
        let d = &self.device;
        let sm = unsafe {
            d.create_shader_module(&vk::ShaderModuleCreateInfo::default().code(&words), None)
        }
        .map_err(vk_err("shader module"))?;
        let entry = std::ffi::CString::new(src.entry).expect("entry names have no NUL");
        let stage = vk::PipelineShaderStageCreateInfo::default()
            .flags(self.stage_flags)
            .stage(vk::ShaderStageFlags::COMPUTE)
            .module(sm)
            .name(&entry);
        let created = unsafe {
            d.create_compute_pipelines(
                vk::PipelineCache::null(),
                &[vk::ComputePipelineCreateInfo::default()
                    .stage(stage)
                    .layout(layout.pipeline)],
                None,
            )
        };
        unsafe { d.destroy_shader_module(sm, None) };
        let p = created.map_err(|(_, e)| vk_err("compute pipeline")(e))?[0];
        cache.pipelines.insert(src.key.clone(), p);
        Ok((p, layout))
    }

    fn host_buffer(&self, size: u64) -> Result<HostBuffer> {
        let d = &self.device;
        let size = size.max(16);
        unsafe {
            let buffer = d
                .create_buffer(
                    &vk::BufferCreateInfo::default()
                        .size(size)
                        .usage(
                            vk::BufferUsageFlags::STORAGE_BUFFER
                                | vk::BufferUsageFlags::UNIFORM_BUFFER
                                | vk::BufferUsageFlags::TRANSFER_DST
                                | vk::BufferUsageFlags::TRANSFER_SRC,
                        )
                        .sharing_mode(vk::SharingMode::EXCLUSIVE),
                    None,
                )
                .map_err(vk_err("host buffer"))?;
            let req = d.get_buffer_memory_requirements(buffer);
            let want =
                vk::MemoryPropertyFlags::HOST_VISIBLE | vk::MemoryPropertyFlags::HOST_COHERENT;
            let Some(type_index) = (0..self.memory.memory_type_count).find(|&i| {
                req.memory_type_bits & (1 << i) != 0
                    && self.memory.memory_types[i as usize]
                        .property_flags
                        .contains(want)
            }) else {
                d.destroy_buffer(buffer, None);
                return Err(Error::Gpu {
                    context: "native replay: host buffer".into(),
                    message: "no host-visible coherent memory type".into(),
                });
            };
            let memory = match d.allocate_memory(
                &vk::MemoryAllocateInfo::default()
                    .allocation_size(req.size)
                    .memory_type_index(type_index),
                None,
            ) {
                Ok(m) => m,
                Err(e) => {
                    d.destroy_buffer(buffer, None);
                    return Err(vk_err("host memory")(e));
                }
            };
            let mapped = d
                .bind_buffer_memory(buffer, memory, 0)
                .and_then(|_| d.map_memory(memory, 0, vk::WHOLE_SIZE, vk::MemoryMapFlags::empty()));
            match mapped {
                Ok(ptr) => Ok(HostBuffer {
                    buffer,
                    memory,
                    ptr: ptr.cast(),
                    size,
                }),
                Err(e) => {
                    d.destroy_buffer(buffer, None);
                    d.free_memory(memory, None);
                    Err(vk_err("mapping host memory")(e))
                }
            }
        }
    }

    fn free(&self, b: &HostBuffer) {
        unsafe {
            self.device.destroy_buffer(b.buffer, None);
            self.device.free_memory(b.memory, None);
        }
    }
}

impl Drop for NativeContext {
    fn drop(&mut self) {
        let cache = self.cache.get_mut().unwrap();
        unsafe {
            for p in cache.pipelines.values() {
                self.device.destroy_pipeline(*p, None);
            }
            for l in cache.layouts.values() {
                self.device.destroy_pipeline_layout(l.pipeline, None);
                self.device.destroy_descriptor_set_layout(l.set, None);
            }
        }
    }
}

fn descriptor_type(a: Access) -> vk::DescriptorType {
    match a {
        Access::Uniform => vk::DescriptorType::UNIFORM_BUFFER,
        Access::Read | Access::ReadWrite => vk::DescriptorType::STORAGE_BUFFER,
        Access::WeightTexture | Access::ActivationTextureRead | Access::ActivationTextureWrite => {
            vk::DescriptorType::STORAGE_IMAGE
        }
    }
}

/// Device memory the host keeps mapped for the replay's lifetime (coherent: no flushes).
struct HostBuffer {
    buffer: vk::Buffer,
    memory: vk::DeviceMemory,
    ptr: *mut u8,
    size: u64,
}

impl HostBuffer {
    fn write(&self, bytes: &[u8]) {
        let n = bytes.len().min(self.size as usize);
        // SAFETY: `ptr` maps `size` bytes for the buffer's lifetime; the caller waited for the
        // last submission that read this buffer.
        unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), self.ptr, n) };
    }
    fn read(&self, out: &mut [u8]) {
        let n = out.len().min(self.size as usize);
        // SAFETY: as in `write`; the submission that wrote it has finished.
        unsafe { std::ptr::copy_nonoverlapping(self.ptr, out.as_mut_ptr(), n) };
    }
}

/// The per-tick inputs a replay takes from mapped host memory instead of wgpu's buffers: in a
/// [`ReplaySpec`] the wgpu buffers they replace, at [`Replay::submit`] their bytes.
pub struct TickInputs<T> {
    /// Each token's noise-level index (u32 per token).
    pub levels: T,
    /// The flow step's uniform state.
    pub state: T,
    /// Caller-supplied fresh noise.
    pub noise: T,
}
const INPUTS: usize = 3;

impl<T> TickInputs<T> {
    fn into_array(self) -> [T; INPUTS] {
        [self.levels, self.state, self.noise]
    }
}

/// What one replay records: per parity (the ping-pong buffer a tick starts from) and noise
/// source, the dispatch list; the wgpu buffers that the per-tick inputs replace; the buffer the
/// popped chunk is read back from.
pub struct ReplaySpec<'a> {
    /// `lists[parity][caller_noise as usize]`.
    pub lists: [[Vec<&'a Dispatch>; 2]; 2],
    pub inputs: TickInputs<&'a wgpu::Buffer>,
    pub popped: &'a wgpu::Buffer,
    pub popped_bytes: u64,
}

/// A step plan recorded into reusable Vulkan command buffers, replayed once per tick.
///
/// Per parity p (tick k has parity k % 2, the same as its ping-pong buffer and readback slot)
/// there is one set of input buffers, one readback buffer and one fence; before tick k reuses
/// them it waits for tick k − 2, normally long finished.
pub struct Replay {
    ctx: Arc<NativeContext>,
    desc_pool: vk::DescriptorPool,
    cmd_pool: vk::CommandPool,
    /// `[parity][caller_noise][pop]`.
    cmds: [[[vk::CommandBuffer; 2]; 2]; 2],
    fences: [vk::Fence; 2],
    pending: [bool; 2],
    inputs: [[HostBuffer; INPUTS]; 2],
    readback: [HostBuffer; 2],
    /// Every buffer the command buffers bind, kept alive with them.
    _bound: Vec<Bound>,
}

// SAFETY: the raw pointers are mappings of memory this replay owns; using a replay from another
// thread is as safe as using it from this one (it is not shared: methods take `&mut self`).
unsafe impl Send for Replay {}

fn raw_view(v: &wgpu::TextureView) -> Result<vk::ImageView> {
    // SAFETY: the handle is only recorded into descriptor sets while `v` is kept alive.
    unsafe { v.as_hal::<wgpu::hal::api::Vulkan>() }
        .map(|h| unsafe { h.raw_handle() })
        .ok_or_else(|| Error::Gpu {
            context: "native replay".into(),
            message: "a texture view is not a Vulkan image view".into(),
        })
}

fn raw_buffer(b: &wgpu::Buffer) -> Result<vk::Buffer> {
    // SAFETY: the handle is only recorded into command buffers while `b` is kept alive.
    unsafe { b.as_hal::<wgpu::hal::api::Vulkan>() }
        .map(|h| unsafe { h.raw_handle() })
        .ok_or_else(|| Error::Gpu {
            context: "native replay".into(),
            message: "a buffer is not a Vulkan buffer".into(),
        })
}

impl Replay {
    pub fn new(gpu: &Gpu, spec: &ReplaySpec) -> Result<Replay> {
        let ctx = gpu.native().ok_or_else(|| Error::Gpu {
            context: "native replay".into(),
            message: "the device is not on Vulkan".into(),
        })?;
        let replaced = [spec.inputs.levels, spec.inputs.state, spec.inputs.noise];
        let mk_inputs = || -> Result<[HostBuffer; INPUTS]> {
            Ok([
                ctx.host_buffer(replaced[0].size())?,
                ctx.host_buffer(replaced[1].size())?,
                ctx.host_buffer(replaced[2].size())?,
            ])
        };
        let inputs = [mk_inputs()?, mk_inputs()?];
        let readback = [
            ctx.host_buffer(spec.popped_bytes)?,
            ctx.host_buffer(spec.popped_bytes)?,
        ];
        let d = &ctx.device;
        let mut r = Replay {
            ctx: ctx.clone(),
            desc_pool: vk::DescriptorPool::null(),
            cmd_pool: vk::CommandPool::null(),
            cmds: Default::default(),
            fences: Default::default(),
            pending: [false; 2],
            inputs,
            readback,
            _bound: Vec::new(),
        };
        // From here on `r`'s Drop frees whatever was created.
        for f in &mut r.fences {
            *f = unsafe { d.create_fence(&vk::FenceCreateInfo::default(), None) }
                .map_err(vk_err("fence"))?;
        }
        // One descriptor set per (dispatch, parity).
        let mut uses: Vec<(usize, &Dispatch)> = Vec::new();
        for (p, by_noise) in spec.lists.iter().enumerate() {
            for list in by_noise {
                for disp in list.iter().flat_map(|d| d.steps()) {
                    if !uses.iter().any(|&(q, e)| q == p && std::ptr::eq(e, disp)) {
                        uses.push((p, disp));
                    }
                }
            }
        }
        let (mut n_uniform, mut n_storage, mut n_image) = (0u32, 0u32, 0u32);
        for (_, disp) in &uses {
            for a in &disp.pipeline.source.layout {
                match a {
                    Access::Uniform => n_uniform += 1,
                    Access::WeightTexture
                    | Access::ActivationTextureRead
                    | Access::ActivationTextureWrite => n_image += 1,
                    _ => n_storage += 1,
                }
            }
        }
        let sizes = [
            vk::DescriptorPoolSize {
                ty: vk::DescriptorType::UNIFORM_BUFFER,
                descriptor_count: n_uniform.max(1),
            },
            vk::DescriptorPoolSize {
                ty: vk::DescriptorType::STORAGE_BUFFER,
                descriptor_count: n_storage.max(1),
            },
            vk::DescriptorPoolSize {
                ty: vk::DescriptorType::STORAGE_IMAGE,
                descriptor_count: n_image.max(1),
            },
        ];
        r.desc_pool = unsafe {
            d.create_descriptor_pool(
                &vk::DescriptorPoolCreateInfo::default()
                    .max_sets(uses.len().max(1) as u32)
                    .pool_sizes(&sizes),
                None,
            )
        }
        .map_err(vk_err("descriptor pool"))?;
        let substitutes: Vec<(vk::Buffer, usize)> = replaced
            .iter()
            .enumerate()
            .map(|(i, b)| Ok((raw_buffer(b)?, i)))
            .collect::<Result<_>>()?;
        let mut sets: Vec<(
            usize,
            *const Dispatch,
            vk::DescriptorSet,
            vk::Pipeline,
            vk::PipelineLayout,
        )> = Vec::with_capacity(uses.len());
        for &(p, disp) in &uses {
            let src = &disp.pipeline.source;
            let (pipeline, layout) = ctx.pipeline(src)?;
            let set = unsafe {
                d.allocate_descriptor_sets(
                    &vk::DescriptorSetAllocateInfo::default()
                        .descriptor_pool(r.desc_pool)
                        .set_layouts(std::slice::from_ref(&layout.set)),
                )
            }
            .map_err(vk_err("descriptor set"))?[0];
            // Buffer and image infos, one slot each per binding (the unused one stays default),
            // so the writes can point into vectors that no longer grow.
            let mut buffers = vec![vk::DescriptorBufferInfo::default(); disp.bindings.len()];
            let mut images = vec![vk::DescriptorImageInfo::default(); disp.bindings.len()];
            for (i, b) in disp.bindings.iter().enumerate() {
                match b {
                    Bound::Buffer(b) => {
                        let raw = raw_buffer(b)?;
                        let raw = match substitutes.iter().find(|(s, _)| *s == raw) {
                            Some(&(_, i)) => r.inputs[p][i].buffer,
                            None => raw,
                        };
                        buffers[i] = vk::DescriptorBufferInfo {
                            buffer: raw,
                            offset: 0,
                            range: vk::WHOLE_SIZE,
                        };
                    }
                    // wgpu left the texture in GENERAL (see Gpu::upload_weight_as and
                    // Gpu::activation_texture).
                    Bound::Texture(v) => {
                        images[i] = vk::DescriptorImageInfo {
                            sampler: vk::Sampler::null(),
                            image_view: raw_view(v)?,
                            image_layout: vk::ImageLayout::GENERAL,
                        }
                    }
                }
            }
            let writes: Vec<vk::WriteDescriptorSet> = src
                .layout
                .iter()
                .enumerate()
                .map(|(i, a)| {
                    let w = vk::WriteDescriptorSet::default()
                        .dst_set(set)
                        .dst_binding(i as u32)
                        .descriptor_type(descriptor_type(*a));
                    match a {
                        Access::WeightTexture
                        | Access::ActivationTextureRead
                        | Access::ActivationTextureWrite => {
                            w.image_info(std::slice::from_ref(&images[i]))
                        }
                        _ => w.buffer_info(std::slice::from_ref(&buffers[i])),
                    }
                })
                .collect();
            unsafe { d.update_descriptor_sets(&writes, &[]) };
            r._bound.extend(disp.bindings.iter().cloned());
            sets.push((p, disp as *const Dispatch, set, pipeline, layout.pipeline));
        }
        r._bound.push(Bound::Buffer(spec.popped.clone()));
        let popped = raw_buffer(spec.popped)?;
        r.cmd_pool = unsafe {
            d.create_command_pool(
                &vk::CommandPoolCreateInfo::default().queue_family_index(ctx.queue_family),
                None,
            )
        }
        .map_err(vk_err("command pool"))?;
        let bufs = unsafe {
            d.allocate_command_buffers(
                &vk::CommandBufferAllocateInfo::default()
                    .command_pool(r.cmd_pool)
                    .level(vk::CommandBufferLevel::PRIMARY)
                    .command_buffer_count(8),
            )
        }
        .map_err(vk_err("command buffers"))?;
        for p in 0..2 {
            for noise in 0..2 {
                for pop in 0..2 {
                    let cmd = bufs[p * 4 + noise * 2 + pop];
                    r.cmds[p][noise][pop] = cmd;
                    let list = &spec.lists[p][noise];
                    unsafe {
                        // Not ONE_TIME_SUBMIT: recorded once, submitted every tick of its kind.
                        d.begin_command_buffer(cmd, &vk::CommandBufferBeginInfo::default())
                            .map_err(vk_err("recording"))?;
                        let all = vk::PipelineStageFlags::ALL_COMMANDS;
                        let compute = vk::PipelineStageFlags::COMPUTE_SHADER;
                        // Everything submitted before (wgpu's prefill, uploads) lands first.
                        barrier(d, cmd, all, all);
                        for disp in list.iter().flat_map(|d| d.steps()) {
                            let &(_, _, set, pipeline, layout) = sets
                                .iter()
                                .find(|s| s.0 == p && std::ptr::eq(s.1, disp))
                                .expect("every listed dispatch has a set");
                            d.cmd_bind_pipeline(cmd, vk::PipelineBindPoint::COMPUTE, pipeline);
                            d.cmd_bind_descriptor_sets(
                                cmd,
                                vk::PipelineBindPoint::COMPUTE,
                                layout,
                                0,
                                &[set],
                                &[],
                            );
                            let [x, y, z] = disp.workgroups();
                            d.cmd_dispatch(cmd, x, y, z);
                            // A dependent chain, as wgpu would order it.
                            barrier(d, cmd, compute, compute | vk::PipelineStageFlags::TRANSFER);
                        }
                        if pop == 1 {
                            d.cmd_copy_buffer(
                                cmd,
                                popped,
                                r.readback[p].buffer,
                                &[vk::BufferCopy {
                                    src_offset: 0,
                                    dst_offset: 0,
                                    size: spec.popped_bytes,
                                }],
                            );
                        }
                        // Reaches later submissions (wgpu's) and the host's reads.
                        barrier(d, cmd, all, all | vk::PipelineStageFlags::HOST);
                        d.end_command_buffer(cmd).map_err(vk_err("recording"))?;
                    }
                }
            }
        }
        Ok(r)
    }

    /// Waits for the last tick of `parity` (if any is in flight).
    pub fn wait(&mut self, parity: usize) -> Result<()> {
        if self.pending[parity] {
            unsafe {
                self.ctx
                    .device
                    .wait_for_fences(&[self.fences[parity]], true, u64::MAX)
            }
            .map_err(vk_err("waiting for a tick"))?;
            self.pending[parity] = false;
        }
        Ok(())
    }

    /// Submits the tick of `parity`: writes its inputs (each replaces the buffer its field names
    /// in the spec; `None` keeps that parity's last value), then one `vkQueueSubmit`. Allocates
    /// nothing.
    pub fn submit(
        &mut self,
        gpu: &Gpu,
        parity: usize,
        inputs: TickInputs<Option<&[u8]>>,
        caller_noise: bool,
        pop: bool,
    ) -> Result<()> {
        self.wait(parity)?;
        for (buf, data) in self.inputs[parity].iter().zip(inputs.into_array()) {
            if let Some(bytes) = data {
                buf.write(bytes);
            }
        }
        let d = &self.ctx.device;
        let fence = self.fences[parity];
        unsafe { d.reset_fences(&[fence]) }.map_err(vk_err("fence"))?;
        gpu.flush_queued_writes();
        let cmd = self.cmds[parity][caller_noise as usize][pop as usize];
        let submit = vk::SubmitInfo::default().command_buffers(std::slice::from_ref(&cmd));
        {
            let _queue = gpu.submit_lock.lock().unwrap();
            unsafe { d.queue_submit(self.ctx.queue, &[submit], fence) }
                .map_err(vk_err("submit"))?;
        }
        self.pending[parity] = true;
        Ok(())
    }

    /// Waits for the tick of `parity` and copies its popped chunk into `out`.
    pub fn read(&mut self, parity: usize, out: &mut [f32]) -> Result<()> {
        self.wait(parity)?;
        self.readback[parity].read(bytemuck::cast_slice_mut(out));
        Ok(())
    }
}

/// A memory dependency: all writes of `src` stages made visible to `dst` stages.
unsafe fn barrier(
    d: &ash::Device,
    cmd: vk::CommandBuffer,
    src: vk::PipelineStageFlags,
    dst: vk::PipelineStageFlags,
) {
    let m = vk::MemoryBarrier::default()
        .src_access_mask(vk::AccessFlags::MEMORY_WRITE)
        .dst_access_mask(vk::AccessFlags::MEMORY_READ | vk::AccessFlags::MEMORY_WRITE);
    unsafe { d.cmd_pipeline_barrier(cmd, src, dst, vk::DependencyFlags::empty(), &[m], &[], &[]) };
}

impl Drop for Replay {
    fn drop(&mut self) {
        let d = &self.ctx.device;
        unsafe {
            for (f, &pending) in self.fences.iter().zip(&self.pending) {
                if *f != vk::Fence::null() {
                    if pending {
                        let _ = d.wait_for_fences(&[*f], true, u64::MAX);
                    }
                    d.destroy_fence(*f, None);
                }
            }
            if self.cmd_pool != vk::CommandPool::null() {
                d.destroy_command_pool(self.cmd_pool, None);
            }
            if self.desc_pool != vk::DescriptorPool::null() {
                d.destroy_descriptor_pool(self.desc_pool, None);
            }
        }
        for b in self.inputs.iter().flatten().chain(&self.readback) {
            self.ctx.free(b);
        }
    }
}
