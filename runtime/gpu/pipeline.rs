//! Compiled kernel variants: the typed key a pipeline is cached under, the WGSL preprocessor that
//! makes variants from one source per kernel family, and naga validation before anything reaches
//! the driver.
//!
//! WGSL variants (weight dtype, epilogue, head_dim...) come from one source per family through a
//! tiny line preprocessor (`#if NAME` / `#else` / `#endif`, `${NAME}` substitution), because WGSL
//! has no conditional compilation and binding types cannot be pipeline-overridable. Scalar knobs
//! that WGSL *can* override stay `override` constants. Numbers both sides must agree on (epilogue
//! codes, flag bits, step modes) are [`ShaderSpec::consts`]: emitted from the Rust enums as WGSL
//! `const`s ahead of the source, so the shader never spells them.

use super::Gpu;
use crate::error::{Error, Result};
use std::sync::Arc;
use wgpu::util::DeviceExt;

/// A kernel family: one WGSL file in `shaders/`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ShaderFamily {
    /// `shaders/linear.wgsl`
    Linear,
    /// `shaders/norm.wgsl`
    Norm,
    /// `shaders/attention.wgsl`
    Attention,
    /// `shaders/rope.wgsl`
    Rope,
    /// `shaders/embed.wgsl`
    Embed,
    /// `shaders/flow.wgsl`
    Flow,
    /// `shaders/roofline.wgsl`
    Roofline,
}

impl ShaderFamily {
    /// The family's name (also its error-message kernel name).
    pub fn name(self) -> &'static str {
        match self {
            ShaderFamily::Linear => "linear",
            ShaderFamily::Norm => "norm",
            ShaderFamily::Attention => "attention",
            ShaderFamily::Rope => "rope",
            ShaderFamily::Embed => "embed",
            ShaderFamily::Flow => "flow",
            ShaderFamily::Roofline => "roofline",
        }
    }

    /// The WGSL source, embedded at compile time.
    pub fn source(self) -> &'static str {
        match self {
            ShaderFamily::Linear => include_str!("../../shaders/linear.wgsl"),
            ShaderFamily::Norm => include_str!("../../shaders/norm.wgsl"),
            ShaderFamily::Attention => include_str!("../../shaders/attention.wgsl"),
            ShaderFamily::Rope => include_str!("../../shaders/rope.wgsl"),
            // The families that take sines append the precise sin/cos (shaders/turns.wgsl; after
            // the source, whose `enable` directives must come first; WGSL declarations may be used
            // before they appear).
            ShaderFamily::Embed => concat!(
                include_str!("../../shaders/embed.wgsl"),
                include_str!("../../shaders/turns.wgsl")
            ),
            ShaderFamily::Flow => concat!(
                include_str!("../../shaders/flow.wgsl"),
                include_str!("../../shaders/turns.wgsl")
            ),
            ShaderFamily::Roofline => include_str!("../../shaders/roofline.wgsl"),
        }
    }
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
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Access {
    /// A uniform block (binding 0 is always the launch's parameters).
    Uniform,
    /// A read-only storage buffer.
    Read,
    /// A read-write storage buffer.
    ReadWrite,
    /// A texture-backed weight ([`super::WeightTexture`]): a read-only `rgba32uint`
    /// `texture_storage_2d_array`.
    WeightTexture,
    /// An activation staged in a texture (`Gpu::activation_texture`): `rgba32float`
    /// `texture_storage_2d`, read-only.
    ActivationTextureRead,
    /// The same, write-only.
    ActivationTextureWrite,
}

/// Everything that identifies one compiled pipeline; also its cache key.
#[derive(Clone, Debug, PartialEq)]
pub struct ShaderSpec {
    /// The kernel family (its WGSL file).
    pub family: ShaderFamily,
    /// The entry point.
    pub entry: &'static str,
    /// Preprocessor defines.
    pub defines: Vec<(&'static str, String)>,
    /// WGSL `const`s emitted ahead of the source, from the Rust enums the shader must agree with.
    pub consts: Vec<(&'static str, u32)>,
    /// WGSL `override` constants.
    pub constants: Vec<(&'static str, f64)>,
    /// The binding layout, in `@binding` order.
    pub layout: &'static [Access],
}

/// [`ShaderSpec`] in hashable form (override values by their bits).
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub(crate) struct PipelineKey {
    family: ShaderFamily,
    entry: &'static str,
    defines: Vec<(&'static str, String)>,
    consts: Vec<(&'static str, u32)>,
    constants: Vec<(&'static str, u64)>,
    layout: &'static [Access],
}

impl ShaderSpec {
    /// A spec with no defines, consts or overrides.
    pub fn new(family: ShaderFamily, entry: &'static str, layout: &'static [Access]) -> Self {
        ShaderSpec {
            family,
            entry,
            defines: Vec::new(),
            consts: Vec::new(),
            constants: Vec::new(),
            layout,
        }
    }

    pub(crate) fn key(&self) -> PipelineKey {
        PipelineKey {
            family: self.family,
            entry: self.entry,
            defines: self.defines.clone(),
            consts: self.consts.clone(),
            constants: self
                .constants
                .iter()
                .map(|&(k, v)| (k, v.to_bits()))
                .collect(),
            layout: self.layout,
        }
    }

    /// `family::entry [defines]`, for messages and validation reports.
    pub fn name(&self) -> String {
        format!("{}::{} {:?}", self.family.name(), self.entry, self.defines)
    }

    /// The WGSL after preprocessing, with the spec's consts ahead of it (what naga and the
    /// driver see).
    pub fn source(&self) -> Result<String> {
        let body = preprocess(self.family.source(), &self.defines).map_err(|m| Error::Shader {
            name: self.family.name().into(),
            message: m,
        })?;
        // After the directives (`enable f16;`), which must open the module.
        let lines: Vec<&str> = body.lines().collect();
        let directives = lines
            .iter()
            .rposition(|l| {
                let t = l.trim_start();
                t.starts_with("enable ")
                    || t.starts_with("requires ")
                    || t.starts_with("diagnostic")
            })
            .map_or(0, |i| i + 1);
        let mut out = String::with_capacity(body.len() + 40 * self.consts.len());
        for l in &lines[..directives] {
            out.push_str(l);
            out.push('\n');
        }
        for (name, value) in &self.consts {
            out.push_str(&format!("const {name}: u32 = {value}u;\n"));
        }
        for l in &lines[directives..] {
            out.push_str(l);
            out.push('\n');
        }
        Ok(out)
    }
}

/// A compiled kernel variant, and the source it came from.
pub struct Pipeline {
    pub(crate) wgpu: wgpu::ComputePipeline,
    #[cfg_attr(not(vulkan_replay), allow(dead_code))]
    pub(crate) source: PipelineSource,
}

/// What compiling a kernel variant took: enough for [`super::native`] to compile the same kernel
/// for its own replay, with the same constants and binding layout.
#[cfg_attr(not(vulkan_replay), allow(dead_code))]
pub(crate) struct PipelineSource {
    /// The spec's cache key.
    pub key: PipelineKey,
    pub name: String,
    /// The WGSL after preprocessing.
    pub wgsl: String,
    pub entry: &'static str,
    pub constants: Vec<(String, f64)>,
    pub layout: Vec<Access>,
}

/// A bind group layout and the pipeline layout of that one group.
pub(crate) type Layouts = Arc<(wgpu::BindGroupLayout, wgpu::PipelineLayout)>;

impl Gpu {
    pub(crate) fn layout(&self, access: &[Access]) -> Layouts {
        let mut cache = self.layouts.lock().unwrap();
        cache
            .entry(access.to_vec())
            .or_insert_with(|| {
                let entries: Vec<wgpu::BindGroupLayoutEntry> = access
                    .iter()
                    .enumerate()
                    .map(|(i, a)| wgpu::BindGroupLayoutEntry {
                        binding: i as u32,
                        visibility: wgpu::ShaderStages::COMPUTE,
                        ty: binding_type(*a),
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
        let name = format!("{}::{}", spec.family.name(), spec.entry);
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

fn binding_type(a: Access) -> wgpu::BindingType {
    let activation = |access| wgpu::BindingType::StorageTexture {
        access,
        format: wgpu::TextureFormat::Rgba32Float,
        view_dimension: wgpu::TextureViewDimension::D2,
    };
    let buffer = |ty| wgpu::BindingType::Buffer {
        ty,
        has_dynamic_offset: false,
        min_binding_size: None,
    };
    match a {
        Access::WeightTexture => wgpu::BindingType::StorageTexture {
            access: wgpu::StorageTextureAccess::ReadOnly,
            format: wgpu::TextureFormat::Rgba32Uint,
            view_dimension: wgpu::TextureViewDimension::D2Array,
        },
        Access::ActivationTextureRead => activation(wgpu::StorageTextureAccess::ReadOnly),
        Access::ActivationTextureWrite => activation(wgpu::StorageTextureAccess::WriteOnly),
        Access::Uniform => buffer(wgpu::BufferBindingType::Uniform),
        Access::ReadWrite => buffer(wgpu::BufferBindingType::Storage { read_only: false }),
        Access::Read => buffer(wgpu::BufferBindingType::Storage { read_only: true }),
    }
}

/// A `#[repr(C)]` parameter block a kernel reads as a WGSL struct, with its field offsets so a
/// test can hold it to naga's layout of the shader's struct (see `shader_params!`).
pub trait ShaderParams: bytemuck::Pod {
    /// `(field name, byte offset)`, in declaration order.
    const FIELDS: &'static [(&'static str, usize)];
}

/// Declares a kernel's parameter struct (`#[repr(C)]`, `Pod`) and its [`ShaderParams`] field
/// table. Field names must be the WGSL struct's: the layout test compares names and offsets.
#[macro_export]
#[doc(hidden)]
macro_rules! shader_params {
    ($(#[$m:meta])* $vis:vis struct $name:ident { $($(#[$fm:meta])* $fvis:vis $field:ident : $ty:ty),* $(,)? }) => {
        $(#[$m])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
        $vis struct $name { $($(#[$fm])* $fvis $field: $ty),* }
        impl $crate::gpu::ShaderParams for $name {
            const FIELDS: &'static [(&'static str, usize)] =
                &[$((stringify!($field), std::mem::offset_of!($name, $field))),*];
        }
    };
}

/// naga's layout of the struct `binding` of group 0 has in `wgsl` (`None`: no such binding or
/// not a struct): `(member name, offset)` and the struct's size.
#[cfg(test)]
pub(crate) fn wgsl_struct_layout(
    wgsl: &str,
    binding: u32,
) -> Option<(Vec<(String, usize)>, usize)> {
    let module = naga::front::wgsl::parse_str(wgsl).ok()?;
    let var = module.global_variables.iter().find_map(|(_, v)| {
        v.binding
            .as_ref()
            .filter(|b| b.group == 0 && b.binding == binding)
            .map(|_| v)
    })?;
    let ty = &module.types[var.ty];
    match &ty.inner {
        naga::TypeInner::Struct { members, span } => Some((
            members
                .iter()
                .map(|m| (m.name.clone().unwrap_or_default(), m.offset as usize))
                .collect(),
            *span as usize,
        )),
        _ => None,
    }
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

    #[test]
    fn consts_come_before_the_source() {
        let mut s = ShaderSpec::new(ShaderFamily::Rope, "rope", &[Access::Uniform]);
        s.consts.push(("SEVEN", 7));
        assert!(s.source().unwrap().starts_with("const SEVEN: u32 = 7u;\n"));
        // Directives stay first.
        let mut s = ShaderSpec::new(ShaderFamily::Embed, "gather", &[Access::Uniform]);
        s.defines = vec![("GATHER", "1".into()), ("T_F16", "1".into())];
        s.consts.push(("SEVEN", 7));
        let src = s.source().unwrap();
        let (enable, konst) = (
            src.find("enable f16;").unwrap(),
            src.find("const SEVEN").unwrap(),
        );
        assert!(enable < konst, "{src}");
    }
}
