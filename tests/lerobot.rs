//! Parity with LeRobot's own PyTorch SmolVLA and π0.5: tiny random policies built and run by
//! LeRobot (`tools/make_lerobot_fixtures.py smolvla pi05 ...`), loaded here from their
//! `save_pretrained` directories as-is. The prefix K/V of every layer and the first velocity are
//! checked too, so a mismatch points at its layer.

mod common;
use common::parity::{check_gpu_actions, check_streaming, load, max_err, observation};
use flashvla::model::config::Family;
use flashvla::model::prepare_state;
use flashvla::model::reference::{Oracle, SuffixSpec};
use flashvla::weights::Checkpoint;
use flashvla::weights::HostWeights;
use flashvla::Policy;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/lerobot")
        .join(name)
}

fn dir() -> PathBuf {
    fixture("smolvla_tiny")
}

/// Prefix K/V of every layer, the first velocity and the actions on the CPU twins, against
/// LeRobot's. LeRobot's prefix also carries masked tokens (the prompt's padding, empty cameras'
/// images) that flashvla leaves out; its valid positions (`prefix.valid`) are compared.
fn check_intermediates_and_actions(dir: &Path) {
    let inp = load(dir.join("inputs.safetensors"));
    let out = load(dir.join("outputs.safetensors"));
    let ck = Checkpoint::open(dir).unwrap();
    let cfg = ck.config.clone();
    let (obs, noise) = observation(&cfg, &inp);
    let oracle = Oracle::new(&cfg, &ck).unwrap();
    let state = prepare_state(&cfg, &obs).unwrap();
    let prefix = oracle.prefill(&obs.images, &obs.tokens, &state).unwrap();
    let (kv, d) = (cfg.vlm.num_kv_heads, cfg.vlm.head_dim);
    let valid: Vec<usize> = (out.get("prefix.valid").1.iter().enumerate())
        .filter(|(_, &m)| m != 0.0)
        .map(|(p, _)| p)
        .collect();
    assert_eq!(valid.len(), prefix.len, "valid prefix tokens");
    for i in 0..cfg.vlm.depth {
        for (what, ours) in [("k", prefix.vlm_k(i)), ("v", prefix.vlm_v(i))] {
            let (shape, theirs) = out.get(&format!("prefix.{i}.{what}"));
            let p_theirs = shape[1];
            assert_eq!((shape[0], shape[2]), (kv, d), "layer {i} {what}");
            // LeRobot: [kv_heads, P, head_dim]; ours: [P_valid, kv_heads·head_dim].
            let t: Vec<f32> = valid
                .iter()
                .flat_map(|&p| (0..kv).flat_map(move |h| (0..d).map(move |j| (h, p, j))))
                .map(|(h, p, j)| theirs[(h * p_theirs + p) * d + j])
                .collect();
            let e = max_err(ours, &t);
            assert!(e <= 1e-4, "prefix layer {i} {what}: max abs err {e}");
        }
    }
    let (h, steps) = (cfg.isolated.chunk_size, cfg.isolated.num_steps);
    let t: Vec<f32> = (0..steps)
        .map(|s| (steps - s) as f32 / steps as f32)
        .collect();
    let tables = oracle.time_tables(&t);
    // The family's own isolated mask: SmolVLA token-causal, π0.5 bidirectional.
    let spec = SuffixSpec {
        levels: vec![0; h],
        block_len: if cfg.family == Family::Pi05 { h } else { 1 },
        suffix_keys: flashvla::kernels::attention::SuffixKeys::UpToOwnBlock,
    };
    let v0 = oracle.expert(&tables, &prefix, &noise, &spec).unwrap();
    let e = max_err(&v0, &out.get("v0").1);
    assert!(e <= 1e-4, "first velocity: max abs err {e}");

    let policy = Policy::load_cpu(dir).unwrap();
    let chunk = policy.decode_isolated(&obs, Some(&noise), 0).unwrap();
    let e = max_err(&chunk.concat(), &out.get("action").1);
    assert!(e <= 1e-4, "actions: max abs err {e} against LeRobot");
}

#[test]
fn smolvla_checkpoint_loads_as_is() {
    let ck = Checkpoint::open(dir()).unwrap();
    let c = &ck.config;
    assert_eq!(c.family, Family::Smolvla);
    assert_eq!(
        (c.vlm.width, c.vlm.depth, c.expert.width, c.expert.mlp_dim),
        (64, 4, 48, 256)
    );
    assert_eq!((c.action_dim, c.state_dim, c.max_action_dim), (4, 5, 8));
    assert_eq!(c.cameras, vec!["observation.images.top".to_string()]);
    assert_eq!(ck.prompt.as_ref().unwrap().tokenizer_max_length, 48);
}

#[test]
fn smolvla_matches_lerobot_intermediates_and_actions_on_the_cpu_twins() {
    check_intermediates_and_actions(&dir());
}

#[test]
fn smolvla_matches_lerobot_actions_on_the_gpu() {
    check_gpu_actions(&dir());
}

#[test]
fn pi05_checkpoint_loads_as_is() {
    let ck = Checkpoint::open(fixture("pi05_tiny")).unwrap();
    let c = &ck.config;
    assert_eq!(c.family, Family::Pi05);
    // The variants say gemma_2b / gemma_300m; flashvla.json's architecture shrinks them.
    assert_eq!(
        (
            c.vlm.width,
            c.vlm.depth,
            c.vlm.num_kv_heads,
            c.expert.width,
            c.expert.mlp_dim
        ),
        (64, 3, 1, 32, 64)
    );
    assert_eq!((c.action_dim, c.state_dim, c.max_action_dim), (4, 5, 8));
    assert!(!c.state_token);
    // The config's camera order, not alphabetical: it is the prefix order.
    // LeRobot's `empty_camera_0` placeholder is not a camera; empty_cameras = 1 lets one of
    // these be absent.
    assert_eq!(
        c.cameras,
        vec![
            "observation.images.top".to_string(),
            "observation.images.side".to_string()
        ]
    );
    assert_eq!(c.empty_cameras, 1);
    assert_eq!(c.isolated.num_steps, 3);
    assert_eq!(ck.prompt.as_ref().unwrap().tokenizer_max_length, 40);
}

#[test]
fn pi05_matches_lerobot_intermediates_and_actions_on_the_cpu_twins() {
    check_intermediates_and_actions(&fixture("pi05_tiny"));
}

#[test]
fn pi05_matches_lerobot_actions_on_the_gpu() {
    check_gpu_actions(&fixture("pi05_tiny"));
}

/// π0.5 from the task string alone: the state is normalised with the checkpoint's quantile
/// statistics, binned into the prompt, and tokenised with the tokenizer.json beside it.
#[test]
fn pi05_predict_builds_the_prompt_from_the_task_and_state() {
    let d = fixture("pi05_tiny");
    let out = load(d.join("outputs.safetensors"));
    let path = edited_inputs_of(&d, "pi05task", |ts, _| {
        ts.retain(|(n, ..)| !n.starts_with("observation.language"))
    });
    let mut a = predict_args(path, "pi05task");
    a.checkpoint = d.clone();
    let r = flashvla::predict::predict(Some(common::gpu()), &a).unwrap();
    let e = max_err(&r.action, &out.get("action").1);
    assert!(e <= 1e-4, "actions: max abs err {e} against LeRobot");
}

/// LeRobot's `dtype="bfloat16"` π0.5: bf16 Gemma weights, f32 vision path and norms.
#[test]
fn pi05_bf16_mixed_precision_matches_lerobot() {
    let d = fixture("pi05_tiny_bf16");
    let ck = Checkpoint::open(&d).unwrap();
    use flashvla::DType;
    for (name, want) in [
        ("vlm.layers.0.mlp.gate_proj.weight", DType::Bf16),
        ("expert.layers.0.self_attn.q_proj.weight", DType::Bf16),
        ("expert.layers.0.input_layernorm.dense.weight", DType::F32),
        ("vision.layers.0.mlp.fc1.weight", DType::F32),
    ] {
        assert_eq!(ck.dtype(name).unwrap(), want, "{name}");
    }
    let out = load(d.join("outputs.safetensors"));
    let mut a = predict_args(d.join("inputs.safetensors"), "pi05bf16");
    a.checkpoint = d.clone();
    let r = flashvla::predict::predict(Some(common::gpu()), &a).unwrap();
    let e = max_err(&r.action, &out.get("action").1);
    assert!(
        e <= 5e-2,
        "bf16 actions: max abs err {e} against LeRobot's bf16 run"
    );
}

/// Rewrites the fixture's IN with `edit` applied to its tensors and metadata.
fn edited_inputs(
    tag: &str,
    edit: impl FnOnce(
        &mut Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>,
        &mut HashMap<String, String>,
    ),
) -> PathBuf {
    edited_inputs_of(&dir(), tag, edit)
}

fn edited_inputs_of(
    d: &Path,
    tag: &str,
    edit: impl FnOnce(
        &mut Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>,
        &mut HashMap<String, String>,
    ),
) -> PathBuf {
    let bytes = std::fs::read(d.join("inputs.safetensors")).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = meta.metadata().clone().unwrap_or_default();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut ts: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec()))
        .collect();
    edit(&mut ts, &mut meta);
    let views: Vec<(String, safetensors::tensor::TensorView)> = ts
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
            )
        })
        .collect();
    let path = std::env::temp_dir().join(format!(
        "flashvla-in-{tag}-{}.safetensors",
        std::process::id()
    ));
    safetensors::serialize_to_file(views, Some(meta), &path).unwrap();
    path
}

fn predict_args(inputs: PathBuf, tag: &str) -> flashvla::predict::PredictArgs {
    flashvla::predict::PredictArgs::new(
        dir(),
        inputs,
        std::env::temp_dir().join(format!(
            "flashvla-out-{tag}-{}.safetensors",
            std::process::id()
        )),
    )
}

#[test]
fn predict_reproduces_lerobot_from_tokens_or_from_the_task_string() {
    let out = load(dir().join("outputs.safetensors"));
    let gpu = common::gpu();
    // As LeRobot's preprocessor left it: tokens + attention mask.
    let a = predict_args(dir().join("inputs.safetensors"), "tokens");
    let r = flashvla::predict::predict(Some(gpu), &a).unwrap();
    assert!(max_err(&r.action, &out.get("action").1) <= 1e-4);
    assert!(max_err(&r.action_normalized, &out.get("action.normalized").1) <= 1e-4);
    let written = load(a.out.clone());
    assert_eq!(written.get("action").0, vec![6, 4]);
    // Only the task string: tokenised here with the tokenizer.json in vlm_model_name's directory.
    let task_only = edited_inputs("task", |ts, _| {
        ts.retain(|(n, ..)| !n.starts_with("observation.language"))
    });
    let r = flashvla::predict::predict(Some(gpu), &predict_args(task_only, "task")).unwrap();
    assert!(max_err(&r.action, &out.get("action").1) <= 1e-4);
}

#[test]
fn predict_rejects_bad_inputs_by_name() {
    let cases: Vec<(&str, PathBuf, &str)> = vec![
        (
            "no camera",
            edited_inputs("nocam", |ts, _| {
                ts.retain(|(n, ..)| !n.starts_with("observation.images"))
            }),
            "missing camera `observation.images.top`",
        ),
        (
            "unknown camera",
            edited_inputs("extracam", |ts, _| {
                let top = ts
                    .iter()
                    .find(|(n, ..)| n == "observation.images.top")
                    .unwrap()
                    .clone();
                ts.push(("observation.images.wrist".into(), top.1, top.2, top.3));
            }),
            "`observation.images.wrist` is not one this policy knows",
        ),
        (
            "no state",
            edited_inputs("nostate", |ts, _| {
                ts.retain(|(n, ..)| n != "observation.state")
            }),
            "the observation has no `observation.state`",
        ),
        (
            "no prompt",
            edited_inputs("noprompt", |ts, meta| {
                ts.retain(|(n, ..)| !n.starts_with("observation.language"));
                meta.clear();
            }),
            "neither `task` nor `observation.language.tokens`",
        ),
        (
            "image as i64",
            edited_inputs("badimg", |ts, _| {
                for t in ts
                    .iter_mut()
                    .filter(|(n, ..)| n == "observation.images.top")
                {
                    t.1 = safetensors::Dtype::I32;
                }
            }),
            "an integer image holds pixel values 0..=255",
        ),
    ];
    for (what, path, needle) in cases {
        let e = flashvla::predict::predict(None, &predict_args(path, what))
            .err()
            .unwrap_or_else(|| panic!("{what}: accepted"))
            .to_string();
        assert!(e.contains(needle), "{what}: {e}");
    }
}

#[test]
fn predict_cli_writes_the_chunk() {
    let out = std::env::temp_dir().join(format!("flashvla-cli-{}.safetensors", std::process::id()));
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_flashvla"))
        .args(["predict", "--checkpoint"])
        .arg(dir())
        .arg("--inputs")
        .arg(dir().join("inputs.safetensors"))
        .arg("--out")
        .arg(&out)
        .args(["--backend", "cpu"])
        .status()
        .unwrap();
    assert!(status.success());
    let want = load(dir().join("outputs.safetensors"));
    assert!(max_err(&load(out).get("action").1, &want.get("action").1) <= 1e-4);
}

/// LeRobot's mixed-precision load (the VLM in bf16, the expert and projections in f32): the
/// bf16 tensors stay bf16 here too, and the chunk matches LeRobot's bf16 run to ~5e-2.
#[test]
fn smolvla_bf16_mixed_precision_matches_lerobot() {
    let d = fixture("smolvla_tiny_bf16");
    let ck = Checkpoint::open(&d).unwrap();
    use flashvla::DType;
    assert_eq!(
        ck.dtype("vlm.layers.0.self_attn.q_proj.weight").unwrap(),
        DType::Bf16
    );
    assert_eq!(
        ck.dtype("vision.layers.0.mlp.fc1.weight").unwrap(),
        DType::Bf16
    );
    assert_eq!(
        ck.dtype("expert.layers.0.self_attn.q_proj.weight").unwrap(),
        DType::F32
    );
    let out = load(d.join("outputs.safetensors"));
    let mut a = predict_args(d.join("inputs.safetensors"), "bf16");
    a.checkpoint = d.clone();
    let r = flashvla::predict::predict(Some(common::gpu()), &a).unwrap();
    let e = max_err(&r.action, &out.get("action").1);
    assert!(
        e <= 5e-2,
        "bf16 actions: max abs err {e} against LeRobot's bf16 run"
    );
}

/// A checkpoint whose VLM config is not at hand: `flashvla.json`'s `"architecture"` supplies the
/// dims (openpi gemma names for the VLM, HF SigLIP names for the vision tower), and the result
/// is the same policy.
#[test]
fn flashvla_json_architecture_completes_a_checkpoint() {
    let tmp = std::env::temp_dir().join(format!("flashvla-arch-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(tmp.join("tiny_smolvlm")).unwrap();
    for e in std::fs::read_dir(dir()).unwrap() {
        let e = e.unwrap();
        if e.path().is_file() {
            std::fs::copy(e.path(), tmp.join(e.file_name())).unwrap();
        }
    }
    std::fs::copy(
        dir().join("tiny_smolvlm/tokenizer.json"),
        tmp.join("tiny_smolvlm/tokenizer.json"),
    )
    .unwrap();
    // Without the VLM's config.json the checkpoint cannot be read...
    let e = Checkpoint::open(&tmp).err().unwrap().to_string();
    assert!(e.contains("put the VLM's config.json there"), "{e}");
    // ...until flashvla.json describes the architecture.
    std::fs::write(
        tmp.join("flashvla.json"),
        r#"{"architecture": {
            "vlm": {"width": 64, "depth": 4, "mlp_dim": 128, "num_heads": 4, "num_kv_heads": 2,
                    "head_dim": 16, "vocab_size": 300, "rms_norm_eps": 1e-5},
            "vision": {"hidden_size": 32, "intermediate_size": 48, "num_hidden_layers": 2,
                       "num_attention_heads": 2, "patch_size": 4, "image_size": 16, "scale_factor": 2}}}"#,
    )
    .unwrap();
    let out = load(dir().join("outputs.safetensors"));
    let mut a = predict_args(tmp.join("inputs.safetensors"), "arch");
    a.checkpoint = tmp.clone();
    let r = flashvla::predict::predict(None, &a).unwrap();
    assert!(max_err(&r.action, &out.get("action").1) <= 1e-4);
    // An unknown key is named.
    std::fs::write(
        tmp.join("flashvla.json"),
        r#"{"architecture": {"vlm": {"widht": 64}}}"#,
    )
    .unwrap();
    let e = Checkpoint::open(&tmp).err().unwrap().to_string();
    assert!(e.contains("unknown key \"widht\""), "{e}");
}

#[test]
fn pi05_flashvla_streams_as_the_reference_tick_on_the_cpu_twins() {
    let d = fixture("pi05_flashvla_tiny");
    check_streaming(&Policy::load_cpu(&d).unwrap(), &d, 1e-4);
}

#[test]
fn pi05_flashvla_streams_as_the_reference_tick_on_the_gpu() {
    let d = fixture("pi05_flashvla_tiny");
    check_streaming(&Policy::load_on(common::gpu(), &d).unwrap(), &d, 1e-4);
}

#[test]
fn smolvla_flashvla_streams_as_the_reference_tick_on_the_cpu_twins() {
    let d = fixture("smolvla_flashvla_tiny");
    check_streaming(&Policy::load_cpu(&d).unwrap(), &d, 1e-4);
}

#[test]
fn smolvla_flashvla_streams_as_the_reference_tick_on_the_gpu() {
    let d = fixture("smolvla_flashvla_tiny");
    check_streaming(&Policy::load_on(common::gpu(), &d).unwrap(), &d, 1e-4);
}

/// The streaming fine-tune in LeRobot's bf16 mixed precision: same bar as the isolated bf16 runs.
#[test]
fn pi05_flashvla_bf16_streams_as_the_reference_tick() {
    let d = fixture("pi05_flashvla_tiny_bf16");
    check_streaming(&Policy::load_on(common::gpu(), &d).unwrap(), &d, 5e-2);
}

/// An absent camera (within `empty_cameras`) is LeRobot's empty image with its mask off: the
/// chunk equals LeRobot's run without that camera, on both backends; two absent cameras are one
/// too many and the error names them.
#[test]
fn pi05_absent_camera_matches_lerobot_empty_image() {
    let d = fixture("pi05_tiny");
    let out = load(d.join("outputs.safetensors"));
    let no_side = edited_inputs_of(&d, "noside", |ts, _| {
        ts.retain(|(n, ..)| n != "observation.images.side")
    });
    for gpu in [None, Some(common::gpu())] {
        let mut a = predict_args(no_side.clone(), "noside");
        a.checkpoint = d.clone();
        let r = flashvla::predict::predict(gpu, &a).unwrap();
        let e = max_err(&r.action, &out.get("no_side.action").1);
        assert!(e <= 1e-4, "gpu {}: max abs err {e}", gpu.is_some());
    }
    let none = edited_inputs_of(&d, "nocams", |ts, _| {
        ts.retain(|(n, ..)| !n.starts_with("observation.images"))
    });
    let mut a = predict_args(none, "nocams");
    a.checkpoint = d.clone();
    let e = flashvla::predict::predict(None, &a)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("missing camera `observation.images.top`, `observation.images.side`"),
        "{e}"
    );
}

/// A stored π0.5 name in LeRobot's tree → the names FlashVLA's older layouts store it under
/// (reference §6): `single_owner` (joint layers own the decoder layers) or the alias era
/// (backbone names, VLM layers also under the joint layers, the embedding also as
/// `prefix_embedder.lang_embedder`).
fn flashvla_names(name: &str, single_owner: bool) -> Vec<String> {
    const VLM: &str = "model.paligemma_with_expert.paligemma.model.language_model.layers.";
    const EXP: &str = "model.paligemma_with_expert.gemma_expert.model.layers.";
    let joint = |rest: &str, attn: &str, mlp: &str, norm: &str| -> String {
        let (n, tail) = rest.split_once('.').unwrap();
        let tail = if let Some(t) = tail.strip_prefix("self_attn.") {
            format!("self_attn.{attn}.{t}")
        } else if let Some(t) = tail.strip_prefix("mlp.") {
            format!("mlp.{mlp}.{t}")
        } else {
            let (ln, t) = tail.split_once('.').unwrap();
            format!("{ln}.{norm}.{t}")
        };
        format!("model.layers.{n}.{tail}")
    };
    let backbone = name
        .replace("model.paligemma_with_expert.paligemma.", "model.vlm.")
        .replace(
            "model.paligemma_with_expert.gemma_expert.",
            "model.action_expert.",
        );
    if let Some(rest) = name.strip_prefix(VLM) {
        let j = joint(rest, "vlm_attention", "vlm_mlp", "0");
        return if single_owner {
            vec![j]
        } else {
            vec![backbone, j]
        };
    }
    if let Some(rest) = name.strip_prefix(EXP) {
        let j = joint(rest, "action_expert_attention", "action_expert_mlp", "1");
        return vec![if single_owner { j } else { backbone }];
    }
    for top in ["action_in_proj.", "time_mlp_in.", "time_mlp_out."] {
        if let Some(rest) = name.strip_prefix(&format!("model.{top}")) {
            return vec![format!("model.suffix_embedder.{top}{rest}")];
        }
    }
    if name.ends_with("language_model.embed_tokens.weight") && !single_owner {
        return vec![
            backbone,
            "model.prefix_embedder.lang_embedder.weight".into(),
        ];
    }
    vec![backbone]
}

/// Writes a copy of checkpoint `d` whose model.safetensors holds `rename(name)` for each stored
/// tensor (none: dropped), plus `extra`.
fn relayout(
    d: &Path,
    tag: &str,
    rename: impl Fn(&str) -> Vec<String>,
    extra: Vec<(String, Vec<usize>, Vec<f32>)>,
) -> PathBuf {
    let tmp = std::env::temp_dir().join(format!("flashvla-layout-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    for e in std::fs::read_dir(d).unwrap() {
        let e = e.unwrap();
        if e.path().is_file() && e.file_name() != "model.safetensors" {
            std::fs::copy(e.path(), tmp.join(e.file_name())).unwrap();
        }
    }
    let bytes = std::fs::read(d.join("model.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, t) in st.tensors() {
        for n in rename(&name) {
            out.push((n, t.dtype(), t.shape().to_vec(), t.data().to_vec()));
        }
    }
    for (n, shape, v) in extra {
        let b = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        out.push((n, safetensors::Dtype::F32, shape, b));
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = out
        .iter()
        .map(|(n, dt, s, b)| {
            let view = safetensors::tensor::TensorView::new(*dt, s.clone(), b).unwrap();
            (n.clone(), view)
        })
        .collect();
    safetensors::serialize_to_file(views, None, &tmp.join("model.safetensors")).unwrap();
    tmp
}

/// FlashVLA's three π0.5 key generations (reference §6) load as one policy: the alias era (with
/// its duplicate names), the single-owner era, and the released robotwin export (single-owner,
/// no lm_heads, the dead expert embedding) give the same tensors as LeRobot's tree, and stream
/// as the reference tick. Aliases that disagree are an error naming both.
#[test]
fn pi05_flashvla_key_generations_load_as_one_policy() {
    let d = fixture("pi05_flashvla_tiny");
    let want = HostWeights::load(&Checkpoint::open(&d).unwrap()).unwrap();
    let (vocab, ew) = (300, 32);
    let expert_embed = vec![(
        "model.action_expert.model.embed_tokens.weight".to_string(),
        vec![vocab, ew],
        vec![0.5; vocab * ew],
    )];
    let layouts = [
        (
            "alias",
            relayout(&d, "alias", |n| flashvla_names(n, false), vec![]),
        ),
        (
            "owner",
            relayout(&d, "owner", |n| flashvla_names(n, true), vec![]),
        ),
        (
            "robotwin",
            relayout(
                &d,
                "robotwin",
                |n| {
                    if n.ends_with("lm_head.weight") {
                        vec![]
                    } else {
                        flashvla_names(n, true)
                    }
                },
                expert_embed,
            ),
        ),
    ];
    for (what, dir) in &layouts {
        let ck = Checkpoint::open(dir).unwrap_or_else(|e| panic!("{what}: {e}"));
        let got = HostWeights::load(&ck).unwrap();
        for (name, shape, _) in want.entries() {
            assert_eq!(got.get(&name), want.get(&name), "{what}: {name} {shape:?}");
        }
    }
    check_streaming(
        &Policy::load_cpu(&layouts[0].1).unwrap(),
        &layouts[0].1,
        1e-4,
    );
    // Two copies of one tensor that differ.
    let lang = "model.prefix_embedder.lang_embedder.weight";
    let bad = relayout(
        &d,
        "conflict",
        |n| {
            let mut v = flashvla_names(n, false);
            v.retain(|x| x != lang);
            v
        },
        vec![(lang.into(), vec![vocab, 64], vec![0.0; vocab * 64])],
    );
    let e = Checkpoint::open(&bad).err().unwrap().to_string();
    assert!(
        e.contains(lang)
            && e.contains("model.vlm.model.language_model.embed_tokens.weight")
            && e.contains("different values"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(bad);
    for (_, dir) in layouts {
        let _ = std::fs::remove_dir_all(dir);
    }
}

/// openpi's PyTorch conversion of the same π0.5: LeRobot's names without `model.`, openpi's
/// small config.json, `assets/<robot>/norm_stats.json` holding the same statistics. flashvla.json
/// supplies the tiny architecture and the fixture's cameras and step count; the chunk equals
/// LeRobot's.
#[test]
fn pi05_openpi_conversion_loads_as_is() {
    let d = fixture("pi05_tiny");
    let tmp = relayout(
        &d,
        "openpi",
        |n| vec![n.strip_prefix("model.").unwrap_or(n).to_string()],
        vec![],
    );
    for f in std::fs::read_dir(&tmp).unwrap() {
        let p = f.unwrap().path();
        let n = p.file_name().unwrap().to_string_lossy().to_string();
        if n.starts_with("policy_") || n == "config.json" || n == "flashvla.json" {
            std::fs::remove_file(p).unwrap();
        }
    }
    std::fs::write(
        tmp.join("config.json"),
        r#"{"action_dim": 8, "action_horizon": 6, "paligemma_variant": "gemma_2b",
            "action_expert_variant": "gemma_300m", "precision": "float32"}"#,
    )
    .unwrap();
    let stats = load(d.join("policy_postprocessor_step_0_unnormalizer_processor.safetensors"));
    let list = |k: &str| format!("{:?}", stats.get(k).1);
    let ns = format!(
        r#"{{"norm_stats": {{"state": {{"q01": {}, "q99": {}, "mean": {}, "std": {}}},
                             "actions": {{"q01": {}, "q99": {}, "mean": {}, "std": {}}}}}}}"#,
        list("observation.state.q01"),
        list("observation.state.q99"),
        list("observation.state.mean"),
        list("observation.state.std"),
        list("action.q01"),
        list("action.q99"),
        list("action.mean"),
        list("action.std"),
    );
    std::fs::create_dir_all(tmp.join("assets/tiny")).unwrap();
    std::fs::write(tmp.join("assets/tiny/norm_stats.json"), ns).unwrap();
    let arch = std::fs::read_to_string(d.join("flashvla.json")).unwrap();
    let arch: serde_json::Value = serde_json::from_str(&arch).unwrap();
    let fj = serde_json::json!({
        "architecture": arch["architecture"],
        "openpi": {"cameras": ["observation.images.top", "observation.images.side"],
                   "empty_cameras": 1, "num_steps": 3},
    });
    std::fs::write(tmp.join("flashvla.json"), fj.to_string()).unwrap();
    let ck = Checkpoint::open(&tmp).unwrap();
    assert_eq!(ck.config.family, Family::Pi05);
    assert_eq!((ck.config.action_dim, ck.config.state_dim), (4, 5));
    let out = load(d.join("outputs.safetensors"));
    let mut a = predict_args(d.join("inputs.safetensors"), "openpi");
    a.checkpoint = tmp.clone();
    let r = flashvla::predict::predict(None, &a).unwrap();
    let e = max_err(&r.action, &out.get("action").1);
    assert!(e <= 1e-4, "openpi layout: max abs err {e} against LeRobot");
    // Two statistics files and none named: the error lists them.
    std::fs::create_dir_all(tmp.join("assets/other")).unwrap();
    std::fs::copy(
        tmp.join("assets/tiny/norm_stats.json"),
        tmp.join("assets/other/norm_stats.json"),
    )
    .unwrap();
    let e = Checkpoint::open(&tmp).err().unwrap().to_string();
    assert!(e.contains("several statistics files"), "{e}");
    let _ = std::fs::remove_dir_all(tmp);
}

/// The CLI runs a camera policy end to end: `flashvla run` feeds synthetic images, and
/// `flashvla serve` warms up on one before it listens (a LeRobot checkpoint, not the demo).
#[test]
fn cli_runs_and_serves_a_camera_policy() {
    let d = fixture("pi05_flashvla_tiny");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_flashvla"))
        .args(["run", "--ticks", "4", "--backend", "cpu", "--model"])
        .arg(&d)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("tick    3 steady"), "{text}");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_flashvla"))
        .args(["serve", "--backend", "cpu", "--port", "0", "--checkpoint"])
        .arg(fixture("pi05_tiny"))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    use std::io::BufRead;
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let _ = child.kill();
    let _ = child.wait();
    assert!(line.starts_with("listening on ws://"), "{line}");
}

/// `flashvla predict --mode streaming` reproduces the reference stream when IN carries slot 0's
/// noise and each tick's fresh noise (`noise.fresh`): the last tick's chunk is the reference's.
#[test]
fn predict_streams_the_reference_with_its_noise() {
    let d = fixture("pi05_flashvla_tiny");
    let out = load(d.join("outputs.safetensors"));
    let (fshape, fresh) = out.get("noise.fresh").clone();
    let ticks = fshape[0];
    let bytes: Vec<u8> = fresh.iter().flat_map(|x| x.to_le_bytes()).collect();
    let path = edited_inputs_of(&d, "fresh", |ts, _| {
        ts.push((
            "noise.fresh".into(),
            safetensors::Dtype::F32,
            fshape.clone(),
            bytes.clone(),
        ))
    });
    let mut a = predict_args(path, "fresh");
    a.checkpoint = d.clone();
    a.ticks = Some(ticks);
    let r = flashvla::predict::predict(Some(common::gpu()), &a).unwrap();
    assert_eq!(r.mode, flashvla::DecodeMode::Streaming);
    let e = max_err(&r.action, &out.get(&format!("tick.{}.action", ticks - 1)).1);
    assert!(
        e <= 1e-4,
        "streamed chunk: max abs err {e} against the reference"
    );
    // Too little fresh noise for the ticks asked: named.
    a.ticks = Some(ticks + 2);
    let e = flashvla::predict::predict(None, &a)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("`noise.fresh` holds"), "{e}");
}

/// A copy of a fixture whose `file` (a JSON object) has `key` set to `value`, or removed for
/// `None`.
fn with_field(
    fixture_name: &str,
    file: &str,
    key: &str,
    value: Option<serde_json::Value>,
) -> PathBuf {
    fn copy(src: &Path, dst: &Path) {
        std::fs::create_dir_all(dst).unwrap();
        for e in std::fs::read_dir(src).unwrap().flatten() {
            if e.path().is_dir() {
                copy(&e.path(), &dst.join(e.file_name()));
            } else {
                std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
            }
        }
    }
    let tag: String = format!("{key}-{value:?}")
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .take(80)
        .collect();
    let dst = std::env::temp_dir().join(format!(
        "flashvla-typed-{fixture_name}-{tag}-{}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dst);
    copy(&fixture(fixture_name), &dst);
    let p = dst.join(file);
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let obj = v.as_object_mut().unwrap();
    match value {
        Some(x) => obj.insert(key.into(), x),
        None => obj.remove(key),
    };
    std::fs::write(&p, v.to_string()).unwrap();
    dst
}

/// A LeRobot field of the wrong type is an error naming it, never its default (issue 26): `"4"`,
/// `null` and `4.7` slots used to become 5 and change the outputs. A missing field keeps its
/// documented default.
#[test]
fn wrong_typed_lerobot_fields_are_errors_naming_the_field() {
    use serde_json::json;
    let cases = [
        ("num_buffer_slots", json!("4")),
        ("num_buffer_slots", json!(null)),
        ("num_buffer_slots", json!(4.7)),
        ("num_vlm_layers", json!("4")),
        ("num_vlm_layers", json!(2.5)),
        ("num_expert_layers", json!("4")),
        ("expert_width_multiplier", json!("0.75")),
        ("expert_width_multiplier", json!(null)),
        ("self_attn_every_n_layers", json!(true)),
        ("cold_start_mode", json!(1)),
        ("chunk_causal", json!("false")),
        ("use_adarms_time_cond", json!("true")),
        ("tokenizer_max_length", json!(-1)),
        ("min_period", json!("0.004")),
        ("empty_cameras", json!(1.5)),
        ("vlm_model_name", json!(7)),
        ("resize_imgs_with_padding", json!(["16", "16"])),
    ];
    for (key, value) in cases {
        let d = with_field(
            "smolvla_flashvla_tiny",
            "config.json",
            key,
            Some(value.clone()),
        );
        let e = match Checkpoint::open(&d) {
            Ok(_) => panic!("{key} = {value} loaded"),
            Err(e) => e.to_string(),
        };
        assert!(e.contains(&format!("`{key}`")), "{key} = {value}: {e}");
        let _ = std::fs::remove_dir_all(d);
    }
    // π0.5's fields and the HF text config go through the same check.
    for (fixture_name, file, key, value) in [
        (
            "pi05_tiny",
            "config.json",
            "paligemma_variant",
            json!(["gemma_2b"]),
        ),
        (
            "pi05_tiny",
            "config.json",
            "use_relative_actions",
            json!("yes"),
        ),
        (
            "smolvla_tiny",
            "tiny_smolvlm/config.json",
            "scale_factor",
            json!("4"),
        ),
    ] {
        let d = with_field(fixture_name, file, key, Some(value.clone()));
        let e = match Checkpoint::open(&d) {
            Ok(_) => panic!("{fixture_name} {key} = {value} loaded"),
            Err(e) => e.to_string(),
        };
        assert!(e.contains(&format!("`{key}`")), "{key} = {value}: {e}");
        let _ = std::fs::remove_dir_all(d);
    }
}

/// The typed LeRobot configs: a field the translation reads may not be missing, a field flashvla
/// does not know may not be there, and a known setting flashvla does not implement may not be
/// on. Each error names the field; a setting that does not change the model may be left out.
#[test]
fn lerobot_configs_are_read_strictly() {
    use serde_json::json;
    let refused = |fixture_name: &str, key: &str, value: Option<serde_json::Value>| {
        let d = with_field(fixture_name, "config.json", key, value.clone());
        let e = match Checkpoint::open(&d) {
            Ok(_) => panic!("{fixture_name}: {key} = {value:?} loaded"),
            Err(e) => e.to_string(),
        };
        let _ = std::fs::remove_dir_all(d);
        assert!(e.contains(key), "{fixture_name}: {key} = {value:?}: {e}");
        e
    };
    // Missing fields that are read: no default stands in for them.
    for key in [
        "num_buffer_slots",
        "cold_start_mode",
        "use_adarms_time_cond",
        "chunk_size",
        "vlm_model_name",
        "num_steps",
        "min_period",
        "empty_cameras",
        "tokenizer_max_length",
        "resize_imgs_with_padding",
        "input_features",
    ] {
        refused("smolvla_flashvla_tiny", key, None);
    }
    for key in [
        "paligemma_variant",
        "image_resolution",
        "num_inference_steps",
        "max_period",
    ] {
        refused("pi05_tiny", key, None);
    }
    // Unknown fields (a newer LeRobot's, or a typo) may change the model.
    let e = refused("smolvla_tiny", "num_vlm_layerz", Some(json!(4)));
    assert!(e.contains("unknown field"), "{e}");
    let e = refused("pi05_tiny", "use_visual_memory", Some(json!(true)));
    assert!(e.contains("unknown field"), "{e}");
    // Settings flashvla does not implement.
    for key in [
        "adapt_to_pi_aloha",
        "use_delta_joint_actions_aloha",
        "add_image_special_tokens",
    ] {
        let e = refused("smolvla_tiny", key, Some(json!(true)));
        assert!(e.contains("not supported"), "{e}");
    }
    // A stock type with FlashVLA's streaming fields, and the reverse.
    refused("smolvla_tiny", "num_buffer_slots", Some(json!(4)));
    refused("smolvla_tiny", "use_adarms_time_cond", Some(json!(true)));
    // A feature without its shape.
    let d = fixture("smolvla_tiny");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("config.json")).unwrap()).unwrap();
    v["input_features"]["observation.state"] = json!({"type": "STATE"});
    let e = refused(
        "smolvla_tiny",
        "input_features",
        Some(v["input_features"].clone()),
    );
    assert!(
        e.contains("observation.state") && e.contains("shape"),
        "{e}"
    );
    // Hub, training and runtime settings may be absent (older LeRobot configs lack some), and so
    // may the switches of features flashvla refuses: absent is off.
    for (fixture_name, key) in [
        ("smolvla_tiny", "push_to_hub"),
        ("smolvla_tiny", "optimizer_lr"),
        ("smolvla_tiny", "use_cache"),
        ("smolvla_tiny", "rtc_config"),
        ("smolvla_tiny", "n_action_steps"),
        ("smolvla_tiny", "adapt_to_pi_aloha"),
        ("smolvla_tiny", "add_image_special_tokens"),
        ("pi05_tiny", "time_sampling_scale"),
        ("pi05_tiny", "use_relative_actions"),
    ] {
        let d = with_field(fixture_name, "config.json", key, None);
        Checkpoint::open(&d).unwrap_or_else(|e| panic!("{fixture_name} without {key}: {e}"));
        let _ = std::fs::remove_dir_all(d);
    }
}

/// The processor files' fields too: `eps` as a string, a non-string normalisation mode.
#[test]
fn wrong_typed_processor_fields_are_errors_naming_the_field() {
    let d = fixture("smolvla_tiny");
    for (key, value) in [
        ("eps", serde_json::json!("1e-8")),
        ("norm_map", serde_json::json!({"STATE": 3})),
    ] {
        let dst = with_field("smolvla_tiny", "config.json", "unused", None);
        let p = dst.join("policy_preprocessor.json");
        let mut v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(d.join("policy_preprocessor.json")).unwrap(),
        )
        .unwrap();
        for s in v["steps"].as_array_mut().unwrap() {
            if s["registry_name"] == "normalizer_processor" {
                s["config"][key] = value.clone();
            }
        }
        std::fs::write(&p, v.to_string()).unwrap();
        let e = match Checkpoint::open(&dst) {
            Ok(_) => panic!("{key} = {value} loaded"),
            Err(e) => e.to_string(),
        };
        assert!(
            e.contains(&format!("`{key}`")) && e.contains("policy_preprocessor.json"),
            "{key} = {value}: {e}"
        );
        let _ = std::fs::remove_dir_all(dst);
    }
}

/// A LeRobot π0.5 whose stats record min/max (LeRobot's always do) at its q01/q99: the tiny
/// random policy's own chunk passes q99 by up to 0.9 ranges, as quantile-normalised outputs
/// may. `predict` returns LeRobot's actions as they are and reports nothing (the default band
/// is |z| ≤ 20 in quantile space); the same chunk passes the serve/run default bound; only the
/// opt-in `minmax` bound withholds it (it was the default, and `predict` refused LeRobot's
/// actions).
#[test]
fn predict_returns_lerobots_quantile_actions_past_the_recorded_max() {
    let src = fixture("pi05_tiny");
    let d = std::env::temp_dir().join(format!("flashvla-pi05-minmax-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), d.join(e.file_name())).unwrap();
    }
    let stats_file = d.join("policy_postprocessor_step_0_unnormalizer_processor.safetensors");
    let bytes = std::fs::read(&stats_file).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut ts: Vec<(String, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.shape().to_vec(), t.data().to_vec()))
        .collect();
    for (q, m) in [("action.q01", "action.min"), ("action.q99", "action.max")] {
        let (_, shape, data) = ts.iter().find(|(n, ..)| n == q).unwrap().clone();
        ts.push((m.to_string(), shape, data));
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = ts
        .iter()
        .map(|(n, s, b)| {
            let v = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b);
            (n.clone(), v.unwrap())
        })
        .collect();
    safetensors::serialize_to_file(views, None, &stats_file).unwrap();

    let want = load(d.join("outputs.safetensors")).get("action").1.clone();
    let mut a = predict_args(d.join("inputs.safetensors"), "pi05minmax");
    a.checkpoint = d.clone();
    let r = flashvla::predict::predict(Some(common::gpu()), &a).unwrap();
    let e = max_err(&r.action, &want);
    assert!(e <= 1e-4, "actions: max abs err {e} against LeRobot");
    assert_eq!(r.out_of_bounds, None);

    let policy = Policy::load_cpu(&d).unwrap();
    let n = &policy.config().action_norm;
    assert_eq!(n.max.len(), policy.config().action_dim, "min/max were read");
    let dim = policy.config().action_dim;
    flashvla::guard::check_chunk(&want, dim, policy.action_bounds()).unwrap();

    a.action_bounds = flashvla::guard::BoundsChoice::MinMax { margin: 0.25 };
    match flashvla::predict::predict(None, &a) {
        Err(flashvla::Error::UnsafeAction(m)) => {
            assert!(m.contains("outside the action bounds"), "{m}")
        }
        other => panic!(
            "minmax should withhold LeRobot's chunk: {:?}",
            other.map(|r| r.rows)
        ),
    }
    std::fs::remove_dir_all(&d).ok();
}
