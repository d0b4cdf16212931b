//! The fused flash-style kernel ([`super::Path::Fused`]): its tilings, query slots per lane and
//! K/V sharing variants.

use super::Flag;
use crate::gpu::{Access, Gpu, ShaderFamily, ShaderSpec};

pub(super) const LAYOUT: &[Access] = &[
    Access::Uniform,
    Access::Read,      // q
    Access::Read,      // prefix k
    Access::Read,      // prefix v
    Access::Read,      // suffix k
    Access::Read,      // suffix v
    Access::ReadWrite, // out
];

/// Lanes per workgroup (the shader's `@workgroup_size`). With [`Tiling::slots`] slots per lane a
/// workgroup takes 32–128 (query, head) slots: an expert layer's 40–50 queries × a GQA group of 3
/// (SmolVLA) or 8 (π0.5) heads is one to four workgroups per kv head, not mostly idle lanes.
const WORKGROUP: usize = 32;

/// Query slots per lane the launcher chooses from ([`slots_per_lane`]).
pub const SLOTS: [usize; 3] = [4, 2, 1];

/// Query slots per lane for `n` (query, head) slots per kv head, `shared` when K/V rows come
/// through subgroup shuffles.
/// - Shared rows: 1. Their loads are already SG-fold amortised, and more slots only add private
///   arrays (q and the accumulator, R·D4 vec4s each) that spill; measured on lavapipe, R = 1 was
///   1.3–3.6× faster than R = 4 on every SmolVLA shape of the kernel bench.
/// - Tiles: every lane runs all its R slots over the workgroup's keys, live or not, so R = 4 wastes
///   most of the work on a short prefix (16 queries of 5 heads: 16 of 128 slots live) while it
///   amortises the tile loads 4× on full ones (π0.5's d = 256: R = 4 about 2× faster than R = 1).
///   Modelled like the GEMM's block height: the workgroups times (R + 1), the least wins, ties
///   to the larger R. 16 slots → 1, 150 (SmolVLA isolated) → 2, 120 and 320 (streaming) → 4.
///
/// The tuning's [`crate::gpu::AttentionTuning::slots`] overrides it.
pub fn slots_per_lane(n: usize, shared: bool) -> usize {
    if shared {
        return 1;
    }
    SLOTS
        .into_iter()
        .min_by_key(|&r| n.max(1).div_ceil(WORKGROUP * r) * (r + 1))
        .unwrap_or(4)
}

/// Workgroup memory the K and V tiles may take together on a device with `max_workgroup_storage`
/// bytes of it: 24 KiB where it has 32 KiB (lavapipe, desktop GPUs), 12 KiB on the 16 KiB WebGPU
/// guarantees (many browsers and phones); the rest is headroom.
pub fn tile_budget(max_workgroup_storage: u32) -> usize {
    (max_workgroup_storage as usize * 3 / 4).min(24 * 1024)
}

/// The budget of a 32 KiB device, for checks that have no device (naga validation, parameters).
pub(super) const DEFAULT_BUDGET: usize = 24 * 1024;

/// How the shader tiles one head dim (`HEAD_DIM`'s variant).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tiling {
    /// Query slots (query row, query head) per lane: each K/V element read from the tile feeds
    /// this many multiply-adds.
    pub slots: usize,
    /// Keys per K/V tile in workgroup memory.
    pub keys: usize,
    /// Head-dim chunks, so no chunk exceeds 32 vec4s (the loop length lavapipe's NIR still
    /// unrolls into constant private-array indices).
    pub chunks: usize,
}

impl Tiling {
    /// The tiling of `head_dim` within `budget` bytes of workgroup memory ([`tile_budget`]), with
    /// `slots` query slots per lane.
    pub fn of(head_dim: usize, budget: usize, slots: usize) -> Tiling {
        let d4 = head_dim / 4;
        Tiling {
            slots,
            keys: (budget / (2 * 4 * head_dim)).clamp(1, 64),
            chunks: d4.div_ceil(32),
        }
    }
    /// Bytes of workgroup memory the variant declares (K and V tiles).
    pub fn workgroup_bytes(&self, head_dim: usize) -> usize {
        2 * self.keys * head_dim * 4
    }
    /// Query slots per workgroup.
    pub(super) fn slots_per_workgroup(&self) -> usize {
        WORKGROUP * self.slots
    }
}

/// Subgroup sizes the subgroup-shared K/V variant is built for (they divide [`WORKGROUP`]).
pub(super) const SG_SIZES: [u32; 3] = [4, 8, 16];

/// Largest head dim the subgroup-shared K/V variant is used for. Measured on lavapipe (256-bit,
/// subgroup 8) against the tiles: 1.3–1.45× faster at d = 64 (SmolVLA, SigLIP) with 4 slots per
/// lane each, and faster still with 1 ([`slots_per_lane`]); at d = 256 (π0.5) 2–3× slower with 1
/// slot and 0.7–0.8× with 4 (2·64 shuffles per key), and its pipelines took seconds to compile.
/// d = 96–192 was not measured, so it keeps the tiles.
pub(super) const SG_MAX_HEAD_DIM: usize = 64;

/// The subgroup size for the subgroup-shared K/V variant, when the tuning asks for it
/// ([`crate::gpu::KvSharing::Shuffle`], the default on CPU adapters, where every load in a loop
/// is a gather over the SIMD lanes) and the launch can run it: subgroups of one fixed size and a
/// head dim up to [`SG_MAX_HEAD_DIM`]. Elsewhere (GPUs, the browser, which has no subgroups) the
/// K/V tiles in workgroup memory.
pub(super) fn sg_size(gpu: &Gpu, head_dim: usize) -> Option<u32> {
    let c = gpu.caps();
    (gpu.tuning().attention.kv == crate::gpu::KvSharing::Shuffle
        && head_dim <= SG_MAX_HEAD_DIM
        && c.subgroup
        && c.subgroup_min_size == c.subgroup_max_size
        && SG_SIZES.contains(&c.subgroup_min_size))
    .then_some(c.subgroup_min_size)
}

pub(super) fn spec(t: Tiling, head_dim: usize, sg: Option<u32>) -> ShaderSpec {
    let mut defines = vec![
        ("HEAD_DIM", head_dim.to_string()),
        ("NCH", t.chunks.to_string()),
        ("WG", WORKGROUP.to_string()),
        ("R", t.slots.to_string()),
        ("BK", t.keys.to_string()),
    ];
    if let Some(sg) = sg {
        defines.push(("SGKV", "1".into()));
        defines.push(("SG", sg.to_string()));
    }
    ShaderSpec {
        defines,
        consts: Flag::ALL.iter().map(|&(f, n)| (n, f as u32)).collect(),
        ..ShaderSpec::new(ShaderFamily::Attention, "attention", LAYOUT)
    }
}
