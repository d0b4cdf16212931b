//! Hardening (issue 14), in the library: no non-finite or absurd chunk ever leaves a policy (on
//! the GPU and the CPU twins, streaming and isolated, through the worker and the controller);
//! degenerate statistics, periods and norms, oversized dimensions and unknown fields fail at
//! load, naming the field; `predict` bounds what it reads and refuses to overwrite its inputs.

mod common;

use flashvla::control::worker::{
    InferReply, InferRequest, PolicyInfo, PolicyWorker, SessionId, Sessions,
};
use flashvla::control::{ActionSource, ControlOptions, Controller};
use flashvla::guard::{ActionBounds, BoundsChoice};
use flashvla::model::config::PolicyConfig;
use flashvla::model::Observation;
use flashvla::weights::{schema, write_checkpoint, Checkpoint};
use flashvla::{DType, Error, Result};
use flashvla::{Policy, StreamOptions};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

const DEMO: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/demo");

fn demo_config_json() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(format!("{DEMO}/config.json")).unwrap()).unwrap()
}

fn obs(state: f32) -> Observation {
    Observation {
        images: Vec::new(),
        tokens: vec![5, 17, 42],
        state: vec![state; 8],
    }
}

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("flashvla-harden-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The demo checkpoint with one tensor element replaced, written to a fresh directory.
fn poisoned_demo(tag: &str, tensor: &str, value: f32) -> PathBuf {
    let ck = Checkpoint::open(DEMO).unwrap();
    let mut tensors = BTreeMap::new();
    for (name, shape) in schema(&ck.config) {
        let mut v = ck.f32(&name).unwrap();
        if name == tensor {
            v[0] = value;
        }
        tensors.insert(name, (shape, v));
    }
    assert!(
        tensors.contains_key(tensor),
        "{tensor} is not a demo tensor"
    );
    let dir = tmp(tag);
    write_checkpoint(&dir, &ck.config, &tensors, DType::F32).unwrap();
    dir
}

fn assert_unsafe(r: Result<impl std::fmt::Debug>, what: &str) {
    match r {
        Err(Error::UnsafeAction(m)) => eprintln!("{what}: {m}"),
        other => panic!("{what}: expected an unsafe-action error, got {other:?}"),
    }
}

/// A finite weight of 3e38 used to turn every action into NaN, reported as a success. Now the
/// first executable chunk is an error on both backends, `out` holds the finite hold action, and
/// the streamer stays usable (it restarts its cold start).
#[test]
fn a_weight_of_3e38_yields_an_unsafe_action_error_on_gpu_and_cpu_never_numbers() {
    let dir = poisoned_demo("weight", "expert.layers.0.self_attn.q_proj.weight", 3e38);
    let gpu = common::gpu();
    for policy in [
        Policy::load_on(gpu, &dir).unwrap(),
        Policy::load_cpu(&dir).unwrap(),
    ] {
        let backend = policy.backend().name();
        let n = policy.config().stream.num_slots;
        let (c, dim) = (
            policy.config().stream.chunk_size,
            policy.config().action_dim,
        );
        let mut s = policy.streamer(StreamOptions { seed: 0 }).unwrap();
        let mut out = vec![0.0; c * dim];
        for tick in 0..n - 1 {
            s.observe(&obs(0.1)).unwrap();
            assert!(
                !s.step_into(&mut out).unwrap(),
                "{backend} tick {tick} is cold"
            );
        }
        s.observe(&obs(0.1)).unwrap();
        assert_unsafe(s.step_into(&mut out), backend);
        assert!(out.iter().all(|v| v.is_finite()), "{backend}: {out:?}");
        // Usable afterwards: the next tick is a cold-start tick again.
        s.observe(&obs(0.1)).unwrap();
        assert!(!s.step_into(&mut out).unwrap(), "{backend}: restarted cold");
        // The isolated decoder refuses its chunk the same way.
        assert_unsafe(
            policy.decode_isolated(&obs(0.1), None, 0),
            &format!("{backend} isolated"),
        );
    }
}

#[test]
fn a_huge_finite_state_or_huge_caller_noise_is_refused_before_it_reaches_the_model() {
    let policy = Policy::load_cpu(DEMO).unwrap();
    let mut s = policy.streamer(StreamOptions { seed: 0 }).unwrap();
    let mut o = obs(0.1);
    o.state[3] = 3e38;
    let e = s.observe(&o).unwrap_err().to_string();
    assert!(
        e.contains("state[3] = 300000000000000000000000000000000000000 is"),
        "{e}"
    );
    let slot = policy.config().stream.chunk_size * policy.config().max_action_dim;
    let e = s.set_next_noise(&vec![1e30; slot]).unwrap_err().to_string();
    assert!(e.contains("not standard normal"), "{e}");
    let h = policy.config().isolated.chunk_size * policy.config().max_action_dim;
    let e = policy
        .decode_isolated(&obs(0.1), Some(&vec![1e30; h]), 0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("not standard normal"), "{e}");
    // And the stream carries on.
    s.observe(&obs(0.1)).unwrap();
    s.step().unwrap();
}

#[test]
fn action_bounds_come_from_the_stats_and_refuse_chunks_outside_them() {
    let mut policy = Policy::load_cpu(DEMO).unwrap();
    // The demo's stats are mean/std only: mean ± 20 std.
    let b = policy.action_bounds().expect("default bounds").clone();
    let n = &policy.config().action_norm;
    for i in 0..policy.config().action_dim {
        let want = (n.mean[i] - 20.0 * n.std[i], n.mean[i] + 20.0 * n.std[i]);
        assert!((b.low[i] - want.0).abs() < 1e-4 && (b.high[i] - want.1).abs() < 1e-4);
    }
    // With min/max in the stats (LeRobot's carry them) the default still bounds in normalised
    // space; min/max widened by the margin is the opt-in `minmax`.
    let mut stats = n.clone();
    stats.min = vec![-1.0; 7];
    stats.max = vec![3.0; 7];
    let d = ActionBounds::from_stats(&stats, 7, 20.0).unwrap().unwrap();
    assert_eq!((d.low[0], d.high[0]), (b.low[0], b.high[0]));
    let m = BoundsChoice::parse("minmax", 0.25).unwrap();
    let b = m.resolve(&stats, 7).unwrap().unwrap();
    assert_eq!((b.low[0], b.high[0]), (-2.0, 4.0));
    // Quantile stats (π0.5): q01 + (z + 1)/2 · (q99 − q01) at z = ±20, i.e. 9.5 ranges beyond
    // each quantile. A value past q99 and past the recorded max is inside it.
    let mut q = flashvla::config::NormStats::identity();
    q.mode = flashvla::config::NormMode::Quantiles;
    q.q01 = vec![-1.0];
    q.q99 = vec![1.0];
    q.min = vec![-1.2];
    q.max = vec![1.2];
    let b = BoundsChoice::default().resolve(&q, 1).unwrap().unwrap();
    assert!(
        (b.low[0] + 20.0).abs() < 1e-4 && (b.high[0] - 20.0).abs() < 1e-4,
        "{b:?}"
    );
    flashvla::guard::check_chunk(&[1.5], 1, Some(&b)).unwrap();
    assert!(flashvla::guard::check_chunk(&[20.5], 1, Some(&b)).is_err());
    assert!(flashvla::guard::check_chunk(&[f32::NAN], 1, None).is_err());

    // Bounds no chunk fits: every executable chunk is refused; `none` lets them through.
    let dim = policy.config().action_dim;
    let tight = ActionBounds::new(vec![-1e-6; dim], vec![1e-6; dim]).unwrap();
    policy
        .set_action_bounds(&BoundsChoice::Fixed(tight))
        .unwrap();
    let steady = |p: &Policy| -> Result<()> {
        let mut s = p.streamer(StreamOptions { seed: 0 }).unwrap();
        for _ in 0..p.config().stream.num_slots {
            s.observe(&obs(0.2))?;
            s.step()?;
        }
        Ok(())
    };
    match steady(&policy) {
        Err(Error::UnsafeAction(m)) => assert!(m.contains("outside the action bounds"), "{m}"),
        other => panic!("expected a bounds error, got {other:?}"),
    }
    policy.set_action_bounds(&BoundsChoice::Off).unwrap();
    steady(&policy).unwrap();
    let wrong = ActionBounds::new(vec![0.0; 3], vec![1.0; 3]).unwrap();
    assert!(policy
        .set_action_bounds(&BoundsChoice::Fixed(wrong))
        .is_err());
    assert!(ActionBounds::new(vec![1.0], vec![0.0]).is_err());
    assert!(ActionBounds::new(vec![f32::NAN], vec![0.0]).is_err());
}

/// The error opening the demo checkpoint with its config.json edited: field checks run when the
/// config parses, the per-tensor size limit when the checkpoint opens (`schema::check_sizes`), so
/// both go through `Checkpoint::open`, as a user's load does.
fn config_error(edit: impl FnOnce(&mut serde_json::Value)) -> String {
    static CASE: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let mut v = demo_config_json();
    edit(&mut v);
    let n = CASE.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = tmp(&format!("config-{n}"));
    std::fs::write(dir.join("config.json"), v.to_string()).unwrap();
    std::fs::copy(
        format!("{DEMO}/model.safetensors"),
        dir.join("model.safetensors"),
    )
    .unwrap();
    let result = Checkpoint::open(&dir);
    std::fs::remove_dir_all(&dir).ok();
    match result {
        Ok(_) => panic!("config accepted: {v}"),
        Err(e) => e.to_string(),
    }
}

/// An edit of a config.json.
type Edit = Box<dyn FnOnce(&mut serde_json::Value)>;

#[test]
fn degenerate_stats_periods_and_norms_fail_at_load_naming_the_field() {
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "std 0, eps 0",
            Box::new(|v| {
                v["state_norm"]["std"][2] = 0.0.into();
                v["state_norm"]["eps"] = 0.0.into();
            }),
            "state_norm.std: std[2] + eps",
        ),
        (
            "negative std",
            Box::new(|v| v["action_norm"]["std"][0] = (-1.0).into()),
            "action_norm.std: std[0] = -1 is negative",
        ),
        (
            "min_period 0",
            Box::new(|v| v["min_period"] = 0.0.into()),
            "min_period: 0 must be positive",
        ),
        (
            "max_period below min_period",
            Box::new(|v| v["max_period"] = 1e-4.into()),
            "max_period",
        ),
        (
            "rms_norm_eps 1e39 (inf as f32)",
            Box::new(|v| v["expert"]["rms_norm_eps"] = 1e39.into()),
            "expert.rms_norm_eps",
        ),
        (
            "an action mean of 3e38 (the band overflows)",
            Box::new(|v| v["action_norm"]["mean"][1] = 3e38.into()),
            "action_norm: dim 1: z = -20 un-normalises to",
        ),
        (
            "an action std of 1e37 (finite, absurd)",
            Box::new(|v| v["action_norm"]["std"][3] = 1e37.into()),
            "cannot describe actions",
        ),
        (
            "an action max of 3e38 riding along",
            Box::new(|v| {
                v["action_norm"]["min"] = vec![-1.0; 7].into();
                v["action_norm"]["max"] = vec![3e38; 7].into();
            }),
            "action_norm.max: max[0] = 3e38 is past ±1e7",
        ),
        (
            "quantiles reversed",
            Box::new(|v| {
                v["action_norm"] = serde_json::json!({
                    "mode": "quantiles", "q01": vec![1.0; 7], "q99": vec![0.0; 7]
                })
            }),
            "action_norm.q99: q99[0] = 0 is below q01[0] = 1",
        ),
        (
            "min/max reversed beside mean/std",
            Box::new(|v| {
                v["action_norm"]["min"] = serde_json::json!(vec![1.0; 7]);
                v["action_norm"]["max"] = serde_json::json!(vec![0.0; 7]);
            }),
            "action_norm.max",
        ),
    ];
    for (what, edit, needle) in cases {
        let e = config_error(edit);
        assert!(e.contains(needle), "{what}: {e}");
    }
}

#[test]
fn sizes_past_the_limits_fail_at_load_naming_the_field() {
    let big = 1_000_000_000u64;
    let cases: Vec<(Edit, &str)> = vec![
        (
            Box::new(move |v| v["stream"]["chunk_size"] = big.into()),
            "stream.chunk_size: 1000000000 exceeds",
        ),
        (
            Box::new(move |v| v["stream"]["num_slots"] = big.into()),
            "stream.num_slots",
        ),
        (
            Box::new(|v| {
                v["stream"]["num_slots"] = 64.into();
                v["stream"]["chunk_size"] = 1000.into();
            }),
            "stream.num_slots × stream.chunk_size",
        ),
        (
            // Head counts near 2^60 used to wrap to a small width, then panic in the CPU twin.
            Box::new(|v| {
                v["vlm"]["num_heads"] = (1u64 << 60).into();
                v["vlm"]["num_kv_heads"] = (1u64 << 60).into();
            }),
            "vlm.num_heads",
        ),
        (
            Box::new(|v| v["vocab_size"] = (1u64 << 40).into()),
            "vocab_size",
        ),
        (
            Box::new(move |v| v["isolated"]["num_steps"] = big.into()),
            "isolated.num_steps",
        ),
        (
            Box::new(|v| {
                v["vocab_size"] = 4_000_000.into();
                v["vlm"]["width"] = 32_768.into();
            }),
            "vlm.embed_tokens.weight",
        ),
    ];
    for (edit, needle) in cases {
        let e = config_error(edit);
        assert!(e.contains(needle), "{e}");
    }
}

#[test]
fn unknown_fields_in_config_json_are_refused_naming_them() {
    let e = config_error(|v| v["vlm"]["widht"] = 64.into());
    assert!(
        e.contains("vlm") && e.contains("unknown field `widht`"),
        "{e}"
    );
    let e = config_error(|v| v["colds_start"] = "zero_delta".into());
    assert!(e.contains("unknown field `colds_start`"), "{e}");
    let e = config_error(|v| v["stream"]["slots"] = 4.into());
    assert!(
        e.contains("stream") && e.contains("unknown field `slots`"),
        "{e}"
    );
    // A bad value names its path too.
    let e = config_error(|v| v["expert"]["depth"] = "four".into());
    assert!(e.contains("expert.depth"), "{e}");
    // The shipped config itself is clean.
    PolicyConfig::from_json(&demo_config_json().to_string()).unwrap();
}

/// A backend that answers with NaN on request `bad` (counted per worker).
struct NanOn {
    bad: u64,
    n: u64,
}

impl Sessions for NanOn {
    fn infer(&mut self, _: SessionId, _: u64, req: &InferRequest) -> Result<InferReply> {
        self.n += 1;
        let v = if self.n == self.bad {
            f32::NAN
        } else {
            req.obs.state[0]
        };
        Ok(InferReply {
            actions: vec![v; 4 * 2],
            rows: 4,
            action_dim: 2,
            hold: false,
            index: self.n,
            infer: Duration::ZERO,
            finished: Instant::now(),
        })
    }
    fn reset(&mut self, _: SessionId) -> Result<()> {
        Ok(())
    }
    fn close(&mut self, _: SessionId) {}
}

fn observe(x: f32) -> Observation {
    Observation {
        images: Vec::new(),
        tokens: vec![1],
        state: vec![x, 0.0],
    }
}

/// `run --async` used to label NaN steps `policy` with 0 errors, and then hold NaN. The worker
/// now refuses any backend's non-finite reply, and the controller executes a finite hold,
/// tagged `Fault`, counting the error; the next boundary launches afresh.
#[test]
fn a_nan_chunk_reaches_no_robot_the_controller_holds_a_finite_action() {
    let info = PolicyInfo::custom("nan", 4, 2, 2);
    // d = 0 (synchronous): inference 2 is the NaN one.
    let worker = PolicyWorker::spawn_custom(info.clone(), || NanOn { bad: 2, n: 0 }).unwrap();
    let mut c = Controller::new(&worker, ControlOptions::new(2, 0)).unwrap();
    let mut got = Vec::new();
    for step in 0..6 {
        let a = c.act(&observe(step as f32 + 1.0)).unwrap();
        assert!(a.values.iter().all(|v| v.is_finite()), "step {step}: {a:?}");
        got.push((a.source, a.values[0]));
    }
    use ActionSource::*;
    assert_eq!(
        got,
        vec![
            (Policy, 1.0),
            (Policy, 1.0),
            (Fault, 1.0), // the last executed action, held
            (Policy, 4.0),
            (Policy, 4.0),
            (Policy, 6.0),
        ]
    );
    assert_eq!((c.metrics().errors, c.metrics().faults), (1, 1));
    match c.take_error() {
        Some(Error::UnsafeAction(m)) => assert!(m.contains("NaN"), "{m}"),
        other => panic!("{other:?}"),
    }
    // A fault before any action holds the policy's cold-start hold (zero delta here): finite.
    let worker = PolicyWorker::spawn_custom(info, || NanOn { bad: 1, n: 0 }).unwrap();
    let mut c = Controller::new(&worker, ControlOptions::new(2, 1)).unwrap();
    let a = c.act(&observe(7.0)).unwrap();
    assert_eq!((a.source, a.values), (Fault, vec![0.0, 0.0]));
    // At d ≥ 1 the relaunch does not block: the loop holds (still a fault) until it lands.
    let t = Instant::now();
    let a = loop {
        let a = c.act(&observe(8.0)).unwrap();
        if a.source != Fault {
            break a;
        }
        assert_eq!(a.values, vec![0.0, 0.0]);
        assert!(t.elapsed() < Duration::from_secs(10));
        std::thread::sleep(Duration::from_millis(1));
    };
    assert_eq!((a.source, a.values), (Policy, vec![8.0, 8.0]));
    assert!(c.metrics().faults >= 2);
    assert_eq!(c.metrics().deadline_misses, 0);
}

/// The demo policy with a poisoned weight behind the real worker: the controller never hands
/// out a NaN, on either backend.
#[test]
fn the_real_worker_refuses_an_unsafe_chunk_and_the_controller_holds() {
    use flashvla::control::worker::{Backend, PolicySource, WorkerOptions};
    let dir = poisoned_demo("worker", "action_out_proj.bias", 3e38);
    for backend in [Backend::Gpu, Backend::Cpu] {
        let worker =
            PolicyWorker::spawn(WorkerOptions::new(PolicySource::Dir(dir.clone()), backend))
                .unwrap();
        // d = 0: every boundary waits for its inference, so no step is a deadline miss.
        let mut c = Controller::new(&worker, ControlOptions::new(5, 0)).unwrap();
        let mut faults = 0;
        for step in 0..40 {
            let a = c.act(&obs(0.1)).unwrap();
            assert!(a.values.iter().all(|v| v.is_finite()), "{backend:?} {step}");
            faults += usize::from(a.source == ActionSource::Fault);
            assert_ne!(a.source, ActionSource::Policy, "{backend:?} step {step}");
        }
        assert!(faults > 0 && c.metrics().errors > 0, "{backend:?}");
    }
}

fn inputs_file(path: &Path, tokens: &[i64], fresh: Option<usize>) {
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let state: Vec<u8> = [0.1f32; 8].iter().flat_map(|x| x.to_le_bytes()).collect();
    let toks: Vec<u8> = tokens.iter().flat_map(|x| x.to_le_bytes()).collect();
    let fresh_bytes: Vec<u8> = vec![0u8; fresh.unwrap_or(0) * 4];
    let mut views = vec![
        (
            "observation.state".to_string(),
            TensorView::new(Dtype::F32, vec![8], &state).unwrap(),
        ),
        (
            "observation.language.tokens".to_string(),
            TensorView::new(Dtype::I64, vec![tokens.len()], &toks).unwrap(),
        ),
    ];
    if let Some(n) = fresh {
        views.push((
            "noise.fresh".to_string(),
            TensorView::new(Dtype::F32, vec![n], &fresh_bytes).unwrap(),
        ));
    }
    safetensors::serialize_to_file(views, None, path).unwrap();
}

#[test]
fn predict_bounds_what_it_reads_and_never_overwrites_its_inputs() {
    use flashvla::predict::{predict, PredictArgs};
    let d = tmp("predict");
    let inputs = d.join("in.safetensors");
    inputs_file(&inputs, &[5, 17, 42], None);
    let out = d.join("out.safetensors");
    let args = |inp: &Path, out: &Path| PredictArgs::new(DEMO.into(), inp.into(), out.into());
    // A good run writes OUT.
    predict(None, &args(&inputs, &out)).unwrap();
    assert!(out.is_file());
    // --out naming --inputs (directly, or through `..`) is refused and the file is untouched.
    let before = std::fs::read(&inputs).unwrap();
    let sneaky = d
        .join("..")
        .join(d.file_name().unwrap())
        .join("in.safetensors");
    for o in [&inputs, &sneaky] {
        let e = predict(None, &args(&inputs, o)).err().unwrap().to_string();
        assert!(e.contains("refusing to overwrite"), "{e}");
    }
    let e = predict(
        None,
        &args(&inputs, &Path::new(DEMO).join("model.safetensors")),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("model.safetensors"), "{e}");
    assert_eq!(std::fs::read(&inputs).unwrap(), before);
    // The size cap: a file of holes over it (refused from its size, unread), and a file over
    // a small cap. (A FIFO or device is refused outright: tests/files.rs.)
    let holes = d.join("holes.safetensors");
    std::fs::File::create(&holes)
        .unwrap()
        .set_len(4 << 20)
        .unwrap();
    let mut a = args(&holes, &out);
    a.max_inputs_bytes = 1 << 20;
    let e = predict(None, &a).err().unwrap().to_string();
    assert!(e.contains("larger than the 1048576-byte limit"), "{e}");
    let mut a = args(&inputs, &out);
    a.max_inputs_bytes = 16;
    assert!(predict(None, &a)
        .err()
        .unwrap()
        .to_string()
        .contains("larger than the 16-byte"));
    // A token id of 2^32 is not "negative".
    let big = d.join("big.safetensors");
    inputs_file(&big, &[5, 1 << 32], None);
    let e = predict(None, &args(&big, &out)).err().unwrap().to_string();
    assert!(
        e.contains("token id 4294967296 does not fit in 32 bits"),
        "{e}"
    );
    // A huge tick count with a short noise.fresh: an error, not an overflow.
    let short = d.join("short.safetensors");
    inputs_file(&short, &[5, 17], Some(10));
    let mut a = args(&short, &out);
    a.ticks = Some(flashvla::predict::MAX_TICKS);
    let e = predict(None, &a).err().unwrap().to_string();
    assert!(e.contains("`noise.fresh` holds 10 values"), "{e}");
    a.ticks = Some(usize::MAX);
    let e = predict(None, &a).err().unwrap().to_string();
    assert!(e.contains("exceeds the limit"), "{e}");
    // Prompts have a cap too.
    let long = d.join("long.safetensors");
    inputs_file(&long, &vec![5; 5000], None);
    let e = predict(None, &args(&long, &out)).err().unwrap().to_string();
    assert!(e.contains("5000 tokens"), "{e}");
}
