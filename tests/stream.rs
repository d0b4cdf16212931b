//! Streaming semantics through the whole policy (CPU-twin backend): the cold start, the shift,
//! causality between slots, determinism, the isolated baseline, and bad input.

mod common;
use flashvla::model::config::PolicyConfig;
use flashvla::model::demo::{pi05_flashvla_tiny, smolvla_flashvla_tiny, write_random};
use flashvla::model::Observation;
use flashvla::DType;
use flashvla::{Policy, Step, StreamOptions};
use std::path::PathBuf;

/// Every test runs on both backends: the CPU twins and the GPU step plan (lavapipe in CI).
fn tiny(name: &str, cfg: &PolicyConfig, dtype: DType, on_gpu: bool) -> Policy {
    // A directory per call: tests run in parallel, and rewriting a file another test has mapped
    // would pull the pages from under it.
    static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = std::env::temp_dir().join(format!("flashvla-test-{name}-{}-{k}", std::process::id()));
    write_random(&dir, cfg, 42, dtype).unwrap();
    if on_gpu {
        Policy::load_on(common::gpu(), &dir).unwrap()
    } else {
        Policy::load_cpu(&dir).unwrap()
    }
}

fn families() -> Vec<(String, Policy)> {
    let mut v = Vec::new();
    for on_gpu in [false, true] {
        let b = if on_gpu { "gpu" } else { "cpu" };
        v.push((
            format!("smolvla/{b}"),
            tiny("smolvla", &smolvla_flashvla_tiny(), DType::F32, on_gpu),
        ));
        v.push((
            format!("pi05/{b}"),
            tiny("pi05", &pi05_flashvla_tiny(), DType::Bf16, on_gpu),
        ));
    }
    v
}

fn obs(p: &Policy, k: usize) -> Observation {
    let c = &p.config();
    Observation {
        images: Vec::new(),
        tokens: (0..9u32)
            .map(|i| (5 * i + k as u32) % c.vocab_size as u32)
            .collect(),
        state: (0..c.state_dim)
            .map(|i| 0.3 * ((k + i) as f32).cos())
            .collect(),
    }
}

#[test]
fn cold_start_is_exactly_n_minus_1_holds_then_a_chunk_every_tick() {
    for (name, p) in families() {
        let n = p.config().stream.num_slots;
        let mut s = p.streamer(StreamOptions { seed: 1 }).unwrap();
        for episode in 0..2 {
            for k in 0..3 * n {
                s.observe(&obs(&p, k)).unwrap();
                let step = s.step().unwrap();
                assert_eq!(
                    step.is_hold(),
                    k < n - 1,
                    "{name} episode {episode} tick {k}"
                );
                assert_eq!(step.actions().len(), p.config().stream.chunk_size);
                assert!(step
                    .actions()
                    .iter()
                    .all(|a| a.len() == p.config().action_dim && a.iter().all(|v| v.is_finite())));
            }
            s.reset().unwrap();
        }
    }
}

#[test]
fn hold_action_follows_the_cold_start_mode() {
    for (name, p) in families() {
        let mut s = p.streamer(StreamOptions::default()).unwrap();
        let o = obs(&p, 0);
        s.observe(&o).unwrap();
        let Step::Hold(h) = s.step().unwrap() else {
            panic!("{name}: first tick must hold")
        };
        let want: Vec<f32> = match p.config().cold_start {
            flashvla::model::config::ColdStartHold::ZeroDelta => vec![0.0; p.config().action_dim],
            flashvla::model::config::ColdStartHold::CurrentState => {
                o.state[..p.config().action_dim].to_vec()
            }
        };
        assert!(h.iter().all(|a| *a == want), "{name}: {h:?}");
    }
}

#[test]
fn the_shift_moves_slot_i_plus_1_to_slot_i() {
    for (name, p) in families() {
        let (n, c, a) = (
            p.config().stream.num_slots,
            p.config().stream.chunk_size,
            p.config().max_action_dim,
        );
        let sl = c * a;
        let mut s = p.streamer(StreamOptions { seed: 3 }).unwrap();
        s.observe(&obs(&p, 0)).unwrap();
        for _ in 0..n - 1 {
            s.step().unwrap();
        }
        // Every slot is real now; after a steady tick, slot i must hold what slot i+1 held, moved
        // by one Euler step (so different, but closer to it than to any other slot).
        let before = s.buffer().unwrap();
        s.step().unwrap();
        let after = s.buffer().unwrap();
        for i in 0..n - 1 {
            let dist = |j: usize| -> f32 {
                after[i * sl..(i + 1) * sl]
                    .iter()
                    .zip(&before[j * sl..(j + 1) * sl])
                    .map(|(x, y)| (x - y).abs())
                    .sum()
            };
            let best = (0..n)
                .min_by(|&x, &y| dist(x).partial_cmp(&dist(y)).unwrap())
                .unwrap();
            assert_eq!(
                best,
                i + 1,
                "{name}: slot {i} after the tick is nearest to slot {best} before it"
            );
        }
    }
}

#[test]
fn noise_of_a_later_slot_never_changes_an_earlier_popped_chunk() {
    for (name, p) in families() {
        let (n, c, a) = (
            p.config().stream.num_slots,
            p.config().stream.chunk_size,
            p.config().max_action_dim,
        );
        let run = |perturb: bool| -> Vec<Step> {
            let mut s = p.streamer(StreamOptions { seed: 5 }).unwrap();
            let mut out = Vec::new();
            for k in 0..=2 * n {
                s.observe(&obs(&p, k)).unwrap();
                if perturb && k == n {
                    s.set_next_noise(&vec![3.0; c * a]).unwrap();
                }
                out.push(s.step().unwrap());
            }
            out
        };
        let (base, pert) = (run(false), run(true));
        // Tick n's fresh noise enters slot n−1 and moves down one slot a tick: every chunk popped
        // before it reaches slot 0 — always an earlier slot than it — is unchanged; the chunk it
        // becomes (popped at tick 2n) is not.
        for k in 0..2 * n {
            assert_eq!(
                base[k], pert[k],
                "{name}: tick {k} changed by noise injected at tick {n}"
            );
        }
        assert_ne!(
            base[2 * n],
            pert[2 * n],
            "{name}: the injected noise must reach its own chunk"
        );
    }
}

#[test]
fn same_seed_same_stream_different_seed_different_stream() {
    for (name, p) in families() {
        let run = |seed| -> Vec<Step> {
            let mut s = p.streamer(StreamOptions { seed }).unwrap();
            (0..6)
                .map(|k| {
                    s.observe(&obs(&p, k)).unwrap();
                    s.step().unwrap()
                })
                .collect()
        };
        assert_eq!(run(7), run(7), "{name}");
        assert_ne!(run(7)[5], run(8)[5], "{name}");
    }
}

#[test]
fn isolated_decoder_is_deterministic_and_depends_on_the_noise() {
    for (name, p) in families() {
        let o = obs(&p, 1);
        let a = p.decode_isolated(&o, None, 11).unwrap();
        assert_eq!(a.len(), p.config().isolated.chunk_size);
        assert_eq!(a, p.decode_isolated(&o, None, 11).unwrap(), "{name}");
        assert_ne!(a, p.decode_isolated(&o, None, 12).unwrap(), "{name}");
        let noise = vec![0.5; p.config().isolated.chunk_size * p.config().max_action_dim];
        let b = p.decode_isolated(&o, Some(&noise), 0).unwrap();
        assert!(b.iter().flatten().all(|v| v.is_finite()));
        assert!(
            p.decode_isolated(&o, Some(&noise[1..]), 0).is_err(),
            "{name}: short noise"
        );
    }
}

#[test]
fn bad_input_is_an_error_and_the_streamer_keeps_working() {
    for (name, p) in families() {
        let mut s = p.streamer(StreamOptions::default()).unwrap();
        let e = s.step().unwrap_err().to_string();
        assert!(e.contains("observe"), "{name}: {e}");
        let good = obs(&p, 0);
        let mut bad = good.clone();
        bad.state.pop();
        assert!(
            s.observe(&bad)
                .unwrap_err()
                .to_string()
                .contains("state has"),
            "{name}"
        );
        let mut nan = good.clone();
        nan.state[0] = f32::NAN;
        assert!(
            s.observe(&nan).unwrap_err().to_string().contains("NaN"),
            "{name}"
        );
        let mut inf = good.clone();
        inf.state[0] = f32::INFINITY;
        assert!(s.observe(&inf).is_err(), "{name}");
        let mut ids = good.clone();
        ids.tokens[2] = p.config().vocab_size as u32;
        assert!(
            s.observe(&ids)
                .unwrap_err()
                .to_string()
                .contains("vocabulary"),
            "{name}"
        );
        let empty = Observation {
            images: Vec::new(),
            tokens: vec![],
            state: good.state.clone(),
        };
        assert!(s.observe(&empty).is_err(), "{name}");
        assert!(s.set_next_noise(&[0.0; 3]).is_err());
        s.observe(&good).unwrap();
        assert!(s.step().unwrap().is_hold());
    }
}

#[test]
fn checkpoint_errors_name_the_key() {
    let cfg = smolvla_flashvla_tiny();
    let base = std::env::temp_dir().join(format!("flashvla-ckpt-{}", std::process::id()));
    type Tensors = std::collections::BTreeMap<String, (Vec<usize>, Vec<f32>)>;
    let write = |name: &str, edit: &dyn Fn(&mut Tensors)| -> PathBuf {
        let dir = base.join(name);
        let mut t = flashvla::model::demo::random_tensors(&cfg, 1);
        edit(&mut t);
        flashvla::weights::write_checkpoint(&dir, &cfg, &t, DType::F32).unwrap();
        dir
    };
    let err = |dir: &PathBuf| Policy::load_cpu(dir).err().expect("must fail").to_string();
    let d = write("missing", &|t| {
        t.remove("expert.layers.1.self_attn.k_proj.weight");
    });
    assert!(
        err(&d).contains("missing tensors: expert.layers.1.self_attn.k_proj.weight"),
        "{}",
        err(&d)
    );
    let d = write("unexpected", &|t| {
        t.insert("expert.layers.9.bogus".into(), (vec![2], vec![0.0, 0.0]));
    });
    assert!(
        err(&d).contains("unexpected tensors: expert.layers.9.bogus"),
        "{}",
        err(&d)
    );
    let d = write("shape", &|t| {
        t.insert("action_out_proj.bias".into(), (vec![31], vec![0.0; 31]));
    });
    assert!(
        err(&d).contains("action_out_proj.bias is [31], expected [32]"),
        "{}",
        err(&d)
    );
    let d = write("nan", &|t| {
        t.get_mut("state_proj.bias").unwrap().1[3] = f32::NAN;
    });
    assert!(
        err(&d).contains("state_proj.bias") && err(&d).contains("non-finite"),
        "{}",
        err(&d)
    );
    // known-unused heads are accepted
    let d = write("lm_head", &|t| {
        t.insert("vlm.lm_head.weight".into(), (vec![2, 2], vec![0.0; 4]));
    });
    Policy::load_cpu(&d).unwrap();
    // a truncated file
    let d = write("truncated", &|_| {});
    let st = d.join("model.safetensors");
    let bytes = std::fs::read(&st).unwrap();
    std::fs::write(&st, &bytes[..bytes.len() - 100]).unwrap();
    assert!(err(&d).contains("truncated"), "{}", err(&d));
    // a bad config names the field
    let d = write("config", &|_| {});
    let text = std::fs::read_to_string(d.join("config.json"))
        .unwrap()
        .replace("\"num_kv_heads\": 2", "\"num_kv_heads\": 3");
    std::fs::write(d.join("config.json"), text).unwrap();
    assert!(err(&d).contains("num_kv_heads"), "{}", err(&d));
    let d = write("noconfig", &|_| {});
    std::fs::remove_file(d.join("config.json")).unwrap();
    assert!(err(&d).contains("config.json"), "{}", err(&d));
    let _ = std::fs::remove_dir_all(&base);
}

#[test]
fn shipped_demo_policy_loads_and_streams() {
    let p = Policy::load_cpu(concat!(env!("CARGO_MANIFEST_DIR"), "/weights/demo")).unwrap();
    assert_eq!(
        *p.config(),
        smolvla_flashvla_tiny(),
        "weights/demo was generated from another config: rerun `flashvla make-demo`"
    );
    let mut s = p.streamer(StreamOptions::default()).unwrap();
    s.observe(&obs(&p, 0)).unwrap();
    s.step().unwrap();
}

#[test]
fn gpu_stream_equals_the_cpu_twin_stream() {
    let g = common::gpu();
    // Joint coupling with Qwen2's q/k/v biases in both stacks (LingBot-VLA's layers).
    let mut biased = pi05_flashvla_tiny();
    biased.vlm.qkv_bias = true;
    biased.expert.qkv_bias = true;
    // LingBot-VLA's norms: FiLM of the raw time embedding, the final norm plain.
    let mut embedding_film = smolvla_flashvla_tiny();
    embedding_film.time_conditioning = flashvla::config::TimeConditioning::ConcatEmbeddingFilm;
    // LingBot-VLA's suffix: the state token ahead of the buffer, in its own block.
    let mut suffix_state = pi05_flashvla_tiny();
    suffix_state.suffix_state = true;
    for (name, cfg, dtype) in [
        ("smolvla", smolvla_flashvla_tiny(), DType::F32),
        ("pi05", pi05_flashvla_tiny(), DType::Bf16),
        ("qkv-bias", biased, DType::F32),
        ("embedding-film", embedding_film, DType::F32),
        ("suffix-state", suffix_state, DType::F32),
    ] {
        let dir =
            std::env::temp_dir().join(format!("flashvla-parity-{name}-{}", std::process::id()));
        write_random(&dir, &cfg, 9, dtype).unwrap();
        let cpu = Policy::load_cpu(&dir).unwrap();
        let gpu = Policy::load_on(g, &dir).unwrap();
        let n = cfg.stream.num_slots;
        let mut sc = cpu.streamer(StreamOptions { seed: 21 }).unwrap();
        let mut sg = gpu.streamer(StreamOptions { seed: 21 }).unwrap();
        assert_eq!(sg.replay(), Some("wgpu"), "no tick yet, nothing recorded");
        let mut worst = 0f32;
        for k in 0..3 * n + 1 {
            // A new observation every other tick, and one prompt length change (a plan rebuild).
            if k % 2 == 0 {
                let mut o = obs(&cpu, k);
                if k == 2 * n {
                    o.tokens.push(3);
                }
                sc.observe(&o).unwrap();
                sg.observe(&o).unwrap();
            }
            let (a, b) = (sc.step().unwrap(), sg.step().unwrap());
            assert_eq!(sg.replay(), Some(expected_replay()), "{name} tick {k}");
            assert_eq!(a.is_hold(), b.is_hold(), "{name} tick {k}");
            let (fa, fb): (Vec<f32>, Vec<f32>) = (a.actions().concat(), b.actions().concat());
            // f32 tolerance over the whole policy and N Euler steps (measured: under 1e-6).
            flashvla::util::assert_close(&format!("{name} tick {k} actions"), &fb, &fa, 1e-4, 1e-4);
            let (ba, bb) = (sc.buffer().unwrap(), sg.buffer().unwrap());
            flashvla::util::assert_close(&format!("{name} tick {k} buffer"), &bb, &ba, 1e-4, 1e-4);
            worst = ba
                .iter()
                .zip(&bb)
                .fold(worst, |m, (x, y)| m.max((x - y).abs()));
        }
        eprintln!(
            "{name}: worst buffer difference GPU vs CPU twin over {} ticks: {worst:e}",
            3 * n + 1
        );
        // The isolated baseline too.
        let o = obs(&cpu, 3);
        let (a, b) = (
            cpu.decode_isolated(&o, None, 4).unwrap(),
            gpu.decode_isolated(&o, None, 4).unwrap(),
        );
        flashvla::util::assert_close(
            &format!("{name} isolated"),
            &b.concat(),
            &a.concat(),
            1e-3,
            1e-3,
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// What `Streamer::replay` must report on this adapter once a tick has run: the native Vulkan
/// replay wherever the device is on Vulkan (lavapipe in CI), unless turned off.
fn expected_replay() -> &'static str {
    let off = std::env::var("FLASHVLA_REPLAY").is_ok_and(|v| v == "wgpu");
    if common::gpu().info().backend == wgpu::Backend::Vulkan && !off {
        "vulkan-native"
    } else {
        "wgpu"
    }
}

#[test]
fn native_replay_equals_the_wgpu_path_and_is_used() {
    // The same stream through the recorded Vulkan command buffers and through wgpu's per-tick
    // encoding: observations between ticks, a prefix-length change (a plan rebuild, so a new
    // recording), caller noise on some ticks (the other recorded variant), a reset.
    for (name, cfg, dtype) in [
        ("smolvla", smolvla_flashvla_tiny(), DType::F32),
        ("pi05", pi05_flashvla_tiny(), DType::Bf16),
    ] {
        let p = tiny(name, &cfg, dtype, true);
        let (n, c, a) = (
            cfg.stream.num_slots,
            cfg.stream.chunk_size,
            cfg.max_action_dim,
        );
        let mut native = p.streamer(StreamOptions { seed: 8 }).unwrap();
        let mut wgpu_path = p.streamer(StreamOptions { seed: 8 }).unwrap();
        wgpu_path.set_native_replay(false);
        let mut worst = 0f32;
        for k in 0..4 * n {
            if k % 3 == 0 {
                let mut o = obs(&p, k);
                if k >= 2 * n {
                    o.tokens.push(1);
                }
                native.observe(&o).unwrap();
                wgpu_path.observe(&o).unwrap();
            }
            if k % 4 == 1 {
                let noise = flashvla::kernels::flow::gaussian_ref(77, k as u32, c * a);
                native.set_next_noise(&noise).unwrap();
                wgpu_path.set_next_noise(&noise).unwrap();
            }
            if k == 3 * n {
                native.reset().unwrap();
                wgpu_path.reset().unwrap();
            }
            let (x, y) = (native.step().unwrap(), wgpu_path.step().unwrap());
            assert_eq!(x.is_hold(), y.is_hold(), "{name} tick {k}");
            let (fx, fy) = (x.actions().concat(), y.actions().concat());
            // The same WGSL and options on the same device: equal up to float reassociation
            // the SPIR-V compilers might do (measured: bit-identical on lavapipe).
            flashvla::util::assert_close(&format!("{name} tick {k}"), &fx, &fy, 1e-6, 1e-6);
            let (bx, by) = (native.buffer().unwrap(), wgpu_path.buffer().unwrap());
            worst = bx
                .iter()
                .zip(&by)
                .fold(worst, |m, (u, v)| m.max((u - v).abs()));
            assert_eq!(native.replay(), Some(expected_replay()), "{name} tick {k}");
            assert_eq!(wgpu_path.replay(), Some("wgpu"));
        }
        eprintln!("{name}: worst buffer difference native vs wgpu replay: {worst:e}");
    }
}

#[test]
fn pipelined_ticks_equal_synchronous_ticks() {
    for (name, p) in families() {
        let (c, dim) = (p.config().stream.chunk_size, p.config().action_dim);
        let n = p.config().stream.num_slots;
        let mut sync = p.streamer(StreamOptions { seed: 4 }).unwrap();
        let mut piped = p.streamer(StreamOptions { seed: 4 }).unwrap();
        let o = obs(&p, 2);
        sync.observe(&o).unwrap();
        piped.observe(&o).unwrap();
        let want: Vec<Vec<f32>> = (0..3 * n)
            .map(|_| sync.step().unwrap().actions().concat())
            .collect();
        // Submit tick k + 1 before collecting tick k: two ticks in flight, two readback slots.
        let mut got = Vec::new();
        let mut pending = Some(piped.submit().unwrap());
        for _ in 0..3 * n {
            let next = (got.len() + 1 < 3 * n).then(|| piped.submit().unwrap());
            let mut out = vec![0.0; c * dim];
            piped.collect(pending.take().unwrap(), &mut out).unwrap();
            got.push(out);
            pending = next;
        }
        assert_eq!(got, want, "{name}");
    }
}

#[test]
fn caller_noise_at_reset_and_per_tick_reproduces_the_philox_stream() {
    // Feeding the Philox values themselves as caller noise must give the very same stream.
    for (name, p) in families() {
        let (n, c, a) = (
            p.config().stream.num_slots,
            p.config().stream.chunk_size,
            p.config().max_action_dim,
        );
        let seed = 6;
        let mut philox = p.streamer(StreamOptions { seed }).unwrap();
        let mut fed = p.streamer(StreamOptions { seed: 999 }).unwrap();
        fed.reset_with_noise(Some(&flashvla::kernels::flow::gaussian_ref(seed, 0, c * a)))
            .unwrap();
        let o = obs(&p, 1);
        philox.observe(&o).unwrap();
        fed.observe(&o).unwrap();
        for k in 0..2 * n {
            fed.set_next_noise(&flashvla::kernels::flow::gaussian_ref(
                seed,
                k as u32 + 1,
                c * a,
            ))
            .unwrap();
            let (x, y) = (philox.step().unwrap(), fed.step().unwrap());
            let (fx, fy) = (x.actions().concat(), y.actions().concat());
            flashvla::util::assert_close(&format!("{name} tick {k}"), &fy, &fx, 1e-5, 1e-5);
        }
        assert!(fed.reset_with_noise(Some(&[0.0; 2])).is_err());
    }
}

/// A tick belongs to the stream that submitted it: a GPU tick handed to a CPU-twin stream is an
/// error (each stream's decoder is built from its own policy, so nothing inside can mismatch).
#[test]
fn a_tick_collected_by_another_backends_stream_is_an_error_not_a_panic() {
    let cfg = smolvla_flashvla_tiny();
    let gpu = tiny("foreign-gpu", &cfg, DType::F32, true);
    let cpu = tiny("foreign-cpu", &cfg, DType::F32, false);
    let (mut g, mut c) = (
        gpu.streamer(StreamOptions::default()).unwrap(),
        cpu.streamer(StreamOptions::default()).unwrap(),
    );
    g.observe(&obs(&gpu, 0)).unwrap();
    let mut out = vec![0.0; cfg.stream.chunk_size * cfg.action_dim];
    let pending = g.submit().unwrap();
    let e = c.collect(pending, &mut out).unwrap_err().to_string();
    assert!(e.contains("submitted to a GPU stream"), "{e}");
    // The profile is a GPU measurement: the CPU twins say so before reading the observation.
    let e = c
        .profile(&obs(&cpu, 0), &Default::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("runs on the CPU twins"), "{e}");
}

/// Each of `ticks` ticks' actions (chunk or hold) of `dir`'s policy on the CPU twins, seeded
/// `seed`, on one observation.
fn stream_actions(dir: &std::path::Path, seed: u64, ticks: usize) -> Vec<Vec<f32>> {
    let p = Policy::load_cpu(dir).unwrap();
    let mut s = p.streamer(StreamOptions { seed }).unwrap();
    s.observe(&obs(&p, 0)).unwrap();
    (0..ticks)
        .map(|_| s.step().unwrap().actions().concat())
        .collect()
}

/// `qkv_bias` stacks read `self_attn.{q,k,v}_proj.bias` (packed as the projection is): the schema
/// lists them at their shapes, a checkpoint without one names it, and the biases reach the output
/// (zeroing them changes the stream).
#[test]
fn qkv_biases_are_required_and_used() {
    use flashvla::weights::schema;
    let mut cfg = pi05_flashvla_tiny();
    cfg.vlm.qkv_bias = true;
    cfg.expert.qkv_bias = true;
    let names = schema(&cfg);
    let (e, v) = (&cfg.expert, &cfg.vlm);
    for (name, len) in [
        (
            "vlm.layers.0.self_attn.q_proj.bias",
            v.num_heads * v.head_dim,
        ),
        (
            "vlm.layers.0.self_attn.k_proj.bias",
            v.num_kv_heads * v.head_dim,
        ),
        (
            "expert.layers.1.self_attn.v_proj.bias",
            e.num_kv_heads * e.head_dim,
        ),
    ] {
        assert!(
            names.iter().any(|(n, s)| n == name && s == &[len]),
            "{name} [{len}] missing from the schema"
        );
    }
    let dir = std::env::temp_dir().join(format!("flashvla-qkv-bias-{}", std::process::id()));
    write_random(&dir, &cfg, 4, DType::F32).unwrap();
    let run = |dir: &std::path::Path| stream_actions(dir, 3, cfg.stream.num_slots).pop().unwrap();
    let with = run(&dir);
    // The same weights with the expert's v biases zeroed.
    let zero_v = |n: &str| n.starts_with("expert.") && n.ends_with("v_proj.bias");
    let zeroed = dir.join("zeroed");
    rewrite_checkpoint(&dir, &zeroed, &cfg, |_| true, zero_v);
    let without = run(&zeroed);
    let moved = with
        .iter()
        .zip(&without)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        moved > 1e-4,
        "zeroing the expert's v biases moved the actions by {moved:e}"
    );
    // A checkpoint without one is refused by name.
    let missing = dir.join("missing");
    let dropped = "vlm.layers.0.self_attn.k_proj.bias";
    rewrite_checkpoint(&dir, &missing, &cfg, |n| n != dropped, |_| false);
    let e = Policy::load_cpu(&missing)
        .err()
        .expect("a missing bias loaded")
        .to_string();
    assert!(e.contains(dropped), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `dir`'s f32 checkpoint rewritten into `dst`: the tensors `keep` accepts, those `zero` names
/// zeroed, and `config` as its config.json.
fn rewrite_checkpoint(
    dir: &std::path::Path,
    dst: &std::path::Path,
    config: &flashvla::config::PolicyConfig,
    keep: impl Fn(&str) -> bool,
    zero: impl Fn(&str) -> bool,
) {
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let tensors: Vec<(String, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .filter(|(n, _)| keep(n))
        .map(|(n, t)| {
            let data = if zero(&n) {
                vec![0; t.data().len()]
            } else {
                t.data().to_vec()
            };
            (n, t.shape().to_vec(), data)
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|(n, s, d)| {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), d)
                .unwrap();
            (n.clone(), view)
        })
        .collect();
    std::fs::create_dir_all(dst).unwrap();
    std::fs::write(dst.join("config.json"), config.to_json()).unwrap();
    safetensors::serialize_to_file(views, None, &dst.join("model.safetensors")).unwrap();
}

/// LingBot-VLA's norm conditioning (`ConcatEmbeddingFilm`): every expert layer norm reads
/// `{γ, β}` linears of the raw time embedding, the final norm and the time MLP read nothing. With
/// γ = β = 0 (how LingBot initialises them) the policy is exactly the plain concat policy with
/// the same weights; with random ones the actions move.
#[test]
fn embedding_film_is_the_concat_policy_when_gamma_and_beta_are_zero() {
    use flashvla::config::TimeConditioning;
    use flashvla::weights::schema;
    let mut cfg = smolvla_flashvla_tiny();
    cfg.time_conditioning = TimeConditioning::ConcatEmbeddingFilm;
    let names: Vec<String> = schema(&cfg).into_iter().map(|(n, _)| n).collect();
    let w = cfg.expert.width;
    assert!(names
        .iter()
        .any(|n| n == "expert.layers.0.input_layernorm.gamma.weight"));
    assert!(schema(&cfg)
        .iter()
        .any(|(n, s)| n == "expert.layers.1.post_attention_layernorm.beta.bias" && s == &[w]));
    for absent in [
        "expert.norm.gamma.weight",
        "expert.norm.dense.weight",
        "time_mlp_in.weight",
    ] {
        assert!(!names.iter().any(|n| n == absent), "{absent} in the schema");
    }
    assert!(names.iter().any(|n| n == "expert.norm.weight"));
    let dir = std::env::temp_dir().join(format!("flashvla-emb-film-{}", std::process::id()));
    write_random(&dir, &cfg, 6, DType::F32).unwrap();
    let film = |n: &str| n.contains(".gamma.") || n.contains(".beta.");
    let zeroed = dir.join("zeroed");
    rewrite_checkpoint(&dir, &zeroed, &cfg, |_| true, film);
    let mut plain = cfg.clone();
    plain.time_conditioning = TimeConditioning::Concat;
    let concat = dir.join("concat");
    rewrite_checkpoint(&dir, &concat, &plain, |n| !film(n), |_| false);
    let run = |dir: &std::path::Path| stream_actions(dir, 8, cfg.stream.num_slots + 2).concat();
    let (z, c, r) = (run(&zeroed), run(&concat), run(&dir));
    assert_eq!(z, c, "γ = β = 0 must leave every norm as it is");
    let moved = r
        .iter()
        .zip(&c)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        moved > 1e-4,
        "random γ and β moved the actions by {moved:e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
