//! The last check before actions leave the runtime: every chunk that `predict`, `serve`, `run`,
//! the async controller or a library [`crate::Streamer`] hands out is finite and inside
//! the policy's action bounds, or it is an [`Error::UnsafeAction`] instead of numbers.
//!
//! Why here and not in the kernels: a NaN can come from anywhere (a finite state of 3e38, a weight
//! of 3e38, caller noise, a degenerate statistic), and the one place all of them pass is the
//! un-normalised chunk. Checking C × action_dim values on the host costs nanoseconds.
//!
//! Bounds are raw (un-normalised) units, per action dim. By default they come from the
//! checkpoint's statistics ([`ActionBounds::from_stats`]): the recorded min/max widened by a
//! margin where the stats carry them (LeRobot's do), else a wide band of the normalised range
//! (|z| ≤ [`Z_LIMIT`]) that no trained policy reaches and every absurd value leaves. They are
//! meant to catch absurd outputs, not to clip ordinary ones.

use crate::config::{NormMode, NormStats};
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::fmt;

/// The normalised band used when the stats hold no min/max: ±20 σ (mean/std) or ±10 ranges
/// beyond the quantiles.
pub const Z_LIMIT: f32 = 20.0;

/// The default margin beyond the stats' min/max, as a fraction of max − min.
pub const DEFAULT_MARGIN: f32 = 0.25;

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

    /// Bounds derived from the action statistics of `dim` features: `[min − m·r, max + m·r]`
    /// (r = max − min, m = `margin`) where the stats carry min/max, else the raw values of
    /// z = ±[`Z_LIMIT`]. `None` for identity normalisation without min/max: nothing says what
    /// the raw scale is, so only finiteness is checked.
    pub fn from_stats(stats: &NormStats, dim: usize, margin: f32) -> Option<ActionBounds> {
        let mut low = Vec::with_capacity(dim);
        let mut high = Vec::with_capacity(dim);
        let minmax = stats.min.len() == dim && stats.max.len() == dim;
        for i in 0..dim {
            let (l, h) = if minmax {
                let (lo, hi) = (stats.min[i], stats.max[i]);
                let r = (hi - lo).abs();
                (lo - margin * r, hi + margin * r)
            } else if stats.mode == NormMode::Identity {
                return None;
            } else {
                let (a, b) = (
                    stats.unnormalize(i, -Z_LIMIT),
                    stats.unnormalize(i, Z_LIMIT),
                );
                (a.min(b), a.max(b))
            };
            // Stats so large that the band overflows: no bound in that dim (finiteness still).
            low.push(if l.is_finite() { l } else { f32::MIN });
            high.push(if h.is_finite() { h } else { f32::MAX });
        }
        ActionBounds::new(low, high).ok()
    }
}

/// How a runtime chooses its action bounds.
#[derive(Clone, Debug, PartialEq)]
pub enum BoundsChoice {
    /// From the checkpoint's statistics ([`ActionBounds::from_stats`]) with this margin.
    Stats {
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
        BoundsChoice::Stats {
            margin: DEFAULT_MARGIN,
        }
    }
}

impl BoundsChoice {
    /// `stats`, `none`, or a JSON file `{"low": [...], "high": [...]}` (the CLI's
    /// `--action-bounds`); `margin` applies to `stats`.
    pub fn parse(s: &str, margin: f32) -> Result<BoundsChoice> {
        if !(margin.is_finite() && (0.0..=100.0).contains(&margin)) {
            return Err(Error::Config(format!(
                "--action-margin {margin} must be in [0, 100]"
            )));
        }
        Ok(match s {
            "stats" => BoundsChoice::Stats { margin },
            "none" => BoundsChoice::Off,
            path => BoundsChoice::Fixed(ActionBounds::from_json_file(path.as_ref())?),
        })
    }

    /// The bounds for a policy with these action stats.
    pub fn resolve(&self, stats: &NormStats, action_dim: usize) -> Result<Option<ActionBounds>> {
        match self {
            BoundsChoice::Stats { margin } => {
                Ok(ActionBounds::from_stats(stats, action_dim, *margin))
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
    match first {
        None => Ok(()),
        Some(mut f) => {
            f.count = count;
            Err(Error::UnsafeAction(f.to_string()))
        }
    }
}
