// Fused attention with online softmax (kernel family "attention").
//
// out[r, h] = softmax_k(scale · q[r, h] · k[k, h/G]) · v[k, h/G] over the keys query r may see, with
// G = Hq / Hkv query heads per kv head (GQA/MQA). Keys are the global sequence [prefix ; suffix];
// queries are either the prefix tokens or the suffix tokens of that sequence (QUERIES_ARE_PREFIX).
// The mask comes from token indices, never from a tensor: prefix token j < prefix_valid is block 0
// (block 1 for j == P-1 under TAIL_BLOCK1), suffix token i < suffix_valid is block
// suffix_block_base + i / block_len, and a key is visible iff block(key) <= block(query). Because
// every prefix key but the tail is block 0 and suffix blocks never decrease, the visible keys of a
// query are two index ranges computed up front: no per-key mask test, and the suffix loop stops at
// the first later block. Under OWN_BLOCK a suffix query sees only the suffix keys of its own block
// (block-diagonal between chunks: FlashVLA's causal-mask ablation), a range too.
//
// One invocation per (query, head); a workgroup is 64 consecutive queries of one head, so all lanes
// read the same K/V rows (what CPU adapters like lavapipe run best: no workgroup memory, no
// barriers). q and the accumulator live in private arrays sized by HEAD_DIM, specialised per
// pipeline. Every operand is read as vec4 (offsets and strides are multiples of 4 elements).
// Normalisation is deferred to the end; a query that sees no key writes exact zeros.

struct Params {
    n_heads: u32,
    group: u32,             // query heads per kv head
    n_queries: u32,
    q_tiles: u32,           // workgroups per head: ceil(n_queries / 64)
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
    _pad0: u32,
    _pad1: u32,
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
// TAIL_BLOCK1, DROP_SUFFIX_KEYS, QUERIES_ARE_PREFIX and OWN_BLOCK (the `flags` bits) are emitted
// ahead of this source from the Rust launcher's flag enum.
// Lowest finite f32: the running max before the first key (WGSL has no infinity literal).
const LOWEST: f32 = -3.4028234663852886e38;

var<private> q: array<vec4<f32>, D4>;    // query row, pre-multiplied by the softmax scale
var<private> acc: array<vec4<f32>, D4>;  // Σ exp(s - m) · v
var<private> m: f32;                     // running max score
var<private> l: f32;                     // Σ exp(s - m)

// Folds score `s` into the running max and sum; returns the weight of this key's value row.
// The accumulator is rescaled only when the max grows, which is rare after the first few keys.
fn online(s: f32) -> f32 {
    if (s > m) {
        let c = exp(m - s);
        l *= c;
        for (var i = 0u; i < D4; i++) {
            acc[i] *= c;
        }
        m = s;
    }
    let w = exp(s - m);
    l += w;
    return w;
}

@compute @workgroup_size(64)
fn attention(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let wg = wid.x + wid.y * nwg.x;
    let h = wg / p.q_tiles;
    let r = (wg % p.q_tiles) * 64u + lid;
    if (h >= p.n_heads || r >= p.n_queries) {
        return;
    }
    let kvh = h / p.group;
    let tail = (p.flags & TAIL_BLOCK1) != 0u;

    // The query's block and validity, by the same rules as the keys of its part of the sequence.
    var valid: bool;
    var qb: u32;
    if ((p.flags & QUERIES_ARE_PREFIX) != 0u) {
        valid = r < p.prefix_valid;
        qb = select(0u, 1u, tail && r + 1u == p.prefix_len);
    } else {
        valid = r < p.suffix_valid;
        qb = p.suffix_block_base + r / p.block_len;
    }

    // Visible keys: prefix 0..n_prefix, suffix s_start..n_suffix.
    var n_prefix = 0u;
    var n_suffix = 0u;
    var s_start = 0u;
    if (valid) {
        n_prefix = p.prefix_valid;
        if (tail && qb == 0u) {
            n_prefix = min(n_prefix, p.prefix_len - 1u);
        }
        if ((p.flags & DROP_SUFFIX_KEYS) == 0u && qb >= p.suffix_block_base) {
            let seen = qb - p.suffix_block_base + 1u;                      // suffix blocks visible
            let blocks = (p.suffix_valid + p.block_len - 1u) / p.block_len; // blocks with valid tokens
            n_suffix = select(seen * p.block_len, p.suffix_valid, seen >= blocks);
            if ((p.flags & OWN_BLOCK) != 0u) {
                s_start = min((seen - 1u) * p.block_len, n_suffix);
            }
        }
    }

    let qbase = p.q_off4 + r * p.q_stride4 + h * D4;
    for (var c = 0u; c < D4; c++) {
        q[c] = qs[qbase + c] * p.scale;
    }
    m = LOWEST;
    l = 0.0;

    let pkb = p.pk_off4 + kvh * D4;
    let pvb = p.pv_off4 + kvh * D4;
    for (var j = 0u; j < n_prefix; j++) {
        let kb = pkb + j * p.pk_stride4;
        var s = 0.0;
        for (var c = 0u; c < D4; c++) {
            s += dot(q[c], pk[kb + c]);
        }
        let w = online(s);
        let vb = pvb + j * p.pv_stride4;
        for (var c = 0u; c < D4; c++) {
            acc[c] += w * pv[vb + c];
        }
    }
    let skb = p.sk_off4 + kvh * D4;
    let svb = p.sv_off4 + kvh * D4;
    for (var i = s_start; i < n_suffix; i++) {
        let kb = skb + i * p.sk_stride4;
        var s = 0.0;
        for (var c = 0u; c < D4; c++) {
            s += dot(q[c], sk[kb + c]);
        }
        let w = online(s);
        let vb = svb + i * p.sv_stride4;
        for (var c = 0u; c < D4; c++) {
            acc[c] += w * sv[vb + c];
        }
    }

    // l == 0 means no visible key: acc is still zero, and so is the row.
    let inv = select(0.0, 1.0 / l, l > 0.0);
    let ob = r * p.out_stride4 + h * D4;
    for (var c = 0u; c < D4; c++) {
        out[ob + c] = acc[c] * inv;
    }
}
