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
/// A tuning budget in seconds (0.1 s to an hour).
pub fn seconds_f64(s: &str) -> Result<f64, String> {
    number(s, 0.1, 3600.0)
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
    /// What every action chunk is checked against before it leaves: `stats` (|z| ≤ 20 in the
    /// policy's normalised space: 20 σ, or 9.5 ranges beyond its quantiles or min/max), `minmax`
    /// (the recorded min/max widened by --action-margin), `none` (finiteness only), or a JSON
    /// file {"low": [...], "high": [...]}. Default: `stats` for run and serve; `none` for
    /// predict, which returns what LeRobot returns and reports values outside `stats` instead.
    /// NaN and Inf are always withheld.
    #[arg(long)]
    action_bounds: Option<String>,
    /// With `--action-bounds minmax`: allowed overshoot beyond min/max, as a fraction of max − min.
    #[arg(long, default_value_t = flashvla::guard::DEFAULT_MARGIN as f64, value_parser = margin)]
    action_margin: f64,
}

impl BoundsArgs {
    /// The choice, `default` where no `--action-bounds` was given.
    pub fn choice_or(
        &self,
        default: flashvla::guard::BoundsChoice,
    ) -> flashvla::Result<flashvla::guard::BoundsChoice> {
        match &self.action_bounds {
            Some(s) => flashvla::guard::BoundsChoice::parse(s, self.action_margin as f32),
            None => Ok(default),
        }
    }

    /// The choice for run and serve (default `stats`).
    pub fn choice(&self) -> flashvla::Result<flashvla::guard::BoundsChoice> {
        self.choice_or(flashvla::guard::BoundsChoice::default())
    }
}
