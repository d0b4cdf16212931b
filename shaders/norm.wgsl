// Row norms with optional FiLM/adaRMS modulation (kernel family "norm").
//
//   RMSNorm:   x̂ = x · rsqrt(mean(x²) + eps)
//   LayerNorm: x̂ = (x − mean) · rsqrt(var + eps)
//   y = x̂ · g + b, with g = 1 (no weight), w (Llama), or 1 + w (Gemma), b = bias (LayerNorm)
//   modulated: y ← y · (1 + scale[level(m)]) + shift[level(m)]
//
// One workgroup per row; the row is read twice (statistics, then output) and the statistics are
// reduced in workgroup memory, or (SG) by one subgroup's subgroupAdd. Variants: LAYER (LayerNorm), WEIGHT (a WEIGHT_* mode, emitted from Rust),
// BIAS, MODULATE.

struct Params {
    rows: u32,
    d: u32,
    eps: f32,
    n_levels: u32,
    mod_stride: u32,
    scale_offset: u32,
    shift_offset: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> mod_table: array<f32>;
@group(0) @binding(5) var<storage, read> levels: array<u32>;
@group(0) @binding(6) var<storage, read_write> out: array<f32>;

const WEIGHT: u32 = ${WEIGHT}u;

#if SG
// One subgroup per row (CPU adapters with one fixed subgroup size, the launcher's choice): the
// sums are subgroupAdd, with no workgroup memory and no barrier. On lavapipe a barrier splits the
// shader into resumable pieces, and the 64-lane tree below costs seven of them per sum.
const WG: u32 = ${SG}u;

fn wg_sum(lid: u32, v: f32) -> f32 {
    return subgroupAdd(v);
}
#else
const WG: u32 = 64u;
var<workgroup> red: array<f32, 64>;

// Sum of `v` over the workgroup (every invocation gets the result).
fn wg_sum(lid: u32, v: f32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            red[lid] += red[lid + s];
        }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}
#endif

@compute @workgroup_size(WG)
fn norm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) {
        return; // uniform per workgroup: barriers below stay in uniform control flow
    }
    let base = row * p.d;
    let inv_d = 1.0 / f32(p.d);
#if LAYER
    var s = 0.0;
    for (var c = lid; c < p.d; c += WG) {
        s += x[base + c];
    }
    let mean = wg_sum(lid, s) * inv_d;
    var ss = 0.0;
    for (var c = lid; c < p.d; c += WG) {
        let v = x[base + c] - mean;
        ss += v * v;
    }
#else
    let mean = 0.0;
    var ss = 0.0;
    for (var c = lid; c < p.d; c += WG) {
        let v = x[base + c];
        ss += v * v;
    }
#endif
    let inv = inverseSqrt(wg_sum(lid, ss) * inv_d + p.eps);
#if MODULATE
    let lvl = min(levels[row], p.n_levels - 1u);
    let mrow = lvl * p.mod_stride;
#endif
    for (var c = lid; c < p.d; c += WG) {
        var y = (x[base + c] - mean) * inv;
        if (WEIGHT == WEIGHT_PLAIN) {
            y *= weight[c];
        } else if (WEIGHT == WEIGHT_ONE_PLUS) {
            y *= 1.0 + weight[c];
        }
#if BIAS
        y += bias[c];
#endif
#if MODULATE
        y = y * (1.0 + mod_table[mrow + p.scale_offset + c]) + mod_table[mrow + p.shift_offset + c];
#endif
        out[base + c] = y;
    }
}
