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
    gate_stride: u32, // level table (gate or per-token bias): row stride, column offset, levels
    gate_offset: u32,
    n_levels: u32,
    row_blocks: u32,  // tiled: ceil(M / 4), the 4-row blocks of one column strip
    level_bias: u32,  // 1: add the level-table row to acc before the epilogue (per-token bias)
    x_offset: u32,    // column of x's row where this layer's input starts (a view into a wider row)
    strips: u32,      // tiled: column strips of strip_blocks blocks
    strip_blocks: u32, // tiled: blocks per strip, a multiple of 16 or of the subgroup size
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
    return x4[(row * p.x_stride + p.x_offset) / 4u + k4];
#else
    let base = row * p.x_stride + p.x_offset + 4u * k4;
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
    if (p.level_bias != 0u) {
        let lvl = min(levels[row], p.n_levels - 1u);
        y += gate_table[lvl * p.gate_stride + p.gate_offset + col];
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

#if SGX
// Subgroup-shared x (CPU adapters with a fixed subgroup size SG ≤ 16): the 16 x values a 4-row
// block needs per K step are the same for every lane of a subgroup (lanes share rows), so each
// lane loads 16 / SG of them and shuffles hand them round, instead of every lane gathering all 16.
const SG: u32 = ${SG}u;
const PER: u32 = 16u / SG;

struct SgX {
    base: array<u32, PER>,  // vec4 index of this lane's values' rows (at k4 = 0)
    comp: array<u32, PER>,  // component within the vec4
}

fn sgx_setup(row0: u32, sid: u32) -> SgX {
    var g: SgX;
    for (var q = 0u; q < PER; q++) {
        let c = sid + q * SG;
        let r = min(row0 + c / 4u, p.m - 1u);
        g.base[q] = (r * p.x_stride + p.x_offset) / 4u;
        g.comp[q] = c % 4u;
    }
    return g;
}

// x rows row0..row0+3 at step k4, as the columns of a matrix.
fn sgx_load(g: SgX, k4: u32) -> mat4x4<f32> {
    var mine: array<f32, PER>;
    for (var q = 0u; q < PER; q++) {
        mine[q] = x4[g.base[q] + k4][g.comp[q]];
    }
    var out: mat4x4<f32>;
    for (var c = 0u; c < 16u; c++) {
        out[c / 4u][c % 4u] = subgroupShuffle(mine[c / SG], c % SG);
    }
    return out;
}
#endif

// ---- tiled: each invocation owns 4 rows × two groups of 4 weight rows: for GLU the gate and up
// rows of 4 output columns, otherwise 8 output columns. The work is a flat list of such blocks,
// ordered column strip (`strip_blocks` blocks wide: 16, i.e. 128 columns or 64 for GLU; 8 for long K
// on CPU adapters, see linear::strip_blocks) → 4-row block → block in strip,
// cut into workgroups of 64 regardless of where strips and row blocks end. Why flat: a fixed
// 16-row workgroup tile wasted 17% of the arithmetic at M = 40 (48 rows computed) and 22% at
// M = 50 (64 rows), the expert's token counts; here only whole 4-row blocks round up (40 → 40,
// 50 → 52). Consecutive workgroups walk one strip's rows, so that strip's weights are read from
// memory once and then hit cache for every row block. ----
const COLS_PER_THREAD: u32 = select(8u, 4u, GLU);

@compute @workgroup_size(64)
#if SGX
fn tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32, @builtin(subgroup_invocation_id) sid: u32) {
#else
fn tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
#endif
    let item = (wid.x + wid.y * nwg.x) * 64u + lid;
    let per_strip = p.row_blocks * p.strip_blocks;
    let strip = item / per_strip;
    let in_strip = item % per_strip;
    // Adjacent invocations take adjacent column groups of the same rows (measured faster on
    // lavapipe than spreading adjacent invocations over rows). A run of `strip_blocks` shares
    // its rows, and the launcher keeps that a multiple of the subgroup size, so a subgroup does.
    let row0 = (in_strip / p.strip_blocks) * 4u;
    let col0 = (strip * p.strip_blocks + in_strip % p.strip_blocks) * COLS_PER_THREAD;
#if SGX
    // Past the last strip whole runs exit together; columns past the edge stay in
    // (clamped, not stored) because the x shuffles need every lane of the subgroup.
    if (strip >= p.strips) {
        return;
    }
    let sgx = sgx_setup(row0, sid);
#else
    if (strip >= p.strips || col0 >= p.n) {
        return;
    }
#endif
    // Rows/columns past the edge are clamped to valid ones: computed, then not stored.
    // Written out by hand (no private arrays): CPU adapters turn dynamically indexed private
    // arrays into memory, which costs more than the arithmetic.
    let r0 = row0;
    let r1 = min(row0 + 1u, p.m - 1u);
    let r2 = min(row0 + 2u, p.m - 1u);
    let r3 = min(row0 + 3u, p.m - 1u);
    let a0 = min(col0, p.n - 1u);
    let a1 = min(col0 + 1u, p.n - 1u);
    let a2 = min(col0 + 2u, p.n - 1u);
    let a3 = min(col0 + 3u, p.n - 1u);
    // Second weight-row group: the "up" rows (GLU) or the next 4 columns.
    var b0 = a0 + p.up_offset;
    var b1 = a1 + p.up_offset;
    var b2 = a2 + p.up_offset;
    var b3 = a3 + p.up_offset;
    if (!GLU) {
        b0 = min(col0 + 4u, p.n - 1u);
        b1 = min(col0 + 5u, p.n - 1u);
        b2 = min(col0 + 6u, p.n - 1u);
        b3 = min(col0 + 7u, p.n - 1u);
    }
    // aI / bI: row I against weight groups a and b.
    var acc_a0 = vec4<f32>(0.0);
    var acc_a1 = vec4<f32>(0.0);
    var acc_a2 = vec4<f32>(0.0);
    var acc_a3 = vec4<f32>(0.0);
    var acc_b0 = vec4<f32>(0.0);
    var acc_b1 = vec4<f32>(0.0);
    var acc_b2 = vec4<f32>(0.0);
    var acc_b3 = vec4<f32>(0.0);
    for (var k4 = 0u; k4 < p.k4; k4++) {
#if SGX
        let xs = sgx_load(sgx, k4);
        let x0 = xs[0];
        let x1 = xs[1];
        let x2 = xs[2];
        let x3 = xs[3];
#else
        let x0 = load_x4(r0, k4);
        let x1 = load_x4(r1, k4);
        let x2 = load_x4(r2, k4);
        let x3 = load_x4(r3, k4);
#endif
        let wa0 = load_w4(a0, k4);
        let wa1 = load_w4(a1, k4);
        let wa2 = load_w4(a2, k4);
        let wa3 = load_w4(a3, k4);
        acc_a0 += vec4<f32>(dot(x0, wa0), dot(x0, wa1), dot(x0, wa2), dot(x0, wa3));
        acc_a1 += vec4<f32>(dot(x1, wa0), dot(x1, wa1), dot(x1, wa2), dot(x1, wa3));
        acc_a2 += vec4<f32>(dot(x2, wa0), dot(x2, wa1), dot(x2, wa2), dot(x2, wa3));
        acc_a3 += vec4<f32>(dot(x3, wa0), dot(x3, wa1), dot(x3, wa2), dot(x3, wa3));
        let wb0 = load_w4(b0, k4);
        let wb1 = load_w4(b1, k4);
        let wb2 = load_w4(b2, k4);
        let wb3 = load_w4(b3, k4);
        acc_b0 += vec4<f32>(dot(x0, wb0), dot(x0, wb1), dot(x0, wb2), dot(x0, wb3));
        acc_b1 += vec4<f32>(dot(x1, wb0), dot(x1, wb1), dot(x1, wb2), dot(x1, wb3));
        acc_b2 += vec4<f32>(dot(x2, wb0), dot(x2, wb1), dot(x2, wb2), dot(x2, wb3));
        acc_b3 += vec4<f32>(dot(x3, wb0), dot(x3, wb1), dot(x3, wb2), dot(x3, wb3));
    }
    store_row(row0, col0, acc_a0, acc_b0);
    store_row(row0 + 1u, col0, acc_a1, acc_b1);
    store_row(row0 + 2u, col0, acc_a2, acc_b2);
    store_row(row0 + 3u, col0, acc_a3, acc_b3);
}

// Stores one row's results from a tile: columns col0..col0+3 (GLU: gate a, up b) or
// col0..col0+7 (a then b), skipping what falls outside the output.
fn store_row(row: u32, col0: u32, a: vec4<f32>, b: vec4<f32>) {
    if (row >= p.m) {
        return;
    }
    for (var j = 0u; j < 4u; j++) {
        if (col0 + j < p.n) {
            store(row, col0 + j, a[j], b[j]);
        }
        if (!GLU && col0 + 4u + j < p.n) {
            store(row, col0 + 4u + j, b[j], 0.0);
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
