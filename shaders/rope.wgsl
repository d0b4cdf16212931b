// Rotary position embedding, half-split, in place (kernel family "rope").
//
// x: [rows, row_stride] f32, typically a packed QKV row [q heads | k heads | v heads]. Heads
// h = 0..n_heads of width head_dim start at column col0 + h·head_dim (col0 already includes the
// first rotated head), so one dispatch rotates q and k and leaves v alone. For c < half = head_dim/2:
//   y[c] = x[c]·cos − x[c+half]·sin,  y[c+half] = x[c+half]·cos + x[c]·sin
// with (cos, sin) looked up from a host-computed table by the row's position: GPU sin/cos of angles
// in the hundreds of radians are too inexact. Positions past the table reuse its last row (the host
// validates positions; this only keeps a bad one from reading out of bounds).
// A row may carry `axes` positions (Qwen2.5-VL's vision RoPE: (h, w)); channel pair c turns with
// axis c / section, and the table's frequencies are laid out to match.
// One invocation per (row, head, c) pair, c fastest so neighbouring lanes touch neighbouring columns.

struct Params {
    n_rows: u32,
    half: u32,
    n_heads: u32,
    row_stride: u32,
    col0: u32,
    head_dim: u32,
    n_positions: u32, // rows of the cos/sin table
    total: u32,       // n_rows · n_heads · half
    axes: u32,        // positions per row
    section: u32,     // channel pairs per axis: half / axes
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> positions: array<u32>;
@group(0) @binding(2) var<storage, read> cos_sin: array<vec2<f32>>; // [n_positions, half] (cos, sin)
@group(0) @binding(3) var<storage, read_write> x: array<f32>;

@compute @workgroup_size(64)
fn rope(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i = (wid.x + wid.y * nwg.x) * 64u + lid;
    if (i >= p.total) {
        return;
    }
    let c = i % p.half;
    let pair = i / p.half;
    let head = pair % p.n_heads;
    let row = pair / p.n_heads;
    let pos = min(positions[row * p.axes + c / p.section], p.n_positions - 1u);
    let cs = cos_sin[pos * p.half + c];
    let a = row * p.row_stride + p.col0 + head * p.head_dim + c;
    let x1 = x[a];
    let x2 = x[a + p.half];
    x[a] = x1 * cs.x - x2 * cs.y;
    x[a + p.half] = x2 * cs.x + x1 * cs.y;
}
