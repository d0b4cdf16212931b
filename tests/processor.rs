//! Normalisation statistics read from LeRobot's own processor files (made by
//! `tools/make_lerobot_fixtures.py processors`), held to LeRobot's normalizer arithmetic, and
//! openpi's `norm_stats.json`.

use flashvla::families::processor::{load_lerobot, load_openpi};
use flashvla::model::config::{NormMode, NormStats};
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("tests/fixtures/lerobot/{name}"))
}

fn read(dir: &std::path::Path, name: &str) -> Vec<f32> {
    let bytes = std::fs::read(dir.join("expected.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensor(name)
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

fn close(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= 1e-5 * w.abs().max(1.0),
            "{what}[{i}]: {g} vs LeRobot {w}"
        );
    }
}

#[test]
fn lerobot_processor_files_give_lerobots_normalisation() {
    for (name, mode) in [
        ("smolvla_processors", NormMode::MeanStd),
        ("pi05_processors", NormMode::Quantiles),
    ] {
        let dir = fixture(name);
        let n = load_lerobot(&dir)
            .unwrap()
            .expect("processor files present");
        assert_eq!((n.state.mode, n.action.mode), (mode, mode), "{name}");
        let apply = |s: &NormStats, x: &[f32], f: fn(&NormStats, usize, f32) -> f32| -> Vec<f32> {
            x.iter().enumerate().map(|(i, &v)| f(s, i, v)).collect()
        };
        let state = read(&dir, "state.raw");
        close(
            &apply(&n.state, &state, NormStats::normalize),
            &read(&dir, "state.normalized"),
            &format!("{name} state"),
        );
        close(
            &apply(&n.action, &read(&dir, "action.raw"), NormStats::normalize),
            &read(&dir, "action.normalized"),
            &format!("{name} action"),
        );
        close(
            &apply(&n.action, &read(&dir, "action.z"), NormStats::unnormalize),
            &read(&dir, "action.z_unnormalized"),
            &format!("{name} action inverse"),
        );
    }
}

#[test]
fn missing_or_broken_processor_files_are_named() {
    let tmp = std::env::temp_dir().join(format!("flashvla-proc-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    assert_eq!(load_lerobot(&tmp).unwrap(), None);
    let src = fixture("pi05_processors");
    std::fs::copy(
        src.join("policy_preprocessor.json"),
        tmp.join("policy_preprocessor.json"),
    )
    .unwrap();
    let e = load_lerobot(&tmp).unwrap_err().to_string();
    assert!(e.contains("no policy_postprocessor.json"), "{e}");
    std::fs::copy(
        src.join("policy_postprocessor.json"),
        tmp.join("policy_postprocessor.json"),
    )
    .unwrap();
    let e = load_lerobot(&tmp).unwrap_err().to_string();
    assert!(e.contains("normalizer_processor.safetensors"), "{e}");

    let openpi = tmp.join("norm_stats.json");
    std::fs::write(
        &openpi,
        r#"{"norm_stats": {"state": {"mean": [0.5, 1.0], "std": [2.0, 4.0], "q01": [-1, 0], "q99": [1, 2]},
                          "actions": {"mean": [0.0], "std": [1.0], "q01": [-2], "q99": [2]}}}"#,
    )
    .unwrap();
    let n = load_openpi(&openpi, NormMode::Quantiles).unwrap();
    assert_eq!(n.state.normalize(1, 1.0), 0.0);
    assert_eq!(n.action.unnormalize(0, 0.5), 1.0);
    let n = load_openpi(&openpi, NormMode::MeanStd).unwrap();
    assert!((n.state.normalize(0, 4.5) - 2.0).abs() < 1e-6);
    std::fs::write(&openpi, r#"{"norm_stats": {"state": {"mean": [0.5]}}}"#).unwrap();
    assert!(load_openpi(&openpi, NormMode::MeanStd).is_err());
}
