//! The `flashvla` command line: `info` (adapters), `check` (kernels vs CPU twins), `run` (stream a
//! policy), `make-demo` (regenerate the demo checkpoint).

use clap::{Parser, Subcommand};
use flashvla::check::run_checks;
use flashvla::control::worker::{Backend, DecodeMode, PolicySource, PolicyWorker, WorkerOptions};
use flashvla::control::{ActionSource, ControlOptions, Controller};
use flashvla::gpu::{wanted_features, AdapterReport};
use flashvla::model::Observation;
use flashvla::serve::keys::KeyChoice;
use flashvla::serve::{ServeOptions, Server};
use flashvla::stream::{Policy, StreamOptions};
use flashvla::{Gpu, GpuOptions};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

#[derive(Parser)]
#[command(
    name = "flashvla",
    version,
    about = "Streaming flow-matching VLA policies on any GPU wgpu reaches"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// List every adapter with its backend, type, driver, features and the limits that matter.
    Info,
    /// Run every kernel on the chosen adapter against its CPU twin; non-zero exit on any failure.
    Check,
    /// Stream a policy (default: the shipped demo) over a synthetic observation stream.
    Run(RunArgs),
    /// Regenerate the demo checkpoint (deterministic random weights).
    MakeDemo(DemoArgs),
    /// Streaming vs isolated action decoding, tick latency, host encode+submit, in one run.
    Bench(BenchArgs),
    /// Serve a policy over openpi's websocket protocol (openpi-client, LIBERO/ALOHA/DROID examples).
    Serve(ServeArgs),
    /// Server overhead on loopback: round trip minus infer_ms for a LIBERO-sized observation.
    BenchServe(BenchServeArgs),
    /// One observation file (LeRobot's names) in, one action chunk out: LeRobot checkpoints as-is.
    Predict(PredictCliArgs),
}

/// `--flag N` as a count in `LO..=HI`: every numeric flag has a range, so none can ask for an
/// allocation or a duration the process cannot make.
fn count<const LO: usize, const HI: usize>(s: &str) -> Result<usize, String> {
    let n: usize = s
        .trim()
        .parse()
        .map_err(|e| format!("{s:?} is not a whole number: {e}"))?;
    if !(LO..=HI).contains(&n) {
        return Err(format!("{n} is outside {LO}..={HI}"));
    }
    Ok(n)
}

/// A finite number in `[lo, hi]`.
fn number(s: &str, lo: f64, hi: f64) -> Result<f64, String> {
    let x: f64 = s
        .trim()
        .parse()
        .map_err(|e| format!("{s:?} is not a number: {e}"))?;
    if !(x.is_finite() && (lo..=hi).contains(&x)) {
        return Err(format!("{x} is outside [{lo}, {hi}]"));
    }
    Ok(x)
}

fn hz(s: &str) -> Result<f64, String> {
    number(s, 0.01, 10_000.0)
}
fn latency_ms(s: &str) -> Result<f64, String> {
    number(s, 0.0, 60_000.0)
}
fn margin(s: &str) -> Result<f64, String> {
    number(s, 0.0, 100.0)
}
/// A timeout in seconds, at most a day.
fn seconds(s: &str) -> Result<Duration, String> {
    number(s, 0.001, 86_400.0).map(Duration::from_secs_f64)
}
/// An eviction age in seconds (0: any idle session may be evicted when full).
fn age(s: &str) -> Result<Duration, String> {
    number(s, 0.0, 86_400.0).map(Duration::from_secs_f64)
}

/// `--action-bounds` and `--action-margin`, shared by run, serve and predict.
#[derive(clap::Args, Clone)]
struct BoundsArgs {
    /// What every action chunk is checked against before it leaves: `stats` (the checkpoint's
    /// min/max widened by --action-margin, else ±20 σ of its normalisation), `none` (finiteness
    /// only), or a JSON file {"low": [...], "high": [...]}.
    #[arg(long, default_value = "stats")]
    action_bounds: String,
    /// With `--action-bounds stats`: allowed overshoot beyond min/max, as a fraction of max − min.
    #[arg(long, default_value_t = flashvla::guard::DEFAULT_MARGIN as f64, value_parser = margin)]
    action_margin: f64,
}

impl BoundsArgs {
    fn choice(&self) -> flashvla::Result<flashvla::guard::BoundsChoice> {
        flashvla::guard::BoundsChoice::parse(&self.action_bounds, self.action_margin as f32)
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // No subcommand: the main job, streaming the shipped demo policy.
    let command =
        cli.command
            .unwrap_or_else(|| match Cli::parse_from(["flashvla", "run"]).command {
                Some(c) => c,
                None => unreachable!("`run` parses"),
            });
    let result = match command {
        Command::Info => info(),
        Command::Check => check(),
        Command::Run(a) => run(a),
        Command::MakeDemo(a) => make_demo(a),
        Command::Bench(a) => bench(a),
        Command::Serve(a) => serve(a),
        Command::BenchServe(a) => bench_serve(a),
        Command::Predict(a) => predict(a),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("flashvla: {e}");
            ExitCode::FAILURE
        }
    }
}

fn print_adapter(i: usize, a: &AdapterReport) {
    let l = &a.limits;
    println!("[{i}] {}", a.info.name);
    println!(
        "    backend {:?}, type {:?}, driver {} ({})",
        a.info.backend, a.info.device_type, a.info.driver, a.info.driver_info
    );
    let named = [
        (wgpu::Features::SHADER_F16, "SHADER_F16"),
        (wgpu::Features::SUBGROUP, "SUBGROUP"),
        (wgpu::Features::TIMESTAMP_QUERY, "TIMESTAMP_QUERY"),
    ];
    debug_assert_eq!(
        named
            .iter()
            .fold(wgpu::Features::empty(), |a, (f, _)| a | *f),
        wanted_features()
    );
    let used: Vec<String> = named
        .iter()
        .map(|(f, name)| format!("{}{name}", if a.features.contains(*f) { "+" } else { "-" }))
        .collect();
    println!("    features used by flashvla: {}", used.join(" "));
    println!(
        "    subgroup size {}..{}",
        a.info.subgroup_min_size, a.info.subgroup_max_size
    );
    println!(
        "    max storage binding {} MiB, max buffer {} MiB, workgroup storage {} KiB, invocations/workgroup {}, workgroups/dim {}",
        l.max_storage_buffer_binding_size >> 20,
        l.max_buffer_size >> 20,
        l.max_compute_workgroup_storage_size >> 10,
        l.max_compute_invocations_per_workgroup,
        l.max_compute_workgroups_per_dimension
    );
}

fn info() -> flashvla::Result<ExitCode> {
    let opts = GpuOptions::from_env();
    let adapters = Gpu::list_adapters(&opts)?;
    if adapters.is_empty() {
        println!(
            "no adapters found; on a machine without a GPU: apt-get install mesa-vulkan-drivers"
        );
        return Ok(ExitCode::FAILURE);
    }
    for (i, a) in adapters.iter().enumerate() {
        print_adapter(i, a);
    }
    let gpu = Gpu::new(&opts)?;
    println!("\nselected: {} (FLASHVLA_ADAPTER=<substring>, FLASHVLA_BACKEND=vulkan|metal|dx12|gl to choose)", gpu.describe());
    let c = &gpu.caps;
    println!(
        "granted: f16 {}, subgroup {}, timestamps {}, max storage binding {} MiB",
        c.f16,
        c.subgroup,
        c.timestamp,
        c.max_storage_binding >> 20
    );
    println!(
        "weight matrices in: {} (FLASHVLA_WEIGHTS=buffer|texture; textures are the default on CPU adapters)",
        gpu.weight_storage.name()
    );
    Ok(ExitCode::SUCCESS)
}

fn check() -> flashvla::Result<ExitCode> {
    let gpu = Gpu::from_env()?;
    println!("adapter: {}", gpu.describe());
    println!(
        "{:<36} {:<38} {:>12} {:>12}  result",
        "kernel", "shape", "max abs err", "max rel err"
    );
    let rows = run_checks(&gpu);
    let mut failed = 0;
    for r in &rows {
        let verdict = if r.pass { "pass" } else { "FAIL" };
        failed += usize::from(!r.pass);
        match &r.error {
            Some(e) => println!(
                "{:<36} {:<38} {:>12} {:>12}  FAIL: {e}",
                r.kernel, r.shape, "-", "-"
            ),
            None => println!(
                "{:<36} {:<38} {:>12.3e} {:>12.3e}  {verdict}",
                r.kernel, r.shape, r.max_abs, r.max_rel
            ),
        }
    }
    println!("{} passed, {} failed", rows.len() - failed, failed);
    Ok(if failed == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

#[derive(clap::Args)]
struct RunArgs {
    /// Checkpoint directory (config.json + model.safetensors); default: the shipped demo policy.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Ticks to run (streaming) or chunks to decode (isolated).
    #[arg(long, default_value_t = 12, value_parser = count::<1, 10_000_000>)]
    ticks: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// gpu: the replayed step plan on the chosen adapter; cpu: the kernels' CPU twins (exact, slow).
    #[arg(long, value_enum, default_value_t = BackendArg::Gpu)]
    backend: BackendArg,
    #[arg(long, value_enum, default_value_t = ModeArg::Streaming)]
    mode: ModeArg,
    /// One JSON object per tick, then a summary object.
    #[arg(long)]
    json: bool,
    /// Drive the policy like a robot: an async controller on a simulated robot clock (`--ticks`
    /// control steps at `--hz`), inference on its own thread; prints the controller's metrics.
    #[arg(long = "async")]
    run_async: bool,
    /// Control rate of the simulated robot (with --async), 0.01 to 10,000 Hz.
    #[arg(long, default_value_t = 30.0, value_parser = hz)]
    hz: f64,
    /// E: actions executed per chunk (with --async; default: the policy's chunk).
    #[arg(long, value_parser = count::<1, 1024>)]
    horizon: Option<usize>,
    /// d: actions executed from the current chunk while the next is inferred (with --async).
    #[arg(long, default_value_t = 1, value_parser = count::<0, 1024>)]
    delay: usize,
    /// Consume each new chunk from row d (FlashVLA's skip_stale_actions, with --async).
    #[arg(long)]
    skip_stale: bool,
    /// Extra latency added to every inference, to see deadline handling (with --async), 0 to
    /// 60,000 ms.
    #[arg(long, default_value_t = 0.0, value_parser = latency_ms)]
    extra_latency_ms: f64,
    #[command(flatten)]
    bounds: BoundsArgs,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum BackendArg {
    Cpu,
    Gpu,
}

#[derive(Clone, Copy, clap::ValueEnum, PartialEq)]
enum ModeArg {
    Streaming,
    Isolated,
}

/// The shipped demo checkpoint, found at run time: under the crate root `cargo run` names
/// (`CARGO_MANIFEST_DIR`), else beside or above the executable (`target/<profile>/flashvla`
/// sits two levels below the crate root). Never a path baked in at build time, which on another
/// machine may point anywhere, and never one with a world-writable directory on the way (a
/// temporary directory anyone could have planted a "demo" in).
fn demo_dir() -> flashvla::Result<PathBuf> {
    let mut candidates = Vec::new();
    if let Some(root) = std::env::var_os("CARGO_MANIFEST_DIR") {
        candidates.push(PathBuf::from(root).join("weights/demo"));
    }
    if let Ok(exe) = std::env::current_exe().and_then(|e| e.canonicalize()) {
        for dir in exe.ancestors().skip(1).take(4) {
            candidates.push(dir.join("weights/demo"));
        }
    }
    let mut refused = Vec::new();
    for c in &candidates {
        if !c.join("config.json").is_file() {
            continue;
        }
        match world_writable_ancestor(c) {
            None => return Ok(c.clone()),
            Some(w) => refused.push(format!(
                "{} (under world-writable {})",
                c.display(),
                w.display()
            )),
        }
    }
    Err(flashvla::Error::Input(format!(
        "no demo checkpoint found: looked in {}{}; pass --model/--checkpoint DIR",
        candidates
            .iter()
            .map(|c| c.display().to_string())
            .collect::<Vec<_>>()
            .join(", "),
        if refused.is_empty() {
            String::new()
        } else {
            format!("; refused {}", refused.join(", "))
        }
    )))
}

/// The first directory at or above `p` that anyone may write to.
fn world_writable_ancestor(p: &std::path::Path) -> Option<PathBuf> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let p = p.canonicalize().ok()?;
        p.ancestors()
            .find(|a| {
                std::fs::metadata(a)
                    .map(|m| m.permissions().mode() & 0o002 != 0)
                    .unwrap_or(false)
            })
            .map(PathBuf::from)
    }
    #[cfg(not(unix))]
    {
        let _ = p;
        None
    }
}

fn model_or_demo(dir: &Option<PathBuf>) -> flashvla::Result<PathBuf> {
    match dir {
        Some(d) => Ok(d.clone()),
        None => demo_dir(),
    }
}

/// What a synthetic observation must look like for a policy.
#[derive(Clone)]
struct ObsShape {
    vocab_size: usize,
    state_dim: usize,
    /// Cameras and the side of their model-ready images (0 cameras: no vision tower).
    cameras: usize,
    image_size: usize,
    /// The state's normalisation: synthetic states move in normalised units around its centre,
    /// so they stay inside the statistics whatever their scale (a feature constant in the
    /// training data, std 0, gets exactly its mean).
    state_norm: Option<flashvla::model::config::NormStats>,
}

impl ObsShape {
    fn of_config(c: &flashvla::model::config::PolicyConfig) -> ObsShape {
        ObsShape {
            vocab_size: c.vocab_size,
            state_dim: c.state_dim,
            cameras: c.cameras.len(),
            image_size: c.vision.as_ref().map_or(0, |v| v.image_size),
            state_norm: Some(c.state_norm.clone()),
        }
    }

    fn of_info(i: &flashvla::control::worker::PolicyInfo) -> ObsShape {
        ObsShape {
            vocab_size: i.vocab_size,
            state_dim: i.state_dim,
            cameras: if i.image.is_some() {
                i.cameras.len()
            } else {
                0
            },
            image_size: i.image.map_or(0, |(s, _)| s),
            state_norm: i.state_norm.clone(),
        }
    }
}

/// The synthetic observation stream: a fixed prompt, a slowly moving state and, for policies
/// with cameras, slowly drifting model-ready images.
fn synthetic_observation(shape: &ObsShape, tick: usize) -> Observation {
    let tokens = (0..12u32)
        .map(|i| (7 * i + 3) % shape.vocab_size as u32)
        .collect();
    let state = (0..shape.state_dim)
        .map(|i| {
            let z = (0.1 * tick as f32 + i as f32).sin() * 0.5;
            shape.state_norm.as_ref().map_or(z, |n| n.unnormalize(i, z))
        })
        .collect();
    let n = 3 * shape.image_size * shape.image_size;
    let images = (0..shape.cameras)
        .map(|c| {
            (0..n)
                .map(|i| ((i as f32 * 0.013) + c as f32 + 0.05 * tick as f32).sin() * 0.8)
                .collect()
        })
        .collect();
    Observation {
        images,
        tokens,
        state,
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn run(a: RunArgs) -> flashvla::Result<ExitCode> {
    if a.run_async {
        return run_async(a);
    }
    let dir = model_or_demo(&a.model)?;
    let gpu_holder;
    let t0 = Instant::now();
    let mut policy = match a.backend {
        BackendArg::Cpu => Policy::load(&dir)?,
        BackendArg::Gpu => {
            gpu_holder = Gpu::from_env()?;
            Policy::load_on(&gpu_holder, &dir)?
        }
    };
    policy.set_action_bounds(&a.bounds.choice()?)?;
    let adapter = policy
        .gpu()
        .map(Gpu::describe)
        .unwrap_or_else(|| "cpu twins".into());
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let cfg = policy.config.clone();
    if !a.json {
        println!(
            "policy {} ({:?}, {}), loaded in {load_ms:.1} ms",
            dir.display(),
            cfg.family,
            if cfg.streaming {
                "FlashVLA streaming"
            } else {
                "stock"
            }
        );
        println!(
            "mode {:?}, backend {} ({adapter}), {} ticks, seed {}",
            if a.mode == ModeArg::Streaming {
                "streaming"
            } else {
                "isolated"
            },
            policy.backend(),
            a.ticks,
            a.seed
        );
    }
    let mut latencies = Vec::with_capacity(a.ticks);
    let (mut observe_ms, mut step_ms) = (0.0, 0.0);
    let mut streamer = policy.streamer(StreamOptions { seed: a.seed })?;
    let mut isolated = policy.isolated_decoder()?;
    let shape = ObsShape::of_config(&cfg);
    let started = Instant::now();
    for tick in 0..a.ticks {
        let obs = synthetic_observation(&shape, tick);
        let t = Instant::now();
        let (phase, actions) = if a.mode == ModeArg::Streaming {
            streamer.observe(&obs)?;
            let o = t.elapsed().as_secs_f64() * 1e3;
            observe_ms += o;
            let s = streamer.step()?;
            step_ms += t.elapsed().as_secs_f64() * 1e3 - o;
            (
                if s.is_hold() { "cold" } else { "steady" },
                s.actions().clone(),
            )
        } else {
            (
                "isolated",
                isolated.decode(&obs, None, a.seed + tick as u64)?,
            )
        };
        let ms = t.elapsed().as_secs_f64() * 1e3;
        latencies.push(ms);
        if a.json {
            println!(
                "{}",
                serde_json::json!({"tick": tick, "phase": phase, "actions": actions, "latency_ms": ms})
            );
        } else {
            let first = actions
                .first()
                .map(|r| format!("{:.3?}", &r[..r.len().min(4)]))
                .unwrap_or_default();
            println!("tick {tick:>4} {phase:<8} {ms:>9.2} ms  first action {first}");
        }
    }
    let wall = started.elapsed().as_secs_f64();
    let mut sorted = latencies.clone();
    sorted.sort_by(|x, y| x.partial_cmp(y).unwrap());
    let summary = serde_json::json!({
        "ticks": a.ticks,
        "hz": a.ticks as f64 / wall,
        "latency_ms": {"p50": percentile(&sorted, 0.5), "p90": percentile(&sorted, 0.9), "p99": percentile(&sorted, 0.99)},
        "phases_ms": {"load": load_ms, "observe_total": observe_ms, "step_total": step_ms},
        "backend": policy.backend(),
        "dispatches_per_tick": streamer.dispatches_per_tick(),
        "mode": if a.mode == ModeArg::Streaming { "streaming" } else { "isolated" },
    });
    if a.json {
        println!("{}", serde_json::json!({ "summary": summary }));
    } else {
        println!(
            "{} ticks in {:.2} s ({:.1} Hz); latency p50 {:.2} ms, p90 {:.2} ms, p99 {:.2} ms; prefill {:.1} ms, expert+flow {:.1} ms in total",
            a.ticks, wall, a.ticks as f64 / wall, percentile(&sorted, 0.5), percentile(&sorted, 0.9), percentile(&sorted, 0.99), observe_ms, step_ms
        );
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(clap::Args)]
struct DemoArgs {
    /// Output directory.
    #[arg(long, default_value = "weights/demo")]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// Writes the demo checkpoint: a SmolVLA-FlashVLA-shaped policy with deterministic random weights.
fn make_demo(a: DemoArgs) -> flashvla::Result<ExitCode> {
    let cfg = flashvla::model::demo::smolvla_flashvla_tiny();
    flashvla::model::demo::write_random(&a.out, &cfg, a.seed, flashvla::DType::F32)?;
    println!("wrote {} (seed {})", a.out.display(), a.seed);
    Ok(ExitCode::SUCCESS)
}

#[derive(clap::Args)]
struct BenchArgs {
    /// A random-weight policy at real expert dimensions: smolvla-expert or pi05-expert.
    #[arg(long, conflicts_with = "model")]
    preset: Option<String>,
    /// A checkpoint directory instead of a preset (default: the demo policy).
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = BackendArg::Gpu)]
    backend: BackendArg,
    /// Steady streaming ticks to time.
    #[arg(long, default_value_t = 10, value_parser = count::<1, 1_000_000>)]
    ticks: usize,
    /// Isolated decodes to time.
    #[arg(long, default_value_t = 3, value_parser = count::<1, 10_000>)]
    reps: usize,
    #[arg(long)]
    json: bool,
}

fn bench(a: BenchArgs) -> flashvla::Result<ExitCode> {
    let gpu_holder = open_gpu(a.backend)?;
    let gpu = gpu_holder.as_ref();
    let (name, policy) = match &a.preset {
        Some(p) => match flashvla::bench::preset_policy(gpu, p)? {
            Some(pol) => (p.clone(), pol),
            None => {
                return Err(flashvla::Error::Input(format!(
                    "unknown preset {p:?}; presets: {}",
                    flashvla::bench::PRESETS.join(", ")
                )))
            }
        },
        None => {
            let dir = model_or_demo(&a.model)?;
            let pol = match gpu {
                Some(g) => Policy::load_on(g, &dir)?,
                None => Policy::load(&dir)?,
            };
            (dir.display().to_string(), pol)
        }
    };
    let adapter = gpu
        .map(|g| g.describe())
        .unwrap_or_else(|| "cpu twins".into());
    let r = flashvla::bench::run(&policy, &adapter, a.ticks, a.reps)?;
    if a.json {
        println!("{}", serde_json::json!({ "policy": name, "report": r }));
    } else {
        println!("policy {name} on {adapter}");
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

/// The adapter for `--backend gpu`, none for `--backend cpu` (the CPU twins).
fn open_gpu(b: BackendArg) -> flashvla::Result<Option<Gpu>> {
    match b {
        BackendArg::Gpu => Gpu::from_env().map(Some),
        BackendArg::Cpu => Ok(None),
    }
}

fn worker_backend(b: BackendArg) -> Backend {
    match b {
        BackendArg::Gpu => Backend::Gpu,
        BackendArg::Cpu => Backend::Cpu,
    }
}

fn fmt_pct(p: &Option<flashvla::control::Percentiles>) -> String {
    match p {
        Some(p) => format!(
            "p50 {:.2}  p90 {:.2}  p99 {:.2}  max {:.2} ms",
            p.p50, p.p90, p.p99, p.max
        ),
        None => "-".into(),
    }
}

/// `run --async`: the demo (or `--model`) policy driven by the async controller at `--hz`, with a
/// sleep-to-deadline loop standing in for the robot.
fn run_async(a: RunArgs) -> flashvla::Result<ExitCode> {
    let dir = model_or_demo(&a.model)?;
    let mut opts = WorkerOptions::new(PolicySource::Dir(dir.clone()), worker_backend(a.backend));
    opts.mode = Some(match a.mode {
        ModeArg::Streaming => DecodeMode::Streaming,
        ModeArg::Isolated => DecodeMode::Isolated,
    });
    // Both ranges are checked by clap, so these durations cannot overflow.
    opts.extra_latency = Duration::from_secs_f64(a.extra_latency_ms / 1e3);
    opts.action_bounds = a.bounds.choice()?;
    let worker = PolicyWorker::spawn(opts)?;
    let info = worker.info().clone();
    let horizon = a.horizon.unwrap_or(info.chunk_rows);
    let period = Duration::from_secs_f64(1.0 / a.hz);
    let mut copts = ControlOptions::new(horizon, a.delay);
    copts.skip_stale = a.skip_stale;
    copts.period = Some(period);
    copts.seed = a.seed;
    let mut ctl = Controller::new(&worker, copts)?;
    if !a.json {
        println!(
            "policy {} ({}, {:?}) on {}; async control at {} Hz, E = {horizon}, d = {}{}, {} steps",
            dir.display(),
            info.family,
            info.mode,
            info.adapter,
            a.hz,
            a.delay,
            if a.skip_stale { ", skip stale" } else { "" },
            a.ticks
        );
    }
    // Warm the pipelines outside the timed episode (first dispatches compile shaders), then reset.
    let shape = ObsShape::of_info(&info);
    let obs_at = |step| synthetic_observation(&shape, step);
    ctl.act(&obs_at(0))?;
    ctl.reset()?;
    let copts = ctl.options().clone();
    drop(ctl);
    let mut ctl = Controller::new(&worker, copts)?;
    let mut sources = std::collections::BTreeMap::<&str, u64>::new();
    let start = Instant::now();
    // Sleep to the next tick; a late tick moves the schedule instead of being caught up with
    // back-to-back steps (what LeRobot's and openpi's loops do: a robot cannot replay lost time).
    let mut next_tick = start;
    for step in 0..a.ticks {
        let now = Instant::now();
        match next_tick.checked_duration_since(now) {
            Some(wait) => std::thread::sleep(wait),
            None => next_tick = now,
        }
        next_tick += period;
        let obs = obs_at(step);
        let act = ctl.act(&obs)?;
        let name = match act.source {
            ActionSource::Policy => "policy",
            ActionSource::ColdHold => "cold_hold",
            ActionSource::DeadlineMiss => "deadline_miss",
            ActionSource::Fault => "fault",
        };
        if act.source == ActionSource::Fault {
            if let Some(e) = ctl.take_error() {
                eprintln!("step {step}: inference failed, holding: {e}");
            }
        }
        *sources.entry(name).or_default() += 1;
        if a.json {
            println!(
                "{}",
                serde_json::json!({"step": step, "source": act.source, "action": act.values})
            );
        }
    }
    let wall = start.elapsed().as_secs_f64();
    let r = ctl.metrics().report();
    if a.json {
        println!(
            "{}",
            serde_json::json!({"summary": {
                "steps": a.ticks, "hz_target": a.hz, "hz": a.ticks as f64 / wall,
                "horizon": horizon, "delay": a.delay, "skip_stale": a.skip_stale,
                "backend": info.backend, "mode": format!("{:?}", info.mode).to_lowercase(),
                "actions": sources, "control": r,
            }})
        );
    } else {
        println!(
            "{} steps in {:.2} s ({:.1} Hz); actions: {:?}",
            a.ticks,
            wall,
            a.ticks as f64 / wall,
            sources
        );
        println!(
            "  inferences {} (chunks {}, cold-start hold chunks {}), deadline misses {}, errors {} (hold steps for them: {})",
            r.inferences, r.chunks, r.hold_chunks, r.deadline_misses, r.errors, r.faults
        );
        if a.delay > 0 {
            println!(
                "  inferences over their budget of d periods ({:.1} ms): {}",
                a.delay as f64 * 1e3 / a.hz,
                r.over_budget
            );
        }
        println!("  inference latency     {}", fmt_pct(&r.inference_ms));
        println!("  worker time           {}", fmt_pct(&r.worker_ms));
        println!("  control step (act)    {}", fmt_pct(&r.act_ms));
        println!("  tick jitter           {}", fmt_pct(&r.jitter_ms));
        println!(
            "  time to first action  {}",
            fmt_pct(&r.time_to_first_action_ms)
        );
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Checkpoint directory; default: the shipped demo policy.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// 0 picks a free port (printed on the first line).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Observation key set: auto, libero, aloha, droid, or a JSON key-map file.
    #[arg(long, default_value = "auto")]
    keys: String,
    #[arg(long, value_enum, default_value_t = BackendArg::Gpu)]
    backend: BackendArg,
    /// Noise seed of every connection's stream.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Largest observation frame accepted, MiB.
    #[arg(long, default_value_t = 64, value_parser = count::<1, 4096>)]
    max_message_mb: usize,
    /// Most msgpack values in one frame (ndarrays count one each).
    #[arg(long, default_value_t = 1 << 18, value_parser = count::<1, { 1 << 26 }>)]
    max_elements: usize,
    /// Partly received frames held over all connections at once, MiB.
    #[arg(long, default_value_t = 256, value_parser = count::<1, 65536>)]
    max_buffered_mb: usize,
    /// Websocket sessions at once (each holds its own decoder state).
    #[arg(long, default_value_t = 16, value_parser = count::<1, 4096>)]
    max_connections: usize,
    /// Sockets still in their handshake at once; at the cap the oldest is closed.
    #[arg(long, default_value_t = 64, value_parser = count::<1, 65536>)]
    max_pending: usize,
    /// Seconds from accept to a finished upgrade.
    #[arg(long, default_value = "10", value_parser = seconds)]
    handshake_timeout_s: Duration,
    /// Seconds without a byte from the client (pings count) before it is disconnected.
    #[arg(long, default_value = "300", value_parser = seconds)]
    idle_timeout_s: Duration,
    /// Seconds a started frame has to arrive in full.
    #[arg(long, default_value = "30", value_parser = seconds)]
    read_timeout_s: Duration,
    /// Seconds a reply has to be taken by the client.
    #[arg(long, default_value = "30", value_parser = seconds)]
    write_timeout_s: Duration,
    /// When every session is taken, a newcomer evicts one idle (no request) for this long.
    #[arg(long, default_value = "30", value_parser = age)]
    evict_idle_s: Duration,
    /// A browser Origin allowed to connect (repeatable; `*` allows any). Without one, every
    /// request carrying an Origin header (every web page) is refused.
    #[arg(long = "allow-origin")]
    allow_origins: Vec<String>,
    /// Require a shared-secret token, read from this file (or FLASHVLA_SERVE_TOKEN): clients
    /// send `Authorization: Api-Key <token>` (openpi-client's api_key) or `Bearer <token>`.
    #[arg(long)]
    token_file: Option<PathBuf>,
    #[command(flatten)]
    bounds: BoundsArgs,
}

/// The serve token: `--token-file`, else FLASHVLA_SERVE_TOKEN, else none.
fn serve_token(file: &Option<PathBuf>) -> flashvla::Result<Option<String>> {
    let t =
        match file {
            Some(f) => Some(std::fs::read_to_string(f).map_err(|e| {
                flashvla::Error::Config(format!("--token-file {}: {e}", f.display()))
            })?),
            None => std::env::var("FLASHVLA_SERVE_TOKEN").ok(),
        };
    Ok(t.map(|t| t.trim().to_string()))
}

fn serve(a: ServeArgs) -> flashvla::Result<ExitCode> {
    let dir = model_or_demo(&a.checkpoint)?;
    let mut wopts = WorkerOptions::new(PolicySource::Dir(dir.clone()), worker_backend(a.backend));
    // One more than the connections: the warm-up session below, closed before serving.
    wopts.max_sessions = a.max_connections + 1;
    wopts.action_bounds = a.bounds.choice()?;
    let worker = PolicyWorker::spawn(wopts)?;
    // Compile every pipeline before the first client arrives (the first inference is otherwise
    // hundreds of milliseconds slower): one inference on a throwaway session.
    {
        let info = worker.info();
        let warm = worker.session(a.seed);
        let mut obs = synthetic_observation(&ObsShape::of_info(info), 0);
        obs.tokens = flashvla::serve::keys::encode_prompt(info, "warm up", &obs.state)?;
        warm.infer(flashvla::control::worker::InferRequest { obs, noise: None })
            .wait()?;
    }
    let opts = ServeOptions {
        keys: KeyChoice::parse(&a.keys)?,
        // In range by clap: 4096 MiB at most, so this cannot wrap.
        max_message_bytes: a.max_message_mb << 20,
        max_elements: a.max_elements,
        max_buffered_bytes: a.max_buffered_mb << 20,
        max_connections: a.max_connections,
        max_pending: a.max_pending,
        handshake_timeout: a.handshake_timeout_s,
        idle_timeout: a.idle_timeout_s,
        read_timeout: a.read_timeout_s,
        write_timeout: a.write_timeout_s,
        evict_idle_after: a.evict_idle_s,
        allowed_origins: a.allow_origins.clone(),
        token: serve_token(&a.token_file)?,
        seed: a.seed,
        log: true,
    };
    opts.validate()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let opts_token_set = opts.token.is_some();
    rt.block_on(async move {
        let info = worker.info().clone();
        let server = Server::bind(&format!("{}:{}", a.host, a.port), worker, opts).await?;
        let addr = server.local_addr()?;
        // A server outlives whoever reads its stdout: a closed pipe must not end it (println!
        // would panic on EPIPE), so these writes ignore errors.
        use std::io::Write;
        let mut out = std::io::stdout();
        let _ = writeln!(out, "listening on ws://{addr}");
        if opts_token_set {
            let _ = writeln!(
                out,
                "clients must send the token (Authorization: Api-Key <token>)"
            );
        }
        let _ = writeln!(
            out,
            "policy {} ({}, {:?}, {} x {} actions per request) on {}",
            dir.display(),
            info.family,
            info.mode,
            info.chunk_rows,
            info.action_dim,
            info.adapter
        );
        let _ = out.flush();
        tokio::select! {
            r = server.run() => r,
            _ = tokio::signal::ctrl_c() => {
                let _ = writeln!(std::io::stdout(), "interrupted, shutting down");
                Ok(())
            }
        }
    })?;
    Ok(ExitCode::SUCCESS)
}

#[derive(clap::Args)]
struct BenchServeArgs {
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = BackendArg::Gpu)]
    backend: BackendArg,
    #[arg(long, default_value_t = 500, value_parser = count::<1, 10_000_000>)]
    requests: usize,
    #[arg(long)]
    json: bool,
}

fn bench_serve(a: BenchServeArgs) -> flashvla::Result<ExitCode> {
    let dir = model_or_demo(&a.checkpoint)?;
    let worker = PolicyWorker::spawn(WorkerOptions::new(
        PolicySource::Dir(dir.clone()),
        worker_backend(a.backend),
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

#[derive(clap::Args)]
struct PredictCliArgs {
    /// A LeRobot smolvla or pi05 directory (config.json + model.safetensors + processor files) or a
    /// flashvla canonical checkpoint.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Observation safetensors: observation.images.<camera>, observation.state, and
    /// observation.language.tokens (+ attention_mask) or the metadata key `task`; optional noise.
    #[arg(long)]
    inputs: PathBuf,
    /// Output safetensors: action [chunk, action_dim] (un-normalised) and action.normalized.
    #[arg(long)]
    out: PathBuf,
    /// Default: streaming for FlashVLA checkpoints, isolated for stock ones.
    #[arg(long, value_enum)]
    mode: Option<ModeArg>,
    /// Streaming: ticks to run on the observation (at least the cold start + 1).
    #[arg(long, value_parser = count::<1, { flashvla::predict::MAX_TICKS }>)]
    ticks: Option<usize>,
    /// A tokenizer.json (or a directory holding one), when neither the checkpoint nor
    /// vlm_model_name's directory has it.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = BackendArg::Gpu)]
    backend: BackendArg,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Largest --inputs file read, MiB.
    #[arg(long, default_value_t = 256, value_parser = count::<1, 16384>)]
    max_inputs_mb: usize,
    #[command(flatten)]
    bounds: BoundsArgs,
}

fn predict(a: PredictCliArgs) -> flashvla::Result<ExitCode> {
    use flashvla::predict::{PredictArgs, PredictMode};
    let gpu_holder = open_gpu(a.backend)?;
    let gpu = gpu_holder.as_ref();
    let args = PredictArgs {
        checkpoint: a.checkpoint,
        inputs: a.inputs,
        out: a.out.clone(),
        mode: a.mode.map(|m| match m {
            ModeArg::Streaming => PredictMode::Streaming,
            ModeArg::Isolated => PredictMode::Isolated,
        }),
        ticks: a.ticks,
        tokenizer: a.tokenizer,
        seed: a.seed,
        max_inputs_bytes: (a.max_inputs_mb as u64) << 20,
        action_bounds: a.bounds.choice()?,
    };
    let t = Instant::now();
    let r = flashvla::predict::predict(gpu, &args)?;
    println!(
        "wrote {} ({:?}: {} x {} actions) in {:.1} ms; first action {:.4?}",
        a.out.display(),
        r.mode,
        r.rows,
        r.action_dim,
        t.elapsed().as_secs_f64() * 1e3,
        &r.action[..r.action_dim]
    );
    Ok(ExitCode::SUCCESS)
}
