// Fused attention with online softmax (kernel family "attention").
//
// out[r, h] = softmax_k(scale · q[r, h] · k[k, h/G]) · v[k, h/G] over the keys query r may see, with
// G = Hq / Hkv query heads per kv head (GQA/MQA). Keys are the global sequence [prefix ; suffix];
// queries are either the prefix tokens or the suffix tokens of that sequence (QUERIES_ARE_PREFIX).
// The mask comes from token indices, never from a tensor: prefix token j < prefix_valid is block 0
// (block 1 for j == P-1 under TAIL_BLOCK1), suffix token i < suffix_valid is block
// suffix_block_base + i / block_len (with a head of h > 0 tokens: block suffix_block_base for
// i < h, then suffix_block_base + 1 + (i − h) / block_len), and a key is visible iff
// block(key) <= block(query). Because
// every prefix key but the tail is block 0 and suffix blocks never decrease, the visible keys of a
// query are two index ranges computed up front (`visible`): the per-key mask is two compares. Under
// OWN_BLOCK a suffix query sees only the suffix keys of its own block (block-diagonal between
// chunks: FlashVLA's causal-mask ablation), a range too.
//
// Two paths compute it (kernels/attention.rs's `Path`, chosen per adapter), both below:
// - GEMM (`#if GEMM`): three GEMM-shaped passes over Q, K and V staged in textures, with the
//   score matrix materialised. CPU adapters, where it is 2–6× faster than the fused kernel.
// - fused (the rest): one flash-style dispatch with an online softmax. GPUs and the browser.
//
// The fused kernel. A workgroup owns one kv head and WG·R consecutive query slots of it, a slot
// being a (query row, query head) pair of that kv head's G heads: GQA reads each K/V row once for
// all G heads, never a repeated copy. The K/V rows reach every lane in one of two ways:
// - tiles: BK rows at a time in workgroup memory (BK sized per head dim by the launcher so both
//   tiles fit the device's budget);
// - SGKV: each lane loads 1/SG of a row and subgroupShuffle hands it round (CPU adapters with one
//   fixed subgroup size; no tiles, no barriers).
// Each lane keeps R slots' queries and accumulators in private arrays, so every K/V element it
// reads feeds R multiply-adds. Every private array is indexed only by the counter of a loop
// whose trip count is that array's length, which lavapipe's NIR unrolls into constant indices
// (head dims above 128 are split into NCH chunks of CH ≤ 32 vec4s for that). The workgroup walks
// the union of its rows' key ranges (the ranges grow with the row, so the union is spanned by the
// first and last valid rows) and each slot masks the keys outside its own. Normalisation is
// deferred to the end; a slot that sees no key writes exact zeros. docs/kernels.md has the
// measurements behind each choice.

#if GEMM
// ---- Attention as three GEMM-shaped passes (CPU adapters; kernels/attention.rs's `Path::Gemm`).
// Q, K and V arrive staged in rgba32float textures by linear.wgsl's pack_x (texel c of line t =
// elements 4c .. 4c + 3 of token t's row, heads side by side; K and V lines are global key
// indices, prefix then suffix). On lavapipe a per-lane buffer load is a loop over the SIMD lanes
// while a texture load is vector code, and a block of rows × columns per invocation reuses every
// loaded texel many times: the tiled GEMM's recipe, which reaches half the FMA peak there.
//   scores:  S[h][r, j] = scale · q[r, h] · k[j, h/G], QR rows × 8 keys per invocation, into a
//            texture (head h's keys at texels h·KT .. h·KT + KT - 1, KT = key_texels).
//   softmax: each (row, head) of S over the keys the mask leaves it (`visible`), into P (same
//            layout); masked keys, the keys past the end and rows that see nothing get exact 0.
//   pv:      out[r, h] = P[h][r, ·] · v[·, h/G], QR rows × 4·DB dims per invocation.
// Every texture line read is clamped to the lines staged, and padding tokens are staged as zeros,
// so a 0 weight never meets garbage (0 · NaN is NaN). The score matrix is materialised: at
// SigLIP's 1024 tokens × 12 heads it is 48 MiB, which a CPU adapter's memory takes in its stride;
// GPUs keep the fused kernel.
struct Params {
    n_heads: u32,
    group: u32,             // query heads per kv head
    n_queries: u32,
    n_keys: u32,            // staged key lines (prefix, then suffix when it is read)
    prefix_len: u32,
    prefix_valid: u32,
    suffix_valid: u32,
    block_len: u32,
    suffix_block_base: u32,
    suffix_head: u32,       // suffix tokens in a block of their own ahead of the rest
    flags: u32,
    scale: f32,
    out_stride4: u32,       // vec4s per output row
    key_texels: u32,        // texels per head in S and P: 2 · ceil(n_keys / 8)
    row_blocks: u32,        // ceil(n_queries / QR)
    col_blocks: u32,        // scores: key_texels / 2; pv: D4 / DB
    total: u32,             // invocations of this pass
}

@group(0) @binding(0) var<uniform> p: Params;

const HEAD_DIM: u32 = ${HEAD_DIM}u;
const D4: u32 = HEAD_DIM / 4u;
const QR: u32 = ${QR}u;     // query rows per invocation
#if SCORES
const KB: u32 = ${KB}u;     // keys per invocation
const KT: u32 = KB / 4u;    // their texels in S
@group(0) @binding(1) var q_tex: texture_storage_2d<rgba32float, read>;
@group(0) @binding(2) var k_tex: texture_storage_2d<rgba32float, read>;
@group(0) @binding(3) var s_tex: texture_storage_2d<rgba32float, write>;
#endif
#if SOFTMAX
@group(0) @binding(1) var s_tex: texture_storage_2d<rgba32float, read>;
@group(0) @binding(2) var p_tex: texture_storage_2d<rgba32float, write>;
#endif
#if PV
const DB: u32 = ${DB}u;     // output texels (4 dims each) per invocation
@group(0) @binding(1) var p_tex: texture_storage_2d<rgba32float, read>;
@group(0) @binding(2) var v_tex: texture_storage_2d<rgba32float, read>;
@group(0) @binding(3) var<storage, read_write> out: array<vec4<f32>>;
#endif
#else
struct Params {
    n_heads: u32,
    group: u32,             // query heads per kv head
    n_queries: u32,
    tiles: u32,             // workgroups per kv head: ceil(n_queries · group / (WG · R))
    prefix_len: u32,
    prefix_valid: u32,
    suffix_valid: u32,
    block_len: u32,         // ≥ 1, clamped by the launcher so block arithmetic cannot overflow
    suffix_block_base: u32,
    flags: u32,             // TAIL_BLOCK1 | DROP_SUFFIX_KEYS | QUERIES_ARE_PREFIX | OWN_BLOCK
    scale: f32,
    out_stride4: u32,       // vec4s per output row (Hq · HEAD_DIM / 4)
    // Per operand: vec4 offset of head 0 within a row, vec4s between rows.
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
    suffix_head: u32,       // suffix tokens in a block of their own ahead of the rest
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> qs: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> pk: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> pv: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> sk: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> sv: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> out: array<vec4<f32>>;

const HEAD_DIM: u32 = ${HEAD_DIM}u;
const D4: u32 = HEAD_DIM / 4u;
const NCH: u32 = ${NCH}u;   // head-dim chunks
const CH: u32 = D4 / NCH;   // vec4s per chunk (≤ 32)
const WG: u32 = ${WG}u;     // lanes per workgroup
const R: u32 = ${R}u;       // query slots per lane
const BK: u32 = ${BK}u;     // keys per K/V tile
// TAIL_BLOCK1, DROP_SUFFIX_KEYS, QUERIES_ARE_PREFIX and OWN_BLOCK (the `flags` bits) are emitted
// ahead of this source from the Rust launcher's flag enum.

// vec4 `c` of key `key`'s row: suffix or prefix, V (`value`) or K.
fn kv_vec4(suffix: bool, value: bool, key: u32, c: u32) -> vec4<f32> {
    if (suffix) {
        if (value) {
            return sv[p.sv_off4 + key * p.sv_stride4 + c];
        }
        return sk[p.sk_off4 + key * p.sk_stride4 + c];
    }
    if (value) {
        return pv[p.pv_off4 + key * p.pv_stride4 + c];
    }
    return pk[p.pk_off4 + key * p.pk_stride4 + c];
}

#if SGKV
// Subgroup-shared K/V rows (CPU adapters with one fixed subgroup size SG): no tiles. Each lane loads
// vec4s sid, sid + SG, … of every head-dim chunk of a row, and subgroupShuffle hands each vec4 to
// every lane: one load instruction per lane yields SG vec4s instead of one. On lavapipe a load is
// a loop over the SIMD lanes while a shuffle by a constant lane (these loops unroll) is a vector
// permute, so the per-key cost falls by about SG× on the loads that dominate it.
const SG: u32 = ${SG}u;
const PER: u32 = (CH + SG - 1u) / SG;  // loads per lane per chunk

// This lane's share of row `key` of kv head `kvh`: K when `value` is false, else V.
fn row_share(suffix: bool, value: bool, key: u32, kvh: u32, sid: u32) -> array<vec4<f32>, NCH * PER> {
    var mine: array<vec4<f32>, NCH * PER>;
    for (var h = 0u; h < NCH; h++) {
        for (var u = 0u; u < PER; u++) {
            // Lanes past the chunk's end repeat its last vec4 (never shuffled out).
            let c = kvh * D4 + h * CH + min(sid + u * SG, CH - 1u);
            mine[h * PER + u] = kv_vec4(suffix, value, key, c);
        }
    }
    return mine;
}
#else
var<workgroup> kt: array<vec4<f32>, BK * D4>;
var<workgroup> vt: array<vec4<f32>, BK * D4>;
#endif

#endif

// Lowest finite f32: the running max before the first key (WGSL has no infinity literal).
const LOWEST: f32 = -3.4028234663852886e38;

// Suffix tokens in the first `b` suffix blocks (the head block first, if any), saturating at
// suffix_valid + 1 so no product overflows.
fn suffix_tokens_in(b: u32) -> u32 {
    let h = p.suffix_head;
    let cap = p.suffix_valid + 1u;
    if (b == 0u) {
        return 0u;
    }
    let rest = select(b, b - 1u, h > 0u);   // full blocks after the head block
    let blocks_cap = cap / p.block_len + 1u;
    return min(h + min(rest, blocks_cap) * p.block_len, cap);
}

// Visible keys of query row r (zero ranges for a padded or out-of-range row).
fn visible(r: u32) -> vec3<u32> {
    let tail = (p.flags & TAIL_BLOCK1) != 0u;
    var valid: bool;
    var qb: u32;
    if ((p.flags & QUERIES_ARE_PREFIX) != 0u) {
        valid = r < p.prefix_valid;
        qb = select(0u, 1u, tail && r + 1u == p.prefix_len);
    } else {
        valid = r < p.suffix_valid;
        let h = p.suffix_head;
        qb = p.suffix_block_base + select(select(0u, 1u, h > 0u) + (r - h) / p.block_len, 0u, r < h);
    }
    var v = vec3<u32>(0u);
    if (valid) {
        v.x = p.prefix_valid;
        if (tail && qb == 0u) {
            v.x = min(v.x, p.prefix_len - 1u);
        }
        if ((p.flags & DROP_SUFFIX_KEYS) == 0u && qb >= p.suffix_block_base) {
            let seen = qb - p.suffix_block_base + 1u;                      // suffix blocks visible
            v.z = min(suffix_tokens_in(seen), p.suffix_valid);
            if ((p.flags & OWN_BLOCK) != 0u) {
                v.y = min(suffix_tokens_in(seen - 1u), v.z);
            }
        }
    }
    return v;
}

#if GEMM
// Invocation i of a pass over `p.total`; the x-major grid of 64-lane workgroups.
fn invocation(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * 64u + lid;
}

// (head, first query row, column block) of invocation i: column blocks fastest, so neighbouring
// lanes share the query rows they load.
fn block_of(i: u32) -> vec3<u32> {
    let rest = i / p.col_blocks;
    return vec3<u32>(rest / p.row_blocks, (rest % p.row_blocks) * QR, i % p.col_blocks);
}

#if SCORES
@compute @workgroup_size(64)
fn scores(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = invocation(wid, nwg, lid);
    if (i >= p.total) {
        return;
    }
    let b = block_of(i);
    let qx = b.x * D4;
    let kx = (b.x / p.group) * D4;
    let j0 = b.z * KB;
    var qrow: array<u32, QR>;
    for (var r = 0u; r < QR; r++) {
        qrow[r] = min(b.y + r, p.n_queries - 1u);
    }
    var krow: array<u32, KB>;
    for (var j = 0u; j < KB; j++) {
        krow[j] = min(j0 + j, p.n_keys - 1u);
    }
    // acc[r][t]: row r's scores against keys j0 + 4t .. j0 + 4t + 3.
    var acc: array<array<vec4<f32>, KT>, QR>;
    for (var c = 0u; c < D4; c++) {
        var kt: array<vec4<f32>, KB>;
        for (var j = 0u; j < KB; j++) {
            kt[j] = textureLoad(k_tex, vec2<u32>(kx + c, krow[j]));
        }
        for (var r = 0u; r < QR; r++) {
            let q = textureLoad(q_tex, vec2<u32>(qx + c, qrow[r]));
            for (var t = 0u; t < KT; t++) {
                acc[r][t] += vec4<f32>(dot(q, kt[4u * t]), dot(q, kt[4u * t + 1u]),
                                       dot(q, kt[4u * t + 2u]), dot(q, kt[4u * t + 3u]));
            }
        }
    }
    let sx = b.x * p.key_texels + KT * b.z;
    for (var r = 0u; r < QR; r++) {
        if (b.y + r < p.n_queries) {
            for (var t = 0u; t < KT; t++) {
                textureStore(s_tex, vec2<u32>(sx + t, b.y + r), acc[r][t] * p.scale);
            }
        }
    }
}
#endif

#if SOFTMAX
// Which of keys 4c .. 4c + 3 (global indices) a row with visible ranges v sees.
fn seen4(v: vec3<u32>, c: u32) -> vec4<bool> {
    let g = vec4<u32>(4u * c) + vec4<u32>(0u, 1u, 2u, 3u);
    let sfx = g - vec4<u32>(p.prefix_len);
    return (g < vec4<u32>(v.x))
        | ((g >= vec4<u32>(p.prefix_len)) & (sfx >= vec4<u32>(v.y)) & (sfx < vec4<u32>(v.z)));
}

@compute @workgroup_size(64)
fn softmax(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let i = invocation(wid, nwg, lid);
    if (i >= p.total) {
        return;
    }
    let r = i % p.n_queries;
    let x0 = (i / p.n_queries) * p.key_texels;
    let v = visible(r);
    var m = LOWEST;
    for (var c = 0u; c < p.key_texels; c++) {
        let s = select(vec4<f32>(LOWEST), textureLoad(s_tex, vec2<u32>(x0 + c, r)), seen4(v, c));
        m = max(m, max(max(s.x, s.y), max(s.z, s.w)));
    }
    var l = 0.0;
    for (var c = 0u; c < p.key_texels; c++) {
        let s = textureLoad(s_tex, vec2<u32>(x0 + c, r));
        let e = select(vec4<f32>(0.0), exp(s - m), seen4(v, c));
        l += e.x + e.y + e.z + e.w;
    }
    // l == 0: the row sees no key, and its weights (hence its output) are exact zeros.
    let inv = select(0.0, 1.0 / l, l > 0.0);
    for (var c = 0u; c < p.key_texels; c++) {
        let s = textureLoad(s_tex, vec2<u32>(x0 + c, r));
        let e = select(vec4<f32>(0.0), exp(s - m), seen4(v, c));
        textureStore(p_tex, vec2<u32>(x0 + c, r), e * inv);
    }
}
#endif

#if PV
@compute @workgroup_size(64)
fn pv(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
      @builtin(local_invocation_index) lid: u32) {
    let i = invocation(wid, nwg, lid);
    if (i >= p.total) {
        return;
    }
    let b = block_of(i);
    let px = b.x * p.key_texels;
    let vx = (b.x / p.group) * D4 + b.z * DB;
    var qrow: array<u32, QR>;
    for (var r = 0u; r < QR; r++) {
        qrow[r] = min(b.y + r, p.n_queries - 1u);
    }
    var acc: array<array<vec4<f32>, DB>, QR>;
    for (var c = 0u; c < p.key_texels; c++) {
        // Keys 4c .. 4c + 3; lines past the last key repeat it (their weights are 0, and every
        // staged line is finite: padding tokens are staged as zeros).
        var vt: array<array<vec4<f32>, DB>, 4>;
        for (var j = 0u; j < 4u; j++) {
            let line = min(4u * c + j, p.n_keys - 1u);
            for (var e = 0u; e < DB; e++) {
                vt[j][e] = textureLoad(v_tex, vec2<u32>(vx + e, line));
            }
        }
        for (var r = 0u; r < QR; r++) {
            let w = textureLoad(p_tex, vec2<u32>(px + c, qrow[r]));
            for (var e = 0u; e < DB; e++) {
                acc[r][e] += w.x * vt[0][e] + w.y * vt[1][e] + w.z * vt[2][e] + w.w * vt[3][e];
            }
        }
    }
    let o = b.x * D4 + b.z * DB;
    for (var r = 0u; r < QR; r++) {
        if (b.y + r < p.n_queries) {
            for (var e = 0u; e < DB; e++) {
                out[(b.y + r) * p.out_stride4 + o + e] = acc[r][e];
            }
        }
    }
}
#endif
#else
@compute @workgroup_size(WG)
#if SGKV
fn attention(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32, @builtin(subgroup_invocation_id) sid: u32) {
#else
fn attention(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
#endif
    let wg = wid.x + wid.y * nwg.x;
    let kvh = wg / p.tiles;
    if (kvh >= p.n_kv_heads) {
        return; // grid padding (uniform: the whole workgroup leaves)
    }
    let n_slots = p.n_queries * p.group;
    let slot0 = (wg % p.tiles) * WG * R;

    // Function-local arrays, indexed only by counters of loops as long as they are, which
    // lavapipe unrolls into constant indices.
    var q: array<array<array<vec4<f32>, CH>, NCH>, R>;    // pre-multiplied by the scale
    var acc: array<array<array<vec4<f32>, CH>, NCH>, R>;  // Σ exp(s - m) · v
    var m: array<f32, R>;          // running max score
    var l: array<f32, R>;          // Σ exp(s - m)
    var rng: array<vec3<u32>, R>;  // visible keys: prefix 0..x, suffix y..z

    for (var i = 0u; i < R; i++) {
        let s = slot0 + i * WG + lid;
        m[i] = LOWEST;
        l[i] = 0.0;
        rng[i] = vec3<u32>(0u);
        let r = s / p.group;
        let qb = p.q_off4 + r * p.q_stride4 + (kvh * p.group + s % p.group) * D4;
        let live = s < n_slots;
        if (live) {
            rng[i] = visible(r);
        }
        for (var h = 0u; h < NCH; h++) {
            for (var c = 0u; c < CH; c++) {
                acc[i][h][c] = vec4<f32>(0.0);
                q[i][h][c] = vec4<f32>(0.0);
                if (live) {
                    q[i][h][c] = qs[qb + h * CH + c] * p.scale;
                }
            }
        }
    }

    // The workgroup's key ranges: every range bound grows with the row, so the first row and
    // the last valid one span them (all empty when the first row is padding).
    let r_lo = slot0 / p.group;
    let n_valid = select(p.suffix_valid, p.prefix_valid, (p.flags & QUERIES_ARE_PREFIX) != 0u);
    var lo = vec3<u32>(0u);
    var hi = vec3<u32>(0u);
    if (r_lo < n_valid) {
        let r_hi = min((min(slot0 + WG * R, n_slots) - 1u) / p.group, n_valid - 1u);
        lo = visible(r_lo);
        hi = visible(r_hi);
    }
    // Prefix keys 0..hi.x, then suffix keys lo.y..hi.z, BK at a time. Every key in range is valid
    // (the ranges stop at the valid counts), so the tiles hold no padding: a masked key's weight
    // is an exact 0 against a finite value row.
    for (var phase = 0u; phase < 2u; phase++) {
        let suffix = phase == 1u;
        let begin = select(0u, lo.y, suffix);
        let end = select(hi.x, hi.z, suffix);
        for (var t0 = begin; t0 < end; t0 += BK) {
            let n = min(BK, end - t0);
#if !SGKV
            workgroupBarrier(); // the previous tile is consumed
            for (var e = lid; e < n * D4; e += WG) {
                let j = t0 + e / D4;
                let c = kvh * D4 + e % D4;
                kt[e] = kv_vec4(suffix, false, j, c);
                vt[e] = kv_vec4(suffix, true, j, c);
            }
            workgroupBarrier();
#endif
            for (var j = 0u; j < n; j++) {
                let key = t0 + j;
#if SGKV
                let kmine = row_share(suffix, false, key, kvh, sid);
                let vmine = row_share(suffix, true, key, kvh, sid);
#endif
                // Initialised explicitly: Chromium's Tint does not re-zero an uninitialised `var`
                // declared in a loop on each iteration (naga does), so scores leaked across keys.
                var sc = array<f32, R>();
                for (var h = 0u; h < NCH; h++) {
                    for (var c = 0u; c < CH; c++) {
#if SGKV
                        let kv = subgroupShuffle(kmine[h * PER + c / SG], c % SG);
#else
                        let kv = kt[j * D4 + h * CH + c];
#endif
                        for (var i = 0u; i < R; i++) {
                            sc[i] += dot(q[i][h][c], kv);
                        }
                    }
                }
                // Online softmax: rescale by exp(m_old - m_new) every key (a branch on a growing max
                // saves nothing on SIMD CPU adapters, which run both sides).
                var cf: array<f32, R>;
                var w: array<f32, R>;
                for (var i = 0u; i < R; i++) {
                    let rg = rng[i];
                    let ok = select((key < rg.x), (key >= rg.y) && (key < rg.z), suffix);
                    let mn = select(m[i], max(m[i], sc[i]), ok);
                    cf[i] = exp(m[i] - mn);
                    w[i] = select(0.0, exp(sc[i] - mn), ok);
                    l[i] = l[i] * cf[i] + w[i];
                    m[i] = mn;
                }
                for (var h = 0u; h < NCH; h++) {
                    for (var c = 0u; c < CH; c++) {
#if SGKV
                        let vv = subgroupShuffle(vmine[h * PER + c / SG], c % SG);
#else
                        let vv = vt[j * D4 + h * CH + c];
#endif
                        for (var i = 0u; i < R; i++) {
                            acc[i][h][c] = acc[i][h][c] * cf[i] + w[i] * vv;
                        }
                    }
                }
            }
        }
    }

    for (var i = 0u; i < R; i++) {
        let s = slot0 + i * WG + lid;
        // l == 0 means no visible key: acc is still zero, and so is the row.
        let inv = select(0.0, 1.0 / l[i], l[i] > 0.0);
        let ob = (s / p.group) * p.out_stride4 + (kvh * p.group + s % p.group) * D4;
        if (s < n_slots) {
            for (var h = 0u; h < NCH; h++) {
                for (var c = 0u; c < CH; c++) {
                    out[ob + h * CH + c] = acc[i][h][c] * inv;
                }
            }
        }
    }
}
#endif
