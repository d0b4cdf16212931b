//! Normalisation statistics and their arithmetic: LeRobot's `NormalizerProcessorStep` modes,
//! and LingBot-VLA's quantile bounds. Checked at load, so a bad statistic fails with its name.

use super::{field, MAX_ACTION_MAGNITUDE, Z_LIMIT};
use crate::error::Result;
use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
/// Which normalisation a feature uses (LeRobot's `NormalizationMode`).
pub enum NormMode {
    /// z = (x − mean) / (std + eps); x = z · std + mean
    MeanStd,
    /// z = 2 (x − q01) / (q99 − q01) − 1 (a zero range becomes eps)
    Quantiles,
    /// z = 2 (x − q10) / (q90 − q10) − 1 (a zero range becomes eps)
    Quantile10,
    /// z = 2 (x − min) / (max − min) − 1 (a zero range becomes eps)
    MinMax,
    /// z = (x − q01) / (q99 − q01 + eps) · 2 − 1, eps always added, no clipping (LingBot-VLA's
    /// `bounds_99_woclip`, eps 1e-6)
    QuantileBounds,
    /// z = x
    Identity,
}

fn default_norm_eps() -> f32 {
    1e-8
}

/// Per-feature normalisation statistics (length = the feature's real dim), with LeRobot's
/// `NormalizerProcessorStep` arithmetic exactly.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormStats {
    /// The normalisation.
    pub mode: NormMode,
    #[serde(default)]
    /// Per-feature mean (`MeanStd`).
    pub mean: Vec<f32>,
    #[serde(default)]
    /// Per-feature standard deviation (`MeanStd`).
    pub std: Vec<f32>,
    #[serde(default)]
    /// 1st percentile (`Quantiles`).
    pub q01: Vec<f32>,
    #[serde(default)]
    /// 99th percentile (`Quantiles`).
    pub q99: Vec<f32>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    /// 10th percentile (`Quantile10`).
    pub q10: Vec<f32>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    /// 90th percentile (`Quantile10`).
    pub q90: Vec<f32>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    /// Minimum (`MinMax`).
    pub min: Vec<f32>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    /// Maximum (`MinMax`).
    pub max: Vec<f32>,
    #[serde(default = "default_norm_eps")]
    /// Added to `std` / used for a zero range.
    pub eps: f32,
}

impl NormStats {
    /// Statistics that leave values unchanged.
    pub fn identity() -> NormStats {
        NormStats {
            mode: NormMode::Identity,
            mean: vec![],
            std: vec![],
            q01: vec![],
            q99: vec![],
            q10: vec![],
            q90: vec![],
            min: vec![],
            max: vec![],
            eps: default_norm_eps(),
        }
    }

    /// The (low, high) pair of a range mode, for feature `i`.
    fn range(&self, i: usize) -> (f32, f32) {
        let (lo, hi) = match self.mode {
            NormMode::Quantiles | NormMode::QuantileBounds => (&self.q01, &self.q99),
            NormMode::Quantile10 => (&self.q10, &self.q90),
            NormMode::MinMax => (&self.min, &self.max),
            NormMode::MeanStd | NormMode::Identity => unreachable!("not a range mode"),
        };
        (lo[i], hi[i])
    }

    fn denom(&self, lo: f32, hi: f32) -> f32 {
        let d = hi - lo;
        if self.mode == NormMode::QuantileBounds {
            d + self.eps
        } else if d == 0.0 {
            self.eps
        } else {
            d
        }
    }
}

impl NormStats {
    pub(super) fn validate(&self, name: &str, dim: usize) -> Result<()> {
        let need: &[(&str, &Vec<f32>)] = match self.mode {
            NormMode::MeanStd => &[("mean", &self.mean), ("std", &self.std)],
            NormMode::Quantiles | NormMode::QuantileBounds => {
                &[("q01", &self.q01), ("q99", &self.q99)]
            }
            NormMode::Quantile10 => &[("q10", &self.q10), ("q90", &self.q90)],
            NormMode::MinMax => &[("min", &self.min), ("max", &self.max)],
            NormMode::Identity => &[],
        };
        // min/max may ride along in any mode (LeRobot's stats carry them): then they are the
        // default action bounds, and must be as sound as the stats in use.
        let optional: &[(&str, &Vec<f32>)] =
            if self.mode != NormMode::MinMax && !(self.min.is_empty() && self.max.is_empty()) {
                &[("min", &self.min), ("max", &self.max)]
            } else {
                &[]
            };
        for (f, v) in need.iter().chain(optional) {
            if v.len() != dim {
                return Err(field(
                    &format!("{name}.{f}"),
                    format!("has {} values, expected {dim}", v.len()),
                ));
            }
            if v.iter().any(|x| !x.is_finite()) {
                return Err(field(&format!("{name}.{f}"), "contains NaN or Inf"));
            }
        }
        if !(self.eps >= 0.0 && self.eps.is_finite()) {
            return Err(field(&format!("{name}.eps"), "must be finite and ≥ 0"));
        }
        // Each divisor must be positive and its reciprocal finite, or normalising makes Inf/NaN
        // out of finite inputs (std 0 with eps 0 did, and the actions came back NaN).
        let divisor_ok = |d: f32| d > 0.0 && (1.0 / d).is_finite();
        match self.mode {
            NormMode::MeanStd => {
                for i in 0..dim {
                    let s = self.std[i];
                    if s < 0.0 {
                        return Err(field(
                            &format!("{name}.std"),
                            format!("std[{i}] = {s} is negative"),
                        ));
                    }
                    if !divisor_ok(s + self.eps) {
                        return Err(field(
                            &format!("{name}.std"),
                            format!(
                                "std[{i}] + eps = {s} + {} is too small to divide by",
                                self.eps
                            ),
                        ));
                    }
                }
            }
            NormMode::Identity => {}
            _ => {
                let (lo_name, hi_name) = match self.mode {
                    NormMode::Quantiles | NormMode::QuantileBounds => ("q01", "q99"),
                    NormMode::Quantile10 => ("q10", "q90"),
                    _ => ("min", "max"),
                };
                for i in 0..dim {
                    let (lo, hi) = self.range(i);
                    if hi < lo {
                        return Err(field(
                            &format!("{name}.{hi_name}"),
                            format!("{hi_name}[{i}] = {hi} is below {lo_name}[{i}] = {lo}"),
                        ));
                    }
                    if !divisor_ok(self.denom(lo, hi)) {
                        return Err(field(
                            &format!("{name}.{hi_name}"),
                            format!(
                                "{hi_name}[{i}] − {lo_name}[{i}] = {} (eps {}) is too small to divide by",
                                hi - lo,
                                self.eps
                            ),
                        ));
                    }
                }
            }
        }
        if !optional.is_empty() {
            if let Some(i) = (0..dim).find(|&i| self.max[i] < self.min[i]) {
                return Err(field(
                    &format!("{name}.max"),
                    format!(
                        "max[{i}] = {} is below min[{i}] = {}",
                        self.max[i], self.min[i]
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Action statistics must describe actions: the default guard's band (|z| ≤ [`Z_LIMIT`],
    /// un-normalised) and any min/max riding along stay finite and within
    /// [`MAX_ACTION_MAGNITUDE`]. Stats of 3e38 used to overflow the band,
    /// which then switched the bound off and let 3e38 actions out.
    pub(super) fn validate_action_band(&self, name: &str, dim: usize) -> Result<()> {
        const MAX: f32 = MAX_ACTION_MAGNITUDE;
        let sane = |x: f32| x.is_finite() && x.abs() <= MAX;
        if self.mode != NormMode::Identity {
            for i in 0..dim {
                for z in [-Z_LIMIT, Z_LIMIT] {
                    let x = self.unnormalize(i, z);
                    if !sane(x) {
                        return Err(field(
                            name,
                            format!(
                                "dim {i}: z = {z} un-normalises to {x}, past ±{MAX:e}: these \
                                 statistics cannot describe actions"
                            ),
                        ));
                    }
                }
            }
        }
        for (f, v) in [("min", &self.min), ("max", &self.max)] {
            if let Some((i, x)) = v.iter().enumerate().find(|(_, &x)| !sane(x)) {
                return Err(field(
                    &format!("{name}.{f}"),
                    format!("{f}[{i}] = {x:e} is past ±{MAX:e}: it cannot describe an action"),
                ));
            }
        }
        Ok(())
    }

    /// Normalised value of raw feature `i`.
    pub fn normalize(&self, i: usize, x: f32) -> f32 {
        match self.mode {
            NormMode::MeanStd => (x - self.mean[i]) / (self.std[i] + self.eps),
            NormMode::Identity => x,
            // LingBot's order of operations, so the f32 roundings agree.
            NormMode::QuantileBounds => {
                let (lo, hi) = self.range(i);
                (x - lo) / self.denom(lo, hi) * 2.0 - 1.0
            }
            _ => {
                let (lo, hi) = self.range(i);
                2.0 * (x - lo) / self.denom(lo, hi) - 1.0
            }
        }
    }

    /// Raw value of normalised feature `i`.
    pub fn unnormalize(&self, i: usize, z: f32) -> f32 {
        match self.mode {
            NormMode::MeanStd => z * self.std[i] + self.mean[i],
            NormMode::Identity => z,
            NormMode::QuantileBounds => {
                let (lo, hi) = self.range(i);
                (z + 1.0) / 2.0 * self.denom(lo, hi) + lo
            }
            _ => {
                let (lo, hi) = self.range(i);
                (z + 1.0) * self.denom(lo, hi) / 2.0 + lo
            }
        }
    }
}
