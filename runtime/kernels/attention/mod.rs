//! Attention with GQA/MQA and index-computed block masks (`shaders/attention.wgsl`).
//!
//! Keys are the global sequence `[prefix ; suffix]`: a per-layer prefix K/V cache followed by the
//! suffix tokens' own K/V. Queries are the suffix tokens (action expert) or the prefix tokens
//! (VLM and vision towers). Every token has a block id and a token may see a key iff both are valid
//! and `block(key) <= block(query)`, which covers bidirectional, token-causal and FlashVLA's
//! chunk-wise causal attention with one parameter, [`AttentionShape::block_len`]. [`SuffixKeys`]
//! narrows what a query sees of the suffix: its own block only (the no-causal ablation of FlashVLA,
//! whose chunks do not see each other) or nothing (SmolVLA's cross-attention layers).
//!
//! Operands are [`View`]s (tensor, offset of head 0 within a row, row stride), so Q, K and V are
//! read straight out of a packed QKV projection without a split.
//!
//! Two paths compute it ([`Path`], [`choose_path`]), one CPU twin checks both:
//! - **fused** (GPUs, the browser): one flash-style dispatch. A workgroup takes one kv head and a
//!   run of (query, query head) slots of its GQA group; K/V rows reach its lanes through tiles of
//!   [`Tiling::keys`] rows in workgroup memory or, on CPU adapters with a fixed subgroup size,
//!   through subgroup shuffles, read once for all the group's heads, and fold into every slot with
//!   an online softmax; each lane carries [`Tiling::slots`] slots.
//! - **GEMM-shaped passes** (CPU adapters): Q, K and V staged in textures by the linear family's
//!   `pack_x`, then scores (Q·Kᵀ), a masked softmax and P·V, each a blocked GEMM-like dispatch
//!   that reads only textures (a texture load is vector code on lavapipe, a buffer load a loop
//!   over the lanes). 1.5–10.6× faster there than the fused kernel; docs/kernels.md has the
//!   numbers.

use super::expect_f32;
use crate::error::{Error, Result};
use crate::gpu::{build, grid, Bind, DType, Dispatch, Gpu, ShaderSpec, Tensor};

mod fused;
mod gemm;
mod shape;
use fused::{sg_size, spec, DEFAULT_BUDGET, LAYOUT, SG_MAX_HEAD_DIM, SG_SIZES};
pub use fused::{slots_per_lane, tile_budget, Tiling, SLOTS};
pub use shape::{AttentionShape, SuffixKeys};

const KERNEL: &str = "attention";

/// Head dims with a compiled variant (the shader sizes its private arrays by the head dim).
pub const HEAD_DIMS: &[usize] = &[8, 12, 16, 24, 32, 48, 64, 72, 80, 96, 128, 160, 192, 256];

/// One operand on the GPU: head `h` of row `t` starts at element `offset + t·stride + h·head_dim`
/// of `tensor` (an unpadded f32 tensor, read as flat storage).
#[derive(Clone, Copy)]
pub struct View<'a> {
    pub tensor: &'a Tensor,
    pub offset: usize,
    pub stride: usize,
}

/// Arguments of one attention launch. `q` has `shape.n_queries()` rows of `n_heads` heads, the
/// prefix K/V `prefix_len` rows and the suffix K/V `suffix_len` rows of `n_kv_heads` heads. Prefix
/// K/V are required when `prefix_len > 0`, suffix K/V when `suffix_len > 0` and not
/// `suffix_keys` is [`SuffixKeys::None`]; otherwise they are ignored. `out` is `[n_queries, n_heads · head_dim]` and
/// must not share a buffer with an input.
pub struct Attention<'a> {
    pub q: View<'a>,
    pub prefix_k: Option<View<'a>>,
    pub prefix_v: Option<View<'a>>,
    pub suffix_k: Option<View<'a>>,
    pub suffix_v: Option<View<'a>>,
    pub out: &'a Tensor,
    pub shape: AttentionShape,
}

/// CPU form of a [`View`].
#[derive(Clone, Copy)]
pub struct ViewCpu<'a> {
    pub data: &'a [f32],
    pub offset: usize,
    pub stride: usize,
}

impl ViewCpu<'_> {
    fn head(&self, row: usize, head: usize, d: usize) -> &[f32] {
        let start = self.offset + row * self.stride + head * d;
        &self.data[start..start + d]
    }
}

/// CPU form of [`Attention`] (the output is a separate `&mut [f32]`).
pub struct AttentionCpu<'a> {
    pub q: ViewCpu<'a>,
    pub prefix_k: Option<ViewCpu<'a>>,
    pub prefix_v: Option<ViewCpu<'a>>,
    pub suffix_k: Option<ViewCpu<'a>>,
    pub suffix_v: Option<ViewCpu<'a>>,
    pub shape: AttentionShape,
}

crate::shader_params! {
struct Params {
    n_heads: u32,
    group: u32,
    n_queries: u32,
    tiles: u32,
    prefix_len: u32,
    prefix_valid: u32,
    suffix_valid: u32,
    block_len: u32,
    suffix_block_base: u32,
    flags: u32,
    scale: f32,
    out_stride4: u32,
    q_off4: u32,
    q_stride4: u32,
    pk_off4: u32,
    pk_stride4: u32,
    pv_off4: u32,
    pv_stride4: u32,
    sk_off4: u32,
    sk_stride4: u32,
    sv_off4: u32,
    sv_stride4: u32,
    n_kv_heads: u32,
    suffix_head: u32,
}
}

/// The bits of the shader's `flags` parameter (emitted into the WGSL as consts of these names).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
enum Flag {
    TailBlock1 = 1,
    DropSuffixKeys = 2,
    QueriesArePrefix = 4,
    OwnBlock = 8,
}

impl Flag {
    const ALL: [(Flag, &'static str); 4] = [
        (Flag::TailBlock1, "TAIL_BLOCK1"),
        (Flag::DropSuffixKeys, "DROP_SUFFIX_KEYS"),
        (Flag::QueriesArePrefix, "QUERIES_ARE_PREFIX"),
        (Flag::OwnBlock, "OWN_BLOCK"),
    ];
    /// This flag's bit when `on`.
    fn bit(self, on: bool) -> u32 {
        if on {
            self as u32
        } else {
            0
        }
    }
}

#[cfg(test)]
pub(crate) fn param_checks() -> Vec<super::ParamCheck> {
    let mut v = vec![super::ParamCheck::of::<Params>(
        spec(Tiling::of(64, DEFAULT_BUDGET, 4), 64, None),
        0,
    )];
    v.extend(gemm::specs(64).map(|spec| super::ParamCheck::of::<gemm::GemmParams>(spec, 0)));
    v
}

/// All WGSL variants this launcher can request (for naga validation).
pub fn variants() -> Vec<ShaderSpec> {
    HEAD_DIMS
        .iter()
        .flat_map(|&d| SLOTS.map(|r| (d, r)))
        .flat_map(|(d, r)| {
            let tiled = [DEFAULT_BUDGET, tile_budget(16 * 1024)]
                .map(|b| spec(Tiling::of(d, b, r), d, None));
            let shared = SG_SIZES
                .into_iter()
                .filter(move |_| d <= SG_MAX_HEAD_DIM)
                .map(move |sg| spec(Tiling::of(d, DEFAULT_BUDGET, r), d, Some(sg)));
            tiled.into_iter().chain(shared)
        })
        .chain(HEAD_DIMS.iter().flat_map(|&d| gemm::specs(d)))
        .collect()
}

fn to_u32(what: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::launch(KERNEL, format!("{what} = {v} does not fit in u32")))
}

/// Checks that `v` holds `rows` rows of `width` elements and returns its (offset, stride) in vec4s.
fn check_view(what: &str, v: &View, rows: usize, width: usize) -> Result<(u32, u32)> {
    let t = v.tensor;
    if t.dtype != DType::F32 || t.row_stride != t.cols() {
        return Err(Error::launch(
            KERNEL,
            format!(
                "{what} must be an unpadded f32 tensor, got {} {:?}",
                t.dtype.name(),
                t.shape
            ),
        ));
    }
    if !v.offset.is_multiple_of(4) || !v.stride.is_multiple_of(4) {
        return Err(Error::launch(
            KERNEL,
            format!(
                "{what} offset {} and stride {} must be multiples of 4 (vec4 loads)",
                v.offset, v.stride
            ),
        ));
    }
    if v.offset.saturating_add(width) > v.stride {
        return Err(Error::launch(
            KERNEL,
            format!(
                "{what} columns {}..{} do not fit in row stride {}",
                v.offset,
                v.offset + width,
                v.stride
            ),
        ));
    }
    if rows.saturating_mul(v.stride) > t.numel() {
        return Err(Error::launch(
            KERNEL,
            format!(
                "{what} tensor {:?} is too small for {rows} rows of stride {}",
                t.shape, v.stride
            ),
        ));
    }
    Ok((to_u32(what, v.offset / 4)?, to_u32(what, v.stride / 4)?))
}

/// A required operand when `needed`, else `None` (bound as a dummy).
fn operand<'a>(what: &str, v: Option<View<'a>>, needed: bool) -> Result<Option<View<'a>>> {
    match (v, needed) {
        (Some(v), true) => Ok(Some(v)),
        (None, true) => Err(Error::launch(KERNEL, format!("{what} is required"))),
        (_, false) => Ok(None),
    }
}

/// Validates `a` and builds the dispatch.
/// A launch that passed validation: its operands and their 4-float offsets and strides.
struct Checked<'a> {
    prefix_k: Option<View<'a>>,
    prefix_v: Option<View<'a>>,
    suffix_k: Option<View<'a>>,
    suffix_v: Option<View<'a>>,
    /// Whether the queries see suffix keys.
    suffix_keys: bool,
    /// (offset, stride) of q, prefix_k, prefix_v, suffix_k, suffix_v, in vec4s.
    views: [(u32, u32); 5],
}

/// Checks `a`'s shape, operands and output against what every path needs.
fn validate<'a>(a: &Attention<'a>) -> Result<Checked<'a>> {
    let s = &a.shape;
    let (hq, hkv, d) = (s.n_heads, s.n_kv_heads, s.head_dim);
    let nq = s.n_queries();
    let what = format!(
        "{hq} query heads / {hkv} kv heads, head_dim {d}, {nq} queries, prefix {}/{}, suffix {}/{}",
        s.prefix_valid, s.prefix_len, s.suffix_valid, s.suffix_len
    );
    if !HEAD_DIMS.contains(&d) {
        return Err(Error::launch(
            KERNEL,
            format!("head_dim {d} has no variant; supported: {HEAD_DIMS:?}"),
        ));
    }
    if hq == 0 || hkv == 0 || !hq.is_multiple_of(hkv) {
        return Err(Error::launch(
            KERNEL,
            format!("{hkv} kv heads must divide {hq} query heads (both non-zero)"),
        ));
    }
    if nq == 0 {
        return Err(Error::launch(KERNEL, format!("no queries ({what})")));
    }
    if s.block_len == 0 {
        return Err(Error::launch(KERNEL, "block_len must be at least 1"));
    }
    if s.suffix_head > s.suffix_len {
        return Err(Error::launch(
            KERNEL,
            format!(
                "suffix_head {} exceeds the {} suffix tokens ({what})",
                s.suffix_head, s.suffix_len
            ),
        ));
    }
    if s.prefix_valid > s.prefix_len || s.suffix_valid > s.suffix_len {
        return Err(Error::launch(
            KERNEL,
            format!("valid counts exceed lengths ({what})"),
        ));
    }
    if !s.scale.is_finite() {
        return Err(Error::launch(
            KERNEL,
            format!("scale {} is not finite", s.scale),
        ));
    }
    // Block ids and key counts must stay within u32 in the shader.
    to_u32(
        "suffix_block_base + suffix_len",
        s.suffix_block_base.saturating_add(s.suffix_len),
    )?;
    to_u32(
        "prefix_len + suffix_len",
        s.prefix_len.saturating_add(s.suffix_len),
    )?;

    let (q_off4, q_stride4) = check_view("q", &a.q, nq, hq * d)?;
    let kv_width = hkv * d;
    let prefix_k = operand("prefix_k", a.prefix_k, s.prefix_len > 0)?;
    let prefix_v = operand("prefix_v", a.prefix_v, s.prefix_len > 0)?;
    let suffix_keys = s.suffix_len > 0 && s.suffix_keys != SuffixKeys::None;
    let suffix_k = operand("suffix_k", a.suffix_k, suffix_keys)?;
    let suffix_v = operand("suffix_v", a.suffix_v, suffix_keys)?;
    let view = |what: &str, v: &Option<View>, rows: usize| match v {
        Some(v) => check_view(what, v, rows, kv_width),
        None => Ok((0, 0)),
    };
    let (pk_off4, pk_stride4) = view("prefix_k", &prefix_k, s.prefix_len)?;
    let (pv_off4, pv_stride4) = view("prefix_v", &prefix_v, s.prefix_len)?;
    let (sk_off4, sk_stride4) = view("suffix_k", &suffix_k, s.suffix_len)?;
    let (sv_off4, sv_stride4) = view("suffix_v", &suffix_v, s.suffix_len)?;
    expect_f32(KERNEL, "out", a.out, &[nq, hq * d])?;
    let inputs = [Some(a.q), prefix_k, prefix_v, suffix_k, suffix_v];
    if inputs
        .iter()
        .flatten()
        .any(|v| *v.tensor.buffer == *a.out.buffer)
    {
        return Err(Error::launch(
            KERNEL,
            "out must not share a buffer with an input",
        ));
    }
    Ok(Checked {
        prefix_k,
        prefix_v,
        suffix_k,
        suffix_v,
        suffix_keys,
        views: [
            (q_off4, q_stride4),
            (pk_off4, pk_stride4),
            (pv_off4, pv_stride4),
            (sk_off4, sk_stride4),
            (sv_off4, sv_stride4),
        ],
    })
}

/// What the device's tuning selects for `s`: the path, and the fused kernel's tiling, subgroup
/// size and workgroups per kv head.
struct Selection {
    path: Path,
    tiling: Tiling,
    sg: Option<u32>,
    tiles: usize,
}

/// One workgroup per kv head and per WG·R (query, query head) slots of its group.
fn select(gpu: &Gpu, s: &AttentionShape) -> Selection {
    let (hq, hkv, d) = (s.n_heads, s.n_kv_heads, s.head_dim);
    let nq = s.n_queries();
    let tuning = gpu.tuning().attention;
    let limit = gpu.caps().max_workgroup_storage;
    let slots = nq * (hq / hkv);
    let sg = sg_size(gpu, d);
    // The subgroup-shared variant has no tiles: its key loop's stride is the default budget's
    // tile length whatever the device, the variant `variants()` validates.
    let budget = match sg {
        Some(_) => DEFAULT_BUDGET,
        None => tile_budget(tuning.workgroup_bytes.map_or(limit, |cap| cap.min(limit))),
    };
    let tiling = Tiling::of(
        d,
        budget,
        tuning
            .slots
            .map(usize::from)
            .unwrap_or_else(|| slots_per_lane(slots, sg.is_some())),
    );
    let tiles = slots.div_ceil(tiling.slots_per_workgroup());
    Selection {
        path: choose_path(gpu),
        tiling,
        sg,
        tiles,
    }
}

/// Validates `a`, selects the path and tiling from the device's tuning, and builds the dispatch
/// (the GEMM-shaped passes fall back to the fused kernel where their textures would not fit).
pub fn attention(gpu: &Gpu, a: &Attention) -> Result<Dispatch> {
    let s = &a.shape;
    let (hq, hkv, d) = (s.n_heads, s.n_kv_heads, s.head_dim);
    let nq = s.n_queries();
    let kv_width = hkv * d;
    let c = validate(a)?;
    let Selection {
        path,
        tiling,
        sg,
        tiles,
    } = select(gpu, s);
    let Checked {
        prefix_k,
        prefix_v,
        suffix_k,
        suffix_v,
        suffix_keys,
        views,
    } = c;
    let [(q_off4, q_stride4), (pk_off4, pk_stride4), (pv_off4, pv_stride4), (sk_off4, sk_stride4), (sv_off4, sv_stride4)] =
        views;
    let flags = Flag::TailBlock1.bit(s.prefix_tail_block1)
        | Flag::OwnBlock.bit(s.suffix_keys == SuffixKeys::OwnBlock)
        | Flag::DropSuffixKeys.bit(s.suffix_keys == SuffixKeys::None)
        | Flag::QueriesArePrefix.bit(s.queries_are_prefix);
    let params = Params {
        n_heads: hq as u32,
        group: (hq / hkv) as u32,
        n_queries: nq as u32,
        tiles: to_u32("workgroups per kv head", tiles)?,
        prefix_len: s.prefix_len as u32,
        prefix_valid: s.prefix_valid as u32,
        suffix_valid: s.suffix_valid as u32,
        // i / L is the same for every L ≥ suffix_len; clamping keeps the shader's
        // `suffix_valid + block_len` from overflowing.
        block_len: s.block_len.min(s.suffix_len.max(1)) as u32,
        suffix_block_base: s.suffix_block_base as u32,
        flags,
        scale: s.scale,
        out_stride4: (hq * d / 4) as u32,
        q_off4,
        q_stride4,
        pk_off4,
        pk_stride4,
        pv_off4,
        pv_stride4,
        sk_off4,
        sk_stride4,
        sv_off4,
        sv_stride4,
        n_kv_heads: hkv as u32,
        suffix_head: s.suffix_head as u32,
    };
    fn bind<'a>(v: &Option<View<'a>>) -> Bind<'a> {
        v.map_or(Bind::Dummy, |v| Bind::Tensor(v.tensor))
    }
    // Per visible (query, key, head): a QK dot and a PV update. K/V are counted once per
    // kv head (every workgroup of it reads them again, but the tiles are shared), Q and out once.
    let pairs: usize = (0..nq)
        .map(|r| {
            let (a, b) = s.visible(r);
            a + b.len()
        })
        .sum();
    let kv_rows = s.prefix_valid + if suffix_keys { s.suffix_valid } else { 0 };
    let work = Work {
        flops: 4.0 * (pairs * hq * d) as f64,
        bytes: 4.0 * (2 * nq * hq * d + 2 * kv_rows * kv_width) as f64,
    };
    let gemm = match path {
        Path::Gemm => gemm::dispatch(gpu, a, suffix_keys, &params, work)?,
        Path::Fused => None,
    };
    if let Some(d) = gemm {
        return Ok(d);
    }
    let mut disp = build(
        gpu,
        KERNEL,
        gpu.pipeline(&spec(tiling, d, sg))?,
        LAYOUT,
        &params,
        &[
            Bind::Tensor(a.q.tensor),
            bind(&prefix_k),
            bind(&prefix_v),
            bind(&suffix_k),
            bind(&suffix_v),
            Bind::Tensor(a.out),
        ],
        grid(KERNEL, gpu, (hkv * tiles) as u64)?,
    )?;
    disp.label = format!(
        "attention[{} {nq}q {hq}/{hkv}h d{d} P{} S{} L{}]",
        if s.queries_are_prefix {
            "prefix"
        } else {
            "suffix"
        },
        s.prefix_len,
        s.suffix_len,
        s.block_len
    );
    disp.flops = work.flops;
    disp.bytes = work.bytes;
    Ok(disp)
}

/// A launch's counted work, for benchmarks and profiles (the GEMM passes split it over their
/// steps).
#[derive(Clone, Copy)]
struct Work {
    /// FLOPs of the visible (query, key, head) pairs: a QK dot and a PV update each.
    flops: f64,
    bytes: f64,
}

/// How a launch computes attention.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Path {
    /// One fused flash-style dispatch (online softmax, K/V shared in tiles or subgroups).
    Fused,
    /// Three GEMM-shaped passes over textures (scores, softmax, P·V) after staging Q, K and V:
    /// CPU adapters, where it runs at several times the fused kernel's rate (docs/kernels.md).
    Gemm,
}

/// The path for attention launches on `gpu`, as its tuning says
/// ([`crate::gpu::AttentionTuning::path`]): by default the GEMM-shaped passes on CPU adapters,
/// where they were 1.5–10.6× faster than the fused kernel at every SmolVLA, π0.5 and SigLIP shape
/// of the kernel bench (docs/kernels.md), including the expert's 40-query ones; the fused kernel
/// on GPUs and in the browser. The GEMM passes need textures within the adapter's limits (the
/// score texture is `heads × keys / 4` texels wide) and fall back to the fused kernel where they
/// would pass them.
pub fn choose_path(gpu: &Gpu) -> Path {
    match gpu.tuning().attention.path {
        crate::gpu::AttentionPath::Gemm => Path::Gemm,
        crate::gpu::AttentionPath::Fused => Path::Fused,
    }
}

/// CPU twin: the mask straight from [`AttentionShape::allowed`], a plain (not online) softmax in
/// f64. `out` is `[n_queries, n_heads · head_dim]`; a query that sees no key gets zeros.
pub fn attention_ref(a: &AttentionCpu, out: &mut [f32]) {
    let s = &a.shape;
    let (hq, d) = (s.n_heads, s.head_dim);
    let group = hq / s.n_kv_heads;
    let kv = |g: usize| -> (&ViewCpu, &ViewCpu, usize) {
        if g < s.prefix_len {
            let k = a.prefix_k.as_ref().expect("prefix_k");
            let v = a.prefix_v.as_ref().expect("prefix_v");
            (k, v, g)
        } else {
            let k = a.suffix_k.as_ref().expect("suffix_k");
            let v = a.suffix_v.as_ref().expect("suffix_v");
            (k, v, g - s.prefix_len)
        }
    };
    for r in 0..s.n_queries() {
        let keys: Vec<usize> = (0..s.n_keys()).filter(|&k| s.allowed(r, k)).collect();
        for h in 0..hq {
            let o = &mut out[(r * hq + h) * d..(r * hq + h + 1) * d];
            o.fill(0.0);
            if keys.is_empty() {
                continue;
            }
            let qh = a.q.head(r, h, d);
            let scores: Vec<f64> = keys
                .iter()
                .map(|&g| {
                    let (k, _, row) = kv(g);
                    let kh = k.head(row, h / group, d);
                    let dot: f64 = qh.iter().zip(kh).map(|(&x, &y)| x as f64 * y as f64).sum();
                    dot * s.scale as f64
                })
                .collect();
            let max = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let weights: Vec<f64> = scores.iter().map(|&x| (x - max).exp()).collect();
            let sum: f64 = weights.iter().sum();
            let mut acc = vec![0f64; d];
            for (&g, &w) in keys.iter().zip(&weights) {
                let (_, v, row) = kv(g);
                for (a, &x) in acc.iter_mut().zip(v.head(row, h / group, d)) {
                    *a += w * x as f64;
                }
            }
            for (o, a) in o.iter_mut().zip(acc) {
                *o = (a / sum) as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every variant fits its device's workgroup memory (32 KiB, and WebGPU's guaranteed 16 KiB)
    /// and splits its head dim into equal chunks of at most 32 vec4s.
    #[test]
    fn tilings_fit_workgroup_memory() {
        for (&d, limit) in HEAD_DIMS
            .iter()
            .flat_map(|d| [(d, 32 * 1024), (d, 16 * 1024)])
        {
            let t = Tiling::of(d, tile_budget(limit), 4);
            assert!(
                t.workgroup_bytes(d) <= limit as usize,
                "head_dim {d}, {limit} B: {t:?}"
            );
            assert!(
                t.keys >= 4 && t.slots >= 1,
                "head_dim {d}, {limit} B: {t:?}"
            );
            assert!(
                (d / 4).is_multiple_of(t.chunks) && d / 4 / t.chunks <= 32,
                "head_dim {d}: {t:?}"
            );
        }
    }

    /// The slot counts the doc of `slots_per_lane` quotes.
    #[test]
    fn slots_per_lane_follows_the_occupancy_model() {
        for (n, r) in [
            (1, 1),
            (16, 1),
            (80, 4),
            (120, 4),
            (150, 2),
            (320, 4),
            (3000, 4),
        ] {
            assert_eq!(slots_per_lane(n, false), r, "{n} slots");
            assert_eq!(slots_per_lane(n, true), 1, "{n} slots");
        }
    }

    /// The shader's closed-form key ranges agree with the mask definition on every flag mix.
    #[test]
    fn visible_ranges_match_the_mask() {
        let keys = [
            SuffixKeys::UpToOwnBlock,
            SuffixKeys::OwnBlock,
            SuffixKeys::None,
        ];
        for (bits, suffix_keys) in (0..4u32).flat_map(|b| keys.map(|k| (b, k))) {
            for (p, pv, sl, sv, l, base, head) in [
                (5, 5, 7, 7, 3, 1, 0),
                (5, 3, 7, 4, 1, 0, 0),
                (1, 1, 6, 6, 6, 2, 0),
                (0, 0, 9, 8, 4, 1, 0),
                (4, 0, 0, 0, 1, 1, 0),
                (3, 3, 12, 10, 4, 2, 0),
                // A head block (LingBot's state token first in the suffix), padded and not.
                (5, 5, 7, 7, 6, 1, 1),
                (5, 4, 9, 6, 4, 2, 1),
                (2, 2, 10, 10, 3, 1, 2),
                (3, 3, 5, 1, 2, 1, 2),
                (0, 0, 6, 6, 5, 1, 1),
            ] {
                let s = AttentionShape {
                    n_heads: 1,
                    n_kv_heads: 1,
                    head_dim: 8,
                    prefix_len: p,
                    prefix_valid: pv,
                    suffix_len: sl,
                    suffix_valid: sv,
                    block_len: l,
                    suffix_block_base: base,
                    prefix_tail_block1: bits & 1 != 0,
                    suffix_head: head,
                    suffix_keys,
                    queries_are_prefix: bits & 2 != 0,
                    scale: 1.0,
                };
                for r in 0..s.n_queries() {
                    let (a, b) = s.visible(r);
                    let want: Vec<usize> = (0..s.n_keys()).filter(|&k| s.allowed(r, k)).collect();
                    let got: Vec<usize> = (0..a).chain(b.start + p..b.end + p).collect();
                    assert_eq!(got, want, "{s:?} query {r}");
                }
            }
        }
    }
}
