//! `flashvla bench` and `flashvla bench-serve`.

use crate::args::count;
use crate::ui::{self, model_or_demo};
use flashvla::control::worker::{PolicySource, PolicyWorker, WorkerOptions};
use flashvla::Backend;
use std::path::PathBuf;
use std::process::ExitCode;

/// `bench --compare-tuning`: defaults against the tuner's choice, in one run.
fn compare_tuning(
    gpu: Option<std::sync::Arc<flashvla::Gpu>>,
    a: &BenchArgs,
) -> flashvla::Result<ExitCode> {
    let Some(gpu) = gpu else {
        return Err(flashvla::Error::Input(
            "--compare-tuning times GPU kernels: use --backend gpu".into(),
        ));
    };
    let preset = a.preset.as_deref().unwrap_or_default();
    let spinner = ui::spinner("comparing kernel variants");
    let r = flashvla::bench::compare::compare_tuning(
        gpu,
        preset,
        std::time::Duration::from_secs_f64(a.budget_s),
        a.reps,
        &mut |what| spinner.set_message(what.to_string()),
    );
    spinner.finish_and_clear();
    let r = r?;
    if a.json {
        println!(
            "{}",
            serde_json::to_string(&r).map_err(|e| flashvla::Error::Input(e.to_string()))?
        );
    } else {
        print!("{}", r.markdown());
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(clap::Args)]
pub struct BenchArgs {
    /// A random-weight policy at real expert dimensions: smolvla-expert or pi05-expert.
    #[arg(long, conflicts_with = "model")]
    preset: Option<String>,
    /// A checkpoint directory instead of a preset (default: the demo policy).
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = Backend::Auto)]
    backend: Backend,
    /// Steady streaming ticks to time.
    #[arg(long, default_value_t = 10, value_parser = count::<1, 1_000_000>)]
    ticks: usize,
    /// Isolated decodes to time (with --profile: timed repetitions of every dispatch and pass,
    /// at most 1000).
    #[arg(long, default_value_t = 3, value_parser = count::<1, 10_000>)]
    reps: usize,
    /// Instead of the streaming vs isolated comparison: time every dispatch of a vision pass
    /// (policies with cameras), a prefill and a streaming tick, and print them by kernel family
    /// and by layer, with the whole passes' wall times.
    #[arg(long)]
    profile: bool,
    /// With --profile: list the dispatches with their FLOP and byte counts, untimed (one
    /// observation's work; what docs/gpu-model.md's rooflines start from).
    #[arg(long, requires = "profile")]
    count: bool,
    /// Instead: profile the preset's passes under the default kernel variants, tune at its
    /// shapes, profile again under the tuned ones (and the defaults once more), and print both
    /// with their ratio. Needs --preset.
    #[arg(long, requires = "preset", conflicts_with = "profile")]
    compare_tuning: bool,
    /// The tuner's budget for --compare-tuning, seconds.
    #[arg(long, default_value_t = 120.0, value_parser = crate::args::seconds_f64)]
    budget_s: f64,
    #[arg(long)]
    json: bool,
}

pub fn bench(a: BenchArgs) -> flashvla::Result<ExitCode> {
    let gpu = ui::open_gpu(a.backend)?;
    if a.compare_tuning {
        return compare_tuning(gpu, &a);
    }
    let (name, policy) = match &a.preset {
        Some(p) => match flashvla::bench::preset_policy(gpu.clone(), p)? {
            Some(pol) => (p.clone(), pol),
            None => {
                return Err(flashvla::Error::Input(format!(
                    "unknown preset {p:?}; presets: {}",
                    flashvla::bench::presets().join(", ")
                )))
            }
        },
        None => {
            let dir = model_or_demo(&a.model)?;
            let device = gpu
                .clone()
                .map_or(flashvla::Device::CpuTwins, flashvla::Device::Gpu);
            let pol = ui::load_with(&dir, device)?;
            (dir.display().to_string(), pol)
        }
    };
    let adapter = gpu
        .as_ref()
        .map(|g| g.describe())
        .unwrap_or_else(|| "cpu twins".into());
    let tuning = gpu.as_ref().map(|g| g.tuning());
    if a.profile {
        let spinner = ui::spinner("profiling every dispatch");
        let p = flashvla::bench::profile_with(&policy, a.reps, !a.count);
        spinner.finish_and_clear();
        let p = p?;
        if a.json {
            println!(
                "{}",
                serde_json::json!({ "policy": name, "tuning": tuning, "profile": p })
            );
        } else {
            println!("profile of {name}");
            if let Some(t) = &tuning {
                println!("kernel variants: {}", t.describe());
            }
            print!("{}", p.markdown());
        }
        return Ok(ExitCode::SUCCESS);
    }
    let spinner = ui::spinner("benchmarking streaming and isolated decoding");
    let r = flashvla::bench::run(&policy, &adapter, a.ticks, a.reps);
    spinner.finish_and_clear();
    let r = r?;
    if a.json {
        println!(
            "{}",
            serde_json::json!({ "policy": name, "tuning": tuning, "report": r })
        );
    } else {
        println!("policy {name} on {adapter}");
        if let Some(t) = &tuning {
            println!("  kernel variants: {}", t.describe());
        }
        println!(
            "  prefix {} tokens; streaming {} tokens per tick vs isolated {} tokens x {} steps",
            r.prefix_tokens, r.stream_tokens, r.isolated_tokens, r.isolated_steps
        );
        println!(
            "  action decoding: streaming {:.2} ms per tick, isolated {:.2} ms per chunk -> {:.1}x",
            r.streaming_decode_ms, r.isolated_decode_ms, r.speedup
        );
        println!(
            "  end-to-end tick (prefill + decode): {:.2} ms (prefill {:.2} ms)",
            r.tick_ms, r.prefill_ms
        );
        if let Some(v) = r.vision_ms {
            println!(
                "  per observation: vision {v:.1} ms ({} camera{}), VLM prefill {:.1} ms",
                r.cameras,
                if r.cameras == 1 { "" } else { "s" },
                r.vlm_prefill_ms.unwrap_or(f64::NAN)
            );
        }
        if r.gpu_weight_mb > 0.0 {
            println!(
                "  weights on the GPU: {:.1} MiB; peak GPU storage (weights + both decoders): {:.1} MiB",
                r.gpu_weight_mb, r.peak_gpu_mb
            );
        }
        println!(
            "  host encode+submit per tick ({}): {:.1} us for {} dispatches ({:.2} us per dispatch), {} submit per tick",
            r.replay, r.encode_submit_us, r.dispatches_per_tick, r.encode_submit_us_per_dispatch, r.submits_per_tick
        );
        if r.replay == "vulkan-native" {
            println!(
                "  the same ticks re-encoded through wgpu: decode {:.2} ms, encode+submit {:.2} us per dispatch; wgpu encoding alone, measured apart: {:.2} us per dispatch",
                r.wgpu_decode_ms,
                r.wgpu_encode_submit_us_per_dispatch,
                r.encode_isolated_us_per_dispatch
            );
        } else {
            println!(
                "  of which encoding: {:.1} us ({:.2} us per dispatch); encoding alone, measured apart: {:.2} us per dispatch",
                r.encode_us,
                r.encode_us_per_dispatch,
                r.encode_isolated_us_per_dispatch
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `flashvla bench-serve`: the server's per-request overhead.
#[derive(clap::Args)]
pub struct BenchServeArgs {
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = Backend::Auto)]
    backend: Backend,
    #[arg(long, default_value_t = 500, value_parser = count::<1, 10_000_000>)]
    requests: usize,
    #[arg(long)]
    json: bool,
}

pub fn bench_serve(a: BenchServeArgs) -> flashvla::Result<ExitCode> {
    let dir = model_or_demo(&a.checkpoint)?;
    let worker = PolicyWorker::spawn(WorkerOptions::new(
        PolicySource::Dir(dir.clone()),
        a.backend,
    ))?;
    let adapter = worker.info().adapter.clone();
    let r = flashvla::bench::serve_overhead(worker, a.requests, 20)?;
    if a.json {
        println!(
            "{}",
            serde_json::json!({"policy": dir.display().to_string(), "adapter": adapter, "report": r})
        );
    } else {
        println!(
            "policy {} on {adapter}; {} requests of {} bytes (LIBERO: two 224x224x3 u8 views + state + prompt) over loopback",
            dir.display(),
            r.requests,
            r.frame_bytes
        );
        let row = |name: &str, p: &flashvla::control::Percentiles| {
            println!(
                "  {name:<22} p50 {:>7.3} ms  p99 {:>7.3} ms  max {:>7.3} ms",
                p.p50, p.p99, p.max
            )
        };
        row("round trip", &r.round_trip_ms);
        row("policy infer_ms", &r.infer_ms);
        row("server overhead", &r.overhead_ms);
    }
    Ok(ExitCode::SUCCESS)
}
