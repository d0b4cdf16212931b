// Packed linear layer y = x·Wᵀ + b with a fused epilogue (kernel family "linear").
//
// x: [M, K] f32 activations. W: [rows, K] in PyTorch layout (one output feature per row), stored as
// f32, f16 or bf16-packed-in-u32. In a buffer each row is zero-padded to a multiple of 8 so the two
// vec4 loads of a K step never straddle rows; with W_TEX it is a read-only rgba32uint texture of
// 16-byte texels blocked by 8 rows (gpu::WeightTexture), what CPU adapters load fastest. Packed
// projections (Q|K|V, gate|up) are one W, hence one dispatch. Accumulation is f32.
//
// Variants (preprocessor): W_F32 / W_F16 / W_BF16, W_TEX (texture storage), VEC4_X (K % 4 == 0:
// x read as vec4), X8 (whole K steps of x readable: K % 8 == 0 or X_TEX), X_TEX (x staged in a
// texture by pack_x), EPI (epilogue); PACK_X selects the pack_x entry point alone.
// Entry points: `tiled` — each invocation owns a ROWS×8 block (ROWS 4 on GPUs, 4–10 on CPU
// adapters; the launcher writes the per-row code out, linear::Tiling::text), no workgroup
// memory and no barriers (what CPU adapters like lavapipe run fastest); `small_m` — M ≤ 8 rows, 8 columns per
// workgroup with the K loop split over 8 lanes and reduced in workgroup memory (GEMV-like, W read once).
// GPU-class entry points, each behind its own define: `gemm_shared` (GEMM_SHARED: workgroup tiles in
// workgroup memory, register blocking; many rows), `skinny` / `skinny_reduce` (SKINNY, SPLIT:
// weight-streaming split-K with a subgroup reduction; a tick's rows) and `coop` (COOP: 8×8 f32
// cooperative matrices). The tuner (runtime/tune) times them against `tiled` on the user's device.
#if W_F16
enable f16;
#endif
#if COOP
enable wgpu_cooperative_matrix;
#endif

#if PACK_X
// ---- pack_x: stages x for the tiled GEMM on CPU adapters (X_TEX below): texel (c, row) of an
// rgba32float texture holds elements 4c .. 4c + 3 of the row's K-column window, zeros past K (so
// the GEMM's K steps need no guards). On lavapipe a per-lane buffer load is a loop over the lanes
// while an image load is vector code, and the GEMM reads each x value once per column strip: staging
// x once costs little next to the GEMM and made it 0–15% faster at expert shapes. ----
struct PackParams {
    m: u32,
    k: u32,
    x_stride: u32,
    x_offset: u32,
    texels: u32, // per row
    total: u32,  // m · texels
    row_offset: u32, // texture line of row 0
    valid_rows: u32, // rows from here on are staged as zeros (padding that may hold anything)
}

@group(0) @binding(0) var<uniform> pp: PackParams;
#if VEC4_X
@group(0) @binding(1) var<storage, read> xs4: array<vec4<f32>>;
#else
@group(0) @binding(1) var<storage, read> xs: array<f32>;
#endif
@group(0) @binding(2) var x_out: texture_storage_2d<rgba32float, write>;

@compute @workgroup_size(64)
fn pack_x(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = (wid.x + wid.y * nwg.x) * 64u + lid;
    if (i >= pp.total) {
        return;
    }
    let row = i / pp.texels;
    let c = i % pp.texels;
    let base = row * pp.x_stride + pp.x_offset + 4u * c;
    let live = row < pp.valid_rows;
#if VEC4_X
    let v = select(vec4<f32>(0.0), xs4[base / 4u], live && 4u * c < pp.k);
#else
    var v = vec4<f32>(0.0);
    for (var j = 0u; j < 4u; j++) {
        if (live && 4u * c + j < pp.k) {
            v[j] = xs[base + j];
        }
    }
#endif
    textureStore(x_out, vec2<u32>(c, row + pp.row_offset), v);
}
#else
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
    row_blocks: u32,  // tiled: ceil(M / ROWS), the row blocks of one column strip
    level_bias: u32,  // 1: add the level-table row to acc before the epilogue (per-token bias)
    x_offset: u32,    // column of x's row where this layer's input starts (a view into a wider row)
    strips: u32,      // tiled: column strips of strip_blocks blocks
    strip_blocks: u32, // tiled: blocks per strip, a multiple of 16 or of the subgroup size
    k8: u32,          // ceil(K / 8): K steps of `tiled`
    w_hlog2: u32,     // W_TEX: log2 of the texture lines per layer (31: one layer)
    w_rows: u32,      // rows of W (2N for GLU)
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
#if X_TEX
@group(0) @binding(1) var x_tex: texture_storage_2d<rgba32float, read>;
#else
#if VEC4_X
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>;
#else
@group(0) @binding(1) var<storage, read> x: array<f32>;
#endif
#endif
#if W_TEX
@group(0) @binding(2) var w_tex: texture_storage_2d_array<rgba32uint, read>;
#else
#if W_F32
@group(0) @binding(2) var<storage, read> w: array<vec4<f32>>;
#endif
#if W_F16
@group(0) @binding(2) var<storage, read> w: array<vec4<f16>>;
#endif
#if W_BF16
@group(0) @binding(2) var<storage, read> w: array<vec2<u32>>;
#endif
#endif
// OUT4 (tiled, N and the level table's stride and offset multiples of 4): bias, level table and
// output are read and written 4 columns at a time. On lavapipe every per-lane buffer access is a
// loop over the lanes, and the K = 720 GEMMs spent about a fifth of their time in the epilogue's
// scalar ones.
#if OUT4
alias V = vec4<f32>;
const VW: u32 = 4u;
#else
alias V = f32;
const VW: u32 = 1u;
#endif
@group(0) @binding(3) var<storage, read> bias: array<V>;
@group(0) @binding(4) var<storage, read> gate_table: array<V>;
@group(0) @binding(5) var<storage, read> levels: array<u32>;
@group(0) @binding(6) var<storage, read_write> out: array<V>;

// The EPI_* codes are emitted ahead of this source from the Rust `Epilogue` enum.
const EPILOGUE: u32 = ${EPI}u;
const GLU: bool = EPILOGUE == EPI_GEGLU || EPILOGUE == EPI_SWIGLU;

fn load_x4(row: u32, k4: u32) -> vec4<f32> {
#if X_TEX
    // Staged by pack_x, zero-padded to whole K steps.
    return textureLoad(x_tex, vec2<u32>(k4, row));
#else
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
#endif
}

// bf16 pairs (low half = even element) → f32.
fn bf16x4(u: vec2<u32>) -> vec4<f32> {
    return vec4<f32>(
        bitcast<f32>(u.x << 16u), bitcast<f32>(u.x & 0xffff0000u),
        bitcast<f32>(u.y << 16u), bitcast<f32>(u.y & 0xffff0000u));
}

// 8 consecutive weights of one row: elements 8·k8 .. 8·k8 + 7.
struct W8 {
    lo: vec4<f32>,
    hi: vec4<f32>,
}

#if W_TEX
// Where weight row `row` lives (see gpu::WeightTexture): its texel t is at x = base.x + 8·t on
// line base.y of layer base.z. Found once per row, so the K loops only step x.
alias WBase = vec3<u32>;

fn w_base(row: u32) -> WBase {
    let line = row >> 3u;
    return vec3<u32>(row & 7u, line & ((1u << p.w_hlog2) - 1u), line >> p.w_hlog2);
}

fn w_texel(base: WBase, t: u32) -> vec4<u32> {
    return textureLoad(w_tex, vec2<u32>(base.x + 8u * t, base.y), base.z);
}

fn unpack8(t: vec4<u32>) -> W8 {
#if W_F16
    return W8(vec4<f32>(unpack2x16float(t.x), unpack2x16float(t.y)),
              vec4<f32>(unpack2x16float(t.z), unpack2x16float(t.w)));
#else
    return W8(bf16x4(t.xy), bf16x4(t.zw));
#endif
}

fn load_w8(base: WBase, k8: u32) -> W8 {
#if W_F32
    return W8(bitcast<vec4<f32>>(w_texel(base, 2u * k8)), bitcast<vec4<f32>>(w_texel(base, 2u * k8 + 1u)));
#else
    return unpack8(w_texel(base, k8));
#endif
}

fn load_w4(row: u32, k4: u32) -> vec4<f32> {
#if W_F32
    return bitcast<vec4<f32>>(w_texel(w_base(row), k4));
#else
    let h = load_w8(w_base(row), k4 / 2u);
    return select(h.lo, h.hi, k4 % 2u == 1u);
#endif
}
#else
alias WBase = u32;

fn w_base(row: u32) -> WBase {
    return row;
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
    return bf16x4(w[i]);
#endif
}

fn load_w8(row: u32, k8: u32) -> W8 {
    return W8(load_w4(row, 2u * k8), load_w4(row, 2u * k8 + 1u));
}
#endif

fn gelu_tanh(v: V) -> V {
    let inner = clamp(0.7978845608028654 * (v + 0.044715 * v * v * v), V(-15.0), V(15.0));
    return 0.5 * v * (1.0 + tanh(inner));
}

// GELU with the exact erf, as 0.5·v·erfc(−v/√2): erfc from Numerical Recipes' Chebyshev fit
// (fractional error < 1.2e-7 everywhere), so large negative v keeps its relative accuracy.
fn gelu_erf(v: V) -> V {
    let z = abs(v) * 0.7071067811865476;
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418
        + t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587
        + t * (-0.82215223 + t * 0.17087277))))))));
    let erfc_z = t * exp(poly);
    // erfc(−v/√2) = erfc(|z|) for v ≤ 0, 2 − erfc(|z|) for v > 0.
    return 0.5 * v * select(2.0 - erfc_z, erfc_z, v <= V(0.0));
}

fn silu(v: V) -> V {
    return v / (1.0 + exp(-v));
}

// Output column `col` of `row` (OUT4: columns col .. col + 3, col a multiple of 4).
fn store(row: u32, col: u32, acc: V, acc_up: V) {
    var y = acc;
    var up = acc_up;
    if (p.has_bias != 0u) {
        y += bias[col / VW];
        if (GLU) {
            up += bias[(col + p.up_offset) / VW];
        }
    }
    if (p.level_bias != 0u) {
        let lvl = min(levels[row], p.n_levels - 1u);
        y += gate_table[(lvl * p.gate_stride + p.gate_offset + col) / VW];
    }
    let o = (row * p.n + col) / VW;
    switch EPILOGUE {
        case EPI_GELU_TANH: { out[o] = gelu_tanh(y); }
        case EPI_GELU_ERF: { out[o] = gelu_erf(y); }
        case EPI_SILU: { out[o] = silu(y); }
        case EPI_GEGLU: { out[o] = gelu_tanh(y) * up; }
        case EPI_SWIGLU: { out[o] = silu(y) * up; }
        case EPI_RESIDUAL: { out[o] = out[o] + y; }
        case EPI_GATED_RESIDUAL: {
            let lvl = min(levels[row], p.n_levels - 1u);
            out[o] = out[o] + gate_table[(lvl * p.gate_stride + p.gate_offset + col) / VW] * y;
        }
        default: { out[o] = y; }
    }
}

// x row `row`, elements 8·k8 .. 8·k8 + 7 (zeros past K).
fn load_x8(row: u32, k8: u32) -> array<vec4<f32>, 2> {
    let lo = load_x4(row, 2u * k8);
    var hi = load_x4(row, 2u * k8 + 1u);
#if !X8
    hi = select(vec4<f32>(0.0), hi, 2u * k8 + 1u < p.k4);
#endif
    return array<vec4<f32>, 2>(lo, hi);
}

// Rows per invocation of `tiled` (chosen by the launcher) and the vec4s of x they take per K step.
const ROWS: u32 = ${ROWS}u;
const XV: u32 = 2u * ROWS;
// GLU: the up half starts on a multiple of 4 rows (N % 4 == 0), so its groups share a line.
const UP_ALIGNED: bool = ${UP_ALIGNED};

#if SGX
// Subgroup-shared x (CPU adapters with a fixed subgroup size SG): the 2·ROWS vec4s of x a block
// needs per K step (each row's low and high half) are the same for every lane of a subgroup
// (lanes share rows), so each lane loads ceil(2·ROWS / SG) of them and shuffles hand them round,
// instead of every lane loading all of them: on lavapipe every per-lane load is a gather.
const SG: u32 = ${SG}u;
const PER: u32 = (XV + SG - 1u) / SG;

struct SgX {
    base: array<u32, PER>,  // vec4 index of this lane's loads at k8 = 0 (X_TEX: the row)
    half: array<u32, PER>,  // 0: elements 0..3 of the K step, 1: elements 4..7
}

fn sgx_setup(row0: u32, sid: u32) -> SgX {
    var g: SgX;
    for (var q = 0u; q < PER; q++) {
        // vec4 v = 2·(row in block) + half; lanes past the last vec4 repeat a load.
        let v = (sid + q * SG) % XV;
        let r = min(row0 + v / 2u, p.m - 1u);
#if X_TEX
        g.base[q] = r;
#else
        g.base[q] = (r * p.x_stride + p.x_offset) / 4u + v % 2u;
#endif
        g.half[q] = v % 2u;
    }
    return g;
}

// The block's x at step k8: element 2r + h is row r's low (h = 0) or high (h = 1) vec4.
fn sgx_load(g: SgX, k8: u32) -> array<vec4<f32>, XV> {
    var mine: array<vec4<f32>, PER>;
    for (var q = 0u; q < PER; q++) {
#if X_TEX
        mine[q] = textureLoad(x_tex, vec2<u32>(2u * k8 + g.half[q], g.base[q]));
#else
        mine[q] = x4[g.base[q] + 2u * k8];
#endif
#if !X8
        mine[q] = select(vec4<f32>(0.0), mine[q], 2u * k8 + g.half[q] < p.k4);
#endif
    }
    // Constant trip counts: lavapipe's NIR unrolls these loops, so every index and shuffle lane is a
    // constant. At 20 rows (40 vec4s) it no longer did, and the shuffles became a loop over the
    // lanes, 4–6× slower: one reason tile_rows stops at 10.
    var out: array<vec4<f32>, XV>;
    for (var v = 0u; v < XV; v++) {
        out[v] = subgroupShuffle(mine[v / SG], v % SG);
    }
    return out;
}
#endif

#if RAW16
// 16-bit weights straight from the texture, unpacked where each is used rather than 8 rows × 8
// weights up front (fewer live registers; a few percent faster on lavapipe).
alias WK = vec4<u32>;

fn wk_load(base: WBase, k8: u32) -> WK {
    return w_texel(base, k8);
}

// Element j (0..7, constant after inlining) of a raw texel.
fn we(w: WK, j: u32) -> f32 {
#if W_F16
    return unpack2x16float(w[j / 2u])[j % 2u];
#else
    let u = w[j / 2u];
    return bitcast<f32>(select(u & 0xffff0000u, u << 16u, j % 2u == 0u));
#endif
}
#else
alias WK = W8;

fn wk_load(base: WBase, k8: u32) -> WK {
    return load_w8(base, k8);
}

fn we(w: WK, j: u32) -> f32 {
    return select(w.hi[j % 4u], w.lo[j % 4u], j < 4u);
}
#endif

// acc + x·[w0 w1 w2 w3] over one K step: x = (lo, hi) of one row, wj = 8 weights of column j.
fn mac8(acc: vec4<f32>, lo: vec4<f32>, hi: vec4<f32>, w0: WK, w1: WK, w2: WK, w3: WK) -> vec4<f32> {
    var a = acc;
    a += vec4<f32>(lo.x) * vec4<f32>(we(w0, 0u), we(w1, 0u), we(w2, 0u), we(w3, 0u));
    a += vec4<f32>(lo.y) * vec4<f32>(we(w0, 1u), we(w1, 1u), we(w2, 1u), we(w3, 1u));
    a += vec4<f32>(lo.z) * vec4<f32>(we(w0, 2u), we(w1, 2u), we(w2, 2u), we(w3, 2u));
    a += vec4<f32>(lo.w) * vec4<f32>(we(w0, 3u), we(w1, 3u), we(w2, 3u), we(w3, 3u));
    a += vec4<f32>(hi.x) * vec4<f32>(we(w0, 4u), we(w1, 4u), we(w2, 4u), we(w3, 4u));
    a += vec4<f32>(hi.y) * vec4<f32>(we(w0, 5u), we(w1, 5u), we(w2, 5u), we(w3, 5u));
    a += vec4<f32>(hi.z) * vec4<f32>(we(w0, 6u), we(w1, 6u), we(w2, 6u), we(w3, 6u));
    a += vec4<f32>(hi.w) * vec4<f32>(we(w0, 7u), we(w1, 7u), we(w2, 7u), we(w3, 7u));
    return a;
}


// What one invocation of `tiled` reads: its x rows (clamped; SGX: its share of the subgroup's x)
// and its two groups of 4 weight rows.
struct Tile {
${TILE_ROWS}
    a0: WBase,
    a1: WBase,
    a2: WBase,
    a3: WBase,
    b0: WBase,
    b1: WBase,
    b2: WBase,
    b3: WBase,
#if SGX
    sgx: SgX,
#endif
}

// Row I against weight groups a and b (aI, bI). Fields, not arrays: CPU adapters turn
// dynamically indexed private arrays into memory.
struct Acc {
${ACC_FIELDS}
}

// One K step of 8 elements.
fn k_step(acc: Acc, t: Tile, k8: u32) -> Acc {
#if SGX
    let xs = sgx_load(t.sgx, k8);
#else
${X_LOADS}
#endif
    var o: Acc;
    let wa0 = wk_load(t.a0, k8);
    let wa1 = wk_load(t.a1, k8);
    let wa2 = wk_load(t.a2, k8);
    let wa3 = wk_load(t.a3, k8);
${MACS_A}
    let wb0 = wk_load(t.b0, k8);
    let wb1 = wk_load(t.b1, k8);
    let wb2 = wk_load(t.b2, k8);
    let wb3 = wk_load(t.b3, k8);
${MACS_B}
    return o;
}

// Weight row `first + j` of a group of 4 consecutive rows. In a texture (rows blocked by 8 per
// line, gpu::WeightTexture) the group's rows share a line when `first` is a multiple of 4: then
// every load of the group uses one line and layer value, which lavapipe's compiler shares
// between the loads instead of repeating the address arithmetic and bounds checks per load.
// Rows past the matrix read zeros there (padding or out of bounds), so nothing is clamped. A
// buffer clamps them to the last row.
fn w_group(first: u32, aligned: bool) -> array<WBase, 4> {
#if W_TEX
    if (aligned) {
        let g = w_base(first);
        return array<WBase, 4>(g, g + vec3<u32>(1u, 0u, 0u), g + vec3<u32>(2u, 0u, 0u), g + vec3<u32>(3u, 0u, 0u));
    }
    return array<WBase, 4>(w_base(first), w_base(first + 1u), w_base(first + 2u), w_base(first + 3u));
#else
    let last = p.w_rows - 1u;
    return array<WBase, 4>(min(first, last), min(first + 1u, last), min(first + 2u, last), min(first + 3u, last));
#endif
}

// ---- tiled: each invocation owns ROWS rows × two groups of 4 weight rows: for GLU the gate and
// up rows of 4 output columns, otherwise 8 output columns. ROWS is up to 10 on CPU adapters (each
// weight texel a lane gathers then serves 10 rows, which beats keeping the accumulators in
// registers) and 4 elsewhere (see linear::tile_rows). The work is a flat list of such blocks,
// ordered column strip (`strip_blocks` blocks wide) → row block → block in strip, cut into
// workgroups of 64 regardless of where strips and row blocks end. Why
// flat: a fixed 16-row workgroup tile wasted 17% of the arithmetic at M = 40 (48 rows computed)
// and 22% at M = 50 (64 rows), the expert's token counts; here only whole row blocks round up.
// Consecutive workgroups walk one strip's rows, so that strip's weights are read from memory
// once and then hit cache for every row block. The K loop steps 8 elements: one texel of 16-bit
// weights per weight row. ----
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
    let row0 = (in_strip / p.strip_blocks) * ROWS;
    let col0 = (strip * p.strip_blocks + in_strip % p.strip_blocks) * COLS_PER_THREAD;
#if SGX
    // Past the last strip whole runs exit together; columns past the edge stay in
    // (not stored) because the x shuffles need every lane of the subgroup.
    if (strip >= p.strips) {
        return;
    }
#else
    if (strip >= p.strips || col0 >= p.n) {
        return;
    }
#endif
    // Rows past the edge are clamped to valid ones: computed, then not stored.
    var t: Tile;
#if SGX
    t.sgx = sgx_setup(row0, sid);
#else
${ROW_SETUP}
#endif
    // Second weight-row group: the "up" rows of the same columns (GLU) or the next 4 columns.
    // col0 is a multiple of 4, so group a shares a texture line, and so does group b unless
    // a GLU's up half starts mid-block.
    let ga = w_group(col0, true);
    var gb: array<WBase, 4>;
    if (GLU) {
        gb = w_group(col0 + p.up_offset, UP_ALIGNED);
    } else {
        gb = w_group(col0 + 4u, true);
    }
    t.a0 = ga[0];
    t.a1 = ga[1];
    t.a2 = ga[2];
    t.a3 = ga[3];
    t.b0 = gb[0];
    t.b1 = gb[1];
    t.b2 = gb[2];
    t.b3 = gb[3];
    // The trip count read once: lavapipe cannot tell that a uniform-buffer value is the same
    // for every lane, so inside the loop it would gather it lane by lane on every trip. (Two K
    // steps per trip ran no faster.)
    let k8_end = p.k8;
    var acc: Acc;
    for (var k8 = 0u; k8 < k8_end; k8++) {
        acc = k_step(acc, t, k8);
    }
${STORES}
}

// Stores one row's results from a tile: columns col0..col0+3 (GLU: gate a, up b) or
// col0..col0+7 (a then b), skipping what falls outside the output.
fn store_row(row: u32, col0: u32, a: vec4<f32>, b: vec4<f32>) {
    if (row >= p.m) {
        return;
    }
#if OUT4
    // N is a multiple of 4 and so is col0: each group of 4 columns is all in or all out.
    if (col0 < p.n) {
        store(row, col0, a, select(vec4<f32>(0.0), b, GLU));
    }
    if (!GLU && col0 + 4u < p.n) {
        store(row, col0 + 4u, b, vec4<f32>(0.0));
    }
#else
    for (var j = 0u; j < 4u; j++) {
        if (col0 + j < p.n) {
            store(row, col0 + j, a[j], b[j]);
        }
        if (!GLU && col0 + 4u + j < p.n) {
            store(row, col0 + 4u + j, b[j], 0.0);
        }
    }
#endif
}

#if !OUT4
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
#endif

#if GEMM_SHARED
// ---- gemm_shared: many rows (prefill, vision; GPUs). A BM×BN output tile per workgroup of
// (BM/TM)·(BN/TN) invocations, each owning TM×TN outputs strided across the tile. x and W tiles of
// 16 K columns are staged in workgroup memory as vec4s, so each value is read from memory once per
// tile, not once per invocation; a GLU tile stages the up rows too. Three tile shapes are built
// (linear::SharedTile); the tuner picks among them. ----
const BM: u32 = ${BM}u;
const BN: u32 = ${BN}u;
const TM: u32 = ${TM}u;
const TN: u32 = ${TN}u;
const TX: u32 = BN / TN;     // invocations along N
const TY: u32 = BM / TM;     // invocations along M
const WG: u32 = TX * TY;
const BK4: u32 = 4u;         // vec4 steps of K per stage: 16 columns
var<workgroup> x_tile: array<vec4<f32>, BM * BK4>;
var<workgroup> w_tile: array<vec4<f32>, 2u * BN * BK4>; // [gate rows; up rows]

@compute @workgroup_size(WG)
fn gemm_shared(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let t = wid.x + wid.y * nwg.x;
    let row0 = (t % p.row_blocks) * BM;
    let col0 = (t / p.row_blocks) * BN;
    let tx = lid % TX;
    let ty = lid / TX;
    var acc: array<f32, TM * TN>;
    var acc_up: array<f32, TM * TN>;
    for (var k0 = 0u; k0 < p.k4; k0 += BK4) {
        for (var i = lid; i < BM * BK4; i += WG) {
            let k4 = k0 + i % BK4;
            let v = load_x4(min(row0 + i / BK4, p.m - 1u), min(k4, p.k4 - 1u));
            x_tile[i] = select(vec4<f32>(0.0), v, k4 < p.k4);
        }
        for (var i = lid; i < BN * BK4; i += WG) {
            let k4 = k0 + i % BK4;
            let live = k4 < p.k4;
            let c = min(col0 + i / BK4, p.n - 1u);
            let kk = min(k4, p.k4 - 1u);
            w_tile[i] = select(vec4<f32>(0.0), load_w4(c, kk), live);
            if (GLU) {
                w_tile[BN * BK4 + i] = select(vec4<f32>(0.0), load_w4(c + p.up_offset, kk), live);
            }
        }
        workgroupBarrier();
        for (var kq = 0u; kq < BK4; kq++) {
            var wv: array<vec4<f32>, TN>;
            var wu: array<vec4<f32>, TN>;
            for (var j = 0u; j < TN; j++) {
                wv[j] = w_tile[(tx + j * TX) * BK4 + kq];
                if (GLU) {
                    wu[j] = w_tile[(BN + tx + j * TX) * BK4 + kq];
                }
            }
            for (var i = 0u; i < TM; i++) {
                let xv = x_tile[(ty + i * TY) * BK4 + kq];
                for (var j = 0u; j < TN; j++) {
                    acc[i * TN + j] += dot(xv, wv[j]);
                    if (GLU) {
                        acc_up[i * TN + j] += dot(xv, wu[j]);
                    }
                }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < TM; i++) {
        let row = row0 + ty + i * TY;
        for (var j = 0u; j < TN; j++) {
            let col = col0 + tx + j * TX;
            if (row < p.m && col < p.n) {
                store(row, col, acc[i * TN + j], acc_up[i * TN + j]);
            }
        }
    }
}
#endif

#if SKINNY
// ---- skinny: up to MAXR rows (a streaming tick's 40–50 tokens; GPUs), weight-streaming: each
// weight is read once. A workgroup is 8 columns × 8 K-lanes (as small_m) over one of the slices of
// K (split-K: more workgroups for a narrow N), and every lane keeps all rows' sums for its column.
// The 8 lanes of a column are reduced by subgroup shuffles (SG_REDUCE: subgroups of at least 8
// lanes) or in workgroup memory, 8 rows at a time. With one slice the epilogue runs here; with more
// (SPLIT), each slice writes raw sums to `partials` and skinny_reduce adds them and applies it.
// Params: strips = column blocks of 8, strip_blocks = vec4 K steps per slice, row_blocks = slices. ----
const MAXR: u32 = ${MAXR}u;
#if SPLIT
@group(0) @binding(7) var<storage, read_write> partials: array<f32>; // [slice][M][rows of W]
#endif
#if !SG_REDUCE
var<workgroup> lane_sums: array<f32, 1024>; // [column 8][lane 8][row 8][gate, up]
#endif

fn skinny_out(slice: u32, row: u32, col: u32, s: f32, s_up: f32) {
#if SPLIT
    let base = (slice * p.m + row) * p.w_rows;
    partials[base + col] = s;
    if (GLU) {
        partials[base + p.up_offset + col] = s_up;
    }
#else
    store(row, col, s, s_up);
#endif
}

@compute @workgroup_size(64)
fn skinny(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let t = wid.x + wid.y * nwg.x;
    let slice = t / p.strips;
    let cl = lid / 8u;
    let lane = lid % 8u;
    let col = (t % p.strips) * 8u + cl;
    let cc = min(col, p.n - 1u);
    let k_lo = slice * p.strip_blocks;
    let k_hi = min(k_lo + p.strip_blocks, p.k4);
    var acc: array<f32, MAXR>;
    var acc_up: array<f32, MAXR>;
    for (var k4 = k_lo + lane; k4 < k_hi; k4 += 8u) {
        let wv = load_w4(cc, k4);
        var wu = vec4<f32>(0.0);
        if (GLU) {
            wu = load_w4(cc + p.up_offset, k4);
        }
        for (var i = 0u; i < MAXR; i++) {
            if (i < p.m) {
                let xv = load_x4(i, k4);
                acc[i] += dot(xv, wv);
                if (GLU) {
                    acc_up[i] += dot(xv, wu);
                }
            }
        }
    }
#if SG_REDUCE
    // The 8 lanes of a column are 8 consecutive invocations, inside one subgroup of >= 8: a
    // butterfly leaves every lane with the column's sums; lane l stores rows l, l + 8, ...
    for (var i = 0u; i < MAXR; i++) {
        var s = acc[i];
        s += subgroupShuffleXor(s, 1u);
        s += subgroupShuffleXor(s, 2u);
        s += subgroupShuffleXor(s, 4u);
        var su = acc_up[i];
        if (GLU) {
            su += subgroupShuffleXor(su, 1u);
            su += subgroupShuffleXor(su, 2u);
            su += subgroupShuffleXor(su, 4u);
        }
        if (i % 8u == lane && i < p.m && col < p.n) {
            skinny_out(slice, i, col, s, su);
        }
    }
#else
    for (var r0 = 0u; r0 < MAXR; r0 += 8u) {
        for (var i = 0u; i < 8u; i++) {
            lane_sums[((cl * 8u + lane) * 8u + i) * 2u] = acc[r0 + i];
            lane_sums[((cl * 8u + lane) * 8u + i) * 2u + 1u] = acc_up[r0 + i];
        }
        workgroupBarrier();
        let row = r0 + lane;
        if (row < p.m && col < p.n) {
            var s = 0.0;
            var su = 0.0;
            for (var l = 0u; l < 8u; l++) {
                s += lane_sums[((cl * 8u + l) * 8u + lane) * 2u];
                su += lane_sums[((cl * 8u + l) * 8u + lane) * 2u + 1u];
            }
            skinny_out(slice, row, col, s, su);
        }
        workgroupBarrier();
    }
#endif
}

#if SPLIT
// One invocation per output: the slices' sums, then the epilogue.
@compute @workgroup_size(64)
fn skinny_reduce(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_index) lid: u32) {
    let i = (wid.x + wid.y * nwg.x) * 64u + lid;
    if (i >= p.m * p.n) {
        return;
    }
    let row = i / p.n;
    let col = i % p.n;
    var s = 0.0;
    var su = 0.0;
    for (var slice = 0u; slice < p.row_blocks; slice++) {
        let base = (slice * p.m + row) * p.w_rows;
        s += partials[base + col];
        if (GLU) {
            su += partials[base + p.up_offset + col];
        }
    }
    store(row, col, s, su);
}
#endif
#endif

#if COOP
// ---- coop: many rows on devices with 8×8 f32 cooperative matrices (Apple7+'s simdgroup
// matrices; Vulkan drivers whose VK_KHR_cooperative_matrix lists 8×8×8 f32). A 32-invocation
// workgroup (one subgroup there) computes a 32×32 output tile as 4×4 accumulator matrices. Each
// K step of 8 stages x (32 rows × 8) and Wᵀ (8 × 32 columns) as f32 in workgroup memory, then
// 16 coopMultiplyAdds; the result goes through workgroup memory to the shared epilogue. Not for
// GLU epilogues (the launcher keeps those on gemm_shared). No device here offers it: naga
// validates it, and the tuner's twin check must pass on the user's device before it is chosen. ----
var<workgroup> coop_x: array<f32, 256>;   // [row 32][k 8]
var<workgroup> coop_w: array<f32, 256>;   // [k 8][column 32]
var<workgroup> coop_out: array<f32, 1024>; // [row 32][column 32]

@compute @workgroup_size(32)
fn coop(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let t = wid.x + wid.y * nwg.x;
    let row0 = (t % p.row_blocks) * 32u;
    let col0 = (t / p.row_blocks) * 32u;
    var c00: coop_mat8x8<f32, C>; var c01: coop_mat8x8<f32, C>; var c02: coop_mat8x8<f32, C>; var c03: coop_mat8x8<f32, C>;
    var c10: coop_mat8x8<f32, C>; var c11: coop_mat8x8<f32, C>; var c12: coop_mat8x8<f32, C>; var c13: coop_mat8x8<f32, C>;
    var c20: coop_mat8x8<f32, C>; var c21: coop_mat8x8<f32, C>; var c22: coop_mat8x8<f32, C>; var c23: coop_mat8x8<f32, C>;
    var c30: coop_mat8x8<f32, C>; var c31: coop_mat8x8<f32, C>; var c32: coop_mat8x8<f32, C>; var c33: coop_mat8x8<f32, C>;
    let r = min(row0 + lid, p.m - 1u);
    let cw = min(col0 + lid, p.n - 1u);
    for (var k8 = 0u; k8 < p.k8; k8++) {
        // Lane l stages x row l and W row (output column) l of this K step; zeros past K.
        let k4 = 2u * k8;
        let x_lo = select(vec4<f32>(0.0), load_x4(r, k4), k4 < p.k4);
        let x_hi = select(vec4<f32>(0.0), load_x4(r, min(k4 + 1u, p.k4 - 1u)), k4 + 1u < p.k4);
        let w8 = load_w8(w_base(cw), k8);
        for (var j = 0u; j < 4u; j++) {
            coop_x[lid * 8u + j] = x_lo[j];
            coop_x[lid * 8u + 4u + j] = x_hi[j];
            coop_w[j * 32u + lid] = w8.lo[j];
            coop_w[(4u + j) * 32u + lid] = w8.hi[j];
        }
        workgroupBarrier();
        let a0 = coopLoadT<coop_mat8x8<f32, A>>(&coop_x[0], 8u);
        let a1 = coopLoadT<coop_mat8x8<f32, A>>(&coop_x[64], 8u);
        let a2 = coopLoadT<coop_mat8x8<f32, A>>(&coop_x[128], 8u);
        let a3 = coopLoadT<coop_mat8x8<f32, A>>(&coop_x[192], 8u);
        let b0 = coopLoadT<coop_mat8x8<f32, B>>(&coop_w[0], 32u);
        let b1 = coopLoadT<coop_mat8x8<f32, B>>(&coop_w[8], 32u);
        let b2 = coopLoadT<coop_mat8x8<f32, B>>(&coop_w[16], 32u);
        let b3 = coopLoadT<coop_mat8x8<f32, B>>(&coop_w[24], 32u);
        c00 = coopMultiplyAdd(a0, b0, c00); c01 = coopMultiplyAdd(a0, b1, c01);
        c02 = coopMultiplyAdd(a0, b2, c02); c03 = coopMultiplyAdd(a0, b3, c03);
        c10 = coopMultiplyAdd(a1, b0, c10); c11 = coopMultiplyAdd(a1, b1, c11);
        c12 = coopMultiplyAdd(a1, b2, c12); c13 = coopMultiplyAdd(a1, b3, c13);
        c20 = coopMultiplyAdd(a2, b0, c20); c21 = coopMultiplyAdd(a2, b1, c21);
        c22 = coopMultiplyAdd(a2, b2, c22); c23 = coopMultiplyAdd(a2, b3, c23);
        c30 = coopMultiplyAdd(a3, b0, c30); c31 = coopMultiplyAdd(a3, b1, c31);
        c32 = coopMultiplyAdd(a3, b2, c32); c33 = coopMultiplyAdd(a3, b3, c33);
        workgroupBarrier();
    }
    coopStoreT(c00, &coop_out[0], 32u); coopStoreT(c01, &coop_out[8], 32u);
    coopStoreT(c02, &coop_out[16], 32u); coopStoreT(c03, &coop_out[24], 32u);
    coopStoreT(c10, &coop_out[256], 32u); coopStoreT(c11, &coop_out[264], 32u);
    coopStoreT(c12, &coop_out[272], 32u); coopStoreT(c13, &coop_out[280], 32u);
    coopStoreT(c20, &coop_out[512], 32u); coopStoreT(c21, &coop_out[520], 32u);
    coopStoreT(c22, &coop_out[528], 32u); coopStoreT(c23, &coop_out[536], 32u);
    coopStoreT(c30, &coop_out[768], 32u); coopStoreT(c31, &coop_out[776], 32u);
    coopStoreT(c32, &coop_out[784], 32u); coopStoreT(c33, &coop_out[792], 32u);
    workgroupBarrier();
    for (var e = lid; e < 1024u; e += 32u) {
        let row = row0 + e / 32u;
        let col = col0 + e % 32u;
        if (row < p.m && col < p.n) {
            store(row, col, coop_out[e], 0.0);
        }
    }
}
#endif
#endif
