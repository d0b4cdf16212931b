//! Dispatches: a pipeline, its bind group and its grid, fully resolved, encodable any number of
//! times. A replayed step plan is a list of these (wgpu has no reusable command buffers, so the
//! wgpu path re-encodes the list every tick; `gpu::native` records it once).

use super::pipeline::{Access, Pipeline};
use super::{Gpu, Tensor};
use crate::error::{Error, Result};
use std::sync::Arc;

/// Where in the forward pass a dispatch was recorded: a part of the pass and, inside a stack of
/// layers, the layer. Set once when the plan is recorded (`plan::recorder`); carried by the
/// dispatch for profiles, never read on the tick path.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Stage {
    /// `vision`, `vision.embed`, `prefix.embed`, `vlm`, `expert.in`, `expert`, `flow`, ...
    /// Empty for a dispatch recorded outside a plan.
    pub part: &'static str,
    /// The layer (or camera, for `prefix.image`) within `part`.
    pub layer: Option<u32>,
}

impl Stage {
    /// A part of the pass outside any layer stack.
    pub const fn part(part: &'static str) -> Stage {
        Stage { part, layer: None }
    }
    /// Layer `layer` of the stack `part`.
    pub const fn layer(part: &'static str, layer: usize) -> Stage {
        Stage {
            part,
            layer: Some(layer as u32),
        }
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.layer {
            Some(l) => write!(f, "{}.{l}", self.part),
            None => f.write_str(self.part),
        }
    }
}

/// A resolved unit of GPU work: pipeline, bind group and grid, encodable any number of times.
/// The buffers it binds stay alive as long as it does.
pub struct Dispatch {
    /// What it computes, for logs and benchmark tables.
    pub label: String,
    /// Its kernel family (`linear`, `linear/pack_x`, `attention`, `norm/rms`, ...), for profiles.
    pub family: &'static str,
    /// Where the plan recorded it (empty outside a plan), for profiles.
    pub stage: Stage,
    /// Dispatches that must run right before this one, in order (the tiled GEMM's staging of x
    /// into a texture on CPU adapters; attention's staging and score passes): part of this
    /// dispatch wherever it is encoded or replayed.
    pub(crate) pre: Vec<Dispatch>,
    pub(crate) pipeline: Arc<Pipeline>,
    bind_group: wgpu::BindGroup,
    /// What is bound, in binding order (0 = the kernel's parameter block), for a native
    /// replay's descriptor sets (not read where there is none: Apple targets, the browser).
    #[cfg_attr(not(vulkan_replay), allow(dead_code))]
    pub(crate) bindings: Vec<Bound>,
    workgroups: [u32; 3],
    /// Multiply-adds (×2 = FLOPs) and bytes moved, for benchmarks.
    pub flops: f64,
    /// See `flops`.
    pub bytes: f64,
}

impl Dispatch {
    /// Encodes the dispatch (and its `pre` step) into `pass`.
    pub fn encode(&self, pass: &mut wgpu::ComputePass<'_>) {
        for pre in &self.pre {
            pre.encode_alone(pass);
        }
        self.encode_alone(pass);
    }
    /// Encodes this dispatch alone, without its `pre` step (profiles time each GPU dispatch of
    /// [`Dispatch::steps`] on its own).
    pub(crate) fn encode_alone(&self, pass: &mut wgpu::ComputePass<'_>) {
        pass.set_pipeline(&self.pipeline.wgpu);
        pass.set_bind_group(0, &self.bind_group, &[]);
        pass.dispatch_workgroups(self.workgroups[0], self.workgroups[1], self.workgroups[2]);
    }
    /// The grid.
    pub fn workgroups(&self) -> [u32; 3] {
        self.workgroups
    }
    /// The GPU dispatches this encodes, in order: [`Dispatch::pre`], then this one. Each
    /// yielded dispatch's own `pre` is to be ignored (a `pre` step has none).
    pub(crate) fn steps(&self) -> impl Iterator<Item = &Dispatch> {
        self.pre.iter().chain(std::iter::once(self))
    }
    /// How many GPU dispatches this encodes.
    pub fn count(&self) -> usize {
        1 + self.pre.len()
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
        family: kernel,
        stage: Stage::default(),
        pre: Vec::new(),
        pipeline,
        bind_group,
        bindings,
        workgroups,
        flops: 0.0,
        bytes: 0.0,
    })
}
