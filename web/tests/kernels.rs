//! Kernels against their CPU twins in a real browser (headless Chromium's WebGPU: Dawn compiles the
//! WGSL with Tint, not naga, and runs it on SwiftShader). A kernel that is right under naga can be
//! wrong under Tint; the stream test would only say "the chunk is off", this says which kernel.
#![cfg(target_arch = "wasm32")]

use flashvla::gpu::KernelKnobs;
use flashvla::kernels::attention::{
    attention, attention_ref, Attention, AttentionCpu, AttentionShape, SuffixKeys, View, ViewCpu,
};
use flashvla::util::{compare, SplitMix};
use flashvla::{Gpu, GpuOptions};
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
