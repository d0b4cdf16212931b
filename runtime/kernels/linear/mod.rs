//! Packed linear `y = x·Wᵀ + b` with fused epilogues (`shaders/linear.wgsl`).
//!
//! Every launch is three steps: validate the problem, select a variant from the device's
//! [`crate::gpu::Tuning`] (by M: few rows, a tick's rows, many rows) filtered by what the device
//! can run, encode. The variants:
//! - `blocked.rs`: `tiled` (blocks of 4–10 rows × 8 columns, barrier-free; what CPU adapters run
//!   fastest) and `small_m` (≤ 8 rows, the K loop split across lanes so each weight is read once);
//! - `gpu_class.rs`: `gemm_shared` (workgroup-memory tiles, three shapes), `skinny` (a tick's rows,
//!   weight-streaming split-K with a subgroup reduction) and `coop` (cooperative matrices).
//!
//! W comes from a buffer or a weight texture ([`crate::gpu::WeightStorage`]); with a texture
//! `tiled` first stages x in a texture too (`pack_x`, run as the dispatch's `pre` step).

use super::{expect_f32, LevelTable, LevelTableCpu};
use crate::error::{Error, Result};
use variants::pack_spec;

mod blocked;
mod gpu_class;
mod variants;
use crate::gpu::{
    build, grid, Access, Bind, DType, Dispatch, Gpu, SharedTile, Tensor, WeightTexture,
};
pub use blocked::cpu_tile_rows;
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
/// [`LAYOUT`] plus split-K's partial sums (`skinny` with SPLIT, `skinny_reduce`).
const LAYOUT_SPLIT: &[Access] = &[
    Access::Uniform,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::ReadWrite,
    Access::ReadWrite, // partials
];
/// [`LAYOUT_SPLIT`] with a texture-backed `w`.
const LAYOUT_TEX_SPLIT: &[Access] = &[
    Access::Uniform,
    Access::Read,
    Access::WeightTexture,
    Access::Read,
    Access::Read,
    Access::Read,
    Access::ReadWrite,
    Access::ReadWrite,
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
    /// `out = gelu(acc)` with the exact erf (PyTorch's `nn.GELU()`: Qwen2.5-VL's patch merger).
    GeluErf,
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
    pub const ALL: [Epilogue; 8] = [
        Epilogue::None,
        Epilogue::GeluTanh,
        Epilogue::GeluErf,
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
            Epilogue::GeluErf => "EPI_GELU_ERF",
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
            Epilogue::GeluErf => "gelu-erf",
            Epilogue::Silu => "silu",
            Epilogue::GeGlu => "geglu",
            Epilogue::SwiGlu => "swiglu",
            Epilogue::Residual => "residual",
            Epilogue::GatedResidual => "gated-residual",
        }
    }
}

/// Which variant a launch runs: `Auto` (the device's tuning, what the model uses) or one named
/// (tests, benchmarks, the tuner's twin checks).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LinearPath {
    Auto,
    /// `tiled`: register blocks, barrier-free.
    Tiled,
    /// `small_m`: at most [`SMALL_M_ROWS`] rows.
    SmallM,
    /// `gemm_shared` with this tile.
    Shared(SharedTile),
    /// `skinny` with K split into this many slices (at most [`SKINNY_ROWS`] rows).
    Skinny(u8),
    /// `coop` (8×8 f32 cooperative matrices).
    Coop,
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
    use variants::{spec, SMALL_M_TILING};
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

/// The most rows the small-M path takes.
pub const SMALL_M_ROWS: usize = 8;

/// The most rows `skinny` takes: each lane keeps every row's sum in registers.
pub const SKINNY_ROWS: usize = 64;

/// What [`LinearPath::Auto`] runs for `m` rows under the device's linear tuning, before the
/// capability filter: `few_rows` up to [`SMALL_M_ROWS`], `mid_rows` up to [`SKINNY_ROWS`],
/// `many_rows` past it. On CPU adapters the defaults are `tiled` at every M (it won everywhere
/// on lavapipe: 3.4× faster than `small_m` at M = 1, 3.6× at M = 8, 2048×720 bf16, because a
/// workgroup-memory reduction and its barrier cost more than the arithmetic there). Kept free of
/// GPU types so it unit-tests.
pub fn choose_path(m: usize, t: &crate::gpu::LinearTuning) -> LinearPath {
    use crate::gpu::{FewRows, ManyRows, MidRows};
    if m <= SMALL_M_ROWS {
        match t.few_rows {
            FewRows::SmallM => LinearPath::SmallM,
            FewRows::Tiled => LinearPath::Tiled,
        }
    } else if m <= SKINNY_ROWS {
        match t.mid_rows {
            MidRows::Blocked => LinearPath::Tiled,
            MidRows::Skinny { splits } => LinearPath::Skinny(splits),
        }
    } else {
        match t.many_rows {
            ManyRows::Blocked => LinearPath::Tiled,
            ManyRows::Shared(tile) => LinearPath::Shared(tile),
            ManyRows::Coop => LinearPath::Coop,
        }
    }
}

/// A launch that passed validation: the sizes every encoder needs.
struct Problem<'a> {
    a: &'a Linear<'a>,
    m: usize,
    n: usize,
    k: usize,
    /// Elements between x rows, and the column of a row where this layer's input starts.
    x_stride: usize,
    x_offset: usize,
    /// Rows of W (2N for a GLU).
    w_rows: usize,
    glu: bool,
    /// x readable as vec4 (K, the window and the stride multiples of 4).
    vec4_x: bool,
    /// The gate table (gated residual) or the per-token bias: they share the bindings.
    table: Option<LevelTable<'a>>,
}

impl Problem<'_> {
    /// The parameter block with the sizes set and every variant-specific field zero.
    fn params(&self) -> Params {
        let (gate_stride, gate_offset, n_levels) = match &self.table {
            Some(t) => (t.row_stride, t.col_offset, t.n_levels()),
            None => (0, 0, 1),
        };
        let a = self.a;
        Params {
            m: self.m as u32,
            n: self.n as u32,
            k: self.k as u32,
            k4: self.k.div_ceil(4) as u32,
            x_stride: self.x_stride as u32,
            w_stride4: (a.w.row_stride / 4) as u32,
            up_offset: self.n as u32,
            has_bias: a.bias.is_some() as u32,
            gate_stride: gate_stride as u32,
            gate_offset: gate_offset as u32,
            n_levels: n_levels as u32,
            row_blocks: 0,
            level_bias: (a.epilogue != Epilogue::GatedResidual && a.level_bias.is_some()) as u32,
            x_offset: self.x_offset as u32,
            strips: 0,
            strip_blocks: 0,
            k8: self.k.div_ceil(8) as u32,
            w_hlog2: WeightTexture::h_log2_of(a.w.texture.as_deref()),
            w_rows: self.w_rows as u32,
            _pad: 0,
        }
    }

    /// Bindings 1–6: `x` (or its staging texture), W, bias, the level table, out.
    fn binds<'b>(&'b self, x: Bind<'b>) -> Vec<Bind<'b>> {
        let (gt, gl) = match &self.table {
            Some(t) => (Bind::Tensor(t.table), Bind::Tensor(t.levels)),
            None => (Bind::Dummy, Bind::Dummy),
        };
        let a = self.a;
        vec![
            x,
            Bind::Tensor(a.w),
            a.bias.map(Bind::Tensor).unwrap_or(Bind::Dummy),
            gt,
            gl,
            Bind::Tensor(a.out),
        ]
    }

    /// `MxNxK dtype[ texture]`, for labels.
    fn shape_label(&self) -> String {
        format!(
            "{}x{}x{} {}{}",
            self.m,
            self.n,
            self.k,
            self.a.w.dtype.name(),
            if self.a.w.texture.is_some() {
                " texture"
            } else {
                ""
            }
        )
    }

    /// Sets the counts every variant shares: FLOPs, and bytes of W, x and out.
    fn count(&self, d: &mut Dispatch) {
        d.flops = 2.0 * (self.m * self.w_rows * self.k) as f64;
        d.bytes =
            (self.a.w.bytes() + (self.m * self.k * 4) as u64 + (self.m * self.n * 4) as u64) as f64;
    }
}

/// Checks `a` against what every variant needs.
fn validate<'a>(gpu: &Gpu, a: &'a Linear<'a>) -> Result<Problem<'a>> {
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
    if let Some(t) = &table {
        t.check(KERNEL, m, n)?;
    }
    Ok(Problem {
        a,
        m,
        n,
        k,
        x_stride,
        x_offset,
        w_rows,
        glu,
        vec4_x: k % 4 == 0 && x_offset % 4 == 0 && x_stride % 4 == 0,
        table,
    })
}

/// The variant to encode: `path`, or for [`LinearPath::Auto`] the tuning's choice for M with
/// what the device cannot run replaced (a tile past its workgroup limits: `tiled`; `coop`
/// without cooperative matrices, or for a GLU: `gemm_shared` 64×64). An explicit path the
/// device or the problem cannot take is an error.
fn select(gpu: &Gpu, p: &Problem, path: LinearPath) -> Result<LinearPath> {
    let caps = gpu.caps();
    let shared_or_tiled = |t: SharedTile| {
        if t.fits(caps) {
            LinearPath::Shared(t)
        } else {
            LinearPath::Tiled
        }
    };
    let coop_ok = caps.coop_f32_8x8 && !p.glu;
    let chosen = match path {
        LinearPath::Auto => match choose_path(p.m, &gpu.tuning().linear) {
            LinearPath::Shared(t) => shared_or_tiled(t),
            LinearPath::Coop if !coop_ok => shared_or_tiled(SharedTile::T64x64),
            other => other,
        },
        explicit => explicit,
    };
    let refuse = |why: String| Err(Error::launch(KERNEL, why));
    match chosen {
        LinearPath::SmallM if p.m > SMALL_M_ROWS => refuse(format!(
            "small-M path takes at most {SMALL_M_ROWS} rows, got {}",
            p.m
        )),
        LinearPath::Skinny(_) if p.m > SKINNY_ROWS => refuse(format!(
            "skinny takes at most {SKINNY_ROWS} rows, got {}",
            p.m
        )),
        LinearPath::Skinny(s) if !matches!(s, 1 | 2 | 4) => {
            refuse(format!("skinny splits K into 1, 2 or 4 slices, not {s}"))
        }
        LinearPath::Shared(t) if !t.fits(caps) => refuse(format!(
            "gemm_shared {} needs {} invocations and {} B of workgroup memory; the device \
             allows {} and {} B",
            t.name(),
            t.invocations(),
            t.workgroup_bytes(),
            caps.max_invocations,
            caps.max_workgroup_storage
        )),
        LinearPath::Coop if !caps.coop_f32_8x8 => refuse(
            "coop needs 8×8 f32 cooperative matrices (EXPERIMENTAL_COOPERATIVE_MATRIX)".into(),
        ),
        LinearPath::Coop if p.glu => refuse("coop takes no GLU epilogue".into()),
        ok => Ok(ok),
    }
}

/// Validates `a`, selects a variant from `path` and the device's tuning, and builds the
/// dispatch.
pub fn linear(gpu: &Gpu, a: &Linear, path: LinearPath) -> Result<Dispatch> {
    let p = validate(gpu, a)?;
    match select(gpu, &p, path)? {
        LinearPath::SmallM => blocked::encode(gpu, &p, true),
        LinearPath::Auto | LinearPath::Tiled => blocked::encode(gpu, &p, false),
        LinearPath::Shared(t) => gpu_class::shared(gpu, &p, t),
        LinearPath::Skinny(splits) => gpu_class::skinny(gpu, &p, splits),
        LinearPath::Coop => gpu_class::coop(gpu, &p),
    }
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

/// `0.5 · v · (1 + erf(v / √2))`, erf exact (libm), in f64.
pub fn gelu_erf(v: f32) -> f32 {
    let v = v as f64;
    (0.5 * v * (1.0 + libm::erf(v * std::f64::consts::FRAC_1_SQRT_2))) as f32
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
                Epilogue::GeluErf => gelu_erf(y),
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
        use crate::gpu::{BlockRows, FewRows, LinearTuning, ManyRows, MidRows};
        let t = |few_rows, mid_rows, many_rows| LinearTuning {
            few_rows,
            mid_rows,
            many_rows,
            rows: BlockRows::Fixed(4),
            shared_x: false,
            stage_x: false,
            out4: false,
            cache_strips: false,
        };
        let gpu = t(
            FewRows::SmallM,
            MidRows::Skinny { splits: 2 },
            ManyRows::Shared(SharedTile::T64x64),
        );
        assert_eq!(choose_path(1, &gpu), LinearPath::SmallM);
        assert_eq!(choose_path(8, &gpu), LinearPath::SmallM);
        assert_eq!(choose_path(9, &gpu), LinearPath::Skinny(2));
        assert_eq!(choose_path(64, &gpu), LinearPath::Skinny(2));
        assert_eq!(
            choose_path(65, &gpu),
            LinearPath::Shared(SharedTile::T64x64)
        );
        let cpu = t(FewRows::Tiled, MidRows::Blocked, ManyRows::Blocked);
        for m in [1, 8, 50, 1024] {
            assert_eq!(choose_path(m, &cpu), LinearPath::Tiled);
        }
        let coop = t(FewRows::Tiled, MidRows::Blocked, ManyRows::Coop);
        assert_eq!(choose_path(256, &coop), LinearPath::Coop);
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
