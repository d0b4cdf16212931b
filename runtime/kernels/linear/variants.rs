//! The linear family's WGSL variants: the preprocessor defines of each entry point, the tiled
//! GEMM's per-row code written out, and the list naga validates.

use super::blocked::SGX_SIZES;
use super::{Epilogue, Problem, XReads, LAYOUT, LAYOUT_PACK, LAYOUT_TEX, LAYOUT_TEX_X};
use super::{LAYOUT_SPLIT, LAYOUT_TEX_SPLIT, SKINNY_ROWS};
use crate::gpu::{DType, ShaderFamily, ShaderSpec, SharedTile};

pub(super) fn pack_spec(vec4_x: bool) -> ShaderSpec {
    let mut defines = vec![("PACK_X", "1".to_string())];
    if vec4_x {
        defines.push(("VEC4_X", "1".into()));
    }
    ShaderSpec {
        defines,
        consts: Epilogue::consts(),
        ..ShaderSpec::new(ShaderFamily::Linear, "pack_x", LAYOUT_PACK)
    }
}

/// The shape of `tiled`'s per-invocation block: `rows` x rows against two groups of 4 weight
/// rows; `up_aligned` when a GLU's up half starts on a multiple of 4 rows, so each group's rows
/// share a texture line (see linear.wgsl's `w_group`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Tiling {
    pub rows: usize,
    pub up_aligned: bool,
    /// The epilogue reads and writes 4 columns at a time (N, and the level table's stride and
    /// column offset, multiples of 4).
    pub out4: bool,
}

impl Tiling {
    /// The row-count-dependent text of `tiled` (fields, loads, multiply-adds and stores written
    /// out per row, like the FMA probe's loop body): hand-written code, not private arrays,
    /// because CPU adapters turn dynamically indexed private arrays into memory.
    fn text(self) -> Vec<(&'static str, String)> {
        let rows = 0..self.rows;
        let lines =
            |f: &dyn Fn(usize) -> String| rows.clone().map(f).collect::<Vec<_>>().join("\n");
        let xs = rows
            .clone()
            .map(|i| format!("x{i}[0], x{i}[1]"))
            .collect::<Vec<_>>()
            .join(", ");
        vec![
            ("ROWS", self.rows.to_string()),
            ("UP_ALIGNED", self.up_aligned.to_string()),
            ("OUT4", u8::from(self.out4).to_string()),
            ("TILE_ROWS", lines(&|i| format!("    r{i}: u32,"))),
            (
                "ACC_FIELDS",
                lines(&|i| format!("    a{i}: vec4<f32>,\n    b{i}: vec4<f32>,")),
            ),
            (
                "X_LOADS",
                lines(&|i| format!("    let x{i} = load_x8(t.r{i}, k8);"))
                    + &format!("\n    let xs = array<vec4<f32>, XV>({xs});"),
            ),
            (
                "MACS_A",
                lines(&|i| {
                    format!(
                        "    o.a{i} = mac8(acc.a{i}, xs[{}], xs[{}], wa0, wa1, wa2, wa3);",
                        2 * i,
                        2 * i + 1
                    )
                }),
            ),
            (
                "MACS_B",
                lines(&|i| {
                    format!(
                        "    o.b{i} = mac8(acc.b{i}, xs[{}], xs[{}], wb0, wb1, wb2, wb3);",
                        2 * i,
                        2 * i + 1
                    )
                }),
            ),
            (
                "ROW_SETUP",
                lines(&|i| format!("    t.r{i} = min(row0 + {i}u, p.m - 1u);")),
            ),
            (
                "STORES",
                lines(&|i| format!("    store_row(row0 + {i}u, col0, acc.a{i}, acc.b{i});")),
            ),
        ]
    }
}

/// The `Tiling` small_m's specs carry: it shares the source file, not the block.
pub(super) const SMALL_M_TILING: Tiling = Tiling {
    rows: 4,
    up_aligned: true,
    out4: false,
};

pub(super) fn spec(
    entry: &'static str,
    wdtype: DType,
    texture: bool,
    x: XReads,
    epi: Epilogue,
    sgx: Option<u32>,
    tiling: Tiling,
) -> ShaderSpec {
    let wdef = match wdtype {
        DType::F16 => "W_F16",
        DType::Bf16 => "W_BF16",
        _ => "W_F32",
    };
    let mut defines = vec![(wdef, "1".to_string()), ("EPI", epi.code().to_string())];
    if texture {
        defines.push(("W_TEX", "1".into()));
        if wdtype != DType::F32 {
            defines.push(("RAW16", "1".into()));
        }
    }
    if x.vec4 {
        defines.push(("VEC4_X", "1".into()));
    }
    if x.x8 {
        defines.push(("X8", "1".into()));
    }
    if x.tex {
        defines.push(("X_TEX", "1".into()));
    }
    defines.extend(tiling.text());
    if let Some(sg) = sgx {
        defines.push(("SGX", "1".into()));
        defines.push(("SG", sg.to_string()));
    }
    let layout = match (texture, x.tex) {
        (true, true) => LAYOUT_TEX_X,
        (true, false) => LAYOUT_TEX,
        _ => LAYOUT,
    };
    ShaderSpec {
        defines,
        consts: Epilogue::consts(),
        ..ShaderSpec::new(ShaderFamily::Linear, entry, layout)
    }
}

/// `gemm_shared`'s defines for `tile`: one place for the launcher and the naga list.
pub(super) fn shared_defines(tile: SharedTile) -> Vec<(&'static str, String)> {
    let [bm, bn, tm, tn] = tile.dims();
    vec![
        ("GEMM_SHARED", "1".into()),
        ("BM", bm.to_string()),
        ("BN", bn.to_string()),
        ("TM", tm.to_string()),
        ("TN", tn.to_string()),
    ]
}

/// Row capacity of a `skinny` pipeline for `m` rows: the next multiple of 8 (its per-lane sums
/// are unrolled to this many rows).
pub(super) fn skinny_capacity(m: usize) -> usize {
    m.div_ceil(8).clamp(1, SKINNY_ROWS / 8) * 8
}

/// `skinny`'s (and `skinny_reduce`'s) defines: `rows` of row capacity, lanes reduced by
/// subgroup shuffles (`sg`) or in workgroup memory, split-K partial sums (`split`).
pub(super) fn skinny_defines(rows: usize, sg: bool, split: bool) -> Vec<(&'static str, String)> {
    let mut d = vec![("SKINNY", "1".to_string()), ("MAXR", rows.to_string())];
    if sg {
        d.push(("SG_REDUCE", "1".into()));
    }
    if split {
        d.push(("SPLIT", "1".into()));
    }
    d
}

/// `coop`'s defines.
pub(super) fn coop_defines() -> Vec<(&'static str, String)> {
    vec![("COOP", "1".into())]
}

/// A GPU-class entry point (`gemm_shared`, `skinny`, `skinny_reduce`, `coop`) with its own
/// `defines`: x from its buffer, the scalar epilogue, and with `split` the partial-sum binding.
fn gpu_class_spec_of(
    entry: &'static str,
    wdtype: DType,
    texture: bool,
    vec4_x: bool,
    epi: Epilogue,
    defines: Vec<(&'static str, String)>,
    split: bool,
) -> ShaderSpec {
    let x = XReads {
        vec4: vec4_x,
        x8: false,
        tex: false,
    };
    let mut s = spec(entry, wdtype, texture, x, epi, None, SMALL_M_TILING);
    s.defines.extend(defines);
    if split {
        s.layout = if texture {
            LAYOUT_TEX_SPLIT
        } else {
            LAYOUT_SPLIT
        };
    }
    s
}

/// [`gpu_class_spec_of`] for a validated problem.
pub(super) fn gpu_class_spec(
    entry: &'static str,
    p: &Problem,
    defines: Vec<(&'static str, String)>,
    split: bool,
) -> ShaderSpec {
    gpu_class_spec_of(
        entry,
        p.a.w.dtype,
        p.a.w.texture.is_some(),
        p.vec4_x,
        p.a.epilogue,
        defines,
        split,
    )
}

/// The GPU-class variants for naga: every tile, both skinny reductions with and without
/// split-K at the smallest and largest row capacity, `coop`; each dtype, storage and x read,
/// for a plain, a GLU and a gated epilogue.
fn gpu_class_variants() -> Vec<ShaderSpec> {
    let mut v = Vec::new();
    for dt in [DType::F32, DType::F16, DType::Bf16] {
        for texture in [false, true] {
            for vec4_x in [false, true] {
                for epi in [Epilogue::None, Epilogue::SwiGlu, Epilogue::GatedResidual] {
                    let mut push = |entry, defines: Vec<(&'static str, String)>, split| {
                        v.push(gpu_class_spec_of(
                            entry, dt, texture, vec4_x, epi, defines, split,
                        ))
                    };
                    for t in SharedTile::ALL {
                        push("gemm_shared", shared_defines(t), false);
                    }
                    for rows in [skinny_capacity(1), skinny_capacity(64)] {
                        for sg in [false, true] {
                            for split in [false, true] {
                                if split {
                                    push("skinny_reduce", skinny_defines(rows, sg, true), true);
                                }
                                push("skinny", skinny_defines(rows, sg, split), split);
                            }
                        }
                    }
                    if !epi.is_glu() {
                        push("coop", coop_defines(), false);
                    }
                }
            }
        }
    }
    v
}

/// All WGSL variants this launcher can request (for naga validation).
pub fn variants() -> Vec<ShaderSpec> {
    let mut v = Vec::new();
    let reads = [
        XReads {
            vec4: false,
            x8: false,
            tex: false,
        },
        XReads {
            vec4: true,
            x8: false,
            tex: false,
        },
        XReads {
            vec4: true,
            x8: true,
            tex: false,
        },
    ];
    let staged = XReads {
        vec4: true,
        x8: true,
        tex: true,
    };
    // Tiled: every block height tile_rows picks (4 everywhere, 8–10 with subgroup-shared x on
    // CPU adapters); for GLU both alignments of the up half.
    for rows in [4, 8, 9, 10] {
        for dt in [DType::F32, DType::F16, DType::Bf16] {
            for epi in Epilogue::ALL {
                let alignments: &[bool] = if epi.is_glu() {
                    &[true, false]
                } else {
                    &[true]
                };
                for (&up_aligned, out4) in alignments.iter().flat_map(|a| [(a, true), (a, false)]) {
                    let tiling = Tiling {
                        rows,
                        up_aligned,
                        out4,
                    };
                    for sg in SGX_SIZES {
                        v.push(spec("tiled", dt, true, staged, epi, Some(sg), tiling));
                    }
                    for texture in [false, true] {
                        for x in reads {
                            if x.vec4 {
                                for sg in SGX_SIZES {
                                    v.push(spec("tiled", dt, texture, x, epi, Some(sg), tiling));
                                }
                            }
                            if rows == 4 {
                                v.push(spec("tiled", dt, texture, x, epi, None, tiling));
                            }
                        }
                    }
                    if rows == 4 {
                        v.push(spec("tiled", dt, true, staged, epi, None, tiling));
                    }
                }
            }
        }
    }
    for dt in [DType::F32, DType::F16, DType::Bf16] {
        for texture in [false, true] {
            for x in reads {
                for epi in Epilogue::ALL {
                    v.push(spec("small_m", dt, texture, x, epi, None, SMALL_M_TILING));
                }
            }
        }
    }
    v.push(pack_spec(false));
    v.push(pack_spec(true));
    v.extend(gpu_class_variants());
    v
}
