//! Roofline probes: a pure-FMA kernel and a copy kernel (`shaders/roofline.wgsl`). Their measured
//! rates are the adapter's practical peaks, against which the benchmarks express every kernel.

use super::{build, grid, Access, Bind, Dispatch, ShaderSpec};
use crate::error::{Error, Result};
use crate::gpu::{Gpu, Tensor};

const KERNEL: &str = "roofline";
const LAYOUT: &[Access] = &[Access::Uniform, Access::Read, Access::ReadWrite];

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    iters: u32,
    _a: u32,
    _b: u32,
}

fn spec(entry: &'static str, chains: u32) -> ShaderSpec<'static> {
    let defines = if chains == 4 {
        vec![("CHAINS4", "1".to_string())]
    } else {
        vec![]
    };
    ShaderSpec {
        family: KERNEL,
        entry,
        defines,
        constants: vec![],
        layout: LAYOUT,
    }
}

pub fn variants() -> Vec<ShaderSpec<'static>> {
    vec![spec("fma_peak", 2), spec("fma_peak", 4), spec("copy", 0)]
}

/// Chain counts the FMA probe is built with; [`crate::check::measure_roofline`] keeps the fastest.
pub const FMA_CHAINS: [u32; 2] = [2, 4];

/// `invocations` threads each running `iters` trips of `chains` independent vec4 FMAs (one of
/// [`FMA_CHAINS`]); `src` needs ≥ 1 vec4 and `dst` one vec4 per invocation.
pub fn fma_peak(
    gpu: &Gpu,
    src: &Tensor,
    dst: &Tensor,
    invocations: usize,
    iters: u32,
    chains: u32,
) -> Result<Dispatch> {
    if invocations == 0 || invocations % 64 != 0 || dst.numel() < invocations * 4 || src.numel() < 4
    {
        return Err(Error::launch(
            KERNEL,
            format!("fma_peak: {invocations} invocations (multiple of 64) need dst ≥ {} floats, got {:?}", invocations * 4, dst.shape),
        ));
    }
    if !FMA_CHAINS.contains(&chains) {
        return Err(Error::launch(
            KERNEL,
            format!("fma_peak: {chains} chains (supported: {FMA_CHAINS:?})"),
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
        gpu.pipeline(&spec("fma_peak", chains))?,
        LAYOUT,
        &p,
        &[Bind::Tensor(src), Bind::Tensor(dst)],
        grid(KERNEL, gpu, (invocations / 64) as u64)?,
    )?;
    d.label = format!("fma_peak[{invocations}x{iters}x{chains}]");
    d.flops = invocations as f64 * iters as f64 * 8.0 * chains as f64;
    Ok(d)
}

/// Copies `src` into `dst` (same length, a multiple of 4 floats).
pub fn copy(gpu: &Gpu, src: &Tensor, dst: &Tensor) -> Result<Dispatch> {
    let n = src.numel();
    if n == 0 || n % 4 != 0 || dst.numel() != n {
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
        gpu.pipeline(&spec("copy", 0))?,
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
pub fn fma_peak_ref(src: [f32; 4], invocations: usize, iters: u32, chains: u32) -> Vec<f32> {
    let mut out = Vec::with_capacity(invocations * 4);
    for i in 0..invocations {
        for &s in &src {
            let b = s + i as f32 * 1e-9;
            let c = s * 0.5;
            let mut parts = Vec::new();
            for ch in 0..chains {
                let mut a = b + ch as f32;
                for _ in 0..iters {
                    a = a.mul_add(b, c);
                }
                parts.push(a);
            }
            // Same association as the shader: (a0 + a1) [+ (a2 + a3)].
            let mut sum = parts[0] + parts[1];
            if chains == 4 {
                sum += parts[2] + parts[3];
            }
            out.push(sum);
        }
    }
    out
}
