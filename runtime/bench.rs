//! `flashvla bench`: streaming vs isolated action decoding on one policy, measured in one run.
//!
//! Presets are random-weight policies at the real action experts' dimensions (the VLM in front of
//! them is shrunk: only its per-layer K/V width must match, and prefill is not action decoding).

use crate::config::*;
use crate::error::Result;
use crate::model::demo::RandomWeights;
use crate::model::Observation;
use crate::DType;
use crate::{Policy, Profile, ProfileOptions, StreamOptions};
use std::time::Duration;
use web_time::Instant;

#[cfg(not(target_arch = "wasm32"))]
pub mod compare;

fn identity_stats() -> NormStats {
    NormStats::identity()
}

/// The presets: `<family>-expert` and `<family>-full` for every family.
pub fn presets() -> Vec<String> {
    let names = || crate::families::ALL.iter().map(|f| f.name());
    let expert = names().map(|n| format!("{n}-expert"));
    expert.chain(names().map(|n| format!("{n}-full"))).collect()
}

/// The preset's config: the family's bench model ([`crate::families::FamilyModule::bench_model`]),
/// streaming N = 4 slots of the family's C (10 for LIBERO's SmolVLA and π0.5, 20 for LingBot's
/// RoboTwin) against isolated H = 50, S = 10.
pub fn preset(name: &str) -> Option<PolicyConfig> {
    let (family, size) = name.rsplit_once('-')?;
    let full = match size {
        "full" => true,
        "expert" => false,
        _ => return None,
    };
    let module = crate::families::ALL
        .into_iter()
        .find(|f| f.name() == family)?;
    let m = module.bench_model(full);
    Some(PolicyConfig {
        family: module.family(),
        vlm: m.vlm,
        vocab_size: m.vocab_size,
        expert: m.expert,
        coupling: m.coupling,
        time_conditioning: m.time_conditioning,
        action_dim: 7,
        state_dim: 8,
        max_action_dim: m.max_dim,
        max_state_dim: m.max_dim,
        state_token: m.state_token,
        suffix_state: m.suffix_state,
        prompt_scale: m.prompt_scale,
        streaming: true,
        stream: StreamConfig {
            chunk_size: m.stream_chunk,
            num_slots: 4,
            chunk_causal: true,
        },
        isolated: IsolatedConfig {
            chunk_size: 50,
            num_steps: 10,
            bf16_times: false,
        },
        cold_start: ColdStartHold::ZeroDelta,
        action_norm: identity_stats(),
        state_norm: identity_stats(),
        min_period: 4e-3,
        max_period: 4.0,
        cameras: match m.vision {
            Some(_) => (0..m.cameras)
                .map(|i| format!("observation.images.camera{i}"))
                .collect(),
            None => vec![],
        },
        vision: m.vision,
        empty_cameras: 0,
    })
}

/// A preset policy with bf16 random weights, generated one tensor at a time (π0.5 at full size
/// is 3.4 B parameters).
pub fn preset_policy(
    gpu: Option<std::sync::Arc<crate::Gpu>>,
    name: &str,
) -> Result<Option<Policy>> {
    let Some(cfg) = preset(name) else {
        return Ok(None);
    };
    let src = RandomWeights::new(&cfg, 1, DType::Bf16);
    Policy::from_source(gpu, cfg, &src).map(Some)
}

/// Everything `flashvla bench` reports, from one run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchReport {
    pub backend: String,
    pub adapter: String,
    pub prefix_tokens: usize,
    pub stream_tokens: usize,
    pub isolated_tokens: usize,
    pub isolated_steps: usize,
    /// Median action-decoding latency of one steady streaming tick (expert pass, flow step, readback).
    pub streaming_decode_ms: f64,
    /// Median action-decoding latency of one isolated chunk (S expert passes, no prefill).
    pub isolated_decode_ms: f64,
    pub speedup: f64,
    /// Median observe + steady tick.
    pub tick_ms: f64,
    pub prefill_ms: f64,
    /// Median host encode + submit per tick, and per dispatch.
    pub encode_submit_us: f64,
    pub encode_submit_us_per_dispatch: f64,
    /// The same without the submit (encoding alone, inside the tick).
    pub encode_us: f64,
    pub encode_us_per_dispatch: f64,
    /// Encoding alone measured in isolation (best of 20, nothing submitted), per dispatch.
    pub encode_isolated_us_per_dispatch: f64,
    pub dispatches_per_tick: usize,
    pub submits_per_tick: usize,
    /// How the ticks above reached the GPU: "vulkan-native" (recorded once, replayed) or "wgpu".
    pub replay: String,
    /// The same steady ticks re-encoded through wgpu every tick, in this run (for comparison;
    /// equal to the above where wgpu is the only path): decode latency and encode+submit.
    pub wgpu_decode_ms: f64,
    pub wgpu_encode_submit_us_per_dispatch: f64,
    /// Per observation (GPU): the vision towers (all cameras) and the VLM prefill, medians.
    pub vision_ms: Option<f64>,
    pub vlm_prefill_ms: Option<f64>,
    pub cameras: usize,
    /// Weights resident on the GPU.
    pub gpu_weight_mb: f64,
    /// The most storage (weights + every plan's activations and buffers) the GPU held at once
    /// since the device was opened: load, streaming and isolated decoders together.
    pub peak_gpu_mb: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// The bench's observation: a synthetic image per camera, 15 prompt tokens, a constant state.
fn observation(cfg: &PolicyConfig) -> Observation {
    let images = match &cfg.vision {
        Some(v) => cfg
            .cameras
            .iter()
            .enumerate()
            .map(|(c, _)| {
                (0..3 * v.image_size * v.image_size)
                    .map(|i| ((i * 7 + c * 13) % 200) as f32 / 100.0 - 1.0)
                    .collect()
            })
            .collect(),
        None => Vec::new(),
    };
    Observation {
        images,
        tokens: (0..15u32).map(|i| i % cfg.vocab_size as u32).collect(),
        state: vec![0.1; cfg.state_dim],
    }
}

/// `flashvla bench --profile`: the bench's observation through the cold start and one steady
/// tick, then a profile of every dispatch of a vision pass, the prefill and a tick
/// ([`crate::Streamer::profile`]), medians of `reps`.
pub fn profile(policy: &Policy, reps: usize) -> Result<Profile> {
    profile_with(policy, reps, true)
}

/// [`profile`], or with `timed` false the passes' dispatches with their FLOP and byte counts
/// alone (`bench --count`: what docs/gpu-model.md's rooflines start from).
pub fn profile_with(policy: &Policy, reps: usize, timed: bool) -> Result<Profile> {
    if policy.gpu().is_none() {
        return Err(crate::Error::Input(
            "--profile times GPU dispatches, and this policy runs on the CPU twins: use --backend gpu"
                .into(),
        ));
    }
    let obs = observation(policy.config());
    let mut s = policy.streamer(StreamOptions { seed: 1 })?;
    s.observe(&obs)?;
    while s.is_cold() {
        s.step()?;
    }
    s.step()?;
    s.profile(
        &obs,
        &ProfileOptions {
            reps,
            peak: timed,
            timed,
        },
    )
}

/// Runs `ticks` steady streaming ticks and `reps` isolated decodes on `policy`.
pub fn run(policy: &Policy, adapter: &str, ticks: usize, reps: usize) -> Result<BenchReport> {
    let cfg = policy.config();
    let obs = observation(cfg);
    // Observed, through the cold start and one warm-up tick.
    let warm_streamer = |native: bool| -> Result<_> {
        let mut s = policy.streamer(StreamOptions { seed: 1 })?;
        s.set_native_replay(native);
        s.observe(&obs)?;
        while s.is_cold() {
            s.step()?;
        }
        s.step()?;
        Ok(s)
    };
    let mut s = warm_streamer(true)?;
    let (mut decode, mut tick, mut prefill) = (Vec::new(), Vec::new(), Vec::new());
    let (mut enc, mut enc_only) = (Vec::new(), Vec::new());
    let (mut vision, mut vlm) = (Vec::new(), Vec::new());
    for _ in 0..ticks.max(1) {
        let t0 = Instant::now();
        s.observe(&obs)?;
        let t1 = Instant::now();
        if let Some((v, p)) = s.last_observe_phases() {
            vision.push(v.as_secs_f64() * 1e3);
            vlm.push(p.as_secs_f64() * 1e3);
        }
        s.step()?;
        let t2 = Instant::now();
        prefill.push((t1 - t0).as_secs_f64() * 1e3);
        decode.push((t2 - t1).as_secs_f64() * 1e3);
        tick.push((t2 - t0).as_secs_f64() * 1e3);
        let (e, es) = s
            .last_encode_submit()
            .unwrap_or((Duration::ZERO, Duration::ZERO));
        enc_only.push(e.as_secs_f64() * 1e6);
        enc.push(es.as_secs_f64() * 1e6);
    }
    let enc_isolated = s
        .measure_encode(20)?
        .map_or(f64::NAN, |d| d.as_secs_f64() * 1e6);
    let replay = s.replay().unwrap_or("cpu").to_string();
    // The wgpu path on the same observation, for the native replay's comparison: the same
    // loop (an observation, then a tick), so both decode after a prefill has run.
    let (mut wgpu_decode, mut wgpu_enc) = (Vec::new(), Vec::new());
    if replay == "vulkan-native" {
        let mut w = warm_streamer(false)?;
        for _ in 0..ticks.max(1) {
            w.observe(&obs)?;
            let t0 = Instant::now();
            w.step()?;
            wgpu_decode.push(t0.elapsed().as_secs_f64() * 1e3);
            let (_, es) = w.last_encode_submit().unwrap_or_default();
            wgpu_enc.push(es.as_secs_f64() * 1e6);
        }
    }
    let mut iso = policy.isolated_decoder()?;
    iso.decode(&obs, None, 0)?; // warm-up
    let mut iso_ms = Vec::new();
    for r in 0..reps.max(1) {
        iso.decode(&obs, None, r as u64)?;
        iso_ms.push(iso.last_decode.as_secs_f64() * 1e3);
    }
    let (sd, id) = (median(decode), median(iso_ms));
    let dispatches = s.dispatches_per_tick();
    let enc_us = median(enc);
    let enc_only_us = median(enc_only);
    let per_dispatch = |us: f64| {
        if dispatches > 0 {
            us / dispatches as f64
        } else {
            f64::NAN
        }
    };
    let (wgpu_decode_ms, wgpu_encode_submit_us_per_dispatch) = if wgpu_enc.is_empty() {
        (sd, per_dispatch(enc_us))
    } else {
        (median(wgpu_decode), per_dispatch(median(wgpu_enc)))
    };
    Ok(BenchReport {
        backend: policy.backend().name().into(),
        adapter: adapter.into(),
        prefix_tokens: crate::model::PrefixLayout::new(cfg, obs.images.len(), obs.tokens.len()).len,
        stream_tokens: cfg.stream.num_slots * cfg.stream.chunk_size,
        isolated_tokens: cfg.isolated.chunk_size,
        isolated_steps: cfg.isolated.num_steps,
        streaming_decode_ms: sd,
        isolated_decode_ms: id,
        speedup: id / sd,
        tick_ms: median(tick),
        prefill_ms: median(prefill),
        encode_submit_us: enc_us,
        encode_submit_us_per_dispatch: per_dispatch(enc_us),
        encode_us: enc_only_us,
        encode_isolated_us_per_dispatch: per_dispatch(enc_isolated),
        encode_us_per_dispatch: per_dispatch(enc_only_us),
        dispatches_per_tick: dispatches,
        submits_per_tick: usize::from(dispatches > 0),
        replay,
        wgpu_decode_ms,
        wgpu_encode_submit_us_per_dispatch,
        vision_ms: (cfg.vision.is_some() && !vision.is_empty()).then(|| median(vision)),
        vlm_prefill_ms: (!vlm.is_empty()).then(|| median(vlm)),
        cameras: cfg.cameras.len(),
        gpu_weight_mb: policy.gpu_weight_bytes() as f64 / (1 << 20) as f64,
        peak_gpu_mb: policy
            .gpu()
            .map_or(0.0, |g| g.memory().peak() as f64 / (1 << 20) as f64),
    })
}

/// Server overhead on loopback, `flashvla bench-serve`: the client's round trip minus the
/// policy's own `infer_ms`, for a LIBERO-sized observation (two 224×224×3 u8 views + state +
/// prompt). Everything else — msgpack both ways, websocket framing, the hop to the worker thread
/// and back — is what the server adds.
#[derive(Clone, Debug, serde::Serialize)]
#[cfg(feature = "serve")]
pub struct ServeOverheadReport {
    pub requests: usize,
    pub frame_bytes: usize,
    pub round_trip_ms: crate::control::Percentiles,
    pub infer_ms: crate::control::Percentiles,
    pub overhead_ms: crate::control::Percentiles,
}

#[cfg(feature = "serve")]
pub fn serve_overhead(
    worker: std::sync::Arc<crate::control::worker::PolicyWorker>,
    requests: usize,
    warmup: usize,
) -> Result<ServeOverheadReport> {
    use crate::serve::{client, keys::KeyMap, msgpack, ServeOptions, Server};
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let opts = ServeOptions {
            log: false,
            ..ServeOptions::default()
        };
        let state_dim = worker.info().state_dim;
        let server = Server::bind("127.0.0.1:0", worker, opts).await?;
        let url = format!("ws://{}", server.local_addr()?);
        tokio::spawn(server.run());
        let mut c = client::PolicyClient::connect(&url).await?;
        let state: Vec<f32> = (0..state_dim).map(|i| 0.1 * i as f32).collect();
        let obs = client::example_observation(&KeyMap::libero(), &state, "pick up the bowl");
        let frame = msgpack::encode(&obs);
        let h =
            || hdrhistogram::Histogram::<u64>::new_with_bounds(1, 60_000_000, 3).expect("bounds");
        let (mut rtt, mut inf, mut over) = (h(), h(), h());
        for i in 0..warmup + requests {
            let t = Instant::now();
            let r = c.infer_bytes(frame.clone()).await?;
            let total_us = t.elapsed().as_secs_f64() * 1e6;
            let infer_ms = r
                .as_map()
                .and_then(|m| msgpack::get(m, "policy_timing"))
                .and_then(|p| p.as_map())
                .and_then(|m| msgpack::get(m, "infer_ms"))
                .and_then(msgpack::as_number)
                .ok_or_else(|| {
                    crate::Error::Request("result without policy_timing.infer_ms".into())
                })?;
            if i >= warmup {
                let inf_us = infer_ms * 1e3;
                rtt.saturating_record(total_us as u64);
                inf.saturating_record(inf_us as u64);
                over.saturating_record((total_us - inf_us).max(1.0) as u64);
            }
        }
        c.close().await;
        let p = |h: &hdrhistogram::Histogram<u64>| {
            crate::control::Percentiles::of(h).expect("at least one request")
        };
        Ok(ServeOverheadReport {
            requests,
            frame_bytes: frame.len(),
            round_trip_ms: p(&rtt),
            infer_ms: p(&inf),
            overhead_ms: p(&over),
        })
    })
}

#[cfg(test)]
mod tests {
    /// Every `<family>-expert|full` preset is a policy the loader would accept.
    #[test]
    fn every_preset_is_a_valid_policy() {
        let names = super::presets();
        assert_eq!(names.len(), 2 * crate::families::ALL.len());
        for name in names {
            let cfg = super::preset(&name).unwrap();
            crate::families::validate(&cfg).unwrap_or_else(|e| panic!("{name}: {e}"));
            crate::weights::schema::check_sizes(&cfg).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(cfg.vision.is_some(), name.ends_with("-full"), "{name}");
        }
    }
}
