//! The GPU-class variants: `gemm_shared` (workgroup tiles for many rows), `skinny` (a tick's
//! rows, weight-streaming split-K) and `coop` (cooperative matrices). Each reads x from its
//! buffer and W from its buffer or texture through the shader's common loads, and ends in the
//! common epilogue; which one runs is the device's tuning (`runtime/tune` measures them).

use super::variants::{
    coop_defines, gpu_class_spec, shared_defines, skinny_capacity, skinny_defines,
};
use super::{Problem, KERNEL};
use crate::error::Result;
use crate::gpu::{build, grid, Bind, Dispatch, Gpu, SharedTile};

/// `gemm_shared`: one workgroup per BM × BN output tile.
pub(super) fn shared(gpu: &Gpu, p: &Problem, tile: SharedTile) -> Result<Dispatch> {
    let [bm, bn, ..] = tile.dims();
    let spec = gpu_class_spec("gemm_shared", p, shared_defines(tile), false);
    let row_blocks = p.m.div_ceil(bm as usize);
    let mut params = p.params();
    params.row_blocks = row_blocks as u32;
    let count = row_blocks * p.n.div_ceil(bn as usize);
    let mut d = build(
        gpu,
        KERNEL,
        gpu.pipeline(&spec)?,
        spec.layout,
        &params,
        &p.binds(Bind::Tensor(p.a.x)),
        grid(KERNEL, gpu, count as u64)?,
    )?;
    d.label = format!(
        "linear[gemm_shared {} {} {}]",
        tile.name(),
        p.shape_label(),
        p.a.epilogue.name()
    );
    p.count(&mut d);
    Ok(d)
}

/// Whether `skinny` reduces a column's 8 lanes with subgroup shuffles: subgroups of at least 8
/// lanes, so each column's 8 consecutive invocations share one.
fn subgroup_reduce(gpu: &Gpu) -> bool {
    let c = gpu.caps();
    c.subgroup && c.subgroup_min_size >= 8 && c.subgroup_min_size.is_power_of_two()
}

/// `skinny` over `splits` slices of K; with more than one, `skinny_reduce` adds the slices'
/// partial sums (a shared scratch buffer) and applies the epilogue.
pub(super) fn skinny(gpu: &Gpu, p: &Problem, splits: u8) -> Result<Dispatch> {
    let k4 = p.k.div_ceil(4);
    // Each slice a whole number of 8-lane steps; fewer slices where K is short.
    let splits = usize::from(splits).clamp(1, k4.div_ceil(8).max(1));
    let per_slice = k4.div_ceil(splits).div_ceil(8) * 8;
    let splits = k4.div_ceil(per_slice);
    let split = splits > 1;
    let defines = skinny_defines(skinny_capacity(p.m), subgroup_reduce(gpu), split);
    let strips = p.n.div_ceil(8);
    let mut params = p.params();
    params.strips = strips as u32;
    params.strip_blocks = per_slice as u32;
    params.row_blocks = splits as u32;
    let spec = gpu_class_spec("skinny", p, defines.clone(), split);
    let scratch = if split {
        Some(gpu.scratch_buffer("linear.partials", (splits * p.m * p.w_rows * 4) as u64)?)
    } else {
        None
    };
    let mut binds = p.binds(Bind::Tensor(p.a.x));
    if let Some(b) = &scratch {
        binds.push(Bind::Buffer(b));
    }
    let mut d = build(
        gpu,
        KERNEL,
        gpu.pipeline(&spec)?,
        spec.layout,
        &params,
        &binds,
        grid(KERNEL, gpu, (strips * splits) as u64)?,
    )?;
    let label = format!(
        "linear[skinny split-K {splits} {} {}]",
        p.shape_label(),
        p.a.epilogue.name()
    );
    p.count(&mut d);
    if split {
        let reduce_spec = gpu_class_spec("skinny_reduce", p, defines, true);
        let mut r = build(
            gpu,
            KERNEL,
            gpu.pipeline(&reduce_spec)?,
            reduce_spec.layout,
            &params,
            &binds,
            grid(KERNEL, gpu, (p.m * p.n).div_ceil(64) as u64)?,
        )?;
        d.label = format!("{label} partials");
        r.label = label;
        r.family = "linear/skinny_reduce";
        r.bytes = (2 * splits * p.m * p.n * 4) as f64;
        r.pre = vec![d];
        return Ok(r);
    }
    d.label = label;
    Ok(d)
}

/// `coop`: one 32-invocation workgroup per 32 × 32 output tile.
pub(super) fn coop(gpu: &Gpu, p: &Problem) -> Result<Dispatch> {
    let spec = gpu_class_spec("coop", p, coop_defines(), false);
    let row_blocks = p.m.div_ceil(32);
    let mut params = p.params();
    params.row_blocks = row_blocks as u32;
    let mut d = build(
        gpu,
        KERNEL,
        gpu.pipeline(&spec)?,
        spec.layout,
        &params,
        &p.binds(Bind::Tensor(p.a.x)),
        grid(KERNEL, gpu, (row_blocks * p.n.div_ceil(32)) as u64)?,
    )?;
    d.label = format!(
        "linear[coop 8x8 {} {}]",
        p.shape_label(),
        p.a.epilogue.name()
    );
    p.count(&mut d);
    Ok(d)
}
