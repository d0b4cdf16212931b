//! Parity with LingBot-VLA: a tiny random LingBot built by our PyTorch reference
//! (`tools/lingbot_reference.py`, with Hugging Face transformers 4.51.3's Qwen2.5-VL tower and
//! text layers; `tools/make_lingbot_fixtures.py`), saved with LingBot's own state-dict names and
//! config, loaded here as-is. The tower's tokens, every layer's prefix K/V and the first velocity
//! are checked too, so a mismatch points at its stage.

mod common;
use common::parity::{check_stream_of, load, max_err, Tensors};
use flashvla::model::config::Family;
use flashvla::model::reference::{Oracle, SuffixSpec};
use flashvla::model::Observation;
use flashvla::weights::Checkpoint;
use flashvla::Policy;
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lingbot")
        .join(name)
}

const VIEWS: [&str; 3] = ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"];

/// The fixture's model-ready inputs: the views its mask keeps (a masked view adds no tokens),
/// the prompt without its padding, the normalised state's real dims, the noise.
fn observation(inp: &Tensors, state_dim: usize) -> (Observation, Vec<f32>) {
    let mask = &inp.get("image_mask").1;
    let images = VIEWS
        .iter()
        .zip(mask)
        .filter(|(_, &m)| m != 0.0)
        .map(|(v, _)| inp.get(&format!("image.{v}")).1.clone())
        .collect();
    let (ids, pmask) = (&inp.get("prompt.ids").1, &inp.get("prompt.mask").1);
    let tokens = ids
        .iter()
        .zip(pmask)
        .filter(|(_, &m)| m != 0.0)
        .map(|(&t, _)| t as u32)
        .collect();
    let state = inp.get("state").1[..state_dim].to_vec();
    (
        Observation {
            images,
            tokens,
            state,
        },
        inp.get("noise").1.clone(),
    )
}

/// The first `dim` columns of each `width`-wide row.
fn columns(x: &[f32], width: usize, dim: usize) -> Vec<f32> {
    x.chunks_exact(width)
        .flat_map(|r| &r[..dim])
        .copied()
        .collect()
}

fn check_intermediates(dir: &Path, tol: f32) {
    let inp = load(dir.join("inputs.safetensors"));
    let out = load(dir.join("outputs.safetensors"));
    let ck = Checkpoint::open(dir).unwrap();
    let cfg = ck.config.clone();
    assert_eq!(cfg.family, Family::Lingbot);
    assert!(cfg.suffix_state && !cfg.streaming);
    let oracle = Oracle::new(&cfg, &ck).unwrap();
    // The tower, every view (the masked one too: LingBot runs it, then masks its tokens).
    let (tshape, want) = out.get("image_tokens");
    let per_view = tshape[0] / VIEWS.len() * tshape[1];
    for (i, v) in VIEWS.iter().enumerate() {
        let got = oracle
            .encode_image(&inp.get(&format!("image.{v}")).1)
            .unwrap();
        let e = max_err(&got, &want[i * per_view..(i + 1) * per_view]);
        assert!(e <= tol, "{v} image tokens: max abs err {e}");
    }
    let (obs, noise) = observation(&inp, cfg.state_dim);
    let mut state = obs.state.clone();
    state.resize(cfg.max_state_dim, 0.0);
    let prefix = oracle.prefill(&obs.images, &obs.tokens, &state).unwrap();
    let valid: Vec<usize> = (out.get("prefix.valid").1.iter().enumerate())
        .filter(|(_, &m)| m != 0.0)
        .map(|(p, _)| p)
        .collect();
    assert_eq!(valid.len(), prefix.len, "valid prefix tokens");
    let kv = cfg.vlm.num_kv_heads * cfg.vlm.head_dim;
    for i in 0..cfg.expert.depth {
        for (what, ours) in [("k", prefix.vlm_k(i)), ("v", prefix.vlm_v(i))] {
            let theirs = &out.get(&format!("prefix.{what}.{i}")).1;
            let t: Vec<f32> = valid
                .iter()
                .flat_map(|&p| &theirs[p * kv..(p + 1) * kv])
                .copied()
                .collect();
            let e = max_err(ours, &t);
            assert!(e <= tol, "prefix layer {i} {what}: max abs err {e}");
        }
    }
    let times = &out.get("times").1;
    let tables = oracle.time_tables(times);
    let h = cfg.isolated.chunk_size;
    let spec = SuffixSpec {
        levels: vec![0; h],
        block_len: h,
        suffix_keys: flashvla::kernels::attention::SuffixKeys::UpToOwnBlock,
    };
    let v0 = oracle.expert(&tables, &prefix, &noise, &spec).unwrap();
    let e = max_err(&v0, &out.get("velocity.0").1);
    assert!(e <= tol, "first velocity: max abs err {e}");
}

/// The isolated chunk through the policy (identity statistics: the fixture has none, so the
/// actions are the model's), the real action dims against the reference's.
fn check_actions(policy: &Policy, dir: &Path, tol: f32) {
    let inp = load(dir.join("inputs.safetensors"));
    let out = load(dir.join("outputs.safetensors"));
    let cfg = policy.config();
    let (obs, noise) = observation(&inp, cfg.state_dim);
    let chunk = policy.decode_isolated(&obs, Some(&noise), 0).unwrap();
    let want = columns(&out.get("actions").1, cfg.max_action_dim, cfg.action_dim);
    assert!(
        want.iter().any(|x| x.abs() > 0.1),
        "trivial reference actions"
    );
    let e = max_err(&chunk.concat(), &want);
    eprintln!("{}: actions max abs err {e}", dir.display());
    assert!(e <= tol, "actions: max abs err {e} against the reference");
}

#[test]
fn lingbot_checkpoint_loads_as_is() {
    let ck = Checkpoint::open(fixture("lingbot_tiny")).unwrap();
    let c = &ck.config;
    assert_eq!((c.vlm.width, c.expert.width, c.vlm.depth), (64, 32, 2));
    assert!(c.vlm.qkv_bias && c.expert.qkv_bias);
    assert_eq!(c.cameras.len(), 3);
    assert_eq!((c.max_state_dim, c.max_action_dim), (75, 75));
    assert_eq!((c.state_dim, c.action_dim), (7, 6));
    assert_eq!(c.vision.as_ref().unwrap().tokens(), 16);
}

#[test]
fn lingbot_matches_the_reference_on_the_cpu_twins() {
    let d = fixture("lingbot_tiny");
    check_intermediates(&d, 1e-4);
    check_actions(&Policy::load_cpu(&d).unwrap(), &d, 1e-4);
}

#[test]
fn lingbot_matches_the_reference_on_the_gpu() {
    let d = fixture("lingbot_tiny");
    check_actions(&Policy::load_on(common::gpu(), &d).unwrap(), &d, 1e-4);
}

#[test]
fn lingbot_bf16_matches_the_reference_bf16_run() {
    let d = fixture("lingbot_tiny_bf16");
    check_actions(&Policy::load_on(common::gpu(), &d).unwrap(), &d, 5e-2);
}

/// FlashVLA's stream on LingBot (N = 3 slots of C = 4 behind the state token) against the
/// reference's tick: every tick's velocity over the real slots and every popped chunk.
fn check_lingbot_stream(policy: &Policy) {
    check_lingbot_stream_of(policy, "lingbot_flashvla_tiny", 1e-4);
}

fn check_lingbot_stream_of(policy: &Policy, name: &str, tol: f32) {
    let d = fixture(name);
    let cfg = policy.config();
    assert!(cfg.streaming && cfg.suffix_state);
    assert_eq!((cfg.stream.num_slots, cfg.stream.chunk_size), (3, 4));
    let inp = load(d.join("inputs.safetensors"));
    let (obs, noise0) = observation(&inp, cfg.state_dim);
    check_stream_of(policy, &d, &obs, &noise0, tol);
}

/// bf16 weights against the reference's bf16 stream (its slot times exact fractions, as
/// flashvla's stream defines them; f32 against bf16 activations leaves ~2e-2).
#[test]
fn lingbot_flashvla_bf16_streams_as_the_reference_bf16_tick() {
    let d = fixture("lingbot_flashvla_tiny_bf16");
    let p = Policy::load_on(common::gpu(), d).unwrap();
    check_lingbot_stream_of(&p, "lingbot_flashvla_tiny_bf16", 5e-2);
}

#[test]
fn lingbot_flashvla_streams_as_the_reference_tick_on_the_cpu_twins() {
    check_lingbot_stream(&Policy::load_cpu(fixture("lingbot_flashvla_tiny")).unwrap());
}

#[test]
fn lingbot_flashvla_streams_as_the_reference_tick_on_the_gpu() {
    check_lingbot_stream(
        &Policy::load_on(common::gpu(), fixture("lingbot_flashvla_tiny")).unwrap(),
    );
}

/// `lingbot_tiny` copied to a fresh directory with its config edited by `edit`, and extra files.
fn edited(tag: &str, edit: impl FnOnce(&mut serde_json::Value), files: &[(&str, &str)]) -> PathBuf {
    let src = fixture("lingbot_tiny");
    let d = std::env::temp_dir().join(format!("flashvla-lingbot-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(d.join("qwen2_5_vl")).unwrap();
    for f in ["model.safetensors", "qwen2_5_vl/config.json"] {
        std::fs::copy(src.join(f), d.join(f)).unwrap();
    }
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("config.json")).unwrap()).unwrap();
    edit(&mut cfg);
    std::fs::write(d.join("config.json"), cfg.to_string()).unwrap();
    for (name, text) in files {
        std::fs::write(d.join(name), text).unwrap();
    }
    d
}

fn open_err(d: &Path) -> String {
    match Checkpoint::open(d) {
        Ok(_) => panic!("{} opened", d.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn lingbot_configs_are_checked_field_by_field() {
    // A variant flashvla does not run, named.
    let d = edited("split", |c| c["split_gate_liner"] = true.into(), &[]);
    assert!(
        open_err(&d).contains("split_gate_liner"),
        "{}",
        open_err(&d)
    );
    // An unknown field, named.
    let d = edited("unknown", |c| c["kv_quant"] = 4.into(), &[]);
    assert!(open_err(&d).contains("kv_quant"), "{}", open_err(&d));
    // A missing field LingBot's translation reads, named.
    let d = edited(
        "missing",
        |c| drop(c.as_object_mut().unwrap().remove("norm_type")),
        &[],
    );
    assert!(open_err(&d).contains("norm_type"), "{}", open_err(&d));
    // The Qwen2.5-VL config the dims come from.
    let d = edited("noqwen", |c| c["tokenizer_path"] = "elsewhere".into(), &[]);
    let e = open_err(&d);
    assert!(
        e.contains("tokenizer_path") && e.contains("elsewhere"),
        "{e}"
    );
    let d = edited("climb", |c| c["tokenizer_path"] = "../x".into(), &[]);
    assert!(open_err(&d).contains("tokenizer_path"), "{}", open_err(&d));
    // LingBot's own absolute path to the user's Qwen2.5-VL: its copy inside the checkpoint
    // (same last component) is what flashvla reads.
    let d = edited(
        "absolute",
        |c| c["tokenizer_path"] = "/models/qwen2_5_vl".into(),
        &[],
    );
    let ck = Checkpoint::open(&d).unwrap();
    assert_eq!(ck.config.vlm.width, 64);
    // The gated adaRMS variant.
    let d = edited("gated", |c| c["old_adanorm"] = false.into(), &[]);
    assert!(open_err(&d).contains("old_adanorm"), "{}", open_err(&d));
    // LeRobot's own π0 shares the type but none of LingBot's fields: not claimed, not supported.
    let d = edited(
        "pi0",
        |c| {
            for f in ["adanorm_time", "old_adanorm", "qwenvl_bos", "norm_type"] {
                c.as_object_mut().unwrap().remove(f);
            }
        },
        &[],
    );
    assert!(
        open_err(&d).contains("\"pi0\" is not supported"),
        "{}",
        open_err(&d)
    );
}

#[test]
fn lingbot_statistics_and_bf16_times_follow_the_checkpoint() {
    // No norm_stats.json: identity, and f32 weights run f32 times.
    let c = Checkpoint::open(fixture("lingbot_tiny")).unwrap().config;
    assert!(!c.isolated.bf16_times);
    assert_eq!(c.action_norm.normalize(0, 0.25), 0.25);
    // A bf16 checkpoint runs LingBot's bf16 Euler loop.
    let c = Checkpoint::open(fixture("lingbot_tiny_bf16"))
        .unwrap()
        .config;
    assert!(c.isolated.bf16_times);
    // LingBot's statistics file, applied as `norm_type` says: bounds_99_woclip.
    let q = |n: usize, lo: f32, hi: f32| {
        format!(
            r#"{{"q01": {:?}, "q99": {:?}, "mean": {:?}, "std": {:?}}}"#,
            vec![lo; n],
            vec![hi; n],
            vec![0.0; n],
            vec![1.0; n]
        )
    };
    let stats = format!(
        r#"{{"norm_stats": {{"observation.state": {}, "action": {}}}}}"#,
        q(7, -2.0, 2.0),
        q(6, 0.0, 4.0)
    );
    let d = edited("stats", |_| {}, &[("norm_stats.json", &stats)]);
    let c = Checkpoint::open(&d).unwrap().config;
    let z = c.action_norm.normalize(0, 1.0);
    let want = (1.0 - 0.0) / (4.0 - 0.0 + 1e-6) * 2.0 - 1.0;
    assert!((z - want).abs() < 1e-7, "{z} vs {want}");
    assert!((c.state_norm.normalize(3, 0.0) - 0.0).abs() < 1e-6);
    let bad = r#"{"norm_stats": {"observation.state": {"q01": [0]}}}"#;
    let d = edited("badstats", |_| {}, &[("norm_stats.json", bad)]);
    assert!(
        open_err(&d).contains("observation.state.q99"),
        "{}",
        open_err(&d)
    );
}

/// `flashvla predict` on LingBot from a LeRobot-named observation file: the raw [0, 1] frames
/// (the fixture's CLIP-normalised views mapped back; the third camera absent), the state, the
/// prompt ids with their mask, the noise. The family's own image preparation and the suffix
/// state run inside, and the chunk is the reference's.
#[test]
fn predict_reproduces_the_reference_from_raw_frames() {
    let d = fixture("lingbot_tiny");
    let inp = load(d.join("inputs.safetensors"));
    let out = load(d.join("outputs.safetensors"));
    let cfg = Checkpoint::open(&d).unwrap().config;
    let (mean, std) = (
        [0.481_454_66f32, 0.457_827_5, 0.408_210_73],
        [0.268_629_54f32, 0.261_302_6, 0.275_777_1],
    );
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    for (cam, view) in cfg.cameras.iter().zip(VIEWS).take(2) {
        let (shape, img) = inp.get(&format!("image.{view}"));
        let plane = shape[1] * shape[2];
        let raw = img
            .iter()
            .enumerate()
            .map(|(i, &v)| v * std[i / plane] + mean[i / plane])
            .collect();
        tensors.push((cam.clone(), shape.clone(), raw));
    }
    let state = inp.get("state").1[..cfg.state_dim].to_vec();
    tensors.push(("observation.state".into(), vec![cfg.state_dim], state));
    for (from, to) in [
        ("prompt.ids", "observation.language.tokens"),
        ("prompt.mask", "observation.language.attention_mask"),
        ("noise", "noise"),
    ] {
        let (shape, v) = inp.get(from);
        tensors.push((to.into(), shape.clone(), v.clone()));
    }
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .zip(&bytes)
        .map(|((n, s, _), b)| {
            let t = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b);
            (n.clone(), t.unwrap())
        })
        .collect();
    let tmp = std::env::temp_dir().join(format!("flashvla-lingbot-predict-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let inputs = tmp.join("inputs.safetensors");
    safetensors::serialize_to_file(views, None, &inputs).unwrap();
    let args = flashvla::predict::PredictArgs::new(d, inputs, tmp.join("out.safetensors"));
    let r = flashvla::predict::predict(Some(common::gpu()), &args).unwrap();
    let want = columns(&out.get("actions").1, cfg.max_action_dim, cfg.action_dim);
    let e = max_err(&r.action, &want);
    assert!(
        e <= 1e-4,
        "predict actions: max abs err {e} against the reference"
    );
}

/// The canonical layout: the LingBot checkpoint rewritten under flashvla's names with its
/// translated config (`family: lingbot`, the Qwen tower, the suffix state) is the same policy.
#[test]
fn lingbot_in_the_canonical_layout_is_the_same_policy() {
    use flashvla::weights::{schema, write_checkpoint};
    let d = fixture("lingbot_tiny");
    let ck = Checkpoint::open(&d).unwrap();
    let tensors = schema(&ck.config)
        .into_iter()
        .map(|(name, shape)| {
            let v = ck.f32(&name).unwrap();
            (name, (shape, v))
        })
        .collect();
    let out =
        std::env::temp_dir().join(format!("flashvla-lingbot-canonical-{}", std::process::id()));
    write_checkpoint(&out, &ck.config, &tensors, flashvla::DType::F32).unwrap();
    let text = std::fs::read_to_string(out.join("config.json")).unwrap();
    assert!(
        text.contains("\"lingbot\"") && text.contains("qwen2_5"),
        "{text}"
    );
    let again = Checkpoint::open(&out).unwrap();
    assert_eq!(again.config, ck.config);
    check_actions(&Policy::load_cpu(&out).unwrap(), &d, 1e-4);
}
