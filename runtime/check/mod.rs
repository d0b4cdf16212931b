//! Kernel cases at realistic shapes, each able to verify itself against its CPU twin. `flashvla
//! check` runs them and prints a table; the benchmarks verify the same cases before timing them.

use crate::error::Result;
use crate::gpu::{DType, Gpu, SharedTile, Tensor};
use crate::kernels::attention::{AttentionShape, SuffixKeys};
use crate::kernels::linear::{Epilogue, LinearPath};
use crate::kernels::norm::{NormKind, WeightMode};
use crate::kernels::Dispatch;
use crate::util::{compare, Compare};

mod cases;
mod probes;
pub use cases::*;
pub use probes::{measure_roofline, FmaProbe, Roofline};

/// Runs the case's dispatches on fresh inputs and compares with the twin.
type Verify = Box<dyn Fn(&Gpu, &[&Dispatch]) -> Result<Compare>>;

/// One kernel launch at one shape, with its inputs resident and a way to check its output.
pub struct Case {
    pub kernel: String,
    pub shape: String,
    pub dispatches: Vec<Dispatch>,
    verify: Verify,
    /// Tolerances `verify` applies (printed in the report).
    pub atol: f32,
    pub rtol: f32,
}

impl Case {
    pub fn verify(&self, gpu: &Gpu) -> Result<Compare> {
        (self.verify)(gpu, &self.refs())
    }
    pub fn flops(&self) -> f64 {
        self.dispatches
            .iter()
            .flat_map(|d| d.steps())
            .map(|d| d.flops)
            .sum()
    }
    pub fn bytes(&self) -> f64 {
        self.dispatches
            .iter()
            .flat_map(|d| d.steps())
            .map(|d| d.bytes)
            .sum()
    }
    pub fn refs(&self) -> Vec<&Dispatch> {
        self.dispatches.iter().collect()
    }
}

/// Up to `n` row indices spread over `0..m`, first and last included. Large cases are verified on
/// these rows only: rows are independent in every kernel checked this way.
pub fn sample_rows(m: usize, n: usize) -> Vec<usize> {
    if m <= n {
        return (0..m).collect();
    }
    let mut v: Vec<usize> = (0..n).map(|i| i * (m - 1) / (n - 1)).collect();
    v.dedup();
    v
}

/// Reads `out`, keeps `rows` (each `width` wide) and compares them with `want`.
pub(crate) fn compare_rows(
    gpu: &Gpu,
    out: &Tensor,
    rows: &[usize],
    width: usize,
    want: &[f32],
    atol: f32,
    rtol: f32,
) -> Result<Compare> {
    let all = gpu.read(out)?;
    let got: Vec<f32> = rows
        .iter()
        .flat_map(|&r| all[r * width..(r + 1) * width].iter().copied())
        .collect();
    Ok(compare(&got, want, atol, rtol))
}

/// The shapes `flashvla check` runs: the real models' shapes, trimmed to what a software adapter
/// finishes in seconds.
pub fn check_cases(gpu: &Gpu) -> Vec<Result<Case>> {
    let bf = DType::Bf16;
    let mut v = vec![
        // SmolVLA expert: QKV (720 → 15·64 + 2·5·64) and SwiGLU MLP at a streaming tick (40 tokens).
        linear_case(gpu, 40, 1600, 720, bf, Epilogue::None, LinearPath::Auto, 1),
        linear_case(
            gpu,
            40,
            2048,
            720,
            bf,
            Epilogue::SwiGlu,
            LinearPath::Auto,
            2,
        ),
        linear_case(
            gpu,
            40,
            720,
            2048,
            bf,
            Epilogue::Residual,
            LinearPath::Auto,
            3,
        ),
        // π0.5 expert: GeGLU and the gated residual; the small-M path at 8 tokens.
        linear_case(
            gpu,
            50,
            1024,
            4096,
            bf,
            Epilogue::GatedResidual,
            LinearPath::Auto,
            4,
        ),
        linear_case(gpu, 8, 4096, 1024, bf, Epilogue::GeGlu, LinearPath::Auto, 5),
        linear_case(
            gpu,
            8,
            4096,
            1024,
            bf,
            Epilogue::GeGlu,
            LinearPath::SmallM,
            5,
        ),
        linear_case(
            gpu,
            1,
            1024,
            1024,
            DType::F32,
            Epilogue::Silu,
            LinearPath::SmallM,
            6,
        ),
        // SigLIP MLP (GELU-tanh) over a few patches.
        linear_case(
            gpu,
            64,
            3072,
            768,
            bf,
            Epilogue::GeluTanh,
            LinearPath::Auto,
            7,
        ),
        norm_case(gpu, 40, 720, NormKind::Rms, WeightMode::Plain, true, 8),
        norm_case(gpu, 50, 1024, NormKind::Rms, WeightMode::None, true, 9),
        norm_case(
            gpu,
            256,
            2048,
            NormKind::Rms,
            WeightMode::OnePlus,
            false,
            10,
        ),
        norm_case(
            gpu,
            256,
            1152,
            NormKind::Layer,
            WeightMode::Plain,
            false,
            11,
        ),
    ];
    if gpu.caps().f16 {
        v.push(linear_case(
            gpu,
            40,
            960,
            960,
            DType::F16,
            Epilogue::None,
            LinearPath::Auto,
            12,
        ));
        v.push(gather_case(gpu, 48, 4096, 960, DType::F16, 13));
    }
    // Every GPU-class linear candidate the tuner may pick on this device, explicitly (the
    // variant `Auto` runs is covered above): each shared-memory tile at a vision-like M past one
    // tile, each skinny split at a tick's rows, and the cooperative-matrix GEMM where offered.
    for (i, t) in SharedTile::ALL.into_iter().enumerate() {
        if t.fits(gpu.caps()) {
            let path = LinearPath::Shared(t);
            v.push(linear_case(
                gpu,
                130,
                200,
                300,
                bf,
                Epilogue::GeluTanh,
                path,
                40 + i as u64,
            ));
        }
    }
    for splits in [1u8, 2, 4] {
        let path = LinearPath::Skinny(splits);
        let seed = 50 + u64::from(splits);
        v.push(linear_case(
            gpu,
            40,
            300,
            720,
            bf,
            Epilogue::SwiGlu,
            path,
            seed,
        ));
    }
    if gpu.caps().coop_f32_8x8 {
        v.push(linear_case(
            gpu,
            130,
            200,
            300,
            bf,
            Epilogue::Residual,
            LinearPath::Coop,
            60,
        ));
    }
    v.extend([
        // Gemma (π0.5): 8 q + 1 kv heads of 256; SmolVLM: 15 + 5 of 64.
        rope_case(
            gpu,
            RopeShape {
                rows: 50,
                hq: 8,
                hkv: 1,
                d: 256,
                theta: 10_000.0,
                axes: 1,
            },
            14,
        ),
        rope_case(
            gpu,
            RopeShape {
                rows: 40,
                hq: 15,
                hkv: 5,
                d: 64,
                theta: 100_000.0,
                axes: 1,
            },
            15,
        ),
        // Qwen2.5-VL's vision RoPE: (h, w) over an 8 × 8 patch grid, 16 heads of 80.
        rope_case(
            gpu,
            RopeShape {
                rows: 64,
                hq: 16,
                hkv: 16,
                d: 80,
                theta: 10_000.0,
                axes: 2,
            },
            16,
        ),
        time_embedding_case(gpu, 10, 1024),
        time_embedding_case(gpu, 4, 720),
        gather_case(gpu, 48, 4096, 960, DType::Bf16, 16),
        // SigLIP B/16 patching at a reduced image size; SmolVLA's 32×32 → 8×8 pixel shuffle.
        patch_embed_case(gpu, 64, 16, 768, 17),
        pixel_shuffle_case(gpu, 32, 768, 4, 18),
        flow_case(gpu, 4, 10, 32, 19),
        flow_guided_case(gpu, 10, 32, 21),
        // SmolVLA expert streaming N=4, C=10 over a 1-camera prefix (64 image + 48 text + state):
        // self-attention and cross-attention layers; π0.5 (8/1 heads of 256) over 256 + 40 tokens.
        attention_case(
            gpu,
            "smolvla-self",
            streaming_attention_shape(15, 5, 64, 113, 4, 10, true, false),
            21,
        ),
        attention_case(
            gpu,
            "smolvla-cross",
            streaming_attention_shape(15, 5, 64, 113, 4, 10, true, true),
            22,
        ),
        attention_case(
            gpu,
            "pi05-stream",
            streaming_attention_shape(8, 1, 256, 296, 4, 10, false, false),
            23,
        ),
        // Isolated baselines: SmolVLA token-causal and π0.5 bidirectional over one 50-action chunk.
        attention_case(
            gpu,
            "smolvla-isolated",
            streaming_attention_shape(15, 5, 64, 113, 50, 1, true, false),
            24,
        ),
        attention_case(
            gpu,
            "pi05-isolated",
            streaming_attention_shape(8, 1, 256, 296, 1, 50, false, false),
            25,
        ),
        // SigLIP So400m (16 heads of 72) over 256 patches; B/16 (12 of 64).
        attention_case(
            gpu,
            "siglip-so400m",
            prefix_attention_shape(16, 16, 72, 256),
            26,
        ),
        attention_case(
            gpu,
            "siglip-b16",
            prefix_attention_shape(12, 12, 64, 256),
            27,
        ),
        // LingBot-VLA (docs/lingbot.md): the isolated [state ; 50 actions] suffix, the state in a
        // head block, over a 3-view prefix (3·64 + 24 tokens), 16/2 heads of 128; Qwen2.5-VL's
        // tower over one 224² view, 16 heads of 80 within its four 64-patch windows.
        attention_case(
            gpu,
            "lingbot-isolated",
            AttentionShape {
                block_len: 50,
                suffix_head: 1,
                ..streaming_attention_shape(16, 2, 128, 216, 1, 51, false, false)
            },
            28,
        ),
        attention_case(
            gpu,
            "qwen-vision-windows",
            AttentionShape {
                prefix_len: 0,
                prefix_valid: 0,
                suffix_len: 256,
                suffix_valid: 256,
                block_len: 64,
                suffix_keys: SuffixKeys::OwnBlock,
                ..streaming_attention_shape(16, 16, 80, 0, 4, 64, false, false)
            },
            29,
        ),
        // Qwen2.5-VL's patch merger: exact-erf GELU (16 merged tokens, a reduced width).
        linear_case(
            gpu,
            16,
            1280,
            1280,
            bf,
            Epilogue::GeluErf,
            LinearPath::Auto,
            30,
        ),
        flow_case(gpu, 5, 50, 32, 20),
        flow_guided_case(gpu, 50, 32, 22),
    ]);
    v
}

/// One row of the check table.
pub struct CheckRow {
    pub kernel: String,
    pub shape: String,
    pub max_abs: f32,
    pub max_rel: f32,
    pub pass: bool,
    pub error: Option<String>,
}

impl CheckRow {
    /// Verifies one case (or reports why it could not be built).
    pub fn of(gpu: &Gpu, case: Result<Case>) -> CheckRow {
        match case.and_then(|c| c.verify(gpu).map(|r| (c, r))) {
            Ok((c, r)) => CheckRow {
                kernel: c.kernel,
                shape: c.shape,
                max_abs: r.max_abs,
                max_rel: r.max_rel,
                pass: r.pass,
                error: None,
            },
            Err(e) => CheckRow {
                kernel: "?".into(),
                shape: String::new(),
                max_abs: f32::NAN,
                max_rel: f32::NAN,
                pass: false,
                error: Some(e.to_string()),
            },
        }
    }
}

/// Runs every check case and returns the table rows.
pub fn run_checks(gpu: &Gpu) -> Vec<CheckRow> {
    check_cases(gpu)
        .into_iter()
        .map(|c| CheckRow::of(gpu, c))
        .collect()
}
