//! flashvla in a real browser: headless Chromium's WebGPU (SwiftShader, no `shader-f16`), driven
//! by wasm-bindgen-test through ChromeDriver (`.ci/run`; see web/README.md to run it by hand).
//!
//! The GPU stream is checked against the kernels' CPU twins on the same bytes, to the tolerance
//! the native GPU path is held to (tests/stream.rs), and bad checkpoints must be clear errors.
#![cfg(target_arch = "wasm32")]

use flashvla::util::compare;
use flashvla_web::{WebGpu, WebPolicy, WebStreamer};
use wasm_bindgen_test::*;

wasm_bindgen_test_configure!(run_in_browser);

const CONFIG: &str = include_str!("../../weights/demo/config.json");
const WEIGHTS: &[u8] = include_bytes!("../../weights/demo/model.safetensors");

/// The native GPU path's tolerance against the CPU twins (tests/stream.rs).
const TOL: f32 = 1e-4;

fn message(e: wasm_bindgen::JsValue) -> String {
    use wasm_bindgen::JsCast;
    e.unchecked_into::<js_sys::Error>().message().into()
}

/// `ticks` ticks of both streams, a fresh synthetic observation every other tick; returns the
/// worst difference.
async fn compare_streams(gpu: &mut WebStreamer, cpu: &mut WebStreamer, ticks: u32) -> f32 {
    let mut worst = 0f32;
    let mut chunks = 0;
    for k in 0..ticks {
        if k % 2 == 0 {
            gpu.observe_synthetic(k).unwrap();
            cpu.observe_synthetic(k).unwrap();
        }
        let (g, c) = (gpu.step().await.unwrap(), cpu.step().await.unwrap());
        assert_eq!(g.is_chunk(), c.is_chunk(), "tick {k}");
        chunks += usize::from(g.is_chunk());
        let (ga, ca) = (g.actions(), c.actions());
        let r = compare(&ga, &ca, TOL, TOL);
        assert!(
            r.pass,
            "tick {k}: browser GPU vs CPU twins: max abs err {:e} at {} (got {}, want {})",
            r.max_abs, r.worst_index, ga[r.worst_index], ca[r.worst_index]
        );
        worst = worst.max(r.max_abs);
    }
    assert!(chunks > 0, "the stream never left its cold start");
    worst
}

#[wasm_bindgen_test]
async fn the_browser_stream_equals_the_cpu_twin_stream() {
    let gpu = WebGpu::open().await.unwrap();
    web_sys_log(&format!(
        "adapter: {} (shader-f16 {}, subgroups {})",
        gpu.describe(),
        gpu.shader_f16(),
        gpu.subgroups()
    ));
    let on_gpu = WebPolicy::load_on_gpu(&gpu, CONFIG, WEIGHTS.to_vec()).unwrap();
    let on_cpu = WebPolicy::load_on_cpu(CONFIG, WEIGHTS.to_vec()).unwrap();
    assert_eq!(on_gpu.backend(), "gpu");
    let ticks = 3 * on_gpu.num_slots() as u32 + 1;
    let (mut g, mut c) = (on_gpu.streamer(5).unwrap(), on_cpu.streamer(5).unwrap());
    let worst = compare_streams(&mut g, &mut c, ticks).await;
    web_sys_log(&format!("worst difference over {ticks} ticks: {worst:e}"));
    // A reset starts the same episode again: the same stream, cold start first.
    g.reset().unwrap();
    c.reset().unwrap();
    compare_streams(&mut g, &mut c, on_gpu.num_slots() as u32 + 1).await;
}

/// The demo's weights re-stored as `dtype` (f16 or bf16), in memory.
fn restored(dtype: safetensors::Dtype) -> Vec<u8> {
    let st = safetensors::SafeTensors::deserialize(WEIGHTS).unwrap();
    let converted: Vec<(String, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(name, view)| {
            let values = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
            let bytes: Vec<u8> = match dtype {
                safetensors::Dtype::F16 => values
                    .flat_map(|x| half::f16::from_f32(x).to_le_bytes())
                    .collect(),
                _ => values
                    .flat_map(|x| half::bf16::from_f32(x).to_le_bytes())
                    .collect(),
            };
            (name, view.shape().to_vec(), bytes)
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = converted
        .iter()
        .map(|(n, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(dtype, s.clone(), b).unwrap(),
            )
        })
        .collect();
    safetensors::serialize(views, None).unwrap()
}

#[wasm_bindgen_test]
async fn half_precision_weights_run_without_shader_f16() {
    let gpu = WebGpu::open().await.unwrap();
    for dtype in [safetensors::Dtype::F16, safetensors::Dtype::BF16] {
        let bytes = restored(dtype);
        let on_gpu = WebPolicy::load_on_gpu(&gpu, CONFIG, bytes.clone()).unwrap();
        let on_cpu = WebPolicy::load_on_cpu(CONFIG, bytes).unwrap();
        let ticks = on_gpu.num_slots() as u32 + 2;
        let (mut g, mut c) = (on_gpu.streamer(3).unwrap(), on_cpu.streamer(3).unwrap());
        compare_streams(&mut g, &mut c, ticks).await;
    }
}

#[wasm_bindgen_test]
async fn a_bad_checkpoint_is_a_clear_error_and_the_device_stays_usable() {
    let gpu = WebGpu::open().await.unwrap();
    let load = |config: &str, bytes: Vec<u8>| {
        WebPolicy::load_on_gpu(&gpu, config, bytes)
            .map(|_| ())
            .map_err(|e| message(e.into()))
    };
    let truncated = load(CONFIG, WEIGHTS[..WEIGHTS.len() / 2].to_vec()).unwrap_err();
    assert!(truncated.contains("truncated"), "{truncated}");
    let garbage = load(CONFIG, b"not a safetensors file".to_vec()).unwrap_err();
    assert!(garbage.contains("safetensors"), "{garbage}");
    let not_json = load("{ family: ", WEIGHTS.to_vec()).unwrap_err();
    assert!(not_json.contains("config.json"), "{not_json}");
    let lerobot = load(r#"{"type": "smolvla"}"#, WEIGHTS.to_vec()).unwrap_err();
    assert!(lerobot.contains("canonical"), "{lerobot}");
    // A tensor missing: named.
    let st = safetensors::SafeTensors::deserialize(WEIGHTS).unwrap();
    let kept: Vec<(String, safetensors::tensor::TensorView)> = st
        .tensors()
        .into_iter()
        .filter(|(n, _)| n != "action_in_proj.weight")
        .collect();
    let missing = load(CONFIG, safetensors::serialize(kept, None).unwrap()).unwrap_err();
    assert!(missing.contains("action_in_proj.weight"), "{missing}");
    // After all that, the same device loads and streams the good checkpoint.
    let p = WebPolicy::load_on_gpu(&gpu, CONFIG, WEIGHTS.to_vec()).unwrap();
    let mut s = p.streamer(1).unwrap();
    let before = s.step().await.map(|_| ()).map_err(|e| message(e.into()));
    assert!(
        before.unwrap_err().contains("observe"),
        "step before observe"
    );
    s.observe_synthetic(0).unwrap();
    let step = s.step().await.unwrap();
    assert_eq!(step.actions().len(), p.chunk_size() * p.action_dim());
    assert!(step.actions().iter().all(|x| x.is_finite()));
}

fn web_sys_log(s: &str) {
    wasm_bindgen_test::console_log!("{s}");
}
