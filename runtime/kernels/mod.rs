//! The kernel library. One module per kernel family, each with one WGSL file in `shaders/`, one
//! launcher that validates its arguments and builds a [`Dispatch`], and one CPU twin in f32.
//!
//! WGSL variants (weight dtype, epilogue, head_dim...) come from one source per family through a
//! tiny line preprocessor (`#if NAME` / `#else` / `#endif`, `${NAME}` substitution), because WGSL
//! has no conditional compilation and binding types cannot be pipeline-overridable. Scalar knobs
//! that WGSL *can* override stay `override` constants.

pub mod attention;
pub mod embed;
pub mod flow;
pub mod linear;
pub mod norm;
pub mod roofline;
pub mod rope;

use crate::error::{Error, Result};
use crate::gpu::{DType, Gpu, Tensor};
use std::sync::Arc;
use wgpu::util::DeviceExt;

/// The WGSL source of each family, embedded at compile time.
pub fn family_source(family: &str) -> Option<&'static str> {
    Some(match family {
        "linear" => include_str!("../../shaders/linear.wgsl"),
        "norm" => include_str!("../../shaders/norm.wgsl"),
        "attention" => include_str!("../../shaders/attention.wgsl"),
        "rope" => include_str!("../../shaders/rope.wgsl"),
        "embed" => include_str!("../../shaders/embed.wgsl"),
        "flow" => include_str!("../../shaders/flow.wgsl"),
        "roofline" => include_str!("../../shaders/roofline.wgsl"),
        _ => return None,
    })
}

/// Expands `#if`/`#else`/`#endif` (a define is true when present and not "0"; `#if !X` negates)
/// and replaces `${NAME}` with the define's value.
pub fn preprocess(src: &str, defines: &[(&str, String)]) -> std::result::Result<String, String> {
    let is_on = |name: &str| defines.iter().any(|(k, v)| *k == name && v.as_str() != "0");
    let mut out = String::with_capacity(src.len());
    // Stack of (this branch active, any enclosing inactive).
    let mut stack: Vec<(bool, bool)> = Vec::new();
    for (lineno, line) in src.lines().enumerate() {
        let t = line.trim_start();
        let active = stack.last().map(|&(a, p)| a && !p).unwrap_or(true);
        if let Some(rest) = t.strip_prefix("#if ") {
            let rest = rest.trim();
            let cond = match rest.strip_prefix('!') {
                Some(n) => !is_on(n.trim()),
                None => is_on(rest),
            };
            stack.push((cond, !active));
        } else if t.starts_with("#else") {
            let top = stack
                .last_mut()
                .ok_or_else(|| format!("line {}: #else without #if", lineno + 1))?;
            top.0 = !top.0;
        } else if t.starts_with("#endif") {
            stack
                .pop()
                .ok_or_else(|| format!("line {}: #endif without #if", lineno + 1))?;
        } else if active {
            let mut l = line.to_string();
            if l.contains("${") {
                for (k, v) in defines {
                    l = l.replace(&format!("${{{k}}}"), v);
                }
                if l.contains("${") {
                    return Err(format!(
                        "line {}: undefined substitution in `{}`",
                        lineno + 1,
                        line.trim()
                    ));
                }
            }
            out.push_str(&l);
            out.push('\n');
        }
    }
    if !stack.is_empty() {
        return Err("unterminated #if".into());
    }
    Ok(out)
}

/// Parses and validates WGSL with naga (all capabilities the runtime may enable).
pub fn validate_wgsl(name: &str, src: &str) -> Result<()> {
    parse_wgsl(name, src).map(|_| ())
}

/// [`validate_wgsl`], keeping naga's module and its analysis (what a SPIR-V writer needs).
pub(crate) fn parse_wgsl(name: &str, src: &str) -> Result<(naga::Module, naga::valid::ModuleInfo)> {
    let module = naga::front::wgsl::parse_str(src).map_err(|e| Error::Shader {
        name: name.to_string(),
        message: e.emit_to_string(src),
    })?;
    let mut v = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    );
    let info = v.validate(&module).map_err(|e| Error::Shader {
        name: name.to_string(),
        message: e.emit_to_string(src),
    })?;
    Ok((module, info))
}

/// How a kernel sees one binding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    Uniform,
    Read,
    ReadWrite,
    /// A texture-backed weight ([`crate::gpu::WeightTexture`]): a read-only `rgba32uint`
    /// `texture_storage_2d_array`.
    WeightTexture,
    /// An activation staged in a texture ([`Gpu::activation_texture`]): `rgba32float`
    /// `texture_storage_2d`, read-only or write-only.
    ActivationTextureRead,
    ActivationTextureWrite,
}

/// Everything that identifies one compiled pipeline.
pub struct ShaderSpec<'a> {
    pub family: &'static str,
    pub entry: &'static str,
    pub defines: Vec<(&'a str, String)>,
    /// WGSL `override` constants.
    pub constants: Vec<(&'a str, f64)>,
    pub layout: &'a [Access],
}

impl ShaderSpec<'_> {
    fn key(&self) -> String {
        format!(
            "{}:{}:{:?}:{:?}:{:?}",
            self.family, self.entry, self.defines, self.constants, self.layout
        )
    }
    /// The WGSL after preprocessing (what naga and the driver see).
    pub fn source(&self) -> Result<String> {
        let src = family_source(self.family).ok_or_else(|| Error::Shader {
            name: self.family.into(),
            message: "unknown kernel family".into(),
        })?;
        preprocess(src, &self.defines).map_err(|m| Error::Shader {
            name: self.family.into(),
            message: m,
        })
    }
}

impl Gpu {
    fn layout(&self, access: &[Access]) -> Arc<(wgpu::BindGroupLayout, wgpu::PipelineLayout)> {
        let key = format!("{access:?}");
        let mut cache = self.layouts.lock().unwrap();
        cache
            .entry(key)
            .or_insert_with(|| {
                let entries: Vec<wgpu::BindGroupLayoutEntry> = access
                    .iter()
                    .enumerate()
                    .map(|(i, a)| wgpu::BindGroupLayoutEntry {
                        binding: i as u32,
                        visibility: wgpu::ShaderStages::COMPUTE,
                        ty: match a {
                            Access::WeightTexture => wgpu::BindingType::StorageTexture {
                                access: wgpu::StorageTextureAccess::ReadOnly,
                                format: wgpu::TextureFormat::Rgba32Uint,
                                view_dimension: wgpu::TextureViewDimension::D2Array,
                            },
                            Access::ActivationTextureRead | Access::ActivationTextureWrite => {
                                wgpu::BindingType::StorageTexture {
                                    access: if *a == Access::ActivationTextureRead {
                                        wgpu::StorageTextureAccess::ReadOnly
                                    } else {
                                        wgpu::StorageTextureAccess::WriteOnly
                                    },
                                    format: wgpu::TextureFormat::Rgba32Float,
                                    view_dimension: wgpu::TextureViewDimension::D2,
                                }
                            }
                            _ => wgpu::BindingType::Buffer {
                                ty: match a {
                                    Access::Uniform => wgpu::BufferBindingType::Uniform,
                                    Access::ReadWrite => {
                                        wgpu::BufferBindingType::Storage { read_only: false }
                                    }
                                    _ => wgpu::BufferBindingType::Storage { read_only: true },
                                },
                                has_dynamic_offset: false,
                                min_binding_size: None,
                            },
                        },
                        count: None,
                    })
                    .collect();
                let bgl = self
                    .device
                    .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                        label: None,
                        entries: &entries,
                    });
                let pl = self
                    .device
                    .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                        label: None,
                        bind_group_layouts: &[Some(&bgl)],
                        immediate_size: 0,
                    });
                Arc::new((bgl, pl))
            })
            .clone()
    }

    /// The pipeline for `spec`, compiled once per device and cached.
    pub fn pipeline(&self, spec: &ShaderSpec) -> Result<Arc<Pipeline>> {
        let key = spec.key();
        if let Some(p) = self.pipelines.lock().unwrap().get(&key) {
            return Ok(p.clone());
        }
        let src = spec.source()?;
        let name = format!("{}::{}", spec.family, spec.entry);
        // naga first: its messages point at the WGSL line, and it never aborts the process.
        validate_wgsl(&name, &src)?;
        let layout = self.layout(spec.layout);
        let pipeline = self.scoped(&format!("compiling {name}"), || {
            let module = self
                .device
                .create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some(&name),
                    source: wgpu::ShaderSource::Wgsl(src.as_str().into()),
                });
            self.device
                .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(&name),
                    layout: Some(&layout.1),
                    module: &module,
                    entry_point: Some(spec.entry),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants: &spec.constants,
                        // Our kernels write workgroup memory before reading it.
                        zero_initialize_workgroup_memory: false,
                    },
                    cache: None,
                })
        })?;
        let p = Arc::new(Pipeline {
            wgpu: pipeline,
            source: PipelineSource {
                key: key.clone(),
                name,
                wgsl: src,
                entry: spec.entry,
                constants: spec
                    .constants
                    .iter()
                    .map(|(k, v)| (k.to_string(), *v))
                    .collect(),
                layout: spec.layout.to_vec(),
            },
        });
        self.pipelines.lock().unwrap().insert(key, p.clone());
        Ok(p)
    }

    /// A uniform buffer holding `params`.
    pub(crate) fn uniform<T: bytemuck::Pod>(&self, params: &T) -> wgpu::Buffer {
        self.note_queued_write();
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("params"),
                contents: bytemuck::bytes_of(params),
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            })
    }
}

/// A compiled kernel variant, and the source it came from.
pub struct Pipeline {
    pub(crate) wgpu: wgpu::ComputePipeline,
    pub(crate) source: PipelineSource,
}

/// What compiling a kernel variant took: enough for [`crate::gpu::native`] to compile the same
/// kernel for its own replay, with the same constants and binding layout.
pub(crate) struct PipelineSource {
    /// The spec's cache key (family, entry, defines, constants, layout).
    pub key: String,
    pub name: String,
    /// The WGSL after preprocessing.
    pub wgsl: String,
    pub entry: &'static str,
    pub constants: Vec<(String, f64)>,
    pub layout: Vec<Access>,
}

/// A resolved unit of GPU work: pipeline, bind group and grid, encodable any number of times.
/// The buffers it binds stay alive as long as it does.
pub struct Dispatch {
    pub label: String,
    /// A dispatch that must run right before this one (e.g. the tiled GEMM's staging of x into
    /// a texture on CPU adapters); part of this dispatch wherever it is encoded or replayed.
    pub(crate) pre: Option<Box<Dispatch>>,
    pub(crate) pipeline: Arc<Pipeline>,
    bind_group: wgpu::BindGroup,
    /// What is bound, in binding order (0 = the kernel's parameter block), for a native
    /// replay's descriptor sets.
    pub(crate) bindings: Vec<Bound>,
    workgroups: [u32; 3],
    /// Multiply-adds (×2 = FLOPs) and bytes moved, for benchmarks.
    pub flops: f64,
    pub bytes: f64,
}

impl Dispatch {
    pub fn encode(&self, pass: &mut wgpu::ComputePass<'_>) {
        if let Some(pre) = &self.pre {
            pre.encode(pass);
        }
        pass.set_pipeline(&self.pipeline.wgpu);
        pass.set_bind_group(0, &self.bind_group, &[]);
        pass.dispatch_workgroups(self.workgroups[0], self.workgroups[1], self.workgroups[2]);
    }
    pub fn workgroups(&self) -> [u32; 3] {
        self.workgroups
    }
    /// The GPU dispatches this encodes, in order: [`Dispatch::pre`] (if any), then this one.
    /// Each yielded dispatch's own `pre` is to be ignored.
    pub(crate) fn steps(&self) -> impl Iterator<Item = &Dispatch> {
        self.pre.as_deref().into_iter().chain(std::iter::once(self))
    }
    /// How many GPU dispatches this encodes.
    pub fn count(&self) -> usize {
        1 + usize::from(self.pre.is_some())
    }
}

/// A resource a [`Dispatch`] binds (kept alive by it).
#[derive(Clone)]
pub(crate) enum Bound {
    Buffer(wgpu::Buffer),
    /// A storage texture's view (it keeps its texture alive).
    Texture(wgpu::TextureView),
}

/// One binding of a launch, in the order of the shader's `@binding`s (0 is always the
/// kernel's uniform parameter block, bound by [`build`]).
pub(crate) enum Bind<'a> {
    /// A tensor's buffer, or its texture where the layout says [`Access::WeightTexture`].
    Tensor(&'a Tensor),
    Buffer(&'a wgpu::Buffer),
    /// An optional input that is absent: a small dummy buffer keeps the layout fixed.
    Dummy,
    /// An activation texture ([`Access::ActivationTextureRead`] / `Write`).
    View(&'a wgpu::TextureView),
}

/// Splits a 1-D workgroup count into an (x, y) grid within the per-dimension limit. Shaders
/// recover the linear index as `wid.x + wid.y * nwg.x`.
pub(crate) fn grid(kernel: &'static str, gpu: &Gpu, count: u64) -> Result<[u32; 3]> {
    let lim = gpu.caps.max_workgroups_per_dim.max(1) as u64;
    if count == 0 {
        return Err(Error::launch(kernel, "nothing to do (a dimension is zero)"));
    }
    let x = count.min(lim);
    let y = count.div_ceil(x);
    if y > lim {
        return Err(Error::launch(
            kernel,
            format!("{count} workgroups exceed the adapter's grid limit {lim}×{lim}"),
        ));
    }
    Ok([x as u32, y as u32, 1])
}

/// Builds the bind group (binding 0 = `params`, then `binds`) and the dispatch, checking every
/// storage binding against the adapter's binding-size limit first.
pub(crate) fn build<P: bytemuck::Pod>(
    gpu: &Gpu,
    kernel: &'static str,
    pipeline: Arc<Pipeline>,
    layout: &[Access],
    params: &P,
    binds: &[Bind],
    workgroups: [u32; 3],
) -> Result<Dispatch> {
    debug_assert_eq!(layout.len(), binds.len() + 1);
    let ubuf = gpu.uniform(params);
    let mut bindings = vec![Bound::Buffer(ubuf)];
    for (i, (b, a)) in binds.iter().zip(&layout[1..]).enumerate() {
        let binding = i + 1;
        let bound = match (b, a) {
            (Bind::View(v), Access::ActivationTextureRead | Access::ActivationTextureWrite) => {
                Bound::Texture(wgpu::TextureView::clone(v))
            }
            (Bind::View(_), _) | (_, Access::ActivationTextureRead | Access::ActivationTextureWrite) => {
                return Err(Error::launch(kernel, format!("binding {binding}: texture and buffer bindings mismatch")))
            }
            (Bind::Tensor(t), Access::WeightTexture) => match &t.texture {
                Some(tex) => Bound::Texture(tex.view.clone()),
                None => {
                    return Err(Error::launch(
                        kernel,
                        format!("binding {binding} wants a texture-backed weight; {} {} is a buffer", t.dtype.name(), t.shape_str()),
                    ))
                }
            },
            (Bind::Tensor(t), _) if t.texture.is_some() => {
                return Err(Error::launch(
                    kernel,
                    format!(
                        "binding {binding}: the {} weight {} lives in a texture (FLASHVLA_WEIGHTS=texture), and this kernel reads it as a buffer",
                        t.dtype.name(),
                        t.shape_str()
                    ),
                ))
            }
            (_, Access::WeightTexture) => {
                return Err(Error::launch(kernel, format!("binding {binding} wants a texture-backed weight")))
            }
            (Bind::Tensor(t), _) => Bound::Buffer(wgpu::Buffer::clone(&t.buffer)),
            (Bind::Buffer(b), _) => Bound::Buffer(wgpu::Buffer::clone(b)),
            (Bind::Dummy, _) => Bound::Buffer(gpu.dummy.clone()),
        };
        if let Bound::Buffer(buf) = &bound {
            if buf.size() > gpu.caps.max_storage_binding {
                return Err(Error::launch(
                    kernel,
                    format!(
                        "binding {binding} is {} bytes, over the adapter's max storage binding of {} bytes",
                        buf.size(),
                        gpu.caps.max_storage_binding
                    ),
                ));
            }
        }
        bindings.push(bound);
    }
    let layout_objs = gpu.layout(layout);
    let entries: Vec<wgpu::BindGroupEntry> = bindings
        .iter()
        .enumerate()
        .map(|(i, b)| wgpu::BindGroupEntry {
            binding: i as u32,
            resource: match b {
                Bound::Buffer(buf) => buf.as_entire_binding(),
                Bound::Texture(v) => wgpu::BindingResource::TextureView(v),
            },
        })
        .collect();
    let bind_group = gpu.scoped(kernel, || {
        gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(kernel),
            layout: &layout_objs.0,
            entries: &entries,
        })
    })?;
    Ok(Dispatch {
        label: kernel.to_string(),
        pre: None,
        pipeline,
        bind_group,
        bindings,
        workgroups,
        flops: 0.0,
        bytes: 0.0,
    })
}

/// Shape checks shared by launchers: `t` must be f32 and have exactly `shape`.
pub(crate) fn expect_f32(
    kernel: &'static str,
    what: &str,
    t: &Tensor,
    shape: &[usize],
) -> Result<()> {
    if t.dtype != DType::F32 {
        return Err(Error::launch(
            kernel,
            format!("{what} must be f32, got {}", t.dtype.name()),
        ));
    }
    if t.shape != shape {
        return Err(Error::launch(
            kernel,
            format!("{what} has shape {:?}, expected {shape:?}", t.shape),
        ));
    }
    if t.row_stride != t.cols() {
        return Err(Error::launch(kernel, format!("{what} must be unpadded")));
    }
    Ok(())
}

pub(crate) fn expect_u32(kernel: &'static str, what: &str, t: &Tensor, len: usize) -> Result<()> {
    if t.dtype != DType::U32 || t.numel() != len {
        return Err(Error::launch(
            kernel,
            format!(
                "{what} must be u32 with {len} elements, got {} {:?}",
                t.dtype.name(),
                t.shape
            ),
        ));
    }
    Ok(())
}

/// A per-token lookup into a table of per-level rows: token `m` reads
/// `table[levels[m] * row_stride + col_offset + n]`. This is how FiLM/adaRMS scale/shift/gate reach
/// the norms and the gated residual: the table is computed once per noise level at load time, and
/// the per-token level index is the only thing that changes between ticks.
#[derive(Clone, Copy)]
pub struct LevelTable<'a> {
    pub table: &'a Tensor,
    pub levels: &'a Tensor,
    pub row_stride: usize,
    pub col_offset: usize,
}

impl LevelTable<'_> {
    /// Checks that every level index < `n_levels` fits the table for rows of width `width`.
    pub(crate) fn check(&self, kernel: &'static str, rows: usize, width: usize) -> Result<()> {
        if self.table.dtype != DType::F32 {
            return Err(Error::launch(kernel, "level table must be f32"));
        }
        expect_u32(kernel, "levels", self.levels, rows)?;
        if self.col_offset + width > self.row_stride || self.table.numel() % self.row_stride != 0 {
            return Err(Error::launch(
                kernel,
                format!(
                    "level table row stride {} cannot hold columns {}..{}",
                    self.row_stride,
                    self.col_offset,
                    self.col_offset + width
                ),
            ));
        }
        Ok(())
    }
    pub(crate) fn n_levels(&self) -> usize {
        self.table.numel() / self.row_stride
    }
}

/// CPU form of a [`LevelTable`].
#[derive(Clone, Copy)]
pub struct LevelTableCpu<'a> {
    pub table: &'a [f32],
    pub levels: &'a [u32],
    pub row_stride: usize,
    pub col_offset: usize,
}

impl LevelTableCpu<'_> {
    pub fn at(&self, m: usize, n: usize) -> f32 {
        let n_levels = self.table.len() / self.row_stride;
        let l = (self.levels[m] as usize).min(n_levels - 1);
        self.table[l * self.row_stride + self.col_offset + n]
    }
}

/// Every (name, preprocessed WGSL) variant the launchers can produce, for validation.
pub fn all_variants() -> Vec<(String, String)> {
    let mut specs = Vec::new();
    specs.extend(linear::variants());
    specs.extend(norm::variants());
    specs.extend(attention::variants());
    specs.extend(rope::variants());
    specs.extend(embed::variants());
    specs.extend(flow::variants());
    specs.extend(roofline::variants());
    specs
        .into_iter()
        .map(|s| {
            let name = format!("{}::{} {:?}", s.family, s.entry, s.defines);
            let src = s.source().unwrap_or_else(|e| panic!("{e}"));
            (name, src)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preprocessor_branches_and_substitutes() {
        let src = "a\n#if X\nb ${N}\n#else\nc\n#endif\n#if !X\nd\n#endif\n";
        let on = preprocess(src, &[("X", "1".into()), ("N", "7".into())]).unwrap();
        assert_eq!(on, "a\nb 7\n");
        let off = preprocess(src, &[("N", "7".into())]).unwrap();
        assert_eq!(off, "a\nc\nd\n");
        assert!(preprocess("#if X\n", &[]).is_err());
        assert!(preprocess("${Y}\n", &[]).is_err());
    }

    /// Every shader variant the launchers can build must parse and validate, so a broken shader
    /// fails here rather than on a user's GPU.
    #[test]
    fn every_shader_variant_validates() {
        let mut n = 0;
        for (name, src) in all_variants() {
            validate_wgsl(&name, &src).unwrap_or_else(|e| panic!("{e}"));
            n += 1;
        }
        assert!(n >= 20, "only {n} variants enumerated");
    }
}
