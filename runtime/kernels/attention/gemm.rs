//! Attention as three GEMM-shaped passes over staged textures ([`super::Path::Gemm`]): the
//! shader's `#if GEMM` half.

use super::{to_u32, Attention, Flag, Params, View, Work, KERNEL};
use crate::error::Result;
use crate::gpu::{build, grid, Access, Bind, Dispatch, Gpu, ShaderFamily, ShaderSpec};

/// Query rows per invocation of `scores` and `pv`: each staged K (or V) texel feeds this many dot
/// products (multiply-adds), as the tiled GEMM's block rows do. Measured on lavapipe, interleaved
/// runs of the kernel bench: 4 rows 1.1–1.4× faster than 8 at every SmolVLA/π0.5/SigLIP shape,
/// 12 and 16 slower still (registers spill).
const GEMM_ROWS: usize = 4;

/// Keys per invocation of `scores` (a multiple of 4: one S texel per 4). 16 keys, or 16 output
/// dims per `pv` invocation, measured within the noise of 8.
const GEMM_KEYS: usize = 8;

fn gemm_spec(pass: &'static str, head_dim: usize, layout: &'static [Access]) -> ShaderSpec {
    let defines = vec![
        ("GEMM", "1".to_string()),
        (
            match pass {
                "scores" => "SCORES",
                "softmax" => "SOFTMAX",
                _ => "PV",
            },
            "1".into(),
        ),
        ("HEAD_DIM", head_dim.to_string()),
        ("QR", GEMM_ROWS.to_string()),
        ("DB", gemm_dims_per_lane(head_dim).to_string()),
        ("KB", GEMM_KEYS.to_string()),
    ];
    ShaderSpec {
        defines,
        consts: Flag::ALL.iter().map(|&(f, n)| (n, f as u32)).collect(),
        ..ShaderSpec::new(ShaderFamily::Attention, pass, layout)
    }
}

/// Output texels (4 dims each) per invocation of `pv`: 2 where the head dim allows.
fn gemm_dims_per_lane(head_dim: usize) -> usize {
    if (head_dim / 4).is_multiple_of(2) {
        2
    } else {
        1
    }
}

const LAYOUT_SCORES: &[Access] = &[
    Access::Uniform,
    Access::ActivationTextureRead,  // staged q
    Access::ActivationTextureRead,  // staged k
    Access::ActivationTextureWrite, // scores
];
const LAYOUT_SOFTMAX: &[Access] = &[
    Access::Uniform,
    Access::ActivationTextureRead,  // scores
    Access::ActivationTextureWrite, // weights
];
const LAYOUT_PV: &[Access] = &[
    Access::Uniform,
    Access::ActivationTextureRead, // weights
    Access::ActivationTextureRead, // staged v
    Access::ReadWrite,             // out
];

crate::shader_params! {
pub(super) struct GemmParams {
    n_heads: u32,
    group: u32,
    n_queries: u32,
    n_keys: u32,
    prefix_len: u32,
    prefix_valid: u32,
    suffix_valid: u32,
    block_len: u32,
    suffix_block_base: u32,
    suffix_head: u32,
    flags: u32,
    scale: f32,
    out_stride4: u32,
    key_texels: u32,
    row_blocks: u32,
    col_blocks: u32,
    total: u32,
}
}

/// The GEMM-shaped passes of `a` ([`super::Path::Gemm`]): the staging of Q, K and V, the scores
/// and the softmax as `pre` steps of the P·V dispatch. `None` where a texture would pass the
/// adapter's limits. `base` is the validated fused-kernel parameter block (the mask fields are
/// shared); `work` is the launch's, half of its FLOPs the scores', half P·V's.
pub(super) fn dispatch(
    gpu: &Gpu,
    a: &Attention,
    suffix_keys: bool,
    base: &Params,
    work: Work,
) -> Result<Option<Dispatch>> {
    use crate::kernels::linear::{stage_rows, StagedRows};
    let s = &a.shape;
    let (hq, hkv, d) = (s.n_heads, s.n_kv_heads, s.head_dim);
    let nq = s.n_queries();
    let nk = s.prefix_len + if suffix_keys { s.suffix_len } else { 0 };
    if nk == 0 {
        return Ok(None);
    }
    let key_texels = GEMM_KEYS / 4 * nk.div_ceil(GEMM_KEYS);
    let texels = |width: usize| 2 * width.div_ceil(8);
    let tex = |role, w: usize, h: usize| -> Result<Option<wgpu::TextureView>> {
        match (u32::try_from(w), u32::try_from(h)) {
            (Ok(w), Ok(h)) => gpu.activation_texture(role, w, h),
            _ => Ok(None),
        }
    };
    let (Some(qt), Some(kt), Some(vt), Some(st), Some(pt)) = (
        tex("attention.q", texels(hq * d), nq)?,
        tex("attention.k", texels(hkv * d), nk)?,
        tex("attention.v", texels(hkv * d), nk)?,
        tex("attention.scores", hq * key_texels, nq)?,
        tex("attention.weights", hq * key_texels, nq)?,
    ) else {
        return Ok(None);
    };
    // Padding tokens are staged as zeros: `pv` then reads every key line it clamps to as finite,
    // and a masked key's 0 weight never meets a NaN.
    let stage = |v: View, rows: usize, valid: usize, width: usize, line: usize, t| {
        stage_rows(
            gpu,
            &StagedRows {
                x: v.tensor,
                rows,
                k: width,
                x_stride: v.stride,
                x_offset: v.offset,
                row_offset: line,
                valid_rows: valid,
            },
            t,
        )
    };
    let mut pre = vec![stage(a.q, nq, nq, hq * d, 0, &qt)?];
    let kv = [(a.prefix_k, &kt), (a.prefix_v, &vt)];
    for (v, t) in kv {
        if let (Some(v), true) = (v, s.prefix_len > 0) {
            pre.push(stage(v, s.prefix_len, s.prefix_valid, hkv * d, 0, t)?);
        }
    }
    if suffix_keys {
        for (v, t) in [(a.suffix_k, &kt), (a.suffix_v, &vt)] {
            if let Some(v) = v {
                let (rows, valid) = (s.suffix_len, s.suffix_valid);
                pre.push(stage(v, rows, valid, hkv * d, s.prefix_len, t)?);
            }
        }
    }
    let row_blocks = nq.div_ceil(GEMM_ROWS);
    let db = gemm_dims_per_lane(d);
    let params = |col_blocks: usize, total: usize| -> Result<GemmParams> {
        Ok(GemmParams {
            n_heads: base.n_heads,
            group: base.group,
            n_queries: base.n_queries,
            n_keys: to_u32("keys", nk)?,
            prefix_len: base.prefix_len,
            prefix_valid: base.prefix_valid,
            suffix_valid: base.suffix_valid,
            block_len: base.block_len,
            suffix_block_base: base.suffix_block_base,
            suffix_head: base.suffix_head,
            flags: base.flags,
            scale: base.scale,
            out_stride4: base.out_stride4,
            key_texels: to_u32("key texels", key_texels)?,
            row_blocks: to_u32("row blocks", row_blocks)?,
            col_blocks: to_u32("column blocks", col_blocks)?,
            total: to_u32("invocations", total)?,
        })
    };
    let pass = |entry: &'static str,
                layout: &'static [Access],
                cols: usize,
                total: usize,
                binds: &[Bind]|
     -> Result<Dispatch> {
        let mut disp = build(
            gpu,
            KERNEL,
            gpu.pipeline(&gemm_spec(entry, d, layout))?,
            layout,
            &params(cols, total)?,
            binds,
            grid(KERNEL, gpu, total.div_ceil(64) as u64)?,
        )?;
        disp.family = match entry {
            "scores" => "attention/scores",
            "softmax" => "attention/softmax",
            _ => "attention/pv",
        };
        disp.label = format!("attention[{entry} {nq}q {nk}k {hq}/{hkv}h d{d}]");
        Ok(disp)
    };
    let score_cols = key_texels / (GEMM_KEYS / 4);
    let mut scores = pass(
        "scores",
        LAYOUT_SCORES,
        score_cols,
        hq * row_blocks * score_cols,
        &[Bind::View(&qt), Bind::View(&kt), Bind::View(&st)],
    )?;
    scores.flops = work.flops / 2.0;
    pre.push(scores);
    pre.push(pass(
        "softmax",
        LAYOUT_SOFTMAX,
        1,
        hq * nq,
        &[Bind::View(&st), Bind::View(&pt)],
    )?);
    let dim_cols = d / 4 / db;
    let mut pv = pass(
        "pv",
        LAYOUT_PV,
        dim_cols,
        hq * row_blocks * dim_cols,
        &[Bind::View(&pt), Bind::View(&vt), Bind::Tensor(a.out)],
    )?;
    pv.flops = work.flops / 2.0;
    pv.bytes = work.bytes;
    pv.pre = pre;
    Ok(Some(pv))
}

/// The GEMM-shaped passes' variants of one head dim.
pub(super) fn specs(d: usize) -> [ShaderSpec; 3] {
    [
        gemm_spec("scores", d, LAYOUT_SCORES),
        gemm_spec("softmax", d, LAYOUT_SOFTMAX),
        gemm_spec("pv", d, LAYOUT_PV),
    ]
}
