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

// Independent vec4 FMA chains per invocation (CHAINS of them: enough to hide FMA latency, few
// enough to stay in registers; the probe keeps the fastest), 8·CHAINS FLOPs per trip, no memory traffic.
@compute @workgroup_size(64)
fn fma_peak(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    let s = src[0];
    let b = s + vec4<f32>(f32(i) * 1e-9);
    let c = s * 0.5;
    var a0 = b;
    var a1 = b + 1.0;
#if CHAINS4
    var a2 = b + 2.0;
    var a3 = b + 3.0;
#endif
    for (var t = 0u; t < p.iters; t++) {
        a0 = fma(a0, b, c);
        a1 = fma(a1, b, c);
#if CHAINS4
        a2 = fma(a2, b, c);
        a3 = fma(a3, b, c);
#endif
    }
    var r = a0 + a1;
#if CHAINS4
    r += a2 + a3;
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
