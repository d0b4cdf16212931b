// Roofline probes (kernel family "roofline"): the adapter's own peak FMA rate and copy bandwidth,
// which the benchmarks report every kernel against.

struct Params {
    n: u32,      // fma: invocations that store; copy: vec4 elements
    iters: u32,  // fma: loop trips
    _a: u32,
    _b: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> dst: array<vec4<f32>>;

// Independent vec4 FMA chains per invocation (4, or 8 with CHAINS8: enough to hide FMA latency, few
// enough to stay in registers), each stepped ${UNROLL} times per loop trip: 8·chains·UNROLL FLOPs per
// trip, no memory traffic. The unrolled body (written out by the launcher) matters on CPU adapters:
// lavapipe runs every loop under an execution mask and blends each loop-carried variable once per
// trip, so one FMA per chain per trip measured a third of what the same FMAs reach unrolled
// (24–31 vs 80–104 GFLOP/s on the CI machine). The benchmarks keep the fastest variant.
@compute @workgroup_size(64)
fn fma_peak(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    let s = src[0];
    let b = s + vec4<f32>(f32(i) * 1e-9);
    let c = s * 0.5;
    var a0 = b;
    var a1 = b + 1.0;
    var a2 = b + 2.0;
    var a3 = b + 3.0;
#if CHAINS8
    var a4 = b + 4.0;
    var a5 = b + 5.0;
    var a6 = b + 6.0;
    var a7 = b + 7.0;
#endif
    for (var t = 0u; t < p.iters; t++) {
${BODY}
    }
    var r = a0 + a1 + a2 + a3;
#if CHAINS8
    r += a4 + a5 + a6 + a7;
#endif
    if (i < p.n) {
        dst[i] = r;
    }
}

// Streaming copy: one vec4 per invocation.
@compute @workgroup_size(64)
fn copy(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i < p.n) {
        dst[i] = src[i];
    }
}
