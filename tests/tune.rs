//! The tuner (`flashvla::tune`): every candidate is checked against its CPU twin before it is
//! timed, a candidate that fails the check is never selected whatever its speed, the fastest
//! passing one is kept, and the cache is read only when it is whole and current.

mod common;
use flashvla::check::{prefix_attention_shape, streaming_attention_shape};
use flashvla::gpu::{TuneMode, Tuning, WeightStorage};
use flashvla::kernels::linear::Epilogue;
use flashvla::kernels::norm::NormKind;
use flashvla::tune::{self, cache, Dimension, LinearShape, NormShape, ShapeSet, Source};
use flashvla::DType;
use std::path::PathBuf;
use std::time::Duration;

/// Shapes a software adapter measures in well under a second per candidate: a few-row launch
/// (M ≤ 8, so `small_m` is a candidate), a tick's rows (`skinny`), many rows (`gemm_shared`),
/// and GQA attention.
fn tiny() -> ShapeSet {
    let lin = |m, n, k, epilogue| LinearShape {
        m,
        n,
        k,
        dtype: DType::Bf16,
        epilogue,
    };
    ShapeSet {
        name: "tiny".into(),
        linear: vec![
            lin(24, 64, 72, Epilogue::SwiGlu),
            lin(4, 48, 64, Epilogue::None),
            lin(72, 40, 48, Epilogue::GeluTanh),
        ],
        attention: vec![
            (
                "stream".into(),
                streaming_attention_shape(4, 2, 32, 12, 2, 4, true, false),
            ),
            ("prefix".into(), prefix_attention_shape(2, 2, 64, 20)),
        ],
        norm: vec![NormShape {
            m: 9,
            d: 96,
            kind: NormKind::Rms,
            modulated: true,
        }],
    }
}

/// A device of its own (the tuner sets its tuning), from the environment's options.
fn device(key: &'static str) -> std::sync::Arc<flashvla::Gpu> {
    common::gpu_with(key, |_| {})
}

fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("flashvla-tune-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn the_search_keeps_the_fastest_candidate_that_passes_its_twin_check() {
    let gpu = device("tune-search");
    let r = tune::measure(
        &gpu,
        &tiny(),
        Duration::from_secs(600),
        &tune::verify_against_twin,
        &mut |_, _| {},
    )
    .unwrap();
    assert!(r.complete, "{}", r.markdown());
    assert_eq!(gpu.tuning(), r.tuning, "the chosen tuning is left set");
    for dim in Dimension::ALL {
        let rows: Vec<_> = r.trials.iter().filter(|t| t.dimension == dim).collect();
        assert!(
            !rows.is_empty(),
            "{dim:?} was not measured:\n{}",
            r.markdown()
        );
        assert!(
            rows.iter().all(|t| t.rejected.is_none()),
            "every variant matches its twin here:\n{}",
            r.markdown()
        );
        let chosen: Vec<_> = rows.iter().filter(|t| t.chosen).collect();
        assert_eq!(chosen.len(), 1, "{dim:?}:\n{}", r.markdown());
        let fastest = rows
            .iter()
            .map(|t| t.ms.unwrap())
            .fold(f64::INFINITY, f64::min);
        // The fastest, or the current choice (measured first) that it did not beat by the
        // margin twice.
        let current = rows[0];
        if chosen[0].ms != Some(fastest) {
            assert!(
                std::ptr::eq(*chosen[0], current),
                "{dim:?}:\n{}",
                r.markdown()
            );
            let challenger = rows.iter().find(|t| t.ms == Some(fastest)).unwrap();
            let first_beat = fastest < current.ms.unwrap() * (1.0 - tune::SWITCH_MARGIN);
            let again_beat = challenger
                .confirm_ms
                .is_some_and(|(new, old)| new < old * (1.0 - tune::SWITCH_MARGIN));
            assert!(!(first_beat && again_beat), "{dim:?}:\n{}", r.markdown());
        }
    }
    // Every GEMM, attention and norm variant the search can pick computes what the twin does.
    let md = r.markdown();
    assert!(md.contains("| weight-storage | buffer |"), "{md}");
    assert!(md.contains("| linear-few-rows | SmallM |"), "{md}");
    for split in [1, 2, 4] {
        assert!(
            md.contains(&format!("| linear-mid-rows | skinny split-K {split} |")),
            "{md}"
        );
    }
    for tile in ["32x32", "64x64", "128x64"] {
        assert!(
            md.contains(&format!("| linear-many-rows | gemm_shared {tile} |")),
            "{md}"
        );
    }
}

#[test]
fn a_candidate_that_fails_its_twin_check_is_never_selected() {
    let gpu = device("tune-sabotage");
    // As if texture weights computed garbage (on lavapipe they are the fastest by far): they
    // are rejected and buffers kept.
    let sabotage = |gpu: &flashvla::Gpu, t: &Tuning, case: &flashvla::check::Case| {
        if t.weights == WeightStorage::Texture {
            return Ok(false);
        }
        tune::verify_against_twin(gpu, t, case)
    };
    let r = tune::measure(
        &gpu,
        &tiny(),
        Duration::from_secs(600),
        &sabotage,
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(r.tuning.weights, WeightStorage::Buffer, "{}", r.markdown());
    let texture: Vec<_> = r
        .trials
        .iter()
        .filter(|t| t.candidate == "texture")
        .collect();
    assert!(!texture.is_empty(), "{}", r.markdown());
    for t in texture {
        assert!(!t.chosen, "{}", r.markdown());
        let why = t.rejected.as_deref().unwrap_or("");
        assert!(
            why.contains("differs from its CPU twin"),
            "{}",
            r.markdown()
        );
    }
    assert!(
        r.trials.iter().any(|t| t.chosen && t.candidate == "buffer"),
        "{}",
        r.markdown()
    );
    // All rejected: the current choice stays.
    let none = |_: &flashvla::Gpu, _: &Tuning, _: &flashvla::check::Case| Ok(false);
    let before = gpu.tuning();
    let r = tune::measure(
        &gpu,
        &tiny(),
        Duration::from_secs(600),
        &none,
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(r.tuning, before);
    assert!(r.trials.iter().all(|t| !t.chosen && t.rejected.is_some()));
}

#[test]
fn a_short_budget_stops_the_search_and_keeps_what_it_measured() {
    let gpu = device("tune-budget");
    let before = gpu.tuning();
    let r = tune::measure(
        &gpu,
        &tiny(),
        Duration::ZERO,
        &tune::verify_against_twin,
        &mut |_, _| {},
    )
    .unwrap();
    assert!(!r.complete);
    assert!(r.trials.is_empty(), "{}", r.markdown());
    assert_eq!(r.tuning, before);
}

#[test]
fn the_cache_is_used_only_when_whole_and_current() {
    let gpu = device("tune-cache");
    let dir = tmp("cache");
    let shapes = tiny();
    let budget = Duration::from_secs(600);
    let key = cache::CacheKey::of(&gpu, &shapes.fingerprint());
    let path = cache::path_in(&dir, &key);

    // Off: defaults, no file.
    let s = tune::prepare_with(&gpu, TuneMode::Off, Some(&dir), &shapes, budget).unwrap();
    assert_eq!(s, Source::Defaults);
    assert!(!path.exists());

    // A miss measures and writes the file; the next open reads it.
    let s = tune::prepare_with(&gpu, TuneMode::Cached, Some(&dir), &shapes, budget).unwrap();
    assert_eq!(s, Source::Measured);
    let entry = cache::load(&path, &key, Some(&shapes.fingerprint())).unwrap();
    assert!(entry.complete);
    let s = tune::prepare_with(&gpu, TuneMode::Cached, Some(&dir), &shapes, budget).unwrap();
    assert_eq!(s, Source::Cache(path.display().to_string()));

    // Corrupt: ignored (and measured over).
    std::fs::write(&path, "{\"key\": 3,").unwrap();
    match cache::load(&path, &key, None) {
        Err(cache::Miss::Corrupt(_)) => {}
        other => panic!("expected a corrupt cache, got {other:?}"),
    }
    let s = tune::prepare_with(&gpu, TuneMode::Cached, Some(&dir), &shapes, budget).unwrap();
    assert_eq!(s, Source::Measured);
    assert!(cache::load(&path, &key, None).is_ok(), "rewritten whole");

    // Stale: another flashvla version, another driver, other shapes.
    let mut e = cache::load(&path, &key, None).unwrap();
    e.key.flashvla = "0.0.1".into();
    std::fs::write(&path, serde_json::to_string(&e).unwrap()).unwrap();
    assert_eq!(
        cache::load(&path, &key, None).unwrap_err(),
        cache::Miss::Stale("flashvla differs".into())
    );
    // A cache from before a tuning field existed (here: without the per-row-class GEMM
    // choice) is stale by its key, not corrupt.
    let mut old = serde_json::to_value(&e).unwrap();
    old["tuning"]["linear"]
        .as_object_mut()
        .unwrap()
        .remove("many_rows");
    std::fs::write(&path, old.to_string()).unwrap();
    assert_eq!(
        cache::load(&path, &key, None).unwrap_err(),
        cache::Miss::Stale("flashvla differs".into())
    );
    e.key.flashvla = key.flashvla.clone();
    e.key.driver_info = "another driver".into();
    std::fs::write(&path, serde_json::to_string(&e).unwrap()).unwrap();
    assert_eq!(
        cache::load(&path, &key, None).unwrap_err(),
        cache::Miss::Stale("driver differs".into())
    );
    e.key.driver_info = key.driver_info.clone();
    e.key.shapes = "0000000000000000".into();
    std::fs::write(&path, serde_json::to_string(&e).unwrap()).unwrap();
    assert_eq!(
        cache::load(&path, &key, Some(&shapes.fingerprint())).unwrap_err(),
        cache::Miss::Stale("shapes differs".into())
    );
    // A device open takes a tuning measured at any shapes (`flashvla tune --model`).
    assert!(cache::load(&path, &key, None).is_ok());
    // Not a regular file: refused, never read.
    std::fs::remove_file(&path).unwrap();
    std::fs::create_dir(&path).unwrap();
    assert!(matches!(
        cache::load(&path, &key, None),
        Err(cache::Miss::Corrupt(_))
    ));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn flashvla_tune_prints_the_table_and_caches_it() {
    let dir = tmp("cli");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_flashvla"))
        .args([
            "tune",
            "--model",
            concat!(env!("CARGO_MANIFEST_DIR"), "/weights/demo"),
        ])
        .args(["--budget-s", "600"])
        .env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .env("FLASHVLA_CACHE_DIR", &dir)
        .output()
        .unwrap();
    let (out, err) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(o.status.success(), "{err}");
    for want in [
        "| family | candidate |",
        "**chosen**",
        "chosen in",
        "cached in",
    ] {
        assert!(out.contains(want), "{want:?} missing:\n{out}");
    }
    let files: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
    assert_eq!(files.len(), 1, "one cache file per device");
    std::fs::remove_dir_all(&dir).ok();
}
