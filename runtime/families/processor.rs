//! Normalisation statistics from the files a checkpoint carries beside its weights.
//!
//! - LeRobot: `policy_preprocessor.json` lists processor steps; its `normalizer_processor` step
//!   names the STATE feature's mode (`norm_map`), its `eps`, and a `state_file` safetensors with
//!   `<feature>.{mean,std,q01,q99,…}`. `policy_postprocessor.json`'s `unnormalizer_processor`
//!   does the same for ACTION. The step index in the file name varies, so it is read from the
//!   JSON rather than guessed.
//! - openpi: `assets/<robot>/norm_stats.json`, `{"norm_stats": {"state": {...}, "actions":
//!   {...}}}`; the mode is the model's (π0.5 quantiles, π0 mean/std), so the caller passes it.

use crate::config::{NormMode, NormStats};
use crate::error::{Error, Result};
use crate::fsio;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// State and action statistics.
#[derive(Clone, Debug, PartialEq)]
pub struct Normalization {
    /// State statistics.
    pub state: NormStats,
    /// Action statistics.
    pub action: NormStats,
}

/// `v[key]` as a `T` (LeRobot JSON: processors here, configs in `layouts`), `None` where the key is absent: a value of another type (`"4"`, `null` or
/// `4.7` for a count) is an error naming the key, never a silent default.
pub(in crate::families) fn field<T: serde::de::DeserializeOwned>(
    v: &Value,
    key: &str,
    path: &Path,
) -> Result<Option<T>> {
    v.get(key)
        .map(|x| T::deserialize(x).map_err(|e| bad(path, format!("`{key}`: {e}"))))
        .transpose()
}

fn bad(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::Checkpoint {
        path: path.display().to_string(),
        message: msg.to_string(),
    }
}

/// `policy_<kind>.json` in `dir`, else the only `policy_<kind>*.json` there.
fn find(dir: &Path, kind: &str) -> Result<Option<PathBuf>> {
    let exact = dir.join(format!("policy_{kind}.json"));
    if exact.is_file() {
        return Ok(Some(exact));
    }
    let mut found: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let n = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
            n.starts_with(&format!("policy_{kind}")) && n.ends_with(".json")
        })
        .collect();
    found.sort();
    match found.len() {
        0 => Ok(None),
        1 => Ok(found.pop()),
        _ => Err(bad(
            dir,
            format!(
                "several policy_{kind}*.json files ({}); keep one",
                found
                    .iter()
                    .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )),
    }
}

fn parse_mode(s: &str, path: &Path) -> Result<NormMode> {
    Ok(match s {
        "MEAN_STD" => NormMode::MeanStd,
        "QUANTILES" => NormMode::Quantiles,
        "QUANTILE10" => NormMode::Quantile10,
        "MIN_MAX" => NormMode::MinMax,
        "IDENTITY" => NormMode::Identity,
        other => {
            return Err(bad(
                path,
                format!("unsupported normalization mode {other:?}"),
            ))
        }
    })
}

/// Reads every f32-convertible tensor of a small stats safetensors file.
fn read_stats(path: &Path) -> Result<std::collections::HashMap<String, Vec<f32>>> {
    let bytes = fsio::read(path, fsio::Kind::StateFile)?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| bad(path, format!("not a safetensors file: {e}")))?;
    let mut out = std::collections::HashMap::new();
    for (name, t) in st.tensors() {
        // Counts and the like (integer dtypes) are not statistics.
        let Some(v) = crate::floats::decode_floats(t.dtype(), t.data()) else {
            continue;
        };
        out.insert(name, v);
    }
    Ok(out)
}

/// One feature's stats from a LeRobot processor file: the step `registry`, the feature of
/// `feature_type` (`STATE` / `ACTION`).
fn lerobot_stats(json_path: &Path, registry: &str, feature_type: &str) -> Result<NormStats> {
    let text = fsio::read_to_string(json_path, fsio::Kind::ProcessorJson)?;
    let v: Value =
        serde_json::from_str(&text).map_err(|e| bad(json_path, format!("not JSON: {e}")))?;
    let steps = v["steps"]
        .as_array()
        .ok_or_else(|| bad(json_path, "no `steps` list"))?;
    let step = steps
        .iter()
        .find(|s| s["registry_name"] == registry)
        .ok_or_else(|| bad(json_path, format!("no `{registry}` step")))?;
    let cfg = &step["config"];
    let norm_map: Option<std::collections::HashMap<String, String>> =
        field(cfg, "norm_map", json_path)?;
    let mode_name = norm_map
        .as_ref()
        .and_then(|m| m.get(feature_type))
        .map_or("IDENTITY", String::as_str);
    let mode = parse_mode(mode_name, json_path)?;
    let eps = field::<f64>(cfg, "eps", json_path)?.unwrap_or(1e-8) as f32;
    let feature = cfg["features"]
        .as_object()
        .and_then(|f| {
            f.iter()
                .find(|(_, spec)| spec["type"] == feature_type)
                .map(|(k, _)| k.clone())
        })
        .ok_or_else(|| {
            bad(
                json_path,
                format!("`{registry}` lists no {feature_type} feature"),
            )
        })?;
    let mut s = NormStats {
        mode,
        eps,
        ..NormStats::identity()
    };
    if mode == NormMode::Identity {
        return Ok(s);
    }
    let file = step["state_file"]
        .as_str()
        .ok_or_else(|| bad(json_path, format!("`{registry}` has no state_file")))?;
    let dir = json_path.parent().unwrap_or(Path::new("."));
    let stats_path = fsio::inside(dir, file, &format!("`{registry}`'s state_file"))?;
    let stats = read_stats(&stats_path)?;
    let need: &[&str] = match mode {
        NormMode::MeanStd => &["mean", "std"],
        NormMode::Quantiles | NormMode::QuantileBounds => &["q01", "q99"],
        NormMode::Quantile10 => &["q10", "q90"],
        NormMode::MinMax => &["min", "max"],
        NormMode::Identity => &[],
    };
    for stat in need {
        let key = format!("{feature}.{stat}");
        let v = stats.get(&key).cloned().ok_or_else(|| {
            bad(
                &stats_path,
                format!("missing `{key}`, which {mode_name} normalization needs"),
            )
        })?;
        match *stat {
            "mean" => s.mean = v,
            "std" => s.std = v,
            "q01" => s.q01 = v,
            "q99" => s.q99 = v,
            "q10" => s.q10 = v,
            "q90" => s.q90 = v,
            "min" => s.min = v,
            _ => s.max = v,
        }
    }
    // LeRobot's stats carry min/max for every feature: kept (when whole) for the opt-in
    // `minmax` action bounds (crate::guard), whatever the normalisation mode.
    if let (Some(lo), Some(hi)) = (
        stats.get(&format!("{feature}.min")),
        stats.get(&format!("{feature}.max")),
    ) {
        if lo.len() == hi.len() {
            s.min = lo.clone();
            s.max = hi.clone();
        }
    }
    Ok(s)
}

/// Statistics from LeRobot processor files in `dir`; `None` when the directory has none.
pub fn load_lerobot(dir: &Path) -> Result<Option<Normalization>> {
    let (pre, post) = (find(dir, "preprocessor")?, find(dir, "postprocessor")?);
    match (pre, post) {
        (None, None) => Ok(None),
        (Some(pre), Some(post)) => Ok(Some(Normalization {
            state: lerobot_stats(&pre, "normalizer_processor", "STATE")?,
            action: lerobot_stats(&post, "unnormalizer_processor", "ACTION")?,
        })),
        (Some(_), None) => Err(bad(
            dir,
            "has policy_preprocessor.json but no policy_postprocessor.json (the action statistics)",
        )),
        (None, Some(_)) => Err(bad(
            dir,
            "has policy_postprocessor.json but no policy_preprocessor.json (the state statistics)",
        )),
    }
}

/// Statistics from openpi's `norm_stats.json`, applied with `mode`.
pub fn load_openpi(path: &Path, mode: NormMode) -> Result<Normalization> {
    load_stats_json(path, mode, ["state", "actions"], NormStats::identity().eps)
}

/// Statistics from a `norm_stats.json` of openpi's shape (`{"norm_stats": {feature: {mean, std,
/// q01, q99}}}`), the state's and the action's under `keys`, applied with `mode` and `eps`.
pub fn load_stats_json(
    path: &Path,
    mode: NormMode,
    keys: [&str; 2],
    eps: f32,
) -> Result<Normalization> {
    let text = fsio::read_to_string(path, fsio::Kind::Stats)?;
    let v: Value = serde_json::from_str(&text).map_err(|e| bad(path, format!("not JSON: {e}")))?;
    let root = v.get("norm_stats").unwrap_or(&v);
    let one = |key: &str| -> Result<NormStats> {
        let f = root
            .get(key)
            .ok_or_else(|| bad(path, format!("no `{key}` statistics")))?;
        let list = |name: &str| -> Vec<f32> {
            f[name]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|x| x.as_f64())
                        .map(|x| x as f32)
                        .collect()
                })
                .unwrap_or_default()
        };
        let s = NormStats {
            mode,
            mean: list("mean"),
            std: list("std"),
            q01: list("q01"),
            q99: list("q99"),
            eps,
            ..NormStats::identity()
        };
        let need = match mode {
            NormMode::MeanStd => [("mean", &s.mean), ("std", &s.std)],
            NormMode::Quantiles | NormMode::QuantileBounds => [("q01", &s.q01), ("q99", &s.q99)],
            _ => return Err(bad(path, "these statistics hold mean/std and q01/q99 only")),
        };
        for (n, v) in need {
            if v.is_empty() {
                return Err(bad(path, format!("`{key}.{n}` is missing")));
            }
        }
        Ok(s)
    };
    Ok(Normalization {
        state: one(keys[0])?,
        action: one(keys[1])?,
    })
}
