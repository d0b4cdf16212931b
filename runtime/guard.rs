//! The last check before actions leave the runtime: every chunk that `predict`, `serve`, `run`,
//! the async controller or a library [`crate::Streamer`] hands out is finite and inside
//! the policy's action bounds, or it is an [`Error::UnsafeAction`] instead of numbers.
//!
//! Why here and not in the kernels: a NaN can come from anywhere (a finite state of 3e38, a weight
//! of 3e38, caller noise, a degenerate statistic), and the one place all of them pass is the
//! un-normalised chunk. Checking C × action_dim values on the host costs nanoseconds.
//!
//! Bounds are raw (un-normalised) units, per action dim. By default they come from the
//! checkpoint's statistics in the policy's own normalised space ([`ActionBounds::from_stats`]):
//! |z| ≤ [`Z_LIMIT`], so 20 σ for mean/std and 9.5 ranges beyond the quantiles or min/max. A
//! working policy never gets near it, whatever its normalisation lets it produce (π0.5's
//! quantile outputs pass q99, and even the recorded max, in ordinary use), while absurd values
//! leave it. The recorded min/max widened by a margin is an opt-in, tighter bound
//! ([`BoundsChoice::MinMax`]). `predict` withholds only NaN/Inf by default and reports values
//! outside the band instead ([`find_fault`]): it returns what LeRobot's own code returns.
//!
//! Statistics whose band would overflow or exceed [`MAX_ACTION_MAGNITUDE`] are refused when the
//! config loads (`config::NormStats`), so no bound ever switches itself off.

use crate::config::{NormMode, NormStats};
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::fmt;

/// The default margin of [`BoundsChoice::MinMax`], as a fraction of max − min.
pub const DEFAULT_MARGIN: f32 = 0.25;

/// The default band and the largest raw action statistics may describe: the config refuses
/// statistics past them at load, so they live with the statistics.
pub use crate::config::{MAX_ACTION_MAGNITUDE, Z_LIMIT};

/// Per-dim limits on un-normalised actions, `low[i] ≤ a[i] ≤ high[i]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionBounds {
    /// Per-dim lower bounds.
    pub low: Vec<f32>,
    /// Per-dim upper bounds.
    pub high: Vec<f32>,
}

impl ActionBounds {
    /// Checked bounds: equal lengths, finite, `low ≤ high`.
    pub fn new(low: Vec<f32>, high: Vec<f32>) -> Result<ActionBounds> {
        if low.len() != high.len() {
            return Err(Error::Config(format!(
                "action bounds: low has {} values, high {}",
                low.len(),
                high.len()
            )));
        }
        for (i, (l, h)) in low.iter().zip(&high).enumerate() {
            if !l.is_finite() || !h.is_finite() || l > h {
                return Err(Error::Config(format!(
                    "action bounds: dim {i} is [{l}, {h}]; need finite low ≤ high"
                )));
            }
        }
        Ok(ActionBounds { low, high })
    }

    /// Reads `{"low": [...], "high": [...]}`.
    pub fn from_json_file(path: &std::path::Path) -> Result<ActionBounds> {
        let text = crate::fsio::read_to_string(path, crate::fsio::Kind::Bounds)
            .map_err(|e| Error::Config(format!("action bounds: {e}")))?;
        let b: ActionBounds = serde_json::from_str(&text)
            .map_err(|e| Error::Config(format!("action bounds {}: {e}", path.display())))?;
        ActionBounds::new(b.low, b.high)
    }

    /// Action dims.
    pub fn dim(&self) -> usize {
        self.low.len()
    }

    /// The default bound: the raw values of z = ±`z_limit` in the stats' own normalisation,
    /// per dim. `None` for identity normalisation: nothing says what the raw scale is, so only
    /// finiteness is checked. An error where the band is not finite (stats a validated config
    /// refuses).
    pub fn from_stats(stats: &NormStats, dim: usize, z_limit: f32) -> Result<Option<ActionBounds>> {
        if stats.mode == NormMode::Identity {
            return Ok(None);
        }
        let (mut low, mut high) = (Vec::with_capacity(dim), Vec::with_capacity(dim));
        for i in 0..dim {
            let (a, b) = (
                stats.unnormalize(i, -z_limit),
                stats.unnormalize(i, z_limit),
            );
            low.push(a.min(b));
            high.push(a.max(b));
        }
        ActionBounds::new(low, high).map(Some)
    }

    /// The recorded min/max widened by `margin`·(max − min) on each side, where the stats carry
    /// min/max (LeRobot's do); else the default band ([`ActionBounds::from_stats`] at
    /// [`Z_LIMIT`]).
    pub fn from_min_max(
        stats: &NormStats,
        dim: usize,
        margin: f32,
    ) -> Result<Option<ActionBounds>> {
        if stats.min.len() != dim || stats.max.len() != dim {
            return ActionBounds::from_stats(stats, dim, Z_LIMIT);
        }
        let (mut low, mut high) = (Vec::with_capacity(dim), Vec::with_capacity(dim));
        for i in 0..dim {
            let (lo, hi) = (stats.min[i], stats.max[i]);
            let r = (hi - lo).abs();
            low.push(lo - margin * r);
            high.push(hi + margin * r);
        }
        ActionBounds::new(low, high).map(Some)
    }
}

/// How a runtime chooses its action bounds.
#[derive(Clone, Debug, PartialEq)]
pub enum BoundsChoice {
    /// |z| ≤ `z_limit` in the policy's normalised space ([`ActionBounds::from_stats`]): the
    /// default of `serve`, `run`, the controller and library streamers.
    Stats {
        /// The normalised band's half-width.
        z_limit: f32,
    },
    /// The stats' recorded min/max widened by a margin ([`ActionBounds::from_min_max`]).
    MinMax {
        /// The allowed overshoot beyond min/max, as a fraction of max − min.
        margin: f32,
    },
    /// Finiteness only.
    Off,
    /// Exactly these.
    Fixed(ActionBounds),
}

impl Default for BoundsChoice {
    fn default() -> Self {
        BoundsChoice::Stats { z_limit: Z_LIMIT }
    }
}

impl BoundsChoice {
    /// `stats`, `minmax`, `none`, or a JSON file `{"low": [...], "high": [...]}` (the CLI's
    /// `--action-bounds`); `margin` applies to `minmax`.
    pub fn parse(s: &str, margin: f32) -> Result<BoundsChoice> {
        if !(margin.is_finite() && (0.0..=100.0).contains(&margin)) {
            return Err(Error::Config(format!(
                "--action-margin {margin} must be in [0, 100]"
            )));
        }
        Ok(match s {
            "stats" => BoundsChoice::default(),
            "minmax" => BoundsChoice::MinMax { margin },
            "none" => BoundsChoice::Off,
            path => BoundsChoice::Fixed(ActionBounds::from_json_file(path.as_ref())?),
        })
    }

    /// The bounds for a policy with these action stats.
    pub fn resolve(&self, stats: &NormStats, action_dim: usize) -> Result<Option<ActionBounds>> {
        match self {
            BoundsChoice::Stats { z_limit } => {
                ActionBounds::from_stats(stats, action_dim, *z_limit)
            }
            BoundsChoice::MinMax { margin } => {
                ActionBounds::from_min_max(stats, action_dim, *margin)
            }
            BoundsChoice::Off => Ok(None),
            BoundsChoice::Fixed(b) if b.dim() != action_dim => Err(Error::Config(format!(
                "action bounds have {} dims, the policy has {action_dim} action dims",
                b.dim()
            ))),
            BoundsChoice::Fixed(b) => Ok(Some(b.clone())),
        }
    }
}

/// What was wrong with a chunk: its first bad value.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionFault {
    /// Chunk row of the first bad value.
    pub row: usize,
    /// Its action dim.
    pub dim: usize,
    /// The value.
    pub value: f32,
    /// The bounds it left (`None`: it is NaN or infinite).
    pub bounds: Option<(f32, f32)>,
    /// Bad values in the chunk.
    pub count: usize,
}

impl fmt::Display for ActionFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "action row {}, dim {} is {}",
            self.row, self.dim, self.value
        )?;
        if let Some((l, h)) = self.bounds {
            write!(f, ", outside the action bounds [{l}, {h}]")?;
        }
        write!(f, " ({} bad value(s) in the chunk)", self.count)
    }
}

/// Checks a `[rows, action_dim]` chunk: every value finite and (with `bounds`) inside them.
pub fn check_chunk(
    actions: &[f32],
    action_dim: usize,
    bounds: Option<&ActionBounds>,
) -> Result<()> {
    match find_fault(actions, action_dim, bounds)? {
        None => Ok(()),
        Some(f) => Err(Error::UnsafeAction(f.to_string())),
    }
}

/// The first value of a `[rows, action_dim]` chunk that is NaN/Inf or (with `bounds`) outside
/// them, with the count of such values; `None` when the chunk is clean. What `predict` reports
/// without withholding.
pub fn find_fault(
    actions: &[f32],
    action_dim: usize,
    bounds: Option<&ActionBounds>,
) -> Result<Option<ActionFault>> {
    if action_dim == 0 || !actions.len().is_multiple_of(action_dim) {
        return Err(Error::UnsafeAction(format!(
            "a chunk of {} values is not whole rows of {action_dim} action dims",
            actions.len()
        )));
    }
    let bounds = bounds.filter(|b| b.dim() == action_dim);
    let mut first: Option<ActionFault> = None;
    let mut count = 0;
    for (j, &v) in actions.iter().enumerate() {
        let i = j % action_dim;
        let out = match bounds {
            _ if !v.is_finite() => Some(None),
            Some(b) if v < b.low[i] || v > b.high[i] => Some(Some((b.low[i], b.high[i]))),
            _ => None,
        };
        if let Some(bounds) = out {
            count += 1;
            first.get_or_insert(ActionFault {
                row: j / action_dim,
                dim: i,
                value: v,
                bounds,
                count: 0,
            });
        }
    }
    Ok(first.map(|mut f| {
        f.count = count;
        f
    }))
}
