//! Prompt token ids against LeRobot's whole preprocessor (normalizer, π0.5's state-in-prompt
//! step, SmolVLA's newline step, the tokenizer step with right padding, pads dropped), made by
//! `tools/make_lerobot_fixtures.py prompts` with a tiny local tokenizer.json.

use flashvla::model::config::{NormMode, NormStats};
use flashvla::preprocess::prompt::{
    find_tokenizer, pi05_prompt, smolvla_prompt, state_bin, PromptTokenizer,
};
use std::path::PathBuf;

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot/prompts")
}

#[test]
fn prompt_ids_match_lerobots_preprocessor() {
    let bytes = std::fs::read(dir().join("expected.safetensors")).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let ints = |name: &str| -> Vec<u32> {
        st.tensor(name)
            .unwrap()
            .data()
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().unwrap()) as u32)
            .collect()
    };
    let state: Vec<f32> = st
        .tensor("state.raw")
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let norm = NormStats {
        mode: NormMode::Quantiles,
        q01: vec![-1.0; 8],
        q99: vec![1.0; 8],
        ..NormStats::identity()
    };
    let z: Vec<f32> = state
        .iter()
        .enumerate()
        .map(|(i, &x)| norm.normalize(i, x))
        .collect();
    let tok_path = find_tokenizer(&dir(), None, None).unwrap();
    for fam in ["smolvla", "pi05"] {
        let max: usize = meta[&format!("{fam}.max_length")].parse().unwrap();
        let tok = PromptTokenizer::load(&tok_path, max).unwrap();
        for i in 0..2 {
            let task = &meta[&format!("task.{i}")];
            let text = match fam {
                "smolvla" => smolvla_prompt(task),
                _ => pi05_prompt(task, &z),
            };
            let want = ints(&format!("{fam}.{i}.ids"));
            assert_eq!(tok.encode(&text).unwrap(), want, "{fam} task {i}: {text:?}");
        }
    }
}

#[test]
fn state_bins_follow_np_digitize() {
    assert_eq!(state_bin(-1.5), -1);
    assert_eq!(state_bin(-1.0), 0);
    assert_eq!(state_bin(-0.9921875), 1);
    assert_eq!(state_bin(0.0), 128);
    assert_eq!(state_bin(0.9921875), 255);
    assert_eq!(state_bin(3.0), 255);
    assert_eq!(
        pi05_prompt(" a_b\nc ", &[0.0, -1.0]),
        "Task: a b c, State: 128 0;\nAction: "
    );
}

#[test]
fn a_missing_tokenizer_says_where_to_put_it() {
    let empty = std::env::temp_dir().join(format!("flashvla-notok-{}", std::process::id()));
    std::fs::create_dir_all(&empty).unwrap();
    let e = find_tokenizer(
        &empty,
        Some("HuggingFaceTB/SmolVLM2-500M-Video-Instruct"),
        None,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("copy the model's tokenizer.json") && e.contains("--tokenizer"),
        "{e}"
    );
    let e = find_tokenizer(&empty, None, Some(&empty))
        .unwrap_err()
        .to_string();
    assert!(e.contains("--tokenizer"), "{e}");
    let bad = empty.join("tokenizer.json");
    std::fs::write(&bad, "{not json").unwrap();
    assert!(PromptTokenizer::load(&bad, 48).is_err());
}
