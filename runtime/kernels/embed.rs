//! Embeddings and patch plumbing (`shaders/embed.wgsl`): the sinusoidal flow-time embedding, the
//! token-embedding gather, im2col for the ViT patch embedding (run through
//! [`linear`](super::linear::linear) it is the stride-p convolution) and Idefics3's pixel shuffle.

use super::{expect_f32, expect_u32};
use crate::error::{Error, Result};
use crate::gpu::{
    build, grid, Access, Bind, DType, Dispatch, Gpu, ShaderFamily, ShaderSpec, Tensor,
    WeightTexture,
};

const KERNEL: &str = "embed";
/// Params, two inputs, output (time embedding, gather).
const LAYOUT_2IN: &[Access] = &[
    Access::Uniform,
    Access::Read,
    Access::Read,
    Access::ReadWrite,
];
/// [`LAYOUT_2IN`] with a texture-backed table.
const LAYOUT_2IN_TEX: &[Access] = &[
    Access::Uniform,
    Access::Read,
    Access::WeightTexture,
    Access::ReadWrite,
];
/// Params, one input, output (im2col, pixel shuffle).
const LAYOUT_1IN: &[Access] = &[Access::Uniform, Access::Read, Access::ReadWrite];

/// The shortest and longest period of the π0 / SmolVLA flow-time embedding.
pub const MIN_PERIOD: f64 = 4e-3;
pub const MAX_PERIOD: f64 = 4.0;

fn spec(
    entry: &'static str,
    section: &'static str,
    table: Option<DType>,
    layout: &'static [Access],
) -> ShaderSpec {
    let mut defines = vec![(section, "1".to_string())];
    if layout == LAYOUT_2IN_TEX {
        defines.push(("T_TEX", "1".into()));
    }
    match table {
        Some(DType::F16) => defines.push(("T_F16", "1".into())),
        Some(DType::Bf16) => defines.push(("T_BF16", "1".into())),
        Some(_) => defines.push(("T_F32", "1".into())),
        None => {}
    }
    ShaderSpec {
        defines,
        ..ShaderSpec::new(ShaderFamily::Embed, entry, layout)
    }
}

#[cfg(test)]
pub(crate) fn param_checks() -> Vec<super::ParamCheck> {
    use super::ParamCheck;
    vec![
        ParamCheck::of::<TimeParams>(spec("time_embedding", "TIME", None, LAYOUT_2IN), 0),
        ParamCheck::of::<GatherParams>(spec("gather", "GATHER", Some(DType::F32), LAYOUT_2IN), 0),
        ParamCheck::of::<Im2ColParams>(spec("im2col", "IM2COL", None, LAYOUT_1IN), 0),
        ParamCheck::of::<ShuffleParams>(spec("pixel_shuffle", "SHUFFLE", None, LAYOUT_1IN), 0),
    ]
}

/// All WGSL variants these launchers can request (for naga validation).
pub fn variants() -> Vec<ShaderSpec> {
    let mut v = vec![
        spec("time_embedding", "TIME", None, LAYOUT_2IN),
        spec("im2col", "IM2COL", None, LAYOUT_1IN),
        spec("pixel_shuffle", "SHUFFLE", None, LAYOUT_1IN),
    ];
    for dt in [DType::F32, DType::F16, DType::Bf16] {
        v.push(spec("gather", "GATHER", Some(dt), LAYOUT_2IN));
        v.push(spec("gather", "GATHER", Some(dt), LAYOUT_2IN_TEX));
    }
    v
}

/// The shaders index with u32.
fn check_u32(what: &str, elements: usize) -> Result<()> {
    if elements > u32::MAX as usize {
        return Err(Error::launch(
            KERNEL,
            format!("{what} has {elements} elements, too many for u32 indexing"),
        ));
    }
    Ok(())
}

// ---- sinusoidal time embedding ----

/// `period_j = min · (max/min)^fraction_j` with `fraction = linspace(0, 1, half)` (a single
/// frequency, `half = 1`, sits at fraction 0 as `linspace(0, 1, 1)` does).
fn period(j: usize, half: usize, min_period: f64, max_period: f64) -> f64 {
    let fraction = if half > 1 {
        j as f64 / (half - 1) as f64
    } else {
        0.0
    };
    min_period * (max_period / min_period).powf(fraction)
}

/// The frequencies of a `dim`-wide time embedding on the GPU, each `1/period_j` (turns per unit t)
/// split as an exact 12-significant-bit head plus an f32 tail so the kernel can reduce the phase
/// exactly (see `shaders/embed.wgsl`).
pub struct TimeFreqTable {
    pub dim: usize,
    /// `[dim/2, 2]`: (f_hi, f_lo).
    pub freq: Tensor,
}

impl TimeFreqTable {
    pub fn new(gpu: &Gpu, dim: usize, min_period: f64, max_period: f64) -> Result<Self> {
        if dim == 0 || !dim.is_multiple_of(2) {
            return Err(Error::launch(
                KERNEL,
                format!("time embedding width must be even and positive, got {dim}"),
            ));
        }
        if !(min_period > 0.0
            && max_period > 0.0
            && min_period.is_finite()
            && max_period.is_finite())
        {
            return Err(Error::launch(
                KERNEL,
                format!(
                    "time embedding periods must be positive, got {min_period} and {max_period}"
                ),
            ));
        }
        let half = dim / 2;
        let mut data = Vec::with_capacity(dim);
        for j in 0..half {
            let f = 1.0 / period(j, half, min_period, max_period);
            let hi = f32::from_bits((f as f32).to_bits() & 0xffff_f000);
            data.extend([hi, (f - hi as f64) as f32]);
        }
        Ok(TimeFreqTable {
            dim,
            freq: gpu.upload(&data, &[half, 2])?,
        })
    }
}

crate::shader_params! {
struct TimeParams {
    m: u32,
    dim: u32,
    half: u32,
    total: u32,
}
}

/// `out [M, D] = [sin(2π t/period_j)]_j ‖ [cos(2π t/period_j)]_j` for `t` f32 `[M]`.
pub fn time_embedding(
    gpu: &Gpu,
    t: &Tensor,
    table: &TimeFreqTable,
    out: &Tensor,
) -> Result<Dispatch> {
    let m = t.numel();
    expect_f32(KERNEL, "time embedding t", t, &[m])?;
    let dim = table.dim;
    if m == 0 {
        return Err(Error::launch(KERNEL, "time embedding of no t values"));
    }
    expect_f32(KERNEL, "time embedding out", out, &[m, dim])?;
    check_u32("time embedding out", m * dim)?;
    let half = dim / 2;
    let params = TimeParams {
        m: m as u32,
        dim: dim as u32,
        half: half as u32,
        total: (m * half) as u32,
    };
    let mut d = build(
        gpu,
        KERNEL,
        gpu.pipeline(&spec("time_embedding", "TIME", None, LAYOUT_2IN))?,
        LAYOUT_2IN,
        &params,
        &[
            Bind::Tensor(t),
            Bind::Tensor(&table.freq),
            Bind::Tensor(out),
        ],
        grid(KERNEL, gpu, (m * half).div_ceil(64) as u64)?,
    )?;
    d.label = format!("embed[time {m}x{dim}]");
    d.family = "embed/time";
    // The phase reduction (sin/cos not counted).
    d.flops = 12.0 * (m * half) as f64;
    d.bytes = (4 * m + 8 * half + 4 * m * dim) as f64;
    Ok(d)
}

/// CPU twin, in f64 exactly as openpi / LeRobot compute it, rounded to f32 at the end.
pub fn time_embedding_ref(t: &[f32], dim: usize, min_period: f64, max_period: f64) -> Vec<f32> {
    let half = dim / 2;
    let scaling: Vec<f64> = (0..half)
        .map(|j| 1.0 / period(j, half, min_period, max_period) * 2.0 * std::f64::consts::PI)
        .collect();
    let mut out = Vec::with_capacity(t.len() * dim);
    for &tv in t {
        out.extend(scaling.iter().map(|s| (s * tv as f64).sin() as f32));
        out.extend(scaling.iter().map(|s| (s * tv as f64).cos() as f32));
    }
    out
}

// ---- token-embedding gather ----

/// Host-side id validation, for callers to run before writing ids for [`gather`]: the kernel
/// writes a zero row for an id past the vocabulary rather than read out of bounds, which would
/// silently corrupt the prompt.
pub fn check_ids(ids: &[u32], vocab: usize) -> Result<()> {
    match ids.iter().position(|&id| id as usize >= vocab) {
        Some(i) => Err(Error::Input(format!(
            "token id {} at position {i} is outside the vocabulary of {vocab}",
            ids[i]
        ))),
        None => Ok(()),
    }
}

crate::shader_params! {
struct GatherParams {
    dim: u32,
    vocab: u32,
    stride: u32,
    total: u32,
    scale: f32,
    accumulate: u32,
    h_log2: u32,
    _pad0: u32,
    _pad1: u32,
    /// Rounds the uniform block up to 48 bytes (past the WGSL struct's 36).
    _tail: [u32; 3],
}
}

/// `out [M, D] = table[ids[m], :] · scale` for u32 `ids [M]` and `table [V, D]` (f32, f16 or bf16,
/// any row stride, e.g. from [`Gpu::upload_weight`]). Ids ≥ V give zero rows; see [`check_ids`].
pub fn gather(
    gpu: &Gpu,
    ids: &Tensor,
    table: &Tensor,
    scale: f32,
    out: &Tensor,
) -> Result<Dispatch> {
    gather_into(gpu, ids, table, scale, out, false)
}

/// [`gather`], or with `accumulate` `out[m, :] += table[ids[m], :] · scale` (ids ≥ V add
/// nothing): how image tokens join a prefix whose text rows a first gather wrote.
pub fn gather_into(
    gpu: &Gpu,
    ids: &Tensor,
    table: &Tensor,
    scale: f32,
    out: &Tensor,
    accumulate: bool,
) -> Result<Dispatch> {
    if table.shape.len() != 2 || !matches!(table.dtype, DType::F32 | DType::F16 | DType::Bf16) {
        return Err(Error::launch(
            KERNEL,
            format!(
                "gather table must be f32/f16/bf16 [V, D], got {} {:?}",
                table.dtype.name(),
                table.shape
            ),
        ));
    }
    if table.dtype == DType::F16 && !gpu.caps().f16 {
        return Err(Error::launch(KERNEL, "f16 gather tables need SHADER_F16"));
    }
    let (vocab, dim) = (table.shape[0], table.shape[1]);
    let m = ids.numel();
    expect_u32(KERNEL, "gather ids", ids, m)?;
    if m == 0 || vocab == 0 || dim == 0 {
        return Err(Error::launch(
            KERNEL,
            format!("gather of {m} ids from table {:?}: zero-sized", table.shape),
        ));
    }
    expect_f32(KERNEL, "gather out", out, &[m, dim])?;
    check_u32("gather table", vocab * table.row_stride)?;
    check_u32("gather out", m * dim)?;
    let h_log2 = WeightTexture::h_log2_of(table.texture.as_deref());
    let params = GatherParams {
        dim: dim as u32,
        vocab: vocab as u32,
        stride: table.row_stride as u32,
        total: (m * dim) as u32,
        scale,
        accumulate: u32::from(accumulate),
        h_log2,
        _pad0: 0,
        _pad1: 0,
        _tail: [0; 3],
    };
    let layout = if table.texture.is_some() {
        LAYOUT_2IN_TEX
    } else {
        LAYOUT_2IN
    };
    let mut d = build(
        gpu,
        KERNEL,
        gpu.pipeline(&spec("gather", "GATHER", Some(table.dtype), layout))?,
        layout,
        &params,
        &[Bind::Tensor(ids), Bind::Tensor(table), Bind::Tensor(out)],
        grid(KERNEL, gpu, (m * dim).div_ceil(64) as u64)?,
    )?;
    d.label = format!(
        "embed[gather{} {m}x{dim} {}]",
        if accumulate { "+=" } else { "" },
        table.dtype.name()
    );
    d.family = "embed/gather";
    d.flops = (m * dim) as f64;
    d.bytes = (4 * m + m * dim * (table.dtype.size() + 4)) as f64;
    Ok(d)
}

/// CPU twin. `table` is `[V, dim]` unpadded (rounded to the storage dtype where the GPU copy is
/// 16-bit); ids ≥ V give zero rows, as on the GPU.
pub fn gather_ref(ids: &[u32], table: &[f32], dim: usize, scale: f32) -> Vec<f32> {
    let vocab = table.len() / dim;
    let mut out = Vec::with_capacity(ids.len() * dim);
    for &id in ids {
        let id = id as usize;
        if id < vocab {
            out.extend(table[id * dim..(id + 1) * dim].iter().map(|v| v * scale));
        } else {
            out.extend(std::iter::repeat_n(0.0, dim));
        }
    }
    out
}

/// CPU twin of [`gather_into`]: `out[m, :] = table[ids[m], :] · scale`, or with `accumulate`
/// `+=` (ids ≥ V add nothing, or write zeros without `accumulate`), on `[M, dim]` `out`.
pub fn gather_into_ref(
    ids: &[u32],
    table: &[f32],
    dim: usize,
    scale: f32,
    accumulate: bool,
    out: &mut [f32],
) {
    let vocab = table.len() / dim;
    for (&id, o) in ids.iter().zip(out.chunks_mut(dim)) {
        let id = id as usize;
        if id < vocab {
            for (o, v) in o.iter_mut().zip(&table[id * dim..(id + 1) * dim]) {
                let y = v * scale;
                *o = if accumulate { *o + y } else { y };
            }
        } else if !accumulate {
            o.fill(0.0);
        }
    }
}

// ---- im2col (patch embedding) ----

crate::shader_params! {
struct Im2ColParams {
    height: u32,
    width: u32,
    patch_size: u32,
    patches_x: u32,
    k: u32,
    total: u32,
}
}

/// `image` f32 `[C, H, W]` → `out [(H/p)·(W/p), C·p·p]`: patch rows in row-major (py, px) order,
/// columns in (c, ky, kx) order, so `linear(out, conv_weight.reshape(D, C·p·p))` equals a
/// stride-p, kernel-p `Conv2d` (transposed to [patches, D]).
pub fn im2col(gpu: &Gpu, image: &Tensor, patch: usize, out: &Tensor) -> Result<Dispatch> {
    if image.shape.len() != 3 {
        return Err(Error::launch(
            KERNEL,
            format!("im2col image must be [C, H, W], got {:?}", image.shape),
        ));
    }
    let (c, h, w) = (image.shape[0], image.shape[1], image.shape[2]);
    expect_f32(KERNEL, "im2col image", image, &[c, h, w])?;
    if patch == 0 || c == 0 || h == 0 || w == 0 || h % patch != 0 || w % patch != 0 {
        return Err(Error::launch(
            KERNEL,
            format!(
                "im2col image {:?} is not a non-empty grid of {patch}×{patch} patches",
                image.shape
            ),
        ));
    }
    let (n, k) = ((h / patch) * (w / patch), c * patch * patch);
    expect_f32(KERNEL, "im2col out", out, &[n, k])?;
    check_u32("im2col out", n * k)?;
    let params = Im2ColParams {
        height: h as u32,
        width: w as u32,
        patch_size: patch as u32,
        patches_x: (w / patch) as u32,
        k: k as u32,
        total: (n * k) as u32,
    };
    let mut d = build(
        gpu,
        KERNEL,
        gpu.pipeline(&spec("im2col", "IM2COL", None, LAYOUT_1IN))?,
        LAYOUT_1IN,
        &params,
        &[Bind::Tensor(image), Bind::Tensor(out)],
        grid(KERNEL, gpu, (n * k).div_ceil(64) as u64)?,
    )?;
    d.label = format!("embed[im2col {c}x{h}x{w} p{patch}]");
    d.family = "embed/im2col";
    d.bytes = (8 * n * k) as f64;
    Ok(d)
}

/// CPU twin of [`im2col`] on a CHW `image`.
pub fn im2col_ref(image: &[f32], c: usize, h: usize, w: usize, patch: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(image.len());
    for py in 0..h / patch {
        for px in 0..w / patch {
            for ch in 0..c {
                for ky in 0..patch {
                    for kx in 0..patch {
                        out.push(image[(ch * h + py * patch + ky) * w + px * patch + kx]);
                    }
                }
            }
        }
    }
    out
}

// ---- pixel shuffle ----

crate::shader_params! {
struct ShuffleParams {
    dim: u32,
    scale: u32,
    side: u32,
    out_cols: u32,
    total: u32,
}
}

/// Idefics3's `pixel_shuffle` (SmolVLA's connector): `x [seq, D]` on a √seq × √seq grid →
/// `out [seq/s², D·s²]`, each output row the s×s block of neighbouring patches.
pub fn pixel_shuffle(gpu: &Gpu, x: &Tensor, scale: usize, out: &Tensor) -> Result<Dispatch> {
    if x.shape.len() != 2 {
        return Err(Error::launch(
            KERNEL,
            format!("pixel shuffle input must be [seq, D], got {:?}", x.shape),
        ));
    }
    let (seq, dim) = (x.shape[0], x.shape[1]);
    expect_f32(KERNEL, "pixel shuffle input", x, &[seq, dim])?;
    let side = seq.isqrt();
    if seq == 0 || dim == 0 || scale == 0 || side * side != seq || side % scale != 0 {
        return Err(Error::launch(
            KERNEL,
            format!(
                "pixel shuffle needs a non-empty square grid with a side divisible by the scale {scale}, got input {:?}",
                x.shape
            ),
        ));
    }
    let (rows, cols) = (seq / (scale * scale), dim * scale * scale);
    expect_f32(KERNEL, "pixel shuffle out", out, &[rows, cols])?;
    check_u32("pixel shuffle out", rows * cols)?;
    let params = ShuffleParams {
        dim: dim as u32,
        scale: scale as u32,
        side: side as u32,
        out_cols: cols as u32,
        total: (rows * cols) as u32,
    };
    let mut d = build(
        gpu,
        KERNEL,
        gpu.pipeline(&spec("pixel_shuffle", "SHUFFLE", None, LAYOUT_1IN))?,
        LAYOUT_1IN,
        &params,
        &[Bind::Tensor(x), Bind::Tensor(out)],
        grid(KERNEL, gpu, (rows * cols).div_ceil(64) as u64)?,
    )?;
    d.label = format!("embed[pixel_shuffle {seq}x{dim} s{scale}]");
    d.family = "embed/pixel_shuffle";
    d.bytes = (8 * rows * cols) as f64;
    Ok(d)
}

/// Swaps the first two axes of a contiguous `[a, b, c]` array (`permute(1, 0, 2)` materialized,
/// as the `reshape` after it does).
fn swap_axes_01(x: &[f32], a: usize, b: usize, c: usize) -> Vec<f32> {
    let mut out = vec![0.0; x.len()];
    for i in 0..a {
        for j in 0..b {
            let (src, dst) = ((i * b + j) * c, (j * a + i) * c);
            out[dst..dst + c].copy_from_slice(&x[src..src + c]);
        }
    }
    out
}

/// CPU twin: the HF Idefics3 code step by step (batch of one), independent of the kernel's
/// closed-form index.
pub fn pixel_shuffle_ref(x: &[f32], seq: usize, dim: usize, scale: usize) -> Vec<f32> {
    let (h, w, s) = (seq.isqrt(), seq.isqrt(), scale);
    // x.view(h, w, D).view(h, w/s, D·s): views of contiguous data.
    // .permute(0, 2, 1, 3) → [w/s, h, D·s]; .reshape(w/s, h/s, D·s²) is a view of the copy.
    let x = swap_axes_01(x, h, w / s, dim * s);
    // .permute(0, 2, 1, 3) → [h/s, w/s, D·s²]; .reshape(seq/s², D·s²) is a view of the copy.
    swap_axes_01(&x, w / s, h / s, dim * s * s)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The closed form `shaders/embed.wgsl` uses equals the step-by-step HF twin.
    #[test]
    fn pixel_shuffle_closed_form_matches_the_hf_steps() {
        for (side, dim, s) in [
            (4, 3, 2),
            (6, 5, 3),
            (8, 2, 4),
            (6, 4, 2),
            (3, 2, 1),
            (2, 1, 2),
        ] {
            let seq = side * side;
            let x: Vec<f32> = (0..seq * dim).map(|i| i as f32).collect();
            let got = pixel_shuffle_ref(&x, seq, dim, s);
            let (side_out, cols) = (side / s, dim * s * s);
            for (i, &v) in got.iter().enumerate() {
                let (row, f) = (i / cols, i % cols);
                let (h2, w2) = (row / side_out, row % side_out);
                let (hr, wr, d) = (f / (dim * s), (f / dim) % s, f % dim);
                let src = ((h2 * s + hr) * side + w2 * s + wr) * dim + d;
                assert_eq!(v, src as f32, "side {side} D {dim} s {s} out[{row}, {f}]");
            }
        }
    }
}
