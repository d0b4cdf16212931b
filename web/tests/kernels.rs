//! Kernels against their CPU twins in a real browser (headless Chromium's WebGPU: Dawn compiles the
//! WGSL with Tint, not naga, and runs it on SwiftShader). A kernel that is right under naga can be
//! wrong under Tint; the stream test would only say "the chunk is off", this says which kernel.
#![cfg(target_arch = "wasm32")]

use flashvla::gpu::KernelKnobs;
use flashvla::kernels::attention::{
    attention, attention_ref, Attention, AttentionCpu, AttentionShape, SuffixKeys, View, ViewCpu,
};
use flashvla::kernels::linear::{linear, linear_ref, Epilogue, Linear, LinearPath};
use flashvla::util::{compare, SplitMix};
use flashvla::{DType, Gpu, GpuOptions, SharedTile};
use wasm_bindgen_test::*;

wasm_bindgen_test_configure!(run_in_browser);

const TOL: f32 = 1e-5;

fn shape(
    (n_heads, n_kv_heads, head_dim): (usize, usize, usize),
    (prefix_len, suffix_len, block_len): (usize, usize, usize),
    suffix_keys: SuffixKeys,
    queries_are_prefix: bool,
) -> AttentionShape {
    AttentionShape {
        n_heads,
        n_kv_heads,
        head_dim,
        prefix_len,
        prefix_valid: prefix_len,
        suffix_len,
        suffix_valid: suffix_len,
        block_len,
        suffix_block_base: 1,
        prefix_tail_block1: false,
        suffix_head: 0,
        suffix_keys,
        queries_are_prefix,
        scale: 1.0 / (head_dim as f32).sqrt(),
    }
}

/// One launch on separate Q, K, V tensors (offset 0, dense rows) vs the twin; the max abs error.
async fn check(g: &Gpu, s: AttentionShape, seed: u64) -> Result<f32, String> {
    let mut rng = SplitMix::new(seed);
    let mut fill = |n: usize| (0..n).map(|_| rng.uniform(-1.0, 1.0)).collect::<Vec<f32>>();
    let (qw, kw) = (s.n_heads * s.head_dim, s.n_kv_heads * s.head_dim);
    let nq = s.n_queries();
    let q = fill(nq * qw);
    let (pk, pv) = (fill(s.prefix_len * kw), fill(s.prefix_len * kw));
    let (sk, sv) = (fill(s.suffix_len * kw), fill(s.suffix_len * kw));
    let up = |d: &[f32], cols: usize| g.upload(d, &[d.len() / cols, cols]).unwrap();
    let (tq, tpk, tpv, tsk, tsv) = (
        up(&q, qw),
        up(&pk, kw),
        up(&pv, kw),
        up(&sk, kw),
        up(&sv, kw),
    );
    let out = up(&vec![f32::NAN; nq * qw], qw);
    let view = |tensor, stride| View {
        tensor,
        offset: 0,
        stride,
    };
    let suffix = s.suffix_keys != SuffixKeys::None;
    let d = attention(
        g,
        &Attention {
            q: view(&tq, qw),
            prefix_k: Some(view(&tpk, kw)),
            prefix_v: Some(view(&tpv, kw)),
            suffix_k: suffix.then(|| view(&tsk, kw)),
            suffix_v: suffix.then(|| view(&tsv, kw)),
            out: &out,
            shape: s,
        },
    )
    .map_err(|e| e.to_string())?;
    g.run(&[&d]).map_err(|e| e.to_string())?;
    let got = g.read_async(&out).await.map_err(|e| e.to_string())?;
    let cv = |data, stride| ViewCpu {
        data,
        offset: 0,
        stride,
    };
    let mut want = vec![0f32; nq * qw];
    attention_ref(
        &AttentionCpu {
            q: cv(&q, qw),
            prefix_k: Some(cv(&pk, kw)),
            prefix_v: Some(cv(&pv, kw)),
            suffix_k: suffix.then(|| cv(&sk, kw)),
            suffix_v: suffix.then(|| cv(&sv, kw)),
            shape: s,
        },
        &mut want,
    );
    let r = compare(&got, &want, TOL, TOL);
    if r.pass {
        Ok(r.max_abs)
    } else {
        Err(format!(
            "{s:?}: max abs err {:e} at {} (got {}, want {})",
            r.max_abs, r.worst_index, got[r.worst_index], want[r.worst_index]
        ))
    }
}

// Both paths, forced, one test each (wasm-bindgen-test-runner gives a test 20 s by default, and
// the two together took 16–19 s on a quiet machine): the fused kernel (what GPUs run) and the
// GEMM-shaped passes over storage textures (what CPU adapters run; SwiftShader may report itself
// as one).
#[wasm_bindgen_test]
async fn fused_attention_matches_its_twin() {
    attention_on(false).await;
}

#[wasm_bindgen_test]
async fn gemm_shaped_attention_matches_its_twin() {
    attention_on(true).await;
}

async fn attention_on(gemm: bool) {
    let opts = GpuOptions {
        kernels: KernelKnobs {
            attention_gemm: Some(gemm),
            ..KernelKnobs::default()
        },
        ..GpuOptions::default()
    };
    let g = Gpu::request(&opts).await.unwrap();
    attention_cases(&g, if gemm { "gemm" } else { "fused" }).await;
}

async fn attention_cases(g: &Gpu, path: &str) {
    // The demo's shapes (4 query heads over 2 kv heads, d 16): the expert's self-attention over
    // the prefix and its own chunks, its cross-attention (prefix keys only), the VLM's prefix; then
    // a SmolVLA-sized GQA group, longer sequences than one K/V tile, and a wide head dim.
    let cases = [
        shape((4, 2, 16), (12, 40, 10), SuffixKeys::UpToOwnBlock, false),
        shape((4, 2, 16), (12, 40, 10), SuffixKeys::None, false),
        shape((4, 2, 16), (12, 0, 10), SuffixKeys::None, true),
        shape((4, 4, 16), (5, 3, 3), SuffixKeys::UpToOwnBlock, false),
        shape((15, 5, 64), (70, 50, 10), SuffixKeys::UpToOwnBlock, false),
        shape((8, 1, 32), (150, 20, 10), SuffixKeys::OwnBlock, false),
        shape((2, 1, 256), (40, 0, 10), SuffixKeys::None, true),
    ];
    let mut failures = vec![];
    for (i, s) in cases.into_iter().enumerate() {
        match check(g, s, 7 + i as u64).await {
            Ok(e) => web_sys_log(&format!("{path} case {i}: ok, max abs err {e:e}")),
            Err(e) => failures.push(format!("{path} case {i}: {e}")),
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

fn web_sys_log(s: &str) {
    wasm_bindgen_test::console_log!("{s}");
}

/// One linear launch on `path` vs the twin (bf16 weights, with bias): Ok, or what differed.
async fn check_linear(
    g: &Gpu,
    path: LinearPath,
    (m, n, k): (usize, usize, usize),
    epilogue: Epilogue,
    seed: u64,
) -> Result<(), String> {
    let mut rng = SplitMix::new(seed);
    let w_rows = if epilogue.is_glu() { 2 * n } else { n };
    let x = rng.vec(m * k, 1.0);
    let w: Vec<f32> = rng
        .vec(w_rows * k, 0.5)
        .into_iter()
        .map(|v| DType::Bf16.round(v))
        .collect();
    let b = rng.vec(w_rows, 0.5);
    let init = rng.vec(m * n, 1.0);
    let e = |e: flashvla::Error| e.to_string();
    let xt = g.upload(&x, &[m, k]).map_err(e)?;
    let wt = g.upload_weight(&w, &[w_rows, k], DType::Bf16).map_err(e)?;
    let bt = g.upload(&b, &[w_rows]).map_err(e)?;
    let out = g.upload(&init, &[m, n]).map_err(e)?;
    let d = linear(
        g,
        &Linear {
            x: &xt,
            w: &wt,
            bias: Some(&bt),
            out: &out,
            epilogue,
            gate: None,
            level_bias: None,
            x_cols: None,
        },
        path,
    )
    .map_err(e)?;
    g.run(&[&d]).map_err(e)?;
    let got = g.read_async(&out).await.map_err(e)?;
    let mut want = init.clone();
    linear_ref(&x, &w, Some(&b), m, k, epilogue, None, None, &mut want);
    let tol = 1e-5 * (k as f32).sqrt().max(1.0);
    let r = compare(&got, &want, tol, 1e-5);
    if r.pass {
        Ok(())
    } else {
        Err(format!(
            "{}: max abs err {:e} at {}",
            d.label, r.max_abs, r.worst_index
        ))
    }
}

// The GPU-class linear candidates the tuner may pick, under Tint: each shared-memory tile and each
// skinny split (WebGPU has no subgroups here, so the workgroup-memory reduction), GLU and not.
#[wasm_bindgen_test]
async fn gpu_class_linear_candidates_match_their_twin() {
    let g = Gpu::request(&GpuOptions::default()).await.unwrap();
    let mut cases: Vec<(LinearPath, (usize, usize, usize))> = SharedTile::ALL
        .into_iter()
        .filter(|t| t.fits(g.caps()))
        .map(|t| (LinearPath::Shared(t), (70, 45, 150)))
        .collect();
    cases.extend([1u8, 2, 4].map(|s| (LinearPath::Skinny(s), (37, 45, 150))));
    let mut failures = vec![];
    for (i, (path, shape)) in cases.into_iter().enumerate() {
        for epi in [Epilogue::GeluTanh, Epilogue::SwiGlu, Epilogue::Residual] {
            match check_linear(&g, path, shape, epi, 30 + i as u64).await {
                Ok(()) => web_sys_log(&format!("{path:?} {epi:?}: ok")),
                Err(e) => failures.push(format!("{path:?} {epi:?}: {e}")),
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
