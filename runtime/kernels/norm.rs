//! RMSNorm (Llama `w·x̂` and Gemma `(1+w)·x̂`), LayerNorm with bias, and FiLM/adaRMS modulation
//! `x̂·(1+scale)+shift` with scale/shift looked up per token by noise level (`shaders/norm.wgsl`).

use super::{expect_f32, expect_u32};
use crate::error::{Error, Result};
use crate::gpu::{build, grid, Access, Bind, Dispatch, Gpu, ShaderFamily, ShaderSpec, Tensor};

const KERNEL: &str = "norm";
const LAYOUT: &[Access] = &[
    Access::Uniform,
    Access::Read,      // x
    Access::Read,      // weight
    Access::Read,      // bias
    Access::Read,      // modulation table
    Access::Read,      // levels
    Access::ReadWrite, // out
];

/// Which statistic the row is normalised by.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormKind {
    Rms,
    Layer,
}

/// How the learned weight multiplies the normalised row (the shader's `WEIGHT_*` codes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum WeightMode {
    /// No gain (π0.5's adaRMS expert norms).
    None = 0,
    /// `w · x̂` (Llama / SmolVLM, SigLIP LayerNorm).
    Plain = 1,
    /// `(1 + w) · x̂` (Gemma).
    OnePlus = 2,
}

impl WeightMode {
    /// The WGSL consts naming each mode.
    fn consts() -> Vec<(&'static str, u32)> {
        vec![
            ("WEIGHT_NONE", WeightMode::None as u32),
            ("WEIGHT_PLAIN", WeightMode::Plain as u32),
            ("WEIGHT_ONE_PLUS", WeightMode::OnePlus as u32),
        ]
    }
}

/// Per-token modulation `y·(1+scale)+shift`: token `m` reads row `levels[m]` of `table`
/// (`row_stride` wide), scale at `scale_offset..+D`, shift at `shift_offset..+D`.
#[derive(Clone, Copy)]
pub struct Modulation<'a> {
    pub table: &'a Tensor,
    pub levels: &'a Tensor,
    pub row_stride: usize,
    pub scale_offset: usize,
    pub shift_offset: usize,
}

pub struct Norm<'a> {
    pub x: &'a Tensor,
    pub out: &'a Tensor,
    pub kind: NormKind,
    pub weight_mode: WeightMode,
    pub weight: Option<&'a Tensor>,
    pub bias: Option<&'a Tensor>,
    pub modulation: Option<Modulation<'a>>,
    pub eps: f32,
}

/// Llama / SmolVLM RMSNorm epsilon.
pub const LLAMA_EPS: f32 = 1e-5;
/// Gemma RMSNorm epsilon.
pub const GEMMA_EPS: f32 = 1e-6;

crate::shader_params! {
struct Params {
    rows: u32,
    d: u32,
    eps: f32,
    n_levels: u32,
    mod_stride: u32,
    scale_offset: u32,
    shift_offset: u32,
    _pad: u32,
}
}

/// Subgroup sizes the one-subgroup-per-row variant is built for.
const SG_SIZES: [u32; 3] = [4, 8, 16];

/// The subgroup size of the one-subgroup-per-row variant, where the tuning asks for it
/// ([`crate::gpu::NormVariant::SubgroupRow`], the default on CPU adapters) and the device has
/// subgroups of one fixed size (lavapipe: 8, or 4 at 128-bit vectors). GPUs keep the 64-lane
/// workgroup tree by default (a subgroup per row would leave most of a GPU's lanes idle); the
/// browser has no subgroups.
fn sg_size(gpu: &Gpu) -> Option<u32> {
    let c = gpu.caps();
    (gpu.tuning().norm.variant == crate::gpu::NormVariant::SubgroupRow
        && c.subgroup
        && c.subgroup_min_size == c.subgroup_max_size
        && SG_SIZES.contains(&c.subgroup_min_size))
    .then_some(c.subgroup_min_size)
}

fn spec(kind: NormKind, wm: WeightMode, bias: bool, modulate: bool, sg: Option<u32>) -> ShaderSpec {
    let mut defines = vec![("WEIGHT", (wm as u32).to_string())];
    if let Some(sg) = sg {
        defines.push(("SG", sg.to_string()));
    }
    if kind == NormKind::Layer {
        defines.push(("LAYER", "1".into()));
    }
    if bias {
        defines.push(("BIAS", "1".into()));
    }
    if modulate {
        defines.push(("MODULATE", "1".into()));
    }
    ShaderSpec {
        defines,
        consts: WeightMode::consts(),
        ..ShaderSpec::new(ShaderFamily::Norm, "norm", LAYOUT)
    }
}

#[cfg(test)]
pub(crate) fn param_checks() -> Vec<super::ParamCheck> {
    let spec = spec(NormKind::Rms, WeightMode::Plain, false, false, None);
    vec![super::ParamCheck::of::<Params>(spec, 0)]
}

pub fn variants() -> Vec<ShaderSpec> {
    let mut v = Vec::new();
    for kind in [NormKind::Rms, NormKind::Layer] {
        for wm in [WeightMode::None, WeightMode::Plain, WeightMode::OnePlus] {
            for bias in [false, true] {
                for m in [false, true] {
                    v.push(spec(kind, wm, bias, m, None));
                    v.extend(SG_SIZES.map(|sg| spec(kind, wm, bias, m, Some(sg))));
                }
            }
        }
    }
    v
}

pub fn norm(gpu: &Gpu, a: &Norm) -> Result<Dispatch> {
    if a.x.shape.len() != 2 {
        return Err(Error::launch(
            KERNEL,
            format!("x must be [M, D], got {:?}", a.x.shape),
        ));
    }
    let (m, d) = (a.x.shape[0], a.x.shape[1]);
    if m == 0 || d == 0 {
        return Err(Error::launch(
            KERNEL,
            format!("zero-sized input {:?}", a.x.shape),
        ));
    }
    if !(a.eps > 0.0 && a.eps.is_finite()) {
        return Err(Error::launch(
            KERNEL,
            format!("eps must be positive and finite, got {}", a.eps),
        ));
    }
    expect_f32(KERNEL, "x", a.x, &[m, d])?;
    expect_f32(KERNEL, "out", a.out, &[m, d])?;
    match (a.weight_mode, a.weight) {
        (WeightMode::None, None) => {}
        (WeightMode::None, Some(_)) => {
            return Err(Error::launch(
                KERNEL,
                "a weight was given with WeightMode::None",
            ))
        }
        (_, Some(w)) => expect_f32(KERNEL, "weight", w, &[d])?,
        (_, None) => return Err(Error::launch(KERNEL, "weight mode needs a weight tensor")),
    }
    if let Some(b) = a.bias {
        expect_f32(KERNEL, "bias", b, &[d])?;
    }
    let (n_levels, mod_stride, scale_offset, shift_offset) = match &a.modulation {
        Some(md) => {
            expect_u32(KERNEL, "levels", md.levels, m)?;
            expect_f32(
                KERNEL,
                "modulation table",
                md.table,
                &md.table.shape.clone(),
            )?;
            let n = md.table.numel();
            if md.row_stride == 0
                || n % md.row_stride != 0
                || md.scale_offset + d > md.row_stride
                || md.shift_offset + d > md.row_stride
            {
                return Err(Error::launch(
                    KERNEL,
                    format!(
                        "modulation table of {n} values with row stride {} cannot hold scale at {} and shift at {} for D = {d}",
                        md.row_stride, md.scale_offset, md.shift_offset
                    ),
                ));
            }
            (
                n / md.row_stride,
                md.row_stride,
                md.scale_offset,
                md.shift_offset,
            )
        }
        None => (1, 0, 0, 0),
    };
    let pipeline = gpu.pipeline(&spec(
        a.kind,
        a.weight_mode,
        a.bias.is_some(),
        a.modulation.is_some(),
        sg_size(gpu),
    ))?;
    let params = Params {
        rows: m as u32,
        d: d as u32,
        eps: a.eps,
        n_levels: n_levels as u32,
        mod_stride: mod_stride as u32,
        scale_offset: scale_offset as u32,
        shift_offset: shift_offset as u32,
        _pad: 0,
    };
    let (mt, ml) = match &a.modulation {
        Some(md) => (Bind::Tensor(md.table), Bind::Tensor(md.levels)),
        None => (Bind::Dummy, Bind::Dummy),
    };
    let mut disp = build(
        gpu,
        KERNEL,
        pipeline,
        LAYOUT,
        &params,
        &[
            Bind::Tensor(a.x),
            a.weight.map(Bind::Tensor).unwrap_or(Bind::Dummy),
            a.bias.map(Bind::Tensor).unwrap_or(Bind::Dummy),
            mt,
            ml,
            Bind::Tensor(a.out),
        ],
        grid(KERNEL, gpu, m as u64)?,
    )?;
    disp.label = format!("norm[{:?} {:?} {m}x{d}]", a.kind, a.weight_mode);
    disp.family = match a.kind {
        NormKind::Rms => "norm/rms",
        NormKind::Layer => "norm/layer",
    };
    disp.flops = 5.0 * (m * d) as f64;
    disp.bytes = (3 * m * d * 4) as f64;
    Ok(disp)
}

/// CPU form of [`Modulation`].
#[derive(Clone, Copy)]
pub struct ModulationCpu<'a> {
    pub table: &'a [f32],
    pub levels: &'a [u32],
    pub row_stride: usize,
    pub scale_offset: usize,
    pub shift_offset: usize,
}

/// CPU twin (f64 statistics).
#[allow(clippy::too_many_arguments)]
pub fn norm_ref(
    x: &[f32],
    d: usize,
    kind: NormKind,
    weight_mode: WeightMode,
    weight: Option<&[f32]>,
    bias: Option<&[f32]>,
    modulation: Option<ModulationCpu>,
    eps: f32,
) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    for (r, (row, o)) in x.chunks(d).zip(out.chunks_mut(d)).enumerate() {
        let mean = match kind {
            NormKind::Layer => row.iter().map(|&v| v as f64).sum::<f64>() / d as f64,
            NormKind::Rms => 0.0,
        };
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
        let inv = 1.0 / (var + eps as f64).sqrt();
        for c in 0..d {
            let mut y = (row[c] as f64 - mean) * inv;
            match weight_mode {
                WeightMode::None => {}
                WeightMode::Plain => y *= weight.unwrap()[c] as f64,
                WeightMode::OnePlus => y *= 1.0 + weight.unwrap()[c] as f64,
            }
            if let Some(b) = bias {
                y += b[c] as f64;
            }
            if let Some(md) = &modulation {
                let n_levels = md.table.len() / md.row_stride;
                let l = (md.levels[r] as usize).min(n_levels - 1) * md.row_stride;
                y = y * (1.0 + md.table[l + md.scale_offset + c] as f64)
                    + md.table[l + md.shift_offset + c] as f64;
            }
            o[c] = y as f32;
        }
    }
    out
}
