//! The `flashvla` command line: `info` (adapters), `check` (kernels vs CPU twins), `run` (stream a
//! policy), `bench`, `serve`, `predict`, `make-demo` (regenerate the demo checkpoint).

mod args;
mod bench;
mod run;
mod serve;
mod tune;
mod ui;

use args::{count, BoundsArgs};
use clap::{Parser, Subcommand};
use flashvla::check::{check_cases, CheckRow};
use flashvla::gpu::{wanted_features, AdapterReport};
use flashvla::{Backend, DecodeMode, Gpu, GpuOptions};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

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
    Run(run::RunArgs),
    /// Regenerate the demo checkpoint (deterministic random weights).
    MakeDemo(DemoArgs),
    /// Streaming vs isolated action decoding, tick latency, host encode+submit, in one run.
    Bench(bench::BenchArgs),
    /// Serve a policy over openpi's websocket protocol (openpi-client, LIBERO/ALOHA/DROID examples).
    Serve(serve::ServeArgs),
    /// Server overhead on loopback: round trip minus infer_ms for a LIBERO-sized observation.
    BenchServe(bench::BenchServeArgs),
    /// One observation file (LeRobot's names) in, one action chunk out: LeRobot checkpoints as-is.
    Predict(PredictCliArgs),
    /// Measure every kernel variant this adapter can run at a policy's shapes (each checked
    /// against its CPU twin first), keep the fastest, cache it, and print the table.
    Tune(tune::TuneArgs),
}

/// `--flag N` as a count in `LO..=HI`: every numeric flag has a range, so none can ask for an
/// allocation or a duration the process cannot make.
fn main() -> ExitCode {
    let cli = Cli::parse();
    ui::init_logging();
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
        Command::Run(a) => run::run(a),
        Command::MakeDemo(a) => make_demo(a),
        Command::Bench(a) => bench::bench(a),
        Command::Serve(a) => serve::serve(a),
        Command::BenchServe(a) => bench::bench_serve(a),
        Command::Predict(a) => predict(a),
        Command::Tune(a) => tune::tune(a),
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
    let opts = GpuOptions::from_env()?;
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
    let c = gpu.caps();
    println!(
        "granted: f16 {}, subgroup {}, timestamps {}, max storage binding {} MiB",
        c.f16,
        c.subgroup,
        c.timestamp,
        c.max_storage_binding >> 20
    );
    println!(
        "kernel variants: {} (FLASHVLA_WEIGHTS, FLASHVLA_LINEAR_*, FLASHVLA_ATTENTION_* override them)",
        gpu.tuning().describe()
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
    let cases = check_cases(&gpu);
    let bar = ui::bar(cases.len() as u64, "checking kernels");
    let rows: Vec<CheckRow> = cases
        .into_iter()
        .map(|c| {
            let row = CheckRow::of(&gpu, c);
            bar.inc(1);
            row
        })
        .collect();
    bar.finish_and_clear();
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
    mode: Option<DecodeMode>,
    /// Streaming: ticks to run on the observation (at least the cold start + 1).
    #[arg(long, value_parser = count::<1, { flashvla::predict::MAX_TICKS }>)]
    ticks: Option<usize>,
    /// A tokenizer.json (or a directory holding one), when neither the checkpoint nor
    /// vlm_model_name's directory has it.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = Backend::Auto)]
    backend: Backend,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Largest --inputs file read, MiB.
    #[arg(long, default_value_t = 256, value_parser = count::<1, 16384>)]
    max_inputs_mb: usize,
    #[command(flatten)]
    bounds: BoundsArgs,
}

fn predict(a: PredictCliArgs) -> flashvla::Result<ExitCode> {
    use flashvla::predict::PredictArgs;
    let gpu_holder = ui::open_gpu(a.backend)?;
    let gpu = gpu_holder.as_ref();
    let args = PredictArgs {
        checkpoint: a.checkpoint,
        inputs: a.inputs,
        out: a.out.clone(),
        mode: a.mode,
        ticks: a.ticks,
        tokenizer: a.tokenizer,
        seed: a.seed,
        max_inputs_bytes: (a.max_inputs_mb as u64) << 20,
        // predict returns what LeRobot returns: NaN/Inf withheld, the band only reported.
        action_bounds: a.bounds.choice_or(flashvla::guard::BoundsChoice::Off)?,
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
    if let Some(m) = &r.out_of_bounds {
        tracing::warn!(
            "outside the default action band (reported, not withheld; --action-bounds stats \
             withholds): {m}"
        );
    }
    Ok(ExitCode::SUCCESS)
}
