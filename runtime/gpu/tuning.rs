//! One [`Tuning`] per device: which variant each kernel family runs, and with which parameters.
//!
//! The launchers never ask what kind of adapter they are on. They read the device's `Tuning`,
//! then keep only what the device can run (a capability filter: subgroups of one fixed size,
//! workgroup memory, texture size), and encode. Where the tuning comes from:
//! - [`Tuning::defaults`]: deterministic defaults from the adapter's type, the choices measured
//!   on lavapipe so far (docs/kernels.md) for CPU adapters and the untuned GPU variants elsewhere;
//! - the `FLASHVLA_*` A/B knobs on top ([`Tuning::with_knobs`]), which can switch a variant on as
//!   well as off;
//! - [`crate::gpu::Gpu::set_tuning`], for a tuner that measured the candidates on this device.

use super::options::KernelKnobs;
use super::tensor::WeightStorage;
use super::Caps;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// When a device's tuning is measured (`FLASHVLA_TUNE`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum TuneMode {
    /// The deterministic defaults (plus knobs); the cache is neither read nor written. What the
    /// tests use, so their variants do not depend on a machine's history.
    Off,
    /// The cached tuning; on a miss (none, corrupt or stale), measure within the default budget
    /// and cache it.
    #[default]
    Cached,
    /// Measure again and replace the cache.
    Full,
}

impl TuneMode {
    /// `off`, `cached` or `full`.
    pub fn parse(s: &str) -> Result<TuneMode> {
        match s {
            "off" => Ok(TuneMode::Off),
            "cached" => Ok(TuneMode::Cached),
            "full" => Ok(TuneMode::Full),
            other => Err(Error::Device(format!(
                "FLASHVLA_TUNE={other:?}: expected off, cached or full"
            ))),
        }
    }
}

/// The linear family's variant for few rows (M ≤ `kernels::linear::SMALL_M_ROWS`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FewRows {
    /// `small_m`: the K loop split across lanes, each weight read once, a workgroup-memory
    /// reduction.
    SmallM,
    /// `tiled`, as for many rows.
    Tiled,
}

/// Rows per block of the tiled GEMM.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BlockRows {
    /// This many rows (1–16) at every M.
    Fixed(u8),
    /// One of 4, 8, 9, 10 per M by the gather model (`kernels::linear::cpu_tile_rows`) where x
    /// is subgroup-shared, else 4: taller blocks amortise weight loads that cost as much as
    /// their multiply-adds.
    GatherModel,
}

/// The output tile of `gemm_shared`: BM × BN outputs per workgroup, TM × TN per invocation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SharedTile {
    /// 32 × 32, 4 × 4 per invocation: 64 invocations, 4 KiB of workgroup memory.
    T32x32,
    /// 64 × 64, 4 × 4 per invocation: 256 invocations, 12 KiB.
    T64x64,
    /// 128 × 64, 8 × 4 per invocation: 256 invocations, 16 KiB.
    T128x64,
}

impl SharedTile {
    /// Every tile shape, smallest first.
    pub const ALL: [SharedTile; 3] = [SharedTile::T32x32, SharedTile::T64x64, SharedTile::T128x64];

    /// `[BM, BN, TM, TN]`.
    pub fn dims(self) -> [u32; 4] {
        match self {
            SharedTile::T32x32 => [32, 32, 4, 4],
            SharedTile::T64x64 => [64, 64, 4, 4],
            SharedTile::T128x64 => [128, 64, 8, 4],
        }
    }

    /// Invocations per workgroup.
    pub fn invocations(self) -> u32 {
        let [bm, bn, tm, tn] = self.dims();
        (bm / tm) * (bn / tn)
    }

    /// Workgroup memory: an x tile of BM × 16 and a W tile of 2·BN × 16 f32 (gate and up rows).
    pub fn workgroup_bytes(self) -> u32 {
        let [bm, bn, ..] = self.dims();
        (bm + 2 * bn) * 16 * 4
    }

    /// Whether a device with `caps` can run it.
    pub fn fits(self, caps: &Caps) -> bool {
        self.invocations() <= caps.max_invocations
            && self.workgroup_bytes() <= caps.max_workgroup_storage
    }

    /// `32x32`, `64x64`, `128x64`.
    pub fn name(self) -> &'static str {
        match self {
            SharedTile::T32x32 => "32x32",
            SharedTile::T64x64 => "64x64",
            SharedTile::T128x64 => "128x64",
        }
    }
}

/// The linear family's variant for many rows (M > `kernels::linear::SKINNY_ROWS`: prefill, vision).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ManyRows {
    /// `tiled`: register blocks, no workgroup memory, no barriers.
    Blocked,
    /// `gemm_shared` with this tile.
    Shared(SharedTile),
    /// `coop`: 8×8 f32 cooperative matrices (only where the device offers them; GLU epilogues
    /// run `gemm_shared` 64×64).
    Coop,
}

impl ManyRows {
    /// `tiled`, `gemm_shared 64x64`, `coop`.
    pub fn name(self) -> String {
        match self {
            ManyRows::Blocked => "tiled".into(),
            ManyRows::Shared(t) => format!("gemm_shared {}", t.name()),
            ManyRows::Coop => "coop".into(),
        }
    }
}

/// The linear family's variant for a tick's rows (`SMALL_M_ROWS` < M ≤ `SKINNY_ROWS`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MidRows {
    /// `tiled`.
    Blocked,
    /// `skinny`: each weight read once, K split into this many slices (1, 2 or 4).
    Skinny {
        /// Slices of K; with more than one, `skinny_reduce` adds them up.
        splits: u8,
    },
}

impl MidRows {
    /// `tiled`, `skinny split-K 2`.
    pub fn name(self) -> String {
        match self {
            MidRows::Blocked => "tiled".into(),
            MidRows::Skinny { splits } => format!("skinny split-K {splits}"),
        }
    }
}

/// The linear family (`kernels::linear`, `shaders/linear.wgsl`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct LinearTuning {
    /// What runs at M ≤ 8.
    pub few_rows: FewRows,
    /// What runs at 8 < M ≤ 64.
    pub mid_rows: MidRows,
    /// What runs at M > 64.
    pub many_rows: ManyRows,
    /// The tiled GEMM's block height.
    pub rows: BlockRows,
    /// The tiled GEMM shares x across a subgroup by shuffles (where subgroups have one fixed
    /// size that divides 16).
    pub shared_x: bool,
    /// With texture weights, the tiled GEMM stages x in a texture first (`pack_x`).
    pub stage_x: bool,
    /// The tiled GEMM's epilogue works 4 columns at a time where N allows.
    pub out4: bool,
    /// 8-block column strips where a 16-block strip's weights would leave a CPU core's cache
    /// (long K; only where subgroups are at most 8 wide).
    pub cache_strips: bool,
}

/// How attention is computed (`kernels::attention`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AttentionPath {
    /// One fused flash-style dispatch (online softmax).
    Fused,
    /// Three GEMM-shaped passes over staged textures (scores, softmax, P·V).
    Gemm,
}

/// How the fused attention kernel shares K/V within a GQA group.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KvSharing {
    /// K/V tiles in workgroup memory.
    Tiles,
    /// Each lane loads 1/SG of a row and `subgroupShuffle` hands it round (head dim ≤ 64, a
    /// fixed subgroup size); tiles elsewhere.
    Shuffle,
}

/// The attention family.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct AttentionTuning {
    /// Fused or GEMM-shaped (the GEMM passes fall back to the fused kernel where the score
    /// texture would pass the device's texture size).
    pub path: AttentionPath,
    /// The fused kernel's K/V sharing.
    pub kv: KvSharing,
    /// Query slots per lane of the fused kernel (1, 2 or 4; `None`: the occupancy model).
    pub slots: Option<u8>,
    /// A cap on the workgroup memory the fused kernel's tiles take (bytes; `None`: the
    /// device's).
    pub workgroup_bytes: Option<u32>,
}

/// How a norm reduces a row (`kernels::norm`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NormVariant {
    /// A 64-lane workgroup tree per row.
    WorkgroupTree,
    /// One subgroup per row, `subgroupAdd` and no barriers (a fixed subgroup size); the tree
    /// elsewhere.
    SubgroupRow,
}

/// The norm family.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct NormTuning {
    /// The row reduction.
    pub variant: NormVariant,
}

/// Every kernel family's choice on one device. Small and `Copy`: a launcher takes a copy.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Tuning {
    /// Where `Gpu::upload_weight` puts weight matrices.
    pub weights: WeightStorage,
    /// The linear family.
    pub linear: LinearTuning,
    /// The attention family.
    pub attention: AttentionTuning,
    /// The norm family.
    pub norm: NormTuning,
}

impl Tuning {
    /// The deterministic defaults. CPU adapters (lavapipe, SwiftShader, WARP) get the variants
    /// measured fastest on lavapipe: texture weights (not on GL), `tiled` at every M with the
    /// gather model's block heights, shared x, cache-sized strips, GEMM-shaped attention with
    /// shuffled K/V, a subgroup per norm row. GPUs get the variants written for them, untuned:
    /// buffer weights, `small_m` for few rows, `skinny` with two K slices for a tick's rows,
    /// `gemm_shared` 64×64 for many rows (4-row `tiled` where it does not fit), fused attention
    /// over workgroup-memory tiles, the workgroup tree.
    pub fn defaults(caps: &Caps, backend: wgpu::Backend) -> Tuning {
        let cpu = caps.is_cpu;
        Tuning {
            weights: if cpu && backend != wgpu::Backend::Gl {
                WeightStorage::Texture
            } else {
                WeightStorage::Buffer
            },
            linear: LinearTuning {
                few_rows: if cpu { FewRows::Tiled } else { FewRows::SmallM },
                mid_rows: if cpu {
                    MidRows::Blocked
                } else {
                    MidRows::Skinny { splits: 2 }
                },
                many_rows: if cpu || !SharedTile::T64x64.fits(caps) {
                    ManyRows::Blocked
                } else {
                    ManyRows::Shared(SharedTile::T64x64)
                },
                rows: if cpu {
                    BlockRows::GatherModel
                } else {
                    BlockRows::Fixed(4)
                },
                shared_x: cpu,
                stage_x: true,
                out4: true,
                cache_strips: cpu,
            },
            attention: AttentionTuning {
                path: if cpu {
                    AttentionPath::Gemm
                } else {
                    AttentionPath::Fused
                },
                kv: if cpu {
                    KvSharing::Shuffle
                } else {
                    KvSharing::Tiles
                },
                slots: None,
                workgroup_bytes: None,
            },
            norm: NormTuning {
                variant: if cpu {
                    NormVariant::SubgroupRow
                } else {
                    NormVariant::WorkgroupTree
                },
            },
        }
    }

    /// This tuning with the A/B knobs applied (`FLASHVLA_LINEAR_*`, `FLASHVLA_ATTENTION_*`,
    /// `FLASHVLA_WEIGHTS`): each set knob replaces its field; an unset one keeps it.
    pub fn with_knobs(mut self, k: &KernelKnobs, weights: Option<WeightStorage>) -> Tuning {
        if let Some(w) = weights {
            self.weights = w;
        }
        let l = &mut self.linear;
        if let Some(r) = k.linear_rows {
            l.rows = BlockRows::Fixed(r.clamp(1, 16) as u8);
        }
        if let Some(on) = k.linear_sgx {
            l.shared_x = on;
        }
        if let Some(on) = k.linear_out4 {
            l.out4 = on;
        }
        if let Some(on) = k.linear_x_staging {
            l.stage_x = on;
        }
        let a = &mut self.attention;
        if let Some(on) = k.attention_gemm {
            a.path = if on {
                AttentionPath::Gemm
            } else {
                AttentionPath::Fused
            };
        }
        if let Some(on) = k.attention_sg {
            a.kv = if on {
                KvSharing::Shuffle
            } else {
                KvSharing::Tiles
            };
        }
        if let Some(s) = k.attention_slots {
            a.slots = Some(s as u8);
        }
        if let Some(b) = k.attention_workgroup_bytes {
            a.workgroup_bytes = Some(b);
        }
        self
    }

    /// One line per family, for `flashvla info`, `bench` and the step plan.
    pub fn describe(&self) -> String {
        let l = &self.linear;
        let a = &self.attention;
        let rows = match l.rows {
            BlockRows::Fixed(r) => format!("{r}-row blocks"),
            BlockRows::GatherModel => "gather-model blocks".into(),
        };
        let on = |b: bool, s: &str| if b { format!(", {s}") } else { String::new() };
        format!(
            "weights {}; linear: few rows {}, tick rows {}, many rows {}, tiled {rows}{}{}{}{}; \
             attention: {}{}{}; norm: {}",
            self.weights.name(),
            match l.few_rows {
                FewRows::SmallM => "small_m",
                FewRows::Tiled => "tiled",
            },
            l.mid_rows.name(),
            l.many_rows.name(),
            on(l.shared_x, "shared x"),
            on(l.stage_x, "x staged with texture weights"),
            on(l.out4, "vec4 epilogue"),
            on(l.cache_strips, "cache-sized strips"),
            match a.path {
                AttentionPath::Fused => "fused",
                AttentionPath::Gemm => "GEMM-shaped passes",
            },
            match a.kv {
                KvSharing::Tiles => ", K/V tiles".to_string(),
                KvSharing::Shuffle => ", K/V shuffled (d <= 64)".to_string(),
            },
            a.slots.map_or(String::new(), |s| format!(", {s} slots")),
            match self.norm.variant {
                NormVariant::WorkgroupTree => "workgroup tree",
                NormVariant::SubgroupRow => "subgroup per row",
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn caps(cpu: bool) -> Caps {
        Caps {
            f16: true,
            subgroup: true,
            timestamp: true,
            subgroup_min_size: 8,
            subgroup_max_size: 8,
            max_storage_binding: 128 << 20,
            max_workgroup_storage: 32 << 10,
            max_invocations: 256,
            max_workgroups_per_dim: 65535,
            min_storage_offset_alignment: 256,
            max_texture_dim: 16384,
            is_cpu: cpu,
            coop_f32_8x8: false,
        }
    }

    #[test]
    fn knobs_replace_fields_both_ways_and_unset_knobs_keep_them() {
        let cpu = Tuning::defaults(&caps(true), wgpu::Backend::Vulkan);
        let gpu = Tuning::defaults(&caps(false), wgpu::Backend::Vulkan);
        assert_eq!(cpu.weights, WeightStorage::Texture);
        assert_eq!(gpu.weights, WeightStorage::Buffer);
        assert_eq!(
            Tuning::defaults(&caps(true), wgpu::Backend::Gl).weights,
            WeightStorage::Buffer
        );
        assert_eq!(cpu.with_knobs(&KernelKnobs::default(), None), cpu);
        // A knob switches a CPU variant on for a GPU, not only off.
        let k = KernelKnobs {
            linear_sgx: Some(true),
            attention_gemm: Some(true),
            attention_slots: Some(2),
            ..KernelKnobs::default()
        };
        let t = gpu.with_knobs(&k, Some(WeightStorage::Texture));
        assert!(t.linear.shared_x);
        assert_eq!(t.attention.path, AttentionPath::Gemm);
        assert_eq!(t.attention.slots, Some(2));
        assert_eq!(t.weights, WeightStorage::Texture);
        let rows = KernelKnobs {
            linear_rows: Some(8),
            linear_sgx: Some(false),
            ..KernelKnobs::default()
        };
        let t = cpu.with_knobs(&rows, None);
        assert_eq!(
            (t.linear.rows, t.linear.shared_x),
            (BlockRows::Fixed(8), false)
        );
        let s = serde_json::to_string(&cpu).unwrap();
        assert_eq!(serde_json::from_str::<Tuning>(&s).unwrap(), cpu);
    }
}
