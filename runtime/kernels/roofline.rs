//! Roofline probes: a pure-FMA kernel and a copy kernel (`shaders/roofline.wgsl`). Their measured
//! rates are the adapter's practical peaks, against which the benchmarks express every kernel.

use crate::error::{Error, Result};
use crate::gpu::{build, grid, Access, Bind, Dispatch, Gpu, ShaderFamily, ShaderSpec, Tensor};

const KERNEL: &str = "roofline";
const LAYOUT: &[Access] = &[Access::Uniform, Access::Read, Access::ReadWrite];

crate::shader_params! {
struct Params {
    n: u32,
    iters: u32,
    _a: u32,
    _b: u32,
}
}

/// One variant of the FMA probe: `chains` independent vec4 chains (4 or 8), each stepped `unroll`
/// times per loop trip.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FmaShape {
    pub chains: u32,
    pub unroll: u32,
}

impl FmaShape {
    /// FLOPs one invocation does per loop trip.
    pub fn flops_per_trip(self) -> f64 {
        8.0 * (self.chains * self.unroll) as f64
    }
}

/// The probe variants [`crate::check::measure_roofline`] times; it keeps the fastest.
pub const FMA_SHAPES: [FmaShape; 2] = [
    FmaShape {
        chains: 4,
        unroll: 8,
    },
    FmaShape {
        chains: 8,
        unroll: 8,
    },
];

fn spec(entry: &'static str, fma: FmaShape) -> ShaderSpec {
    // The loop body, written out: WGSL has no unroll hint, and a loop inside the loop would be
    // masked and blended like the outer one (see roofline.wgsl).
    let mut body = String::new();
    for _ in 0..fma.unroll {
        body += "       ";
        for j in 0..fma.chains {
            body += &format!(" a{j} = fma(a{j}, b, c);");
        }
        body += "\n";
    }
    let mut defines = vec![
        ("BODY", body.trim_end().to_string()),
        ("UNROLL", fma.unroll.to_string()),
    ];
    if fma.chains == 8 {
        defines.push(("CHAINS8", "1".to_string()));
    }
    ShaderSpec {
        defines,
        ..ShaderSpec::new(ShaderFamily::Roofline, entry, LAYOUT)
    }
}

#[cfg(test)]
pub(crate) fn param_checks() -> Vec<super::ParamCheck> {
    vec![super::ParamCheck::of::<Params>(
        spec("fma_peak", FMA_SHAPES[0]),
        0,
    )]
}

pub fn variants() -> Vec<ShaderSpec> {
    let mut v: Vec<_> = FMA_SHAPES.iter().map(|&f| spec("fma_peak", f)).collect();
    v.push(spec("copy", FMA_SHAPES[0]));
    v
}

/// `invocations` threads each running `iters` trips of `fma.chains` independent vec4 FMA chains,
/// `fma.unroll` steps each; `src` needs ≥ 1 vec4 and `dst` one vec4 per invocation.
pub fn fma_peak(
    gpu: &Gpu,
    src: &Tensor,
    dst: &Tensor,
    invocations: usize,
    iters: u32,
    fma: FmaShape,
) -> Result<Dispatch> {
    if invocations == 0
        || !invocations.is_multiple_of(64)
        || dst.numel() < invocations * 4
        || src.numel() < 4
    {
        return Err(Error::launch(
            KERNEL,
            format!("fma_peak: {invocations} invocations (multiple of 64) need dst ≥ {} floats, got {:?}", invocations * 4, dst.shape),
        ));
    }
    if !matches!(fma.chains, 4 | 8) || fma.unroll == 0 || fma.unroll > 64 {
        return Err(Error::launch(
            KERNEL,
            format!(
                "fma_peak: {} chains × {} steps (chains 4 or 8, 1..=64 steps)",
                fma.chains, fma.unroll
            ),
        ));
    }
    let p = Params {
        n: invocations as u32,
        iters,
        _a: 0,
        _b: 0,
    };
    let mut d = build(
        gpu,
        KERNEL,
        gpu.pipeline(&spec("fma_peak", fma))?,
        LAYOUT,
        &p,
        &[Bind::Tensor(src), Bind::Tensor(dst)],
        grid(KERNEL, gpu, (invocations / 64) as u64)?,
    )?;
    d.label = format!(
        "fma_peak[{invocations}x{iters}x{}x{}]",
        fma.chains, fma.unroll
    );
    d.flops = invocations as f64 * iters as f64 * fma.flops_per_trip();
    Ok(d)
}

/// Copies `src` into `dst` (same length, a multiple of 4 floats).
pub fn copy(gpu: &Gpu, src: &Tensor, dst: &Tensor) -> Result<Dispatch> {
    let n = src.numel();
    if n == 0 || !n.is_multiple_of(4) || dst.numel() != n {
        return Err(Error::launch(
            KERNEL,
            format!(
                "copy: src {:?} and dst {:?} must match and hold a multiple of 4 floats",
                src.shape, dst.shape
            ),
        ));
    }
    let n4 = n / 4;
    let p = Params {
        n: n4 as u32,
        iters: 0,
        _a: 0,
        _b: 0,
    };
    let mut d = build(
        gpu,
        KERNEL,
        gpu.pipeline(&spec("copy", FMA_SHAPES[0]))?,
        LAYOUT,
        &p,
        &[Bind::Tensor(src), Bind::Tensor(dst)],
        grid(KERNEL, gpu, n4.div_ceil(64) as u64)?,
    )?;
    d.label = format!("copy[{n}]");
    d.bytes = (2 * n * 4) as f64;
    Ok(d)
}

/// CPU twin of [`fma_peak`]: what invocation `i` stores, for `invocations` invocations.
pub fn fma_peak_ref(src: [f32; 4], invocations: usize, iters: u32, fma: FmaShape) -> Vec<f32> {
    let mut out = Vec::with_capacity(invocations * 4);
    for i in 0..invocations {
        for &s in &src {
            let b = s + i as f32 * 1e-9;
            let c = s * 0.5;
            let parts: Vec<f32> = (0..fma.chains)
                .map(|ch| {
                    let mut a = b + ch as f32;
                    for _ in 0..iters * fma.unroll {
                        a = a.mul_add(b, c);
                    }
                    a
                })
                .collect();
            // Same association as the shader: ((a0 + a1) + a2) + a3 [+ (((a4 + a5) + a6) + a7)].
            let mut sum = parts[..4].iter().copied().reduce(|x, y| x + y).unwrap();
            if fma.chains == 8 {
                sum += parts[4..].iter().copied().reduce(|x, y| x + y).unwrap();
            }
            out.push(sum);
        }
    }
    out
}
