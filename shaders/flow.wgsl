// Flow-matching step of the streaming action decoder, and its counter-based Gaussian RNG (kernel
// family "flow").
//
// The action buffer holds N slots of S = C·A f32 values (slot 0 cleanest); v has the same layout.
// Per slot i: y_i = x_in[i] − delta[i]·v[i], with y_i = 0 for padding slots i ≥ n_valid.
// The step taken is the *runtime* `st.mode`, so one pipeline and bind group serve every tick:
//   EULER: x_out[i] = y_i (0 for i ≥ n_valid); no noise.
//   SHIFT: x_out[i] = y_{i+1} for i < N−1 (0 once i+1 ≥ n_valid), x_out[N−1] = fresh noise.
//   COLD:  x_out[i] = y_i for i < n_valid, x_out[n_valid] = fresh noise (if n_valid < N), 0 after.
//   (any other value runs as EULER; the host refuses to write such a state.)
//   st.pop != 0 and POP (a popped tensor is bound): popped = y_0. Otherwise popped is not written.
// RTC guidance (GUIDE, a `guide` [2, N·C·A] bound: the target, then the weights): with
// st.guidance = g ≠ 0 the velocity is first guided, v' = v − g·(target − (x − t·v))·weight with
// t = st.guide_time, and y_i uses v' (runtime/model/rtc.rs; LeRobot's RTC denoise step).
// Fresh noise is Philox4x32-10 + Box–Muller (NOISE_PHILOX), copied from `noise` [C, A]
// (NOISE_BUFFER), or 0 (NOISE_NONE, a dispatch built without a noise source).
//
// RNG layout: element e of a noise run uses Philox counter (e / 4, tick, 0, 0) under key
// (seed_lo, seed_hi); the 4 output words map to elements 4b..4b+3, words (0, 1) and (2, 3) each
// forming one Box–Muller pair. Each invocation owns one such block of 4 elements, so the fresh
// slot's element e gets the same value in SHIFT (slot N−1) and COLD (slot n_valid).
//
// Entry points: `update` (the flow step), `gaussian` (fills x_out with noise: one slot of S
// elements) and, in the BITS variant, `bits` (the raw Philox words, to check the integer math).

struct Params {
    n_slots: u32,
    slot_len: u32, // S = C·A elements per slot
    blocks: u32,   // ceil(S / 4): Philox blocks per slot
    _pad: u32,
}

// Rewritten by the caller between ticks (queue.write_buffer); the dispatch is never rebuilt.
struct State {
    key: vec2<u32>, // seed, low word first
    tick: u32,
    n_valid: u32,
    mode: u32, // MODE_*
    pop: u32,  // 0 or 1
    guide_time: f32, // RTC: LeRobot's time t of this step
    guidance: f32,   // RTC: g(t); 0 leaves v unguided
}

// MODE_* (the Rust `StepMode`) and NOISE_* (the noise source) are emitted ahead of this source.

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<uniform> st: State;
#if BITS
@group(0) @binding(2) var<storage, read_write> bits_out: array<u32>;
#else
@group(0) @binding(2) var<storage, read_write> x_out: array<f32>;
@group(0) @binding(3) var<storage, read_write> popped: array<f32>;
@group(0) @binding(4) var<storage, read> x_in: array<f32>;
@group(0) @binding(5) var<storage, read> v: array<f32>;
@group(0) @binding(6) var<storage, read> delta: array<f32>;
@group(0) @binding(7) var<storage, read> noise: array<f32>;
@group(0) @binding(8) var<storage, read> guide: array<f32>;

// Build-time: the fresh-noise source (0 none, 1 Philox, 2 `noise` buffer) and whether a popped
// tensor is bound (otherwise binding 3 aliases x_out and must never be written).
override NOISE: u32 = NOISE_PHILOX;
override POP: bool = false;
// Build-time: a `guide` is bound (the isolated decoder's dispatch); otherwise binding 8 is a dummy.
override GUIDE: bool = false;
#endif

const PHILOX_M0: u32 = 0xD2511F53u;
const PHILOX_M1: u32 = 0xCD9E8D57u;
const PHILOX_W0: u32 = 0x9E3779B9u;
const PHILOX_W1: u32 = 0xBB67AE85u;

// (high, low) words of the 64-bit product; WGSL has no widening multiply, so build it from
// 16-bit halves (every partial product fits in 32 bits).
fn mulhilo(a: u32, b: u32) -> vec2<u32> {
    let al = a & 0xffffu;
    let ah = a >> 16u;
    let bl = b & 0xffffu;
    let bh = b >> 16u;
    let ll = al * bl;
    let lh = al * bh;
    let hl = ah * bl;
    let mid = (ll >> 16u) + (lh & 0xffffu) + (hl & 0xffffu);
    return vec2<u32>(ah * bh + (lh >> 16u) + (hl >> 16u) + (mid >> 16u), a * b);
}

fn philox(counter: vec4<u32>, key: vec2<u32>) -> vec4<u32> {
    var c = counter;
    var k = key;
    for (var i = 0u; i < 10u; i++) {
        let p0 = mulhilo(PHILOX_M0, c.x);
        let p1 = mulhilo(PHILOX_M1, c.z);
        c = vec4<u32>(p1.x ^ c.y ^ k.x, p1.y, p0.x ^ c.w ^ k.y, p0.y);
        k += vec2<u32>(PHILOX_W0, PHILOX_W1);
    }
    return c;
}

fn block_bits(b: u32) -> vec4<u32> {
    return philox(vec4<u32>(b, st.tick, 0u, 0u), st.key);
}

#if !BITS
const TWO_NEG24: f32 = 5.9604644775390625e-8;

// Two N(0, 1) values from two words. u1 = (top 24 bits of a + 1)·2^-24 ∈ (0, 1]; θ is taken
// directly in [−½, ½) turns (sincos_turns, exact to f32 rounding on any device), and
// −r·cos(2π(u2 − ½)) = r·cos(2πu2).
fn box_muller(a: u32, b: u32) -> vec2<f32> {
    let m = a >> 8u;
    let u1 = (f32(m) + 1.0) * TWO_NEG24;
    // ln u1 near 1 from the exact w = 1 − u1 (a short log1p series): GPU log has an absolute,
    // not relative, error bound there, which sqrt would amplify into a visible error in r.
    let w = f32(0xffffffu - m) * TWO_NEG24;
    var ln_u1 = log(u1);
    if (w < 1.0 / 256.0) {
        ln_u1 = -w * (1.0 + w * (0.5 + w * (1.0 / 3.0 + w * 0.25)));
    }
    let r = sqrt(-2.0 * ln_u1);
    let sc = sincos_turns(f32(b >> 8u) * TWO_NEG24 - 0.5);
    return vec2<f32>(-r * sc.y, -r * sc.x);
}

fn gaussian4(b: u32) -> vec4<f32> {
    let u = block_bits(b);
    return vec4<f32>(box_muller(u.x, u.y), box_muller(u.z, u.w));
}

fn y(slot: u32, e: u32) -> f32 {
    if (slot >= st.n_valid) {
        return 0.0;
    }
    let i = slot * p.slot_len + e;
    var vi = v[i];
    if (GUIDE && st.guidance != 0.0) {
        // The same order of operations as LeRobot's torch code.
        let x1 = x_in[i] - st.guide_time * vi;
        let err = (guide[i] - x1) * guide[p.n_slots * p.slot_len + i];
        vi = vi - st.guidance * err;
    }
    return x_in[i] - delta[slot] * vi;
}

// The slot that receives fresh noise this tick, or 0xffffffff (never a slot) when none does.
fn fresh_slot() -> u32 {
    if (st.mode == MODE_SHIFT) {
        return p.n_slots - 1u;
    }
    if (st.mode == MODE_COLD) {
        return st.n_valid; // ≥ N: no room, so no fresh slot
    }
    return 0xffffffffu;
}

@compute @workgroup_size(64)
fn update(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let t = (wid.x + wid.y * nwg.x) * 64u + lid;
    let slot = t / p.blocks;
    let b = t % p.blocks;
    if (slot >= p.n_slots) {
        return;
    }
    let e0 = 4u * b;
    let base = slot * p.slot_len;
    if (slot == fresh_slot()) {
        var z = vec4<f32>(0.0);
        if (NOISE == NOISE_PHILOX) {
            z = gaussian4(b);
        }
        for (var j = 0u; j < 4u; j++) {
            let e = e0 + j;
            if (e < p.slot_len) {
                if (NOISE == NOISE_BUFFER) {
                    x_out[base + e] = noise[e];
                } else {
                    x_out[base + e] = z[j];
                }
            }
        }
    } else {
        let src = select(slot, slot + 1u, st.mode == MODE_SHIFT);
        for (var j = 0u; j < 4u; j++) {
            let e = e0 + j;
            if (e < p.slot_len) {
                x_out[base + e] = y(src, e);
            }
        }
    }
    if (POP && st.pop != 0u && slot == 0u) {
        for (var j = 0u; j < 4u; j++) {
            let e = e0 + j;
            if (e < p.slot_len) {
                popped[e] = y(0u, e);
            }
        }
    }
}

@compute @workgroup_size(64)
fn gaussian(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let b = (wid.x + wid.y * nwg.x) * 64u + lid;
    if (b >= p.blocks) {
        return;
    }
    let z = gaussian4(b);
    for (var j = 0u; j < 4u; j++) {
        let e = 4u * b + j;
        if (e < p.slot_len) {
            x_out[e] = z[j];
        }
    }
}
#else
@compute @workgroup_size(64)
fn bits(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let b = (wid.x + wid.y * nwg.x) * 64u + lid;
    if (b >= p.blocks) {
        return;
    }
    let u = block_bits(b);
    for (var j = 0u; j < 4u; j++) {
        let e = 4u * b + j;
        if (e < p.slot_len) {
            bits_out[e] = u[j];
        }
    }
}
#endif
