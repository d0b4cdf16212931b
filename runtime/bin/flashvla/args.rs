//! Flag parsing shared by the subcommands: every numeric flag has a range.

use std::time::Duration;

pub fn count<const LO: usize, const HI: usize>(s: &str) -> Result<usize, String> {
    let n: usize = s
        .trim()
        .parse()
        .map_err(|e| format!("{s:?} is not a whole number: {e}"))?;
    if !(LO..=HI).contains(&n) {
        return Err(format!("{n} is outside {LO}..={HI}"));
    }
    Ok(n)
}

/// A finite number in `[lo, hi]`.
pub fn number(s: &str, lo: f64, hi: f64) -> Result<f64, String> {
    let x: f64 = s
        .trim()
        .parse()
        .map_err(|e| format!("{s:?} is not a number: {e}"))?;
    if !(x.is_finite() && (lo..=hi).contains(&x)) {
        return Err(format!("{x} is outside [{lo}, {hi}]"));
    }
    Ok(x)
}

pub fn hz(s: &str) -> Result<f64, String> {
    number(s, 0.01, 10_000.0)
}
pub fn latency_ms(s: &str) -> Result<f64, String> {
    number(s, 0.0, 60_000.0)
}
pub fn margin(s: &str) -> Result<f64, String> {
    number(s, 0.0, 100.0)
}
/// A timeout in seconds, at most a day.
pub fn seconds(s: &str) -> Result<Duration, String> {
    number(s, 0.001, 86_400.0).map(Duration::from_secs_f64)
}
/// An eviction age in seconds (0: any idle session may be evicted when full).
pub fn age(s: &str) -> Result<Duration, String> {
    number(s, 0.0, 86_400.0).map(Duration::from_secs_f64)
}

/// `--action-bounds` and `--action-margin`, shared by run, serve and predict.
#[derive(clap::Args, Clone)]
pub struct BoundsArgs {
    /// What every action chunk is checked against before it leaves: `stats` (the checkpoint's
    /// min/max widened by --action-margin, else ±20 σ of its normalisation), `none` (finiteness
    /// only), or a JSON file {"low": [...], "high": [...]}.
    #[arg(long, default_value = "stats")]
    action_bounds: String,
    /// With `--action-bounds stats`: allowed overshoot beyond min/max, as a fraction of max − min.
    #[arg(long, default_value_t = flashvla::guard::DEFAULT_MARGIN as f64, value_parser = margin)]
    action_margin: f64,
}

impl BoundsArgs {
    pub fn choice(&self) -> flashvla::Result<flashvla::guard::BoundsChoice> {
        flashvla::guard::BoundsChoice::parse(&self.action_bounds, self.action_margin as f32)
    }
}
