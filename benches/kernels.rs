//! Kernel microbenchmarks at the real models' shapes. Every case is first verified against its CPU
//! twin (a failing case aborts the bench), then timed with criterion; the closing table reports
//! GFLOP/s, GB/s and the fraction of the adapter's own roofline, all measured in this one run.
//!
//! `cargo bench --bench kernels` (quick set; `FLASHVLA_BENCH_FULL=1` adds M = 1024 and the largest
//! projections). Criterion filters work as usual: `cargo bench --bench kernels -- linear`.

use criterion::{Criterion, SamplingMode, Throughput};
use flashvla::check::{
    attention_case, flow_case, gather_case, linear_case, linear_case_in, measure_roofline,
    norm_case, patch_embed_case, pixel_shuffle_case, prefix_attention_shape, rope_case,
    streaming_attention_shape, time_embedding_case, Case, FmaProbe, Roofline, RopeShape,
};
use flashvla::kernels::linear::{Epilogue, LinearPath};
use flashvla::kernels::norm::{NormKind, WeightMode};
use flashvla::{DType, Gpu, WeightStorage};
use std::cell::RefCell;
use std::io::Write;
use std::time::Duration;

fn cases(gpu: &Gpu, full: bool) -> Vec<Case> {
    let mut ms = vec![1, 8, 40, 50, 256];
    // (K, N): SmolVLA expert MLP in/out, π0.5 expert QKV / MLP in / MLP out, SmolVLM QKV-ish.
    let mut kn = vec![
        (720, 2048),
        (2048, 720),
        (1024, 2560),
        (1024, 4096),
        (4096, 1024),
        (960, 2560),
    ];
    if full {
        ms.push(1024);
        kn.extend([(2048, 4096), (4096, 2048), (2560, 960)]);
    }
    let mut v = Vec::new();
    let mut seed = 100;
    for &m in &ms {
        for &(k, n) in &kn {
            seed += 1;
            v.push(
                linear_case(
                    gpu,
                    m,
                    n,
                    k,
                    DType::Bf16,
                    Epilogue::None,
                    LinearPath::Auto,
                    seed,
                )
                .expect("linear case"),
            );
        }
    }
    // The other weight storage at two expert shapes: on CPU adapters textures are the default and
    // buffers what GPUs use (gpu::WeightStorage), elsewhere the reverse.
    let other = match gpu.weight_storage() {
        WeightStorage::Texture => WeightStorage::Buffer,
        WeightStorage::Buffer => WeightStorage::Texture,
    };
    for &(m, k, n) in &[(40, 720, 2048), (50, 4096, 1024)] {
        v.push(
            linear_case_in(
                gpu,
                other,
                m,
                n,
                k,
                DType::Bf16,
                Epilogue::None,
                LinearPath::Auto,
                90,
            )
            .expect("linear case"),
        );
    }
    // The small-M path that GPUs take for M ≤ 8 (CPU adapters run `tiled`, see linear::choose_path).
    for &m in &[1, 8] {
        v.push(
            linear_case(
                gpu,
                m,
                2048,
                720,
                DType::Bf16,
                Epilogue::None,
                LinearPath::SmallM,
                60,
            )
            .unwrap(),
        );
        v.push(
            linear_case(
                gpu,
                m,
                1024,
                4096,
                DType::Bf16,
                Epilogue::None,
                LinearPath::SmallM,
                61,
            )
            .unwrap(),
        );
    }
    // Storage dtypes and fused epilogues at one expert shape.
    for dt in [DType::F32, DType::F16] {
        if dt == DType::F16 && !gpu.caps().f16 {
            continue;
        }
        v.push(linear_case(gpu, 40, 2048, 720, dt, Epilogue::None, LinearPath::Auto, 1).unwrap());
    }
    v.push(
        linear_case(
            gpu,
            40,
            2048,
            720,
            DType::Bf16,
            Epilogue::SwiGlu,
            LinearPath::Auto,
            2,
        )
        .unwrap(),
    );
    v.push(
        linear_case(
            gpu,
            50,
            1024,
            4096,
            DType::Bf16,
            Epilogue::GatedResidual,
            LinearPath::Auto,
            3,
        )
        .unwrap(),
    );
    for &(m, d) in &[(40, 720), (50, 1024), (256, 960), (1024, 2048)] {
        v.push(norm_case(gpu, m, d, NormKind::Rms, WeightMode::Plain, true, 7).unwrap());
    }
    v.push(
        norm_case(
            gpu,
            1024,
            1152,
            NormKind::Layer,
            WeightMode::Plain,
            false,
            8,
        )
        .unwrap(),
    );
    // Attention: streaming (N=4, C=10) and isolated (H=50) expert layers over prefixes of 16–1024
    // keys, SmolVLA (15/5 heads of 64) and π0.5 (8/1 of 256); a short VLM prompt; SigLIP prefix
    // self-attention.
    let mut prefixes = vec![16, 256];
    if full {
        prefixes.push(1024);
    }
    for &p in &prefixes {
        v.push(
            attention_case(
                gpu,
                "smolvla-stream",
                streaming_attention_shape(15, 5, 64, p, 4, 10, true, false),
                9,
            )
            .unwrap(),
        );
        v.push(
            attention_case(
                gpu,
                "smolvla-isolated",
                streaming_attention_shape(15, 5, 64, p, 50, 1, true, false),
                10,
            )
            .unwrap(),
        );
        v.push(
            attention_case(
                gpu,
                "pi05-stream",
                streaming_attention_shape(8, 1, 256, p, 4, 10, false, false),
                11,
            )
            .unwrap(),
        );
        v.push(
            attention_case(
                gpu,
                "pi05-isolated",
                streaming_attention_shape(8, 1, 256, p, 1, 50, false, false),
                12,
            )
            .unwrap(),
        );
    }
    v.push(
        attention_case(
            gpu,
            "smolvla-cross",
            streaming_attention_shape(15, 5, 64, 256, 4, 10, true, true),
            13,
        )
        .unwrap(),
    );
    // SmolVLA's VLM over a short prompt (no image): few (query, head) slots per kv head, where
    // the launcher gives each lane fewer of them.
    v.push(
        attention_case(
            gpu,
            "smolvla-prompt",
            prefix_attention_shape(15, 5, 64, 24),
            21,
        )
        .unwrap(),
    );
    v.push(
        attention_case(
            gpu,
            "siglip-b16",
            prefix_attention_shape(12, 12, 64, 256),
            14,
        )
        .unwrap(),
    );
    v.push(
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
        )
        .unwrap(),
    );
    v.push(
        rope_case(
            gpu,
            RopeShape {
                rows: 256,
                hq: 8,
                hkv: 1,
                d: 256,
                theta: 10_000.0,
                axes: 1,
            },
            16,
        )
        .unwrap(),
    );
    v.push(time_embedding_case(gpu, 10, 1024).unwrap());
    v.push(gather_case(gpu, 256, 8192, 2048, DType::Bf16, 17).unwrap());
    v.push(patch_embed_case(gpu, 224, 14, 1152, 18).unwrap());
    v.push(pixel_shuffle_case(gpu, 32, 768, 4, 19).unwrap());
    v.push(flow_case(gpu, 4, 10, 32, 20).unwrap());
    v
}

struct Row {
    kernel: String,
    shape: String,
    seconds: f64,
    flops: f64,
    bytes: f64,
    /// Compute-bound kernels (the GEMMs): the median fraction of the FMA peak over probe/kernel
    /// pairs timed back to back.
    paired: Option<f64>,
}

fn main() {
    let gpu = Gpu::from_env().unwrap_or_else(|e| panic!("benchmarks need an adapter: {e}"));
    let full = std::env::var("FLASHVLA_BENCH_FULL").is_ok_and(|v| v != "0");
    let roof: Roofline = measure_roofline(&gpu).expect("roofline probes");
    println!("adapter: {}", gpu.describe());
    println!(
        "roofline: FMA peak {:.1} GFLOP/s, copy {:.2} GB/s",
        roof.fma_gflops, roof.copy_gbs
    );

    let mut crit = Criterion::default()
        .configure_from_args()
        .sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    let probe = FmaProbe::new(&gpu).expect("FMA probe");
    let mut rows = Vec::new();
    for case in cases(&gpu, full) {
        let id = format!("{} {}", case.kernel, case.shape);
        if !crit_filter_matches(&id) {
            continue;
        }
        let r = case.verify(&gpu).expect("verify");
        assert!(r.pass, "{id}: GPU result differs from the CPU twin (max abs {:e}, max rel {:e}); not timing a wrong kernel", r.max_abs, r.max_rel);
        let samples: RefCell<Vec<f64>> = RefCell::new(Vec::new());
        let refs = case.refs();
        {
            let mut g = crit.benchmark_group(&case.kernel);
            g.sampling_mode(SamplingMode::Flat);
            g.throughput(Throughput::Elements(case.flops() as u64));
            g.bench_function(&case.shape, |b| {
                b.iter_custom(|iters| {
                    let t = gpu.time(&refs, iters).expect("timing");
                    samples.borrow_mut().push(t.as_secs_f64() / iters as f64);
                    t
                })
            });
            g.finish();
        }
        let mut s = samples.into_inner();
        s.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let median = s[s.len() / 2];
        let paired = case.kernel.starts_with("linear") || case.kernel.starts_with("embed/patch");
        rows.push(Row {
            kernel: case.kernel.clone(),
            shape: case.shape.clone(),
            seconds: median,
            flops: case.flops(),
            bytes: case.bytes(),
            paired: paired.then(|| {
                probe
                    .paired_fraction(&gpu, &refs, case.flops(), 9)
                    .expect("paired timing")
            }),
        });
    }
    // The machine is shared: probe again at the end and keep the better peaks, so no kernel's
    // fraction is flattered by a probe that ran during a slow spell. Both probes and kernels are
    // medians of their samples.
    let end = measure_roofline(&gpu).expect("roofline probes");
    println!(
        "roofline at the end: FMA peak {:.1} GFLOP/s, copy {:.2} GB/s",
        end.fma_gflops, end.copy_gbs
    );
    let roof = Roofline {
        fma_gflops: roof.fma_gflops.max(end.fma_gflops),
        copy_gbs: roof.copy_gbs.max(end.copy_gbs),
    };
    report(&gpu, &roof, &rows);
}

/// Criterion's positional filter, applied before building expensive inputs' timings.
fn crit_filter_matches(id: &str) -> bool {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    args.is_empty() || args.iter().any(|f| id.contains(f.as_str()))
}

fn report(gpu: &Gpu, roof: &Roofline, rows: &[Row]) {
    let mut out = String::new();
    out += &format!("adapter: {}\n", gpu.describe());
    out += &format!(
        "weights: {} (FLASHVLA_WEIGHTS=buffer|texture)\n",
        gpu.weight_storage().name()
    );
    out += &format!(
        "roofline probes: FMA {:.1} GFLOP/s, copy {:.2} GB/s\n\n",
        roof.fma_gflops, roof.copy_gbs
    );
    out += "| kernel | shape | time | GFLOP/s | GB/s | % FMA peak | % FMA peak, paired | % roofline |\n|---|---|---:|---:|---:|---:|---:|---:|\n";
    for r in rows {
        let gflops = r.flops / r.seconds / 1e9;
        let gbs = r.bytes / r.seconds / 1e9;
        // Roofline time: the slower of doing the FLOPs at peak and moving the bytes at peak.
        let t_roof = (r.flops / (roof.fma_gflops * 1e9)).max(r.bytes / (roof.copy_gbs * 1e9));
        out += &format!(
            "| {} | {} | {:.3} ms | {:.2} | {:.2} | {:.0}% | {} | {:.0}% |\n",
            r.kernel,
            r.shape,
            r.seconds * 1e3,
            gflops,
            gbs,
            100.0 * gflops / roof.fma_gflops,
            r.paired.map_or("".into(), |f| format!("{:.0}%", 100.0 * f)),
            100.0 * t_roof / r.seconds
        );
    }
    println!("\n{out}");
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/flashvla-kernels.md");
    if let Ok(mut f) = std::fs::File::create(&path) {
        let _ = f.write_all(out.as_bytes());
        println!("table written to {}", path.display());
    }
}
