//! Packed linear `y = x·Wᵀ + b` with fused epilogues (`shaders/linear.wgsl`).
//!
//! Two paths: `tiled` (blocks of 4–10 rows × 8 columns, barrier-free; many rows) and `small_m`
//! (≤ 8 rows, the K loop split across lanes so each weight is read once). [`LinearPath::Auto`]
//! picks by M.
//! W comes from a buffer or, on CPU adapters, a weight texture ([`crate::gpu::WeightStorage`]);
//! with a texture the tiled path first stages x in a texture too (`pack_x`, run as the
//! dispatch's `pre` step).

use super::{expect_f32, LevelTable, LevelTableCpu};
use crate::error::{Error, Result};
use variants::{pack_spec, spec, Tiling, SMALL_M_TILING};

mod variants;
use crate::gpu::{build, grid, Access, Bind, DType, Dispatch, Gpu, Tensor, WeightTexture};
pub use variants::variants;

const KERNEL: &str = "linear";
const LAYOUT: &[Access] = &[
    Access::Uniform,
    Access::Read,      // x
    Access::Read,      // w
    Access::Read,      // bias
    Access::Read,      // gate table
    Access::Read,      // levels
    Access::ReadWrite, // out
];
/// [`LAYOUT_TEX`] with x staged in a texture by `pack_x`.
const LAYOUT_TEX_X: &[Access] = &[
    Access::Uniform,
    Access::ActivationTextureRead,
    Access::WeightTexture,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::ReadWrite,
];
/// `pack_x`: params, x, the staging texture.
const LAYOUT_PACK: &[Access] = &[
    Access::Uniform,
    Access::Read,
    Access::ActivationTextureWrite,
];
/// [`LAYOUT`] with a texture-backed `w` (see [`crate::gpu::WeightStorage`]).
const LAYOUT_TEX: &[Access] = &[
    Access::Uniform,
    Access::Read,
    Access::WeightTexture,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::ReadWrite,
];

/// What happens to `acc = x·wᵀ + b` before it is stored in `out[m, n]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Epilogue {
    /// `out = acc`
    None,
    /// `out = gelu_tanh(acc)`
    GeluTanh,
    /// `out = silu(acc)`
    Silu,
    /// `out = gelu_tanh(gate) · up`, W packed as `[gate rows; up rows]` (2N rows).
    GeGlu,
    /// `out = silu(gate) · up`, W packed as `[gate rows; up rows]` (2N rows).
    SwiGlu,
    /// `out += acc` (the residual stream is updated in place).
    Residual,
    /// `out += gate[level(m), n] · acc` (π0.5 adaRMS gated residual).
    GatedResidual,
}

impl Epilogue {
    pub const ALL: [Epilogue; 7] = [
        Epilogue::None,
        Epilogue::GeluTanh,
        Epilogue::Silu,
        Epilogue::GeGlu,
        Epilogue::SwiGlu,
        Epilogue::Residual,
        Epilogue::GatedResidual,
    ];
    fn code(self) -> u32 {
        self as u32
    }
    /// The WGSL const naming this epilogue's code (`EPI_*`).
    fn const_name(self) -> &'static str {
        match self {
            Epilogue::None => "EPI_NONE",
            Epilogue::GeluTanh => "EPI_GELU_TANH",
            Epilogue::Silu => "EPI_SILU",
            Epilogue::GeGlu => "EPI_GEGLU",
            Epilogue::SwiGlu => "EPI_SWIGLU",
            Epilogue::Residual => "EPI_RESIDUAL",
            Epilogue::GatedResidual => "EPI_GATED_RESIDUAL",
        }
    }
    /// Every epilogue's code as a WGSL const, for the shader's `switch`.
    fn consts() -> Vec<(&'static str, u32)> {
        Epilogue::ALL
            .iter()
            .map(|e| (e.const_name(), e.code()))
            .collect()
    }
    pub fn is_glu(self) -> bool {
        matches!(self, Epilogue::GeGlu | Epilogue::SwiGlu)
    }
    pub fn name(self) -> &'static str {
        match self {
            Epilogue::None => "none",
            Epilogue::GeluTanh => "gelu",
            Epilogue::Silu => "silu",
            Epilogue::GeGlu => "geglu",
            Epilogue::SwiGlu => "swiglu",
            Epilogue::Residual => "residual",
            Epilogue::GatedResidual => "gated-residual",
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LinearPath {
    Auto,
    Tiled,
    SmallM,
}

/// Arguments of one linear launch. `w` is `[N, K]` (or `[2N, K]` for GLU epilogues), `out` is
/// `[M, N]`, `bias` is `[N]` (or `[2N]`).
pub struct Linear<'a> {
    pub x: &'a Tensor,
    pub w: &'a Tensor,
    pub bias: Option<&'a Tensor>,
    pub out: &'a Tensor,
    pub epilogue: Epilogue,
    /// Required by [`Epilogue::GatedResidual`]: the per-token gate, `[N]` wide.
    pub gate: Option<LevelTable<'a>>,
    /// Read x's columns `offset..offset + K` of each row instead of the whole row: `(offset, K)`.
    pub x_cols: Option<(usize, usize)>,
    /// A per-token bias `[N]` wide added before the epilogue (e.g. a time embedding folded into
    /// a projection, precomputed per noise level). Not combinable with a gate.
    pub level_bias: Option<LevelTable<'a>>,
}

crate::shader_params! {
struct Params {
    m: u32,
    n: u32,
    k: u32,
    k4: u32,
    x_stride: u32,
    w_stride4: u32,
    up_offset: u32,
    has_bias: u32,
    gate_stride: u32,
    gate_offset: u32,
    n_levels: u32,
    row_blocks: u32,
    level_bias: u32,
    x_offset: u32,
    strips: u32,
    strip_blocks: u32,
    k8: u32,
    w_hlog2: u32,
    w_rows: u32,
    _pad: u32,
}
}

/// How x is read: `vec4` when K and the column window are multiples of 4, `x8` when whole K
/// steps of 8 are readable without a guard (K a multiple of 8, or `tex`), `tex` when `pack_x`
/// staged it in a texture (tiled GEMM with texture weights: see linear.wgsl's pack_x).
#[derive(Clone, Copy)]
struct XReads {
    vec4: bool,
    x8: bool,
    tex: bool,
}

crate::shader_params! {
struct PackParams {
    m: u32,
    k: u32,
    x_stride: u32,
    x_offset: u32,
    texels: u32,
    total: u32,
    row_offset: u32,
    valid_rows: u32,
}
}

#[cfg(test)]
pub(crate) fn param_checks() -> Vec<crate::kernels::ParamCheck> {
    use crate::kernels::ParamCheck;
    let x = XReads {
        vec4: true,
        x8: true,
        tex: false,
    };
    let tiled = spec(
        "tiled",
        DType::Bf16,
        false,
        x,
        Epilogue::None,
        None,
        SMALL_M_TILING,
    );
    vec![
        ParamCheck::of::<Params>(tiled, 0),
        ParamCheck::of::<PackParams>(pack_spec(true), 0),
    ]
}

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
const SGX_SIZES: [u32; 3] = [4, 8, 16];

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

/// The most rows the small-M path takes.
pub const SMALL_M_ROWS: usize = 8;

/// What [`LinearPath::Auto`] runs for `m` rows under `few_rows`, the tuning's choice for
/// M ≤ [`SMALL_M_ROWS`]: `small_m` by default on GPUs, whose grid has one workgroup per 8
/// columns (`tiled` would launch a handful of workgroups); `tiled` on CPU adapters (lavapipe),
/// where it won at every M: measured 3.4× faster at M = 1 and 3.6× at M = 8 (2048×720, bf16),
/// because `small_m`'s workgroup-memory reduction and barrier cost more than the arithmetic
/// there. Kept free of GPU types so it unit-tests.
pub fn choose_path(m: usize, few_rows: crate::gpu::FewRows) -> LinearPath {
    if m <= SMALL_M_ROWS && few_rows == crate::gpu::FewRows::SmallM {
        LinearPath::SmallM
    } else {
        LinearPath::Tiled
    }
}

/// Validates `a` and builds the dispatch.
pub fn linear(gpu: &Gpu, a: &Linear, path: LinearPath) -> Result<Dispatch> {
    let x = a.x;
    if x.shape.len() != 2 || x.dtype != DType::F32 || x.row_stride != x.cols() {
        return Err(Error::launch(
            KERNEL,
            format!(
                "x must be an f32 [M, K] tensor, got {} {:?}",
                x.dtype.name(),
                x.shape
            ),
        ));
    }
    // x may be a column window of a wider row (e.g. the K part of a packed QKV output).
    let (m, x_stride) = (x.shape[0], x.shape[1]);
    let (x_offset, k) = a.x_cols.unwrap_or((0, x_stride));
    if x_offset + k > x_stride || k == 0 {
        return Err(Error::launch(
            KERNEL,
            format!(
                "x columns {x_offset}..{} do not fit rows of {x_stride} (x {:?})",
                x_offset + k,
                x.shape
            ),
        ));
    }
    let w = a.w;
    if w.shape.len() != 2 || w.shape[1] != k {
        return Err(Error::launch(
            KERNEL,
            format!(
                "w has shape {:?}; expected [N, {k}] to match x {:?}",
                w.shape, x.shape
            ),
        ));
    }
    if !matches!(w.dtype, DType::F32 | DType::F16 | DType::Bf16) || !w.row_stride.is_multiple_of(8)
    {
        return Err(Error::launch(
            KERNEL,
            "w must be uploaded with Gpu::upload_weight (f32/f16/bf16, rows padded to 8)",
        ));
    }
    if w.dtype == DType::F16 && !gpu.caps().f16 {
        return Err(Error::launch(KERNEL, "f16 weights need SHADER_F16"));
    }
    let glu = a.epilogue.is_glu();
    let w_rows = w.shape[0];
    if glu && !w_rows.is_multiple_of(2) {
        return Err(Error::launch(
            KERNEL,
            format!(
                "{} needs W packed as [gate; up] with an even row count, got {w_rows}",
                a.epilogue.name()
            ),
        ));
    }
    let n = if glu { w_rows / 2 } else { w_rows };
    if m == 0 || n == 0 || k == 0 {
        return Err(Error::launch(
            KERNEL,
            format!("zero-sized problem M={m} N={n} K={k}"),
        ));
    }
    expect_f32(KERNEL, "out", a.out, &[m, n])?;
    if let Some(b) = a.bias {
        expect_f32(KERNEL, "bias", b, &[w_rows])?;
    }
    // The gate (gated residual) and the per-token bias share the level-table bindings.
    let table = match (a.epilogue, &a.gate, &a.level_bias) {
        (_, Some(_), Some(_)) if a.epilogue == Epilogue::GatedResidual => {
            return Err(Error::launch(
                KERNEL,
                "a gated residual cannot also take a level bias",
            ))
        }
        (Epilogue::GatedResidual, Some(g), _) => Some(*g),
        (Epilogue::GatedResidual, None, _) => {
            return Err(Error::launch(KERNEL, "gated residual needs a gate table"))
        }
        (_, _, Some(b)) => Some(*b),
        _ => None,
    };
    let (gate_stride, gate_offset, n_levels) = match &table {
        Some(t) => {
            t.check(KERNEL, m, n)?;
            (t.row_stride, t.col_offset, t.n_levels())
        }
        None => (0, 0, 1),
    };
    let small = match path {
        LinearPath::Auto => choose_path(m, gpu.tuning().linear.few_rows) == LinearPath::SmallM,
        LinearPath::SmallM => true,
        LinearPath::Tiled => false,
    };
    if small && m > SMALL_M_ROWS {
        return Err(Error::launch(
            KERNEL,
            format!("small-M path takes at most {SMALL_M_ROWS} rows, got {m}"),
        ));
    }
    let vec4_x = k % 4 == 0 && x_offset % 4 == 0 && x_stride % 4 == 0;
    let entry = if small { "small_m" } else { "tiled" };
    let tex = w.texture.as_deref();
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
        vec4: vec4_x || staging.is_some(),
        x8: staging.is_some() || (vec4_x && k % 8 == 0),
        tex: staging.is_some(),
    };
    let sgx = (entry == "tiled" && (vec4_x || reads.tex))
        .then(|| sgx_size(gpu))
        .flatten();
    let tiling = if small {
        SMALL_M_TILING
    } else {
        Tiling {
            rows: tile_rows(gpu, m, sgx),
            // Only a GLU has an up half; one pipeline for the others whatever N.
            up_aligned: !glu || n % 4 == 0,
            out4: gpu.tuning().linear.out4
                && n % 4 == 0
                && table
                    .as_ref()
                    .is_none_or(|t| t.row_stride % 4 == 0 && t.col_offset % 4 == 0),
        }
    };
    let pipeline = gpu.pipeline(&spec(
        entry,
        w.dtype,
        tex.is_some(),
        reads,
        a.epilogue,
        sgx,
        tiling,
    ))?;
    // Tiled: a flat list of `rows` × 8-column blocks (4 for GLU), 16 blocks per column strip,
    // 64 blocks per workgroup (see the shader); small-M: 8 columns per workgroup.
    let strip_blocks = strip_blocks(gpu, k, w.dtype);
    let strips = n.div_ceil(strip_blocks * if glu { 4 } else { 8 });
    let row_blocks = m.div_ceil(tiling.rows);
    let count = if small {
        n.div_ceil(8)
    } else {
        (strips * row_blocks * strip_blocks).div_ceil(64)
    };
    let w_hlog2 = WeightTexture::h_log2_of(tex);
    let params = Params {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        k4: k.div_ceil(4) as u32,
        x_stride: x_stride as u32,
        w_stride4: (w.row_stride / 4) as u32,
        up_offset: n as u32,
        has_bias: a.bias.is_some() as u32,
        gate_stride: gate_stride as u32,
        gate_offset: gate_offset as u32,
        n_levels: n_levels as u32,
        row_blocks: row_blocks as u32,
        level_bias: (a.epilogue != Epilogue::GatedResidual && a.level_bias.is_some()) as u32,
        x_offset: x_offset as u32,
        strips: strips as u32,
        strip_blocks: strip_blocks as u32,
        k8: k.div_ceil(8) as u32,
        w_hlog2,
        w_rows: w_rows as u32,
        _pad: 0,
    };
    let gate_binds = match &table {
        Some(t) => [Bind::Tensor(t.table), Bind::Tensor(t.levels)],
        None => [Bind::Dummy, Bind::Dummy],
    };
    let [gt, gl] = gate_binds;
    let pre = match &staging {
        Some(view) => vec![stage_rows(
            gpu,
            &StagedRows {
                x,
                rows: m,
                k,
                x_stride,
                x_offset,
                row_offset: 0,
                valid_rows: m,
            },
            view,
        )?],
        None => Vec::new(),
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
        &[
            match &staging {
                Some(view) => Bind::View(view),
                None => Bind::Tensor(x),
            },
            Bind::Tensor(w),
            a.bias.map(Bind::Tensor).unwrap_or(Bind::Dummy),
            gt,
            gl,
            Bind::Tensor(a.out),
        ],
        grid(KERNEL, gpu, count as u64)?,
    )?;
    d.pre = pre;
    d.label = format!(
        "linear[{entry}{} {}x{}x{} {}{} {}]",
        if small {
            String::new()
        } else {
            format!(" {}-row", tiling.rows)
        },
        m,
        n,
        k,
        w.dtype.name(),
        match (tex.is_some(), !d.pre.is_empty()) {
            (true, true) => " texture x-staged",
            (true, false) => " texture",
            _ => "",
        },
        a.epilogue.name()
    );
    d.flops = 2.0 * (m * w_rows * k) as f64;
    d.bytes = (w.bytes() + (m * k * 4) as u64 + (m * n * 4) as u64) as f64;
    Ok(d)
}

/// Rows of an f32 activation to stage in a texture ([`stage_rows`]).
pub(crate) struct StagedRows<'a> {
    pub x: &'a Tensor,
    pub rows: usize,
    /// Elements per row to stage (zero-padded to whole steps of 8).
    pub k: usize,
    /// Elements between rows of `x`, and the column where the staged window starts.
    pub x_stride: usize,
    pub x_offset: usize,
    /// The texture line of row 0.
    pub row_offset: usize,
    /// Rows from this one on are staged as zeros (padding tokens, which may hold anything).
    pub valid_rows: usize,
}

/// `pack_x`: stages `r.rows` rows of `r.x` (`r.k` columns from `r.x_offset`) in `texture`, one
/// line per row from line `r.row_offset`, texel `c` holding elements 4c .. 4c + 3 and zeros past
/// `k`. The tiled GEMM stages its x this way on CPU adapters; attention's GEMM-shaped passes
/// stage Q, K and V with it (`kernels::attention`).
pub(crate) fn stage_rows(
    gpu: &Gpu,
    r: &StagedRows,
    texture: &wgpu::TextureView,
) -> Result<Dispatch> {
    let StagedRows {
        x,
        rows,
        k,
        x_stride,
        x_offset,
        row_offset,
        valid_rows,
    } = *r;
    let texels = 2 * k.div_ceil(8);
    let vec4_x = k % 4 == 0 && x_offset % 4 == 0 && x_stride % 4 == 0;
    let to_u32 = |what: &str, v: usize| {
        u32::try_from(v)
            .map_err(|_| Error::launch(KERNEL, format!("pack_x {what} = {v} overflows u32")))
    };
    let pp = PackParams {
        m: to_u32("rows", rows)?,
        k: to_u32("k", k)?,
        x_stride: to_u32("x_stride", x_stride)?,
        x_offset: to_u32("x_offset", x_offset)?,
        texels: to_u32("texels", texels)?,
        total: to_u32("texels in all", rows.saturating_mul(texels))?,
        row_offset: to_u32("row_offset", row_offset)?,
        valid_rows: to_u32("valid_rows", valid_rows.min(rows))?,
    };
    let mut pd = build(
        gpu,
        KERNEL,
        gpu.pipeline(&pack_spec(vec4_x))?,
        LAYOUT_PACK,
        &pp,
        &[Bind::Tensor(x), Bind::View(texture)],
        grid(KERNEL, gpu, (rows * texels).div_ceil(64) as u64)?,
    )?;
    pd.label = format!("linear[pack_x {rows}x{k}]");
    pd.family = "linear/pack_x";
    pd.bytes = (2 * rows * k * 4) as f64;
    Ok(pd)
}

pub fn gelu_tanh(v: f32) -> f32 {
    let v = v as f64;
    let inner = 0.7978845608028654 * (v + 0.044715 * v * v * v);
    (0.5 * v * (1.0 + inner.tanh())) as f32
}

pub fn silu(v: f32) -> f32 {
    let v = v as f64;
    (v / (1.0 + (-v).exp())) as f32
}

/// CPU twin. `level_bias` is added (per token) before the epilogue. `w` is `[rows, k]` unpadded f32 (already rounded to the storage dtype if the GPU
/// copy is 16-bit); `out` is `[m, n]` and is read for the residual epilogues. f64 accumulation.
#[allow(clippy::too_many_arguments)]
pub fn linear_ref(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    m: usize,
    k: usize,
    epilogue: Epilogue,
    gate: Option<LevelTableCpu>,
    level_bias: Option<LevelTableCpu>,
    out: &mut [f32],
) {
    let w_rows = w.len() / k;
    let n = if epilogue.is_glu() {
        w_rows / 2
    } else {
        w_rows
    };
    let dot = |r: usize, row: usize| -> f64 {
        let xr = &x[r * k..(r + 1) * k];
        let wr = &w[row * k..(row + 1) * k];
        let mut s = 0f64;
        for i in 0..k {
            s += xr[i] as f64 * wr[i] as f64;
        }
        s + bias.map(|b| b[row] as f64).unwrap_or(0.0)
    };
    for r in 0..m {
        for c in 0..n {
            let lb = level_bias.map_or(0.0, |t| t.at(r, c) as f64);
            let y = (dot(r, c) + lb) as f32;
            let o = &mut out[r * n + c];
            *o = match epilogue {
                Epilogue::None => y,
                Epilogue::GeluTanh => gelu_tanh(y),
                Epilogue::Silu => silu(y),
                Epilogue::GeGlu => gelu_tanh(y) * dot(r, c + n) as f32,
                Epilogue::SwiGlu => silu(y) * dot(r, c + n) as f32,
                Epilogue::Residual => *o + y,
                Epilogue::GatedResidual => *o + gate.expect("gate table").at(r, c) * y,
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_path_choice() {
        use crate::gpu::FewRows;
        assert_eq!(choose_path(1, FewRows::SmallM), LinearPath::SmallM);
        assert_eq!(choose_path(8, FewRows::SmallM), LinearPath::SmallM);
        assert_eq!(choose_path(9, FewRows::SmallM), LinearPath::Tiled);
        assert_eq!(choose_path(1, FewRows::Tiled), LinearPath::Tiled);
        assert_eq!(choose_path(50, FewRows::Tiled), LinearPath::Tiled);
    }

    #[test]
    fn cpu_tile_rows_follows_the_cost_model() {
        // Few rows: one block of 4 (the least time for M ≤ 4, and 12 = 3·4 beats 2·8).
        assert_eq!(cpu_tile_rows(0), 4);
        assert_eq!(cpu_tile_rows(1), 4);
        assert_eq!(cpu_tile_rows(4), 4);
        assert_eq!(cpu_tile_rows(12), 4);
        assert_eq!(cpu_tile_rows(8), 8);
        // The expert's token counts: blocks of 10, no spare rows.
        assert_eq!(cpu_tile_rows(40), 10);
        assert_eq!(cpu_tile_rows(50), 10);
        // 44: five blocks of 9 (one spare row) beat eleven of 4.
        assert_eq!(cpu_tile_rows(44), 9);
        for m in 1..600 {
            let r = cpu_tile_rows(m);
            let cost = |r: usize| m.div_ceil(r) * (r + 1);
            for other in [4, 8, 9, 10] {
                assert!(cost(r) <= cost(other), "m={m}: {r} vs {other}");
            }
        }
    }
}
