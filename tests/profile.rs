//! The per-dispatch profile (`Streamer::profile`, `flashvla bench --profile`) on the GPU plan:
//! each pass lists every one of its dispatches exactly once, labelled by kernel family and stage
//! and grouped consistently; times are positive and finite and shares sum to 100%; profiling
//! leaves the stream bit-identical; bad input is an error, not a panic.

mod common;
use flashvla::model::config::PolicyConfig;
use flashvla::model::demo::{
    pi05_flashvla_tiny, smolvla_flashvla_tiny, smolvla_vision_tiny, write_random,
};
use flashvla::model::Observation;
use flashvla::profile::PassProfile;
use flashvla::{DType, Error, Policy, ProfileOptions, StreamOptions, Streamer};
use std::collections::BTreeSet;

const OPTS: ProfileOptions = ProfileOptions {
    reps: 2,
    peak: false,
    timed: true,
};

/// The tiny SmolVLA with a small SigLIP tower and `cameras` cameras.
fn smolvla_cameras(cameras: usize) -> PolicyConfig {
    let mut cfg = smolvla_flashvla_tiny();
    cfg.vision = Some(smolvla_vision_tiny());
    cfg.cameras = (0..cameras)
        .map(|c| format!("observation.images.cam{c}"))
        .collect();
    cfg.validate().unwrap();
    cfg
}

fn load(name: &str, cfg: &PolicyConfig, dtype: DType, on_gpu: bool) -> Policy {
    static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!(
        "flashvla-profile-{name}-{}-{k}",
        std::process::id()
    ));
    write_random(&dir, cfg, 7, dtype).unwrap();
    if on_gpu {
        Policy::load_on(common::gpu(), &dir).unwrap()
    } else {
        Policy::load_cpu(&dir).unwrap()
    }
}

/// (name, policy): a two-camera SmolVLA (vision, prefill and tick) and a π0.5 (no cameras).
fn policies() -> Vec<(&'static str, Policy)> {
    vec![
        (
            "smolvla-2cam",
            load("smolvla", &smolvla_cameras(2), DType::F32, true),
        ),
        (
            "pi05",
            load("pi05", &pi05_flashvla_tiny(), DType::Bf16, true),
        ),
    ]
}

fn obs(cfg: &PolicyConfig, k: usize) -> Observation {
    let images = match &cfg.vision {
        Some(v) => (0..cfg.cameras.len())
            .map(|c| {
                (0..3 * v.image_size * v.image_size)
                    .map(|i| (((i * 7 + c * 13 + k) % 200) as f32 / 100.0) - 1.0)
                    .collect()
            })
            .collect(),
        None => Vec::new(),
    };
    Observation {
        images,
        tokens: (0..9u32)
            .map(|i| (3 * i + k as u32) % cfg.vocab_size as u32)
            .collect(),
        state: (0..cfg.state_dim)
            .map(|i| 0.2 * ((k + i) as f32).sin())
            .collect(),
    }
}

/// Observed and ticked `ticks` times.
fn stream(p: &Policy, o: &Observation, ticks: usize) -> Streamer {
    let mut s = p.streamer(StreamOptions { seed: 3 }).unwrap();
    s.observe(o).unwrap();
    for _ in 0..ticks {
        s.step().unwrap();
    }
    s
}

/// Stages in order of first appearance.
fn stages(p: &PassProfile) -> Vec<String> {
    let mut v: Vec<String> = Vec::new();
    for d in &p.dispatches {
        if v.last() != Some(&d.stage) {
            v.push(d.stage.clone());
        }
    }
    v
}

#[test]
fn every_dispatch_is_listed_once_labelled_timed_and_grouped() {
    for (name, p) in policies() {
        let cfg = p.config().clone();
        let o = obs(&cfg, 0);
        let mut s = stream(&p, &o, 1);
        let prof = s.profile(&o, &OPTS).unwrap();
        let names: Vec<&str> = prof.passes.iter().map(|p| p.name).collect();
        let want: &[&str] = if cfg.vision.is_some() {
            &["vision", "prefill", "tick"]
        } else {
            &["prefill", "tick"]
        };
        assert_eq!(names, want, "{name}");
        assert_eq!(prof.reps, OPTS.reps);
        assert!(
            prof.fma_gflops.is_none(),
            "{name}: the peak was not asked for"
        );
        // Every dispatch exactly once: as many as the plan holds, per pass.
        let counts = [
            ("vision", s.dispatches_per_vision_pass()),
            ("prefill", s.dispatches_per_prefill()),
            ("tick", s.dispatches_per_tick()),
        ];
        for (pass, n) in counts {
            match prof.pass(pass) {
                Some(pp) => {
                    assert!(n > 0, "{name}/{pass}");
                    assert_eq!(pp.dispatches.len(), n, "{name}/{pass}");
                }
                None => assert_eq!((pass, n), ("vision", 0), "{name}"),
            }
        }
        for pp in &prof.passes {
            let ctx = format!("{name}/{}", pp.name);
            for d in &pp.dispatches {
                assert!(!d.family.is_empty(), "{ctx}: {d:?}");
                assert!(!d.stage.is_empty(), "{ctx}: {d:?} has no stage");
                assert!(!d.label.is_empty(), "{ctx}: {d:?}");
                assert!(d.ms.is_finite() && d.ms > 0.0, "{ctx}: {d:?}");
                assert!(d.flops.is_finite() && d.flops >= 0.0, "{ctx}: {d:?}");
            }
            assert!(pp.wall_ms.is_finite() && pp.wall_ms > 0.0, "{ctx}");
            assert!((pp.gap_ms() - (pp.wall_ms - pp.sum_ms())).abs() < 1e-9);
            // Both groupings partition the pass: counts and times add up, shares to 100%, each
            // name once, and each group holds exactly the dispatches that carry its name.
            for (key, groups) in [("family", pp.by_family(None)), ("stage", pp.by_stage(None))] {
                let n: usize = groups.iter().map(|g| g.dispatches).sum();
                assert_eq!(n, pp.dispatches.len(), "{ctx} by {key}");
                let share: f64 = groups.iter().map(|g| g.share).sum();
                assert!((share - 100.0).abs() <= 0.1, "{ctx} by {key}: {share}");
                let ms: f64 = groups.iter().map(|g| g.ms).sum();
                assert!((ms - pp.sum_ms()).abs() <= 1e-9 * pp.sum_ms().max(1.0));
                let unique: BTreeSet<&str> = groups.iter().map(|g| g.name.as_str()).collect();
                assert_eq!(unique.len(), groups.len(), "{ctx} by {key}");
                for g in &groups {
                    let members = pp
                        .dispatches
                        .iter()
                        .filter(|d| {
                            if key == "family" {
                                d.family == g.name
                            } else {
                                d.stage == g.name
                            }
                        })
                        .count();
                    assert_eq!(members, g.dispatches, "{ctx}: {}", g.name);
                    assert!(g.peak_pct.is_none());
                }
            }
            // The GEMMs carry a FLOP count, the copies none.
            for g in pp.by_family(None) {
                match g.name.as_str() {
                    "linear" | "attention" => {
                        assert!(g.gflops.is_some_and(|x| x.is_finite() && x > 0.0), "{ctx}")
                    }
                    "linear/pack_x" | "embed/im2col" | "embed/pixel_shuffle" => {
                        assert!(g.gflops.is_none(), "{ctx}: {g:?}")
                    }
                    _ => {}
                }
            }
        }
        // Stages in pass order: each stack's layers once, in order, between its in and out.
        let depth = |n: usize, part: &'static str| (0..n).map(move |i| format!("{part}.{i}"));
        let mut tick = vec!["expert.in".to_string()];
        tick.extend(depth(cfg.expert.depth, "expert"));
        tick.extend(["expert.out".into(), "flow".into()]);
        assert_eq!(stages(prof.pass("tick").unwrap()), tick, "{name}");
        let mut prefill = vec!["prefix.embed".to_string()];
        prefill.extend(depth(cfg.cameras.len(), "prefix.image"));
        prefill.extend(depth(cfg.vlm.depth.min(cfg.expert.depth), "vlm"));
        assert_eq!(stages(prof.pass("prefill").unwrap()), prefill, "{name}");
        if let Some(v) = &cfg.vision {
            let mut vision = vec!["vision.embed".to_string()];
            vision.extend(depth(v.num_hidden_layers, "vision"));
            vision.push("vision.connector".into());
            assert_eq!(stages(prof.pass("vision").unwrap()), vision, "{name}");
        }
        let md = prof.markdown();
        for pp in &prof.passes {
            assert!(md.contains(&format!("#### {}:", pp.name)), "{md}");
        }
        assert!(
            md.contains("wall − sum") && md.contains("| **total** |"),
            "{md}"
        );
    }
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn profiling_leaves_the_stream_bit_identical() {
    for (name, p) in policies() {
        let cfg = p.config().clone();
        let o = obs(&cfg, 1);
        let n = cfg.stream.num_slots;
        // Past the cold start (N − 1 holds) and one chunk, then one stream is profiled.
        let mut a = stream(&p, &o, n);
        let mut b = stream(&p, &o, n);
        a.profile(&o, &OPTS).unwrap();
        assert_eq!(bits(&a.buffer().unwrap()), bits(&b.buffer().unwrap()));
        let dim = cfg.action_dim;
        let (mut ca, mut cb) = (
            vec![0.0; cfg.stream.chunk_size * dim],
            vec![0.0; cfg.stream.chunk_size * dim],
        );
        for t in 0..3 {
            assert!(a.step_into(&mut ca).unwrap());
            assert!(b.step_into(&mut cb).unwrap());
            assert_eq!(bits(&ca), bits(&cb), "{name}: tick {t} after the profile");
            assert_eq!(
                bits(&a.buffer().unwrap()),
                bits(&b.buffer().unwrap()),
                "{name}"
            );
        }
        assert_eq!(a.replay(), b.replay(), "{name}");
    }
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let cfg = smolvla_cameras(1);
    let p = load("bad", &cfg, DType::F32, true);
    let o = obs(&cfg, 2);
    let mut s = p.streamer(StreamOptions::default()).unwrap();
    // No image for a policy with a camera.
    let no_image = Observation {
        images: Vec::new(),
        ..o.clone()
    };
    match s.profile(&no_image, &OPTS) {
        Err(Error::Input(m)) => assert!(m.contains("images given"), "{m}"),
        r => panic!("profiling without an image: {:?}", r.map(|_| ())),
    }
    // A repetition count out of range.
    for reps in [0, 1001] {
        let opts = ProfileOptions {
            reps,
            peak: false,
            timed: true,
        };
        match s.profile(&o, &opts) {
            Err(Error::Input(m)) => assert!(m.contains("repetitions"), "{m}"),
            r => panic!("reps {reps}: {:?}", r.map(|_| ())),
        }
    }
    // A tick whose chunk is still uncollected.
    s.observe(&o).unwrap();
    while s.is_cold() {
        s.step().unwrap();
    }
    let pending = s.submit().unwrap();
    match s.profile(&o, &OPTS) {
        Err(Error::Input(m)) => assert!(m.contains("uncollected"), "{m}"),
        r => panic!("profiling with a tick in flight: {:?}", r.map(|_| ())),
    }
    let mut out = vec![0.0; cfg.stream.chunk_size * cfg.action_dim];
    assert!(s.collect(pending, &mut out).unwrap());
    // The stream still works, and now profiles.
    s.profile(&o, &OPTS).unwrap();
    s.step().unwrap();
    // The CPU twins have no dispatches to time.
    let cpu = load("cpu", &cfg, DType::F32, false);
    let mut s = cpu.streamer(StreamOptions::default()).unwrap();
    match s.profile(&o, &OPTS) {
        Err(Error::Input(m)) => assert!(m.contains("CPU twins"), "{m}"),
        r => panic!("profiling on the CPU twins: {:?}", r.map(|_| ())),
    }
}

/// `flashvla bench --profile`'s library call on the shipped demo: the method the adapter gets,
/// the FMA probe measured in the same run, and the "% of peak" column filled for the GEMMs.
#[test]
fn the_demo_profile_measures_the_peak_and_names_its_method() {
    let demo = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/demo");
    let p = Policy::load_on(common::gpu(), demo).unwrap();
    let prof = flashvla::bench::profile(&p, 1).unwrap();
    assert_eq!(prof.method, common::gpu().dispatch_timing());
    if common::gpu().caps().is_cpu {
        assert_eq!(prof.method, flashvla::gpu::TimingMethod::SplitSubmits);
        assert!(prof
            .empty_submit_ms
            .is_some_and(|e| e.is_finite() && e > 0.0));
    }
    let peak = prof.fma_gflops.unwrap();
    assert!(peak.is_finite() && peak > 0.0);
    let tick = prof.pass("tick").unwrap();
    let linear = tick
        .by_family(Some(peak))
        .into_iter()
        .find(|g| g.name == "linear")
        .unwrap();
    assert!(linear.peak_pct.is_some_and(|x| x.is_finite() && x > 0.0));
    assert!(prof.markdown().contains("FMA probe peak (this run)"));
}
