//! Rotary position embedding, half-split, in place on a packed QKV buffer (`shaders/rope.wgsl`).
//!
//! One position per row (the language stacks), or several ([`RopeTable::sectioned`]): the
//! rotated channel pairs split into `axes` equal sections, section `a` turning with the row's
//! position on axis `a` at the frequencies of a `2·section`-wide head. With two axes that is
//! Qwen2.5-VL's vision RoPE over (h, w) patch ids: `cat(h·f, w·f)` for `f = inv_freq(θ, d/2)`.
//!
//! The angles follow HF transformers / openpi: `inv_freq_c = 1 / θ^(2c/d)` and
//! `angle = pos · inv_freq_c`, both in f32, so the model sees the same (slightly rounded) angles it
//! was trained with. cos/sin of those angles are evaluated on the host in f64 and stored in a
//! [`RopeTable`]: the kernel only looks them up, because GPU sin/cos are only specified to about
//! 2^-11 even inside [−π, π] and positions reach the thousands of radians.

use super::{expect_f32, expect_u32};
use crate::error::{Error, Result};
use crate::gpu::{
    build, grid, Access, Bind, DType, Dispatch, Gpu, ShaderFamily, ShaderSpec, Tensor,
};

const KERNEL: &str = "rope";
const LAYOUT: &[Access] = &[
    Access::Uniform,
    Access::Read,      // positions
    Access::Read,      // cos/sin table
    Access::ReadWrite, // x
];

fn spec() -> ShaderSpec {
    ShaderSpec::new(ShaderFamily::Rope, "rope", LAYOUT)
}

#[cfg(test)]
pub(crate) fn param_checks() -> Vec<super::ParamCheck> {
    vec![super::ParamCheck::of::<Params>(spec(), 0)]
}

/// All WGSL variants this launcher can request (for naga validation).
pub fn variants() -> Vec<ShaderSpec> {
    vec![spec()]
}

/// `inv_freq_c = 1 / θ^(2c/d)` for `c < d/2`, computed in f32 exactly as HF does.
pub fn inv_freq(theta: f32, head_dim: usize) -> Vec<f32> {
    (0..head_dim / 2)
        .map(|c| 1.0 / theta.powf((2 * c) as f32 / head_dim as f32))
        .collect()
}

/// (cos, sin) of the f32 angle `pos · inv_freq`, evaluated in f64 and rounded to f32.
pub fn cos_sin(pos: u32, inv_freq: f32) -> (f32, f32) {
    let angle = (pos as f32 * inv_freq) as f64;
    (angle.cos() as f32, angle.sin() as f32)
}

/// The frequency of each of a head's `head_dim/2` rotated channel pairs when they split into
/// `axes` equal sections: section `a` holds `inv_freq(θ, 2·section)`.
pub fn sectioned_inv_freq(theta: f32, head_dim: usize, axes: usize) -> Vec<f32> {
    let section = head_dim / 2 / axes;
    let f = inv_freq(theta, 2 * section);
    (0..axes).flat_map(|_| f.iter().copied()).collect()
}

/// The cos/sin of every (position, frequency) pair a model will use, resident on the GPU.
pub struct RopeTable {
    pub theta: f32,
    pub head_dim: usize,
    pub max_positions: usize,
    /// Position axes per row (1: one position; 2: Qwen2.5-VL's (h, w)).
    pub axes: usize,
    /// `[max_positions, head_dim/2, 2]`: (cos, sin) pairs.
    pub cos_sin: Tensor,
}

impl RopeTable {
    /// One position per row.
    pub fn new(gpu: &Gpu, theta: f32, head_dim: usize, max_positions: usize) -> Result<Self> {
        RopeTable::sectioned(gpu, theta, head_dim, 1, max_positions)
    }

    /// `axes` positions per row, each turning one equal section of the channel pairs.
    pub fn sectioned(
        gpu: &Gpu,
        theta: f32,
        head_dim: usize,
        axes: usize,
        max_positions: usize,
    ) -> Result<Self> {
        if head_dim == 0 || !head_dim.is_multiple_of(2) {
            return Err(Error::launch(
                KERNEL,
                format!("head_dim must be even and positive, got {head_dim}"),
            ));
        }
        if axes == 0 || !(head_dim / 2).is_multiple_of(axes) {
            return Err(Error::launch(
                KERNEL,
                format!(
                    "{axes} position axes do not split head_dim/2 = {} channel pairs evenly",
                    head_dim / 2
                ),
            ));
        }
        if max_positions == 0 || !(theta.is_finite() && theta > 0.0) {
            return Err(Error::launch(
                KERNEL,
                format!("table needs max_positions > 0 and a positive theta, got {max_positions} and {theta}"),
            ));
        }
        let half = head_dim / 2;
        let freqs = sectioned_inv_freq(theta, head_dim, axes);
        let mut data = Vec::with_capacity(max_positions * head_dim);
        for pos in 0..max_positions as u32 {
            for &f in &freqs {
                let (c, s) = cos_sin(pos, f);
                data.extend([c, s]);
            }
        }
        Ok(RopeTable {
            theta,
            head_dim,
            max_positions,
            axes,
            cos_sin: gpu.upload(&data, &[max_positions, half, 2])?,
        })
    }

    /// Host-side check for positions before they are written for the kernel. The kernel itself
    /// clamps a position past the table to its last row (so it never reads out of bounds), which
    /// would silently give a wrong rotation.
    pub fn check_positions(&self, positions: &[u32]) -> Result<()> {
        match positions
            .iter()
            .position(|&p| p as usize >= self.max_positions)
        {
            Some(i) => Err(Error::Input(format!(
                "position {} (row {i}) is past the RoPE table's {} positions",
                positions[i], self.max_positions
            ))),
            None => Ok(()),
        }
    }
}

/// One RoPE launch: rotate heads `head_start..head_start + n_heads` (each `head_dim` wide, starting
/// at column `col_offset`) of the first `n_rows` rows of `x` `[rows, row_stride]`, in place.
/// `positions` is u32 `[n_rows · table.axes]`, a row's axes together.
pub struct Rope<'a> {
    pub x: &'a Tensor,
    pub positions: &'a Tensor,
    pub table: &'a RopeTable,
    pub n_rows: usize,
    pub head_dim: usize,
    pub n_heads: usize,
    pub head_start: usize,
    /// Column where head 0 starts (0 for a plain packed QKV row).
    pub col_offset: usize,
}

crate::shader_params! {
struct Params {
    n_rows: u32,
    half: u32,
    n_heads: u32,
    row_stride: u32,
    col0: u32,
    head_dim: u32,
    n_positions: u32,
    total: u32,
    axes: u32,
    section: u32,
}
}

/// Validates `a` and builds the dispatch.
pub fn rope(gpu: &Gpu, a: &Rope) -> Result<Dispatch> {
    let x = a.x;
    if x.shape.len() != 2 {
        return Err(Error::launch(
            KERNEL,
            format!("x must be [rows, row_stride], got {:?}", x.shape),
        ));
    }
    let (rows, row_stride) = (x.shape[0], x.shape[1]);
    expect_f32(KERNEL, "x", x, &[rows, row_stride])?;
    let d = a.head_dim;
    if d == 0 || !d.is_multiple_of(2) || d != a.table.head_dim {
        return Err(Error::launch(
            KERNEL,
            format!(
                "head_dim {d} must be even and match the table's head_dim {}",
                a.table.head_dim
            ),
        ));
    }
    if a.n_rows == 0 || a.n_heads == 0 || a.n_rows > rows {
        return Err(Error::launch(
            KERNEL,
            format!(
                "cannot rotate {} rows × {} heads of x {:?}",
                a.n_rows, a.n_heads, x.shape
            ),
        ));
    }
    let col0 = a.col_offset + a.head_start * d;
    let col_end = col0 + a.n_heads * d;
    if col_end > row_stride {
        return Err(Error::launch(
            KERNEL,
            format!(
                "heads {}..{} of width {d} from column {} end at column {col_end}, past x's row of {row_stride} ({:?})",
                a.head_start,
                a.head_start + a.n_heads,
                a.col_offset,
                x.shape
            ),
        ));
    }
    let axes = a.table.axes;
    expect_u32(KERNEL, "positions", a.positions, a.n_rows * axes)?;
    // The shader indexes with u32.
    if x.numel() > u32::MAX as usize || a.table.cos_sin.numel() > u32::MAX as usize {
        return Err(Error::launch(
            KERNEL,
            format!("x {:?} or the table is too large for u32 indexing", x.shape),
        ));
    }
    let half = d / 2;
    let total = a.n_rows * a.n_heads * half;
    let params = Params {
        n_rows: a.n_rows as u32,
        half: half as u32,
        n_heads: a.n_heads as u32,
        row_stride: row_stride as u32,
        col0: col0 as u32,
        head_dim: d as u32,
        n_positions: a.table.max_positions as u32,
        total: total as u32,
        axes: axes as u32,
        section: (half / axes) as u32,
    };
    let mut dispatch = build(
        gpu,
        KERNEL,
        gpu.pipeline(&spec())?,
        LAYOUT,
        &params,
        &[
            Bind::Tensor(a.positions),
            Bind::Tensor(&a.table.cos_sin),
            Bind::Tensor(x),
        ],
        grid(KERNEL, gpu, total.div_ceil(64) as u64)?,
    )?;
    dispatch.label = format!("rope[{}x{}x{d}]", a.n_rows, a.n_heads);
    // Per pair: 4 multiplies, 2 adds; x read and written, one (cos, sin) read.
    dispatch.flops = 6.0 * total as f64;
    dispatch.bytes = (total * (16 + 8) + a.n_rows * axes * DType::U32.size()) as f64;
    Ok(dispatch)
}

/// CPU twin on a row-major `x` with rows of `row_stride` (one position per row), using the same
/// f32-angle, f64-trig definition as [`RopeTable`] but computed directly, not looked up.
#[allow(clippy::too_many_arguments)]
pub fn rope_ref(
    x: &mut [f32],
    row_stride: usize,
    positions: &[u32],
    theta: f32,
    head_dim: usize,
    n_heads: usize,
    head_start: usize,
    col_offset: usize,
) {
    let heads = head_start..head_start + n_heads;
    rope_ref_axes(
        x, row_stride, positions, 1, theta, head_dim, heads, col_offset,
    );
}

/// [`rope_ref`] with `axes` positions per row (`positions` `[rows · axes]`), section `a` of the
/// channel pairs turning with axis `a` ([`RopeTable::sectioned`]).
#[allow(clippy::too_many_arguments)]
pub fn rope_ref_axes(
    x: &mut [f32],
    row_stride: usize,
    positions: &[u32],
    axes: usize,
    theta: f32,
    head_dim: usize,
    heads: std::ops::Range<usize>,
    col_offset: usize,
) {
    let half = head_dim / 2;
    let section = half / axes;
    let freqs = sectioned_inv_freq(theta, head_dim, axes);
    for (row, pos) in positions.chunks_exact(axes).enumerate() {
        for h in heads.clone() {
            let base = row * row_stride + col_offset + h * head_dim;
            for (c, &f) in freqs.iter().enumerate() {
                let (cos, sin) = cos_sin(pos[c / section], f);
                let (x1, x2) = (x[base + c], x[base + c + half]);
                x[base + c] = x1 * cos - x2 * sin;
                x[base + c + half] = x2 * cos + x1 * sin;
            }
        }
    }
}
