//! `flashvla run`: the demo (or any) policy over a synthetic observation stream, directly or
//! under the async controller.

use crate::args::{count, hz, latency_ms, BoundsArgs, RtcArgs};
use crate::ui::{self, model_or_demo};
use flashvla::control::worker::{PolicySource, PolicyWorker, WorkerOptions};
use flashvla::control::{ActionSource, ControlOptions, Controller};
pub use flashvla::preprocess::synthetic::{synthetic_observation, ObsShape};
use flashvla::{Backend, DecodeMode};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

#[derive(clap::Args)]
pub struct RunArgs {
    /// Checkpoint directory (config.json + model.safetensors); default: the shipped demo policy.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Ticks to run (streaming) or chunks to decode (isolated).
    #[arg(long, default_value_t = 12, value_parser = count::<1, 10_000_000>)]
    ticks: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// auto: the GPU when an adapter exists, else the CPU twins (with a notice); gpu: the GPU or
    /// an error; cpu: the kernels' CPU twins (exact, slower on large models).
    #[arg(long, value_enum, default_value_t = Backend::Auto)]
    backend: Backend,
    /// Default: streaming for FlashVLA checkpoints, isolated for stock ones.
    #[arg(long, value_enum)]
    mode: Option<DecodeMode>,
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
    #[command(flatten)]
    rtc: RtcArgs,
}

/// The synthetic observation shape of a worker's policy (what it reports, not its config).
pub fn obs_shape_of_info(i: &flashvla::control::worker::PolicyInfo) -> ObsShape {
    ObsShape {
        vocab_size: i.vocab_size,
        state_dim: i.state_dim,
        cameras: if i.preprocessor.image().is_some() {
            i.cameras.len()
        } else {
            0
        },
        image_size: i.preprocessor.image().map_or(0, |(s, ..)| s),
        state_norm: i.state_norm.clone(),
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

pub fn run(a: RunArgs) -> flashvla::Result<ExitCode> {
    if a.run_async {
        return run_async(a);
    }
    let dir = model_or_demo(&a.model)?;
    let t0 = Instant::now();
    let mut policy = ui::load_policy(&dir, a.backend)?;
    policy.set_action_bounds(&a.bounds.choice()?)?;
    let adapter = policy
        .gpu()
        .map(|g| g.describe())
        .unwrap_or_else(|| "cpu twins".into());
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let cfg = policy.config().clone();
    let mode = a.mode.unwrap_or(DecodeMode::of(&cfg));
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
            mode.name(),
            policy.backend().name(),
            a.ticks,
            a.seed
        );
    }
    let mut latencies = Vec::with_capacity(a.ticks);
    let (mut observe_ms, mut step_ms) = (0.0, 0.0);
    let mut streamer = match mode {
        DecodeMode::Streaming => Some(policy.streamer(flashvla::StreamOptions { seed: a.seed })?),
        DecodeMode::Isolated => None,
    };
    let mut isolated = match mode {
        DecodeMode::Isolated => Some(policy.isolated_decoder()?),
        DecodeMode::Streaming => None,
    };
    let shape = ObsShape::of_config(&cfg);
    let started = Instant::now();
    for tick in 0..a.ticks {
        let obs = synthetic_observation(&shape, tick);
        let t = Instant::now();
        let (phase, actions) = if let Some(streamer) = &mut streamer {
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
            let iso = isolated.as_mut().expect("isolated mode");
            ("isolated", iso.decode(&obs, None, a.seed + tick as u64)?)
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
        "backend": policy.backend().name(),
        "dispatches_per_tick": streamer.as_ref().map_or(0, |s| s.dispatches_per_tick()),
        "mode": mode.name(),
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

pub fn fmt_pct(p: &Option<flashvla::control::Percentiles>) -> String {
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
    let mut opts = WorkerOptions::new(PolicySource::Dir(dir.clone()), a.backend);
    opts.mode = a.mode;
    // Both ranges are checked by clap, so these durations cannot overflow.
    opts.extra_latency = Duration::from_secs_f64(a.extra_latency_ms / 1e3);
    opts.action_bounds = a.bounds.choice()?;
    opts.rtc = a.rtc.config();
    let opts_rtc = opts.rtc.is_some();
    let worker = PolicyWorker::spawn(opts)?;
    let info = worker.info().clone();
    let horizon = a.horizon.unwrap_or(info.chunk_rows);
    let period = Duration::from_secs_f64(1.0 / a.hz);
    let mut copts = ControlOptions::new(horizon, a.delay);
    copts.skip_stale = a.skip_stale;
    copts.rtc = opts_rtc;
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
            match (a.skip_stale, opts_rtc) {
                (_, true) => ", RTC",
                (true, false) => ", skip stale",
                _ => "",
            },
            a.ticks
        );
    }
    // Warm the pipelines outside the timed episode (first dispatches compile shaders), then reset.
    let shape = obs_shape_of_info(&info);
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
                "horizon": horizon, "delay": a.delay, "skip_stale": a.skip_stale, "rtc": opts_rtc,
                "backend": info.backend.name(), "mode": info.mode.name(),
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
