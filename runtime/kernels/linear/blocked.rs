//! `tiled` and `small_m`, the register-blocked variants without workgroup tiles: what CPU
//! adapters run fastest, and `small_m` for a GPU's few rows. With texture weights `tiled` stages
//! x in a texture first (`pack_x`, the dispatch's `pre` step).

use super::variants::{spec, Tiling, SMALL_M_TILING};
use super::{stage_rows, Problem, StagedRows, XReads, KERNEL, LAYOUT, LAYOUT_TEX, LAYOUT_TEX_X};
use crate::error::Result;
use crate::gpu::{build, grid, Bind, DType, Dispatch, Gpu};

/// Blocks per column strip of `tiled`: 16 (128 columns), or 8 when a strip's weights would not
/// stay in a CPU core's cache next to x while every row block walks it (long K: on lavapipe
/// K = 4096 bf16 went from 47–49% to 54–59% of the FMA peak at M = 40–50). Lanes of a subgroup
/// must share their rows, so 8 only where subgroups are at most 8 wide.
fn strip_blocks(gpu: &Gpu, k: usize, dtype: DType) -> usize {
    let strip_bytes = 128 * k * dtype.size();
    let cache_strips = gpu.tuning().linear.cache_strips;
    if cache_strips && gpu.caps().subgroup_max_size <= 8 && strip_bytes > 512 << 10 {
        8
    } else {
        16
    }
}

/// Rows per block of `tiled` for `m` rows, as the device's tuning says
/// ([`crate::gpu::BlockRows`]): a fixed height (4 by default on GPUs, where registers per thread
/// bound occupancy), or one of 4, 8, 9, 10 by [`cpu_tile_rows`] (10 at M = 40 and 50, the
/// expert's token counts; the CPU adapters' default): there every weight texel a lane loads is a
/// gather costing about as much as the multiply-adds it feeds, so taller blocks amortise it
/// (docs/kernels.md has the measurements). The model sizes blocks whose x is subgroup-shared
/// (`sgx`); without it, 4 rows.
fn tile_rows(gpu: &Gpu, m: usize, sgx: Option<u32>) -> usize {
    match (gpu.tuning().linear.rows, sgx) {
        (crate::gpu::BlockRows::Fixed(r), _) => usize::from(r).clamp(1, 16),
        (crate::gpu::BlockRows::GatherModel, Some(_)) => cpu_tile_rows(m),
        (crate::gpu::BlockRows::GatherModel, None) => 4,
    }
}

/// `tile_rows` on CPU adapters (kept free of GPU types so it unit-tests): the block height
/// with the least modelled time, `blocks · (rows + 1)` (a block's K loop costs about one row's
/// multiply-adds in gathers on top of its rows: the 4-to-8-row measurement above), ties to the
/// taller block. Few heights keep the pipeline count down; 9 and 10 fit M = 18, 27, 40, 45, 50.
pub fn cpu_tile_rows(m: usize) -> usize {
    [10, 9, 8, 4]
        .into_iter()
        .min_by_key(|&r| m.max(1).div_ceil(r) * (r + 1))
        .unwrap_or(4)
}

/// Subgroup sizes the subgroup-shared-x variant of `tiled` is built for.
pub(super) const SGX_SIZES: [u32; 3] = [4, 8, 16];

/// The subgroup size for `tiled`'s shared-x variant, when the tuning asks for it (the default on
/// CPU adapters, where every per-lane load is a gather) and the device can run it: subgroups of
/// one fixed size that divides 16.
fn sgx_size(gpu: &Gpu) -> Option<u32> {
    let c = gpu.caps();
    (gpu.tuning().linear.shared_x
        && c.subgroup
        && c.subgroup_min_size == c.subgroup_max_size
        && SGX_SIZES.contains(&c.subgroup_min_size))
    .then_some(c.subgroup_min_size)
}

/// Builds `small_m` (`small`) or `tiled` for a validated problem.
pub(super) fn encode(gpu: &Gpu, p: &Problem, small: bool) -> Result<Dispatch> {
    let a = p.a;
    let (m, n, k) = (p.m, p.n, p.k);
    let entry = if small { "small_m" } else { "tiled" };
    let tex = a.w.texture.as_deref();
    // With texture weights the tiled GEMM reads x from a texture too, staged by `pack_x`: a row
    // of vec4 texels per x row, zero-padded to whole K steps of 8.
    let staged_texels = 2 * k.div_ceil(8);
    let staging = match (tex, small) {
        (Some(_), false) if gpu.tuning().linear.stage_x => {
            gpu.activation_texture("linear.x", staged_texels as u32, m as u32)?
        }
        _ => None,
    };
    // Staged x reads the same whatever K is (the texture is zero-padded to whole K steps).
    let reads = XReads {
        vec4: p.vec4_x || staging.is_some(),
        x8: staging.is_some() || (p.vec4_x && k % 8 == 0),
        tex: staging.is_some(),
    };
    let sgx = (!small && (p.vec4_x || reads.tex))
        .then(|| sgx_size(gpu))
        .flatten();
    let tiling = if small {
        SMALL_M_TILING
    } else {
        Tiling {
            rows: tile_rows(gpu, m, sgx),
            // Only a GLU has an up half; one pipeline for the others whatever N.
            up_aligned: !p.glu || n % 4 == 0,
            out4: gpu.tuning().linear.out4
                && n % 4 == 0
                && p.table
                    .as_ref()
                    .is_none_or(|t| t.row_stride % 4 == 0 && t.col_offset % 4 == 0),
        }
    };
    let pipeline = gpu.pipeline(&spec(
        entry,
        a.w.dtype,
        tex.is_some(),
        reads,
        a.epilogue,
        sgx,
        tiling,
    ))?;
    // Tiled: a flat list of `rows` × 8-column blocks (4 for GLU), 16 blocks per column strip,
    // 64 blocks per workgroup (see the shader); small-M: 8 columns per workgroup.
    let strip_blocks = strip_blocks(gpu, k, a.w.dtype);
    let strips = n.div_ceil(strip_blocks * if p.glu { 4 } else { 8 });
    let row_blocks = m.div_ceil(tiling.rows);
    let count = if small {
        n.div_ceil(8)
    } else {
        (strips * row_blocks * strip_blocks).div_ceil(64)
    };
    let mut params = p.params();
    params.row_blocks = row_blocks as u32;
    params.strips = strips as u32;
    params.strip_blocks = strip_blocks as u32;
    let pre = match &staging {
        Some(view) => vec![stage_rows(
            gpu,
            &StagedRows {
                x: a.x,
                rows: m,
                k,
                x_stride: p.x_stride,
                x_offset: p.x_offset,
                row_offset: 0,
                valid_rows: m,
            },
            view,
        )?],
        None => Vec::new(),
    };
    let x = match &staging {
        Some(view) => Bind::View(view),
        None => Bind::Tensor(a.x),
    };
    let mut d = build(
        gpu,
        KERNEL,
        pipeline,
        match (tex.is_some(), &staging) {
            (true, Some(_)) => LAYOUT_TEX_X,
            (true, None) => LAYOUT_TEX,
            _ => LAYOUT,
        },
        &params,
        &p.binds(x),
        grid(KERNEL, gpu, count as u64)?,
    )?;
    d.pre = pre;
    d.label = format!(
        "linear[{entry}{} {}{} {}]",
        if small {
            String::new()
        } else {
            format!(" {}-row", tiling.rows)
        },
        p.shape_label(),
        if d.pre.is_empty() { "" } else { " x-staged" },
        a.epilogue.name()
    );
    p.count(&mut d);
    Ok(d)
}
