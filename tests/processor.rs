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

/// LingBot-VLA's `bounds_99_woclip`: `(x − q01)/(q99 − q01 + 1e-6)·2 − 1` and its inverse
/// `(y + 1)/2·(q99 − q01 + 1e-6) + q01`, with the 1e-6 added even to a zero range and no
/// clipping past the bounds, in LingBot's order of operations.
#[test]
fn quantile_bounds_are_lingbots_bounds_99_woclip() {
    let eps = 1e-6f32;
    let s = NormStats {
        mode: NormMode::QuantileBounds,
        q01: vec![-1.0, 0.25, 3.0],
        q99: vec![2.0, 0.25, 3.5],
        eps,
        ..NormStats::identity()
    };
    for (i, x) in [(0, 0.5f32), (0, 7.0), (1, 0.25), (1, -4.0), (2, 3.1)] {
        let (lo, hi) = (s.q01[i], s.q99[i]);
        let want = (x - lo) / (hi - lo + eps) * 2.0 - 1.0;
        let z = s.normalize(i, x);
        assert_eq!(z, want, "normalize dim {i} x {x}");
        let back = (z + 1.0) / 2.0 * (hi - lo + eps) + lo;
        assert_eq!(s.unnormalize(i, z), back, "unnormalize dim {i}");
        assert!(
            (back - x).abs() <= 1e-5 * x.abs().max(1.0),
            "round trip dim {i}: {back} vs {x}"
        );
    }
    // Past the bounds stays past them (no clipping): x = 7 on [-1, 2] is z = 4.33.
    assert!(s.normalize(0, 7.0) > 4.3);
    // The zero range (dim 1) divides by eps, not by zero.
    assert!(s.normalize(1, 0.25 + 1e-6).is_finite());
}
