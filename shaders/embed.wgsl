// Embeddings and patch plumbing (kernel family "embed"). One section per entry point, selected by a
// define (TIME, GATHER, IM2COL, SHUFFLE) so each variant declares only its own bindings. All are
// one invocation per output element (or per sin/cos pair), 64 per workgroup on a 1-D grid.
#if T_F16
enable f16;
#endif

fn flat_index(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * 64u + lid;
}

#if TIME
// Sinusoidal flow-time embedding: out[m] = [sin(2π t_m f_j)]_j ‖ [cos(2π t_m f_j)]_j, f_j = 1/period_j.
// t·f reaches hundreds of turns, where an f32 angle and GPU sin lose accuracy, so the phase is
// reduced in turns first: t = t_hi + t_lo and f = f_hi + f_lo with t_hi, f_hi of 12 significant bits,
// so t_hi·f_hi and t_lo·f_hi are exact in f32 and so is dropping their whole turns (x − round(x)).
// Only t·f_lo (≤ 2^-11 of the total) is rounded. The turns handed to sincos_turns are within ±½.
struct Params {
    m: u32,
    dim: u32,
    half: u32,
    total: u32, // m · half
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> t: array<f32>;
@group(0) @binding(2) var<storage, read> freq: array<vec2<f32>>; // (f_hi, f_lo) turns per unit t
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

fn centered(x: f32) -> f32 {
    return x - round(x);
}

@compute @workgroup_size(64)
fn time_embedding(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= p.total) {
        return;
    }
    let j = i % p.half;
    let m = i / p.half;
    let tv = t[m];
    let f = freq[j];
    let t_hi = bitcast<f32>(bitcast<u32>(tv) & 0xfffff000u);
    let t_lo = tv - t_hi;
    let turns = centered(centered(t_hi * f.x) + centered(t_lo * f.x) + tv * f.y);
    let sc = sincos_turns(turns);
    out[m * p.dim + j] = sc.x;
    out[m * p.dim + p.half + j] = sc.y;
}
#endif

#if GATHER
// Token-embedding gather: out[m, :] = table[ids[m], :] · scale. The table is stored as T_F32, T_F16
// or T_BF16 (packed two per u32, low half = even element) with rows `stride` elements apart, or
// with T_TEX in a weight texture (gpu::WeightTexture: 16-byte texels blocked by 8 rows). An id
// past the vocabulary gives a zero row instead of an out-of-bounds read (the host validates ids).
struct Params {
    dim: u32,
    vocab: u32,
    stride: u32,
    total: u32, // m · dim
    scale: f32,
    accumulate: u32, // 1: out += row (image tokens into a prefix the text gather wrote)
    h_log2: u32, // T_TEX: log2 of the texture lines per layer (31: one layer)
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> ids: array<u32>;
#if T_TEX
@group(0) @binding(2) var table: texture_storage_2d_array<rgba32uint, read>;
#else
#if T_F32
@group(0) @binding(2) var<storage, read> table: array<f32>;
#endif
#if T_F16
@group(0) @binding(2) var<storage, read> table: array<f16>;
#endif
#if T_BF16
@group(0) @binding(2) var<storage, read> table: array<u32>;
#endif
#endif
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

// Element e of the table (row e / stride, column e % stride).
fn load(e: u32) -> f32 {
#if T_TEX
    let row = e / p.stride;
    let col = e % p.stride;
#if T_F32
    let per = 4u;
#else
    let per = 8u;
#endif
    let line = row >> 3u;
    let xy = vec2<u32>(8u * (col / per) + (row & 7u), line & ((1u << p.h_log2) - 1u));
    let texel = textureLoad(table, xy, line >> p.h_log2);
    let c = col % per;
#if T_F32
    return bitcast<f32>(texel[c]);
#endif
#if T_F16
    return unpack2x16float(texel[c / 2u])[c % 2u];
#endif
#if T_BF16
    let word = texel[c / 2u];
    return bitcast<f32>(select(word & 0xffff0000u, word << 16u, c % 2u == 0u));
#endif
#else
#if T_BF16
    let word = table[e / 2u];
    return bitcast<f32>(select(word & 0xffff0000u, word << 16u, e % 2u == 0u));
#else
    return f32(table[e]);
#endif
#endif
}

@compute @workgroup_size(64)
fn gather(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= p.total) {
        return;
    }
    let id = ids[i / p.dim];
    var v = 0.0;
    if (id < p.vocab) {
        v = load(id * p.stride + i % p.dim) * p.scale;
    }
    if (p.accumulate != 0u) {
        out[i] = out[i] + v;
    } else {
        out[i] = v;
    }
}
#endif

#if IM2COL
// im2col for a stride-p, kernel-p convolution: image [C, H, W] → patches [(H/p)·(W/p), C·p·p],
// patches in row-major (py, px) order and columns in (c, ky, kx) order, the flattening of a PyTorch
// Conv2d weight [D, C, p, p] — so patches · weightᵀ is the convolution.
struct Params {
    height: u32,
    width: u32,
    patch_size: u32,
    patches_x: u32, // W / p
    k: u32,         // C · p · p
    total: u32,     // patches · k
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> image: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn im2col(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= p.total) {
        return;
    }
    let n = i / p.k;
    let col = i % p.k;
    let ps = p.patch_size;
    let c = col / (ps * ps);
    let ky = (col / ps) % ps;
    let kx = col % ps;
    let y = (n / p.patches_x) * ps + ky;
    let x = (n % p.patches_x) * ps + kx;
    out[i] = image[(c * p.height + y) * p.width + x];
}
#endif

#if SHUFFLE
// Idefics3 pixel shuffle (space-to-depth), scale s: x [seq, D] on a side×side grid →
// out [seq/s², D·s²] with out[h2·(side/s) + w2, (hr·s + wr)·D + d] = x[(h2·s + hr)·side + w2·s + wr, d].
struct Params {
    dim: u32,
    scale: u32,
    side: u32,
    out_cols: u32, // D · s²
    total: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(64)
fn pixel_shuffle(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_index) lid: u32) {
    let i = flat_index(wid, nwg, lid);
    if (i >= p.total) {
        return;
    }
    let row = i / p.out_cols;
    let f = i % p.out_cols;
    let side_out = p.side / p.scale;
    let h = (row / side_out) * p.scale + f / (p.dim * p.scale);
    let w = (row % side_out) * p.scale + (f / p.dim) % p.scale;
    out[i] = x[(h * p.side + w) * p.dim + f % p.dim];
}
#endif
