//! Real-Time Chunking against LeRobot's own: the tiny random SmolVLA and π0.5 run through
//! LeRobot 0.6.1's `predict_action_chunk(batch, noise, inference_delay=, prev_chunk_left_over=,
//! execution_horizon=)` (`tools/make_lerobot_fixtures.py smolvla pi05`, `rtc.safetensors`): every
//! prefix schedule, horizons capped by short leftovers, delays 0 to 3. flashvla's guided chunk
//! must match to 1e-4 (f32) on the CPU twins and on the GPU. Bad requests are errors that leave
//! the decoder usable.

mod common;
use common::parity::{load, max_err, observation};
use flashvla::model::rtc::{Leftover, PrefixSchedule, RtcConfig, RtcRequest};
use flashvla::Policy;
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot")
        .join(name)
}

/// One case of `rtc.safetensors`: its settings (metadata `cases`) and tensors.
struct Case {
    cfg: RtcConfig,
    request_horizon: Option<usize>,
    delay: usize,
    leftover: Vec<f32>,
    want: Vec<f32>,
}

fn cases(d: &Path) -> Vec<Case> {
    let bytes = std::fs::read(d.join("rtc.safetensors")).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let text = &meta.metadata().as_ref().unwrap()["cases"];
    let list: Vec<serde_json::Value> = serde_json::from_str(text).unwrap();
    let t = load(d.join("rtc.safetensors"));
    list.iter()
        .enumerate()
        .map(|(i, c)| Case {
            cfg: RtcConfig {
                prefix_attention_schedule: PrefixSchedule::parse(c["schedule"].as_str().unwrap())
                    .unwrap(),
                max_guidance_weight: c["max_guidance_weight"].as_f64().unwrap() as f32,
                execution_horizon: c["execution_horizon"].as_u64().unwrap() as usize,
            },
            request_horizon: c["request_horizon"].as_u64().map(|h| h as usize),
            delay: c["inference_delay"].as_u64().unwrap() as usize,
            leftover: t.get(&format!("case{i}.leftover")).1.clone(),
            want: t.get(&format!("case{i}.action.normalized")).1.clone(),
        })
        .collect()
}

/// Every case of the fixture in `d` through `policy`'s isolated decoder, to 1e-4.
fn check_rtc(policy: &Policy, d: &Path) {
    let inp = load(d.join("inputs.safetensors"));
    let plain = load(d.join("outputs.safetensors"))
        .get("action.normalized")
        .1
        .clone();
    let cfg = policy.config().clone();
    let (obs, noise) = observation(&cfg, &inp);
    let mut dec = policy.isolated_decoder().unwrap();
    let all = cases(d);
    assert_eq!(all.len(), 4, "one case per prefix schedule");
    for (i, c) in all.iter().enumerate() {
        dec.set_rtc_config(c.cfg).unwrap();
        let req = RtcRequest {
            leftover: Leftover::Normalized(&c.leftover),
            inference_delay: c.delay,
            execution_horizon: c.request_horizon,
        };
        let x = dec
            .decode_normalized_rtc(&obs, Some(&noise), 0, Some(&req))
            .unwrap();
        let ours: Vec<f32> = x
            .chunks(cfg.max_action_dim)
            .flat_map(|r| r[..cfg.action_dim].to_vec())
            .collect();
        let e = max_err(&ours, &c.want);
        eprintln!(
            "{}: case {i} ({:?}): max abs err {e:.1e}",
            d.display(),
            c.cfg
        );
        assert!(
            e <= 1e-4,
            "case {i} ({:?}): max abs err {e} against LeRobot's RTC",
            c.cfg
        );
        // The guidance moved the chunk far past the tolerance: the case tests something.
        assert!(max_err(&c.want, &plain) > 0.1, "case {i} barely guided");
    }
    // Without a request the decoder is the plain one again.
    let x = dec.decode_normalized(&obs, Some(&noise), 0).unwrap();
    let ours: Vec<f32> = x
        .chunks(cfg.max_action_dim)
        .flat_map(|r| r[..cfg.action_dim].to_vec())
        .collect();
    assert!(max_err(&ours, &plain) <= 1e-4);
}

#[test]
fn smolvla_rtc_matches_lerobot_on_the_cpu_twins() {
    let d = fixture("smolvla_tiny");
    check_rtc(&Policy::load_cpu(&d).unwrap(), &d);
}

#[test]
fn smolvla_rtc_matches_lerobot_on_the_gpu() {
    let d = fixture("smolvla_tiny");
    check_rtc(&Policy::load_on(common::gpu(), &d).unwrap(), &d);
}

#[test]
fn pi05_rtc_matches_lerobot_on_the_cpu_twins() {
    let d = fixture("pi05_tiny");
    check_rtc(&Policy::load_cpu(&d).unwrap(), &d);
}

#[test]
fn pi05_rtc_matches_lerobot_on_the_gpu() {
    let d = fixture("pi05_tiny");
    check_rtc(&Policy::load_on(common::gpu(), &d).unwrap(), &d);
}

/// A raw (un-normalised) leftover is the normalised one through the policy's action statistics:
/// passing the robot's own actions back gives LeRobot's chunk too.
#[test]
fn raw_leftover_is_normalised_with_the_policy_stats() {
    let d = fixture("smolvla_tiny");
    let policy = Policy::load_on(common::gpu(), &d).unwrap();
    let cfg = policy.config().clone();
    let c = &cases(&d)[0];
    let raw: Vec<f32> = c
        .leftover
        .iter()
        .enumerate()
        .map(|(i, &z)| cfg.action_norm.unnormalize(i % cfg.action_dim, z))
        .collect();
    let (obs, noise) = observation(&cfg, &load(d.join("inputs.safetensors")));
    let mut dec = policy.isolated_decoder().unwrap();
    dec.set_rtc_config(c.cfg).unwrap();
    let req = RtcRequest {
        leftover: Leftover::Raw(&raw),
        inference_delay: c.delay,
        execution_horizon: c.request_horizon,
    };
    let chunk = dec.decode_rtc(&obs, Some(&noise), 0, &req).unwrap();
    let want: Vec<f32> = c
        .want
        .iter()
        .enumerate()
        .map(|(i, &z)| cfg.action_norm.unnormalize(i % cfg.action_dim, z))
        .collect();
    let e = max_err(&chunk.concat(), &want);
    assert!(e <= 1e-4, "raw leftover: max abs err {e}");
}

#[test]
fn bad_rtc_requests_are_errors_and_the_decoder_stays_usable() {
    let d = fixture("smolvla_tiny");
    let policy = Policy::load_on(common::gpu(), &d).unwrap();
    let cfg = policy.config().clone();
    let (obs, noise) = observation(&cfg, &load(d.join("inputs.safetensors")));
    let mut dec = policy.isolated_decoder().unwrap();
    let good = dec.decode(&obs, Some(&noise), 0).unwrap();
    let a = cfg.action_dim;
    let ragged = vec![0.0; a + 1];
    let long = vec![0.0; a * (cfg.isolated.chunk_size + 1)];
    let nan = vec![f32::NAN; a];
    let ok = vec![0.0; 2 * a];
    let bad = [
        (Leftover::Normalized(&ragged), 0, "whole rows"),
        (Leftover::Normalized(&long), 0, "more than the chunk"),
        (Leftover::Raw(&nan), 0, "not finite"),
        (
            Leftover::Normalized(&ok),
            cfg.isolated.chunk_size + 1,
            "past the chunk",
        ),
    ];
    for (leftover, delay, msg) in bad {
        let req = RtcRequest {
            leftover,
            inference_delay: delay,
            execution_horizon: None,
        };
        let e = dec.decode_rtc(&obs, Some(&noise), 0, &req).unwrap_err();
        assert!(e.to_string().contains(msg), "{e}");
    }
    let e = dec
        .set_rtc_config(RtcConfig {
            max_guidance_weight: -1.0,
            ..RtcConfig::default()
        })
        .unwrap_err();
    assert!(e.to_string().contains("max_guidance_weight"), "{e}");
    assert_eq!(dec.decode(&obs, Some(&noise), 0).unwrap(), good);
}

/// Through the worker (what `serve --rtc` and the controller use): a request carrying the raw
/// leftover gets the guided chunk; without RTC on such a request is refused; a streaming worker
/// cannot turn RTC on.
#[test]
fn worker_sessions_guide_requests_that_carry_a_leftover() {
    use flashvla::control::worker::{DecodeMode, WorkerOptions};
    use flashvla::control::worker::{InferRequest, PolicySource, PolicyWorker, RtcInputs};
    let d = fixture("smolvla_tiny");
    let policy = Policy::load_cpu(&d).unwrap();
    let cfg = policy.config().clone();
    let (obs, noise) = observation(&cfg, &load(d.join("inputs.safetensors")));
    let c = &cases(&d)[0];
    let raw: Vec<f32> = c
        .leftover
        .iter()
        .enumerate()
        .map(|(i, &z)| cfg.action_norm.unnormalize(i % cfg.action_dim, z))
        .collect();
    let mut req = InferRequest::new(obs.clone());
    req.noise = Some(noise.clone());
    req.rtc = Some(RtcInputs {
        leftover: raw.clone(),
        inference_delay: c.delay,
        execution_horizon: c.request_horizon,
    });
    let mut opts = WorkerOptions::new(PolicySource::Dir(d.clone()), flashvla::Backend::Cpu);
    opts.rtc = Some(c.cfg);
    let worker = PolicyWorker::spawn(opts).unwrap();
    assert_eq!(worker.info().rtc, Some(c.cfg));
    let reply = worker.session(0).infer(req.clone()).wait().unwrap();
    let mut dec = policy.isolated_decoder().unwrap();
    dec.set_rtc_config(c.cfg).unwrap();
    let want = dec
        .decode_rtc(
            &obs,
            Some(&noise),
            0,
            &RtcRequest {
                leftover: Leftover::Raw(&raw),
                inference_delay: c.delay,
                execution_horizon: c.request_horizon,
            },
        )
        .unwrap();
    assert_eq!(reply.actions, want.concat());

    let plain = PolicyWorker::spawn(WorkerOptions::new(
        PolicySource::Dir(d.clone()),
        flashvla::Backend::Cpu,
    ))
    .unwrap();
    let e = plain.session(0).infer(req).wait().unwrap_err().to_string();
    assert!(e.contains("RTC is off"), "{e}");

    let streaming = fixture("smolvla_flashvla_tiny");
    let mut opts = WorkerOptions::new(PolicySource::Dir(streaming), flashvla::Backend::Cpu);
    opts.rtc = Some(RtcConfig::default());
    opts.mode = Some(DecodeMode::Streaming);
    let e = PolicyWorker::spawn(opts).err().unwrap().to_string();
    assert!(e.contains("RTC guides isolated decoding"), "{e}");
}
