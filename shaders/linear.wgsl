// Packed linear layer y = x·Wᵀ + b with a fused epilogue (kernel family "linear").
//
// x: [M, K] f32 activations. W: [rows, K] in PyTorch layout (one output feature per row), stored as
// f32, f16 or bf16-packed-in-u32, each row zero-padded to a multiple of 4 so vec4 loads never straddle
// rows. Packed projections (Q|K|V, gate|up) are one W, hence one dispatch. Accumulation is f32.
//
// Variants (preprocessor): W_F32 / W_F16 / W_BF16, VEC4_X (K % 4 == 0: x read as vec4), EPI (epilogue).
// Entry points: `tiled` — each invocation owns a 4×4 register block, no workgroup memory and no
// barriers (what CPU adapters like lavapipe run fastest); `small_m` — M ≤ 8 rows, 8 columns per
// workgroup with the K loop split over 8 lanes and reduced in workgroup memory (GEMV-like, W read once).
#if W_F16
enable f16;
#endif

struct Params {
    m: u32,
    n: u32,
    k: u32,
    k4: u32,          // ceil(K / 4): vec4 steps along K
    x_stride: u32,    // elements between x rows
    w_stride4: u32,   // vec4s between W rows
    up_offset: u32,   // GLU: row (and bias) offset of the "up" half, = N
    has_bias: u32,
    gate_stride: u32, // gated residual: level-table row stride, column offset, number of levels
    gate_offset: u32,
    n_levels: u32,
    tiles_n: u32,     // tiled: workgroup tiles along N
}

@group(0) @binding(0) var<uniform> p: Params;
#if VEC4_X
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>;
#else
@group(0) @binding(1) var<storage, read> x: array<f32>;
#endif
#if W_F32
@group(0) @binding(2) var<storage, read> w: array<vec4<f32>>;
#endif
#if W_F16
@group(0) @binding(2) var<storage, read> w: array<vec4<f16>>;
#endif
#if W_BF16
@group(0) @binding(2) var<storage, read> w: array<vec2<u32>>;
#endif
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> gate_table: array<f32>;
@group(0) @binding(5) var<storage, read> levels: array<u32>;
@group(0) @binding(6) var<storage, read_write> out: array<f32>;

// 0 none, 1 GELU-tanh, 2 SiLU, 3 GeGLU, 4 SwiGLU, 5 residual add, 6 gated residual.
const EPILOGUE: u32 = ${EPI}u;
const GLU: bool = EPILOGUE == 3u || EPILOGUE == 4u;

fn load_x4(row: u32, k4: u32) -> vec4<f32> {
#if VEC4_X
    return x4[row * (p.x_stride / 4u) + k4];
#else
    let base = row * p.x_stride + 4u * k4;
    let kk = 4u * k4;
    return vec4<f32>(
        select(0.0, x[base], kk < p.k),
        select(0.0, x[base + 1u], kk + 1u < p.k),
        select(0.0, x[base + 2u], kk + 2u < p.k),
        select(0.0, x[base + 3u], kk + 3u < p.k));
#endif
}

fn load_w4(row: u32, k4: u32) -> vec4<f32> {
    let i = row * p.w_stride4 + k4;
#if W_F32
    return w[i];
#endif
#if W_F16
    return vec4<f32>(w[i]);
#endif
#if W_BF16
    let u = w[i];
    return vec4<f32>(
        bitcast<f32>(u.x << 16u), bitcast<f32>(u.x & 0xffff0000u),
        bitcast<f32>(u.y << 16u), bitcast<f32>(u.y & 0xffff0000u));
#endif
}

fn gelu_tanh(v: f32) -> f32 {
    let inner = clamp(0.7978845608028654 * (v + 0.044715 * v * v * v), -15.0, 15.0);
    return 0.5 * v * (1.0 + tanh(inner));
}

fn silu(v: f32) -> f32 {
    return v / (1.0 + exp(-v));
}

fn store(row: u32, col: u32, acc: f32, acc_up: f32) {
    var y = acc;
    var up = acc_up;
    if (p.has_bias != 0u) {
        y += bias[col];
        if (GLU) {
            up += bias[col + p.up_offset];
        }
    }
    let o = row * p.n + col;
    switch EPILOGUE {
        case 1u: { out[o] = gelu_tanh(y); }
        case 2u: { out[o] = silu(y); }
        case 3u: { out[o] = gelu_tanh(y) * up; }
        case 4u: { out[o] = silu(y) * up; }
        case 5u: { out[o] = out[o] + y; }
        case 6u: {
            let lvl = min(levels[row], p.n_levels - 1u);
            out[o] = out[o] + gate_table[lvl * p.gate_stride + p.gate_offset + col] * y;
        }
        default: { out[o] = y; }
    }
}

// ---- tiled: 64 invocations = 16 (N) × 4 (M), each a 4×4 block → a 16×64 output tile ----
@compute @workgroup_size(64)
fn tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let t = wid.x + wid.y * nwg.x;
    let tile_n = t % p.tiles_n;
    let tile_m = t / p.tiles_n;
    let row0 = tile_m * 16u + (lid / 16u) * 4u;
    let col0 = tile_n * 64u + (lid % 16u) * 4u;
    if (row0 >= p.m || col0 >= p.n) {
        return;
    }
    // Clamp rows/cols past the edge to a valid one: they are computed and then not stored.
    var r: array<u32, 4>;
    var c: array<u32, 4>;
    for (var i = 0u; i < 4u; i++) {
        r[i] = min(row0 + i, p.m - 1u);
        c[i] = min(col0 + i, p.n - 1u);
    }
    var acc: array<vec4<f32>, 4>;   // acc[i][j]: row i, column j
    var accu: array<vec4<f32>, 4>;  // GLU "up" half
    for (var k4 = 0u; k4 < p.k4; k4++) {
        let x0 = load_x4(r[0], k4);
        let x1 = load_x4(r[1], k4);
        let x2 = load_x4(r[2], k4);
        let x3 = load_x4(r[3], k4);
        for (var j = 0u; j < 4u; j++) {
            let wv = load_w4(c[j], k4);
            acc[0][j] += dot(x0, wv);
            acc[1][j] += dot(x1, wv);
            acc[2][j] += dot(x2, wv);
            acc[3][j] += dot(x3, wv);
            if (GLU) {
                let wu = load_w4(c[j] + p.up_offset, k4);
                accu[0][j] += dot(x0, wu);
                accu[1][j] += dot(x1, wu);
                accu[2][j] += dot(x2, wu);
                accu[3][j] += dot(x3, wu);
            }
        }
    }
    for (var i = 0u; i < 4u; i++) {
        if (row0 + i < p.m) {
            for (var j = 0u; j < 4u; j++) {
                if (col0 + j < p.n) {
                    store(row0 + i, col0 + j, acc[i][j], accu[i][j]);
                }
            }
        }
    }
}

// ---- small_m: M ≤ 8; 64 invocations = 8 columns × 8 K-lanes ----
const SMALL_M_MAX: u32 = 8u;
var<workgroup> partial: array<f32, 1024>; // [column 8][lane 8][row 8][gate, up]

@compute @workgroup_size(64)
fn small_m(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let cl = lid / 8u;
    let lane = lid % 8u;
    let col = (wid.x + wid.y * nwg.x) * 8u + cl;
    let cc = min(col, p.n - 1u);
    var acc: array<f32, 8>;
    var accu: array<f32, 8>;
    for (var k4 = lane; k4 < p.k4; k4 += 8u) {
        let wv = load_w4(cc, k4);
        var wu = vec4<f32>(0.0);
        if (GLU) {
            wu = load_w4(cc + p.up_offset, k4);
        }
        for (var i = 0u; i < SMALL_M_MAX; i++) {
            if (i < p.m) {
                let xv = load_x4(i, k4);
                acc[i] += dot(xv, wv);
                if (GLU) {
                    accu[i] += dot(xv, wu);
                }
            }
        }
    }
    for (var i = 0u; i < SMALL_M_MAX; i++) {
        partial[((cl * 8u + lane) * 8u + i) * 2u] = acc[i];
        partial[((cl * 8u + lane) * 8u + i) * 2u + 1u] = accu[i];
    }
    workgroupBarrier();
    // Lane l of a column reduces row l: 8 rows, 8 lanes.
    let i = lane;
    if (col < p.n && i < p.m) {
        var s = 0.0;
        var su = 0.0;
        for (var l = 0u; l < 8u; l++) {
            s += partial[((cl * 8u + l) * 8u + i) * 2u];
            su += partial[((cl * 8u + l) * 8u + i) * 2u + 1u];
        }
        store(i, col, s, su);
    }
}
