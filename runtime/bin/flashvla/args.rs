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

/// `--rtc` and its settings (LeRobot's `RTCConfig`), shared by run and serve.
#[derive(clap::Args, Clone)]
pub struct RtcArgs {
    /// Real-Time Chunking (LeRobot 0.6.1's) for isolated decoding: a request carrying the last
    /// chunk's un-executed rows (`prev_chunk_left_over`, with `inference_delay`) gets a chunk
    /// guided towards them. With `run --async`, the controller sends them itself.
    #[arg(long)]
    rtc: bool,
    /// With --rtc: how the prefix weights fall from 1 to 0 over the execution horizon.
    #[arg(long, value_enum, default_value_t = flashvla::model::rtc::PrefixSchedule::Linear)]
    rtc_schedule: flashvla::model::rtc::PrefixSchedule,
    /// With --rtc: the largest guidance weight.
    #[arg(long, default_value_t = 10.0, value_parser = guidance)]
    rtc_max_guidance_weight: f64,
    /// With --rtc: rows guided towards the leftover (a request may name its own).
    #[arg(long, default_value_t = 10, value_parser = count::<0, 1024>)]
    rtc_execution_horizon: usize,
}

fn guidance(s: &str) -> Result<f64, String> {
    let g: f64 = s.parse().map_err(|_| format!("`{s}` is not a number"))?;
    if g.is_finite() && g > 0.0 && g <= 1e6 {
        Ok(g)
    } else {
        Err(format!("{g} is not a guidance weight in (0, 1e6]"))
    }
}

impl RtcArgs {
    /// The RTC settings, or `None` without `--rtc`.
    pub fn config(&self) -> Option<flashvla::model::rtc::RtcConfig> {
        self.rtc.then_some(flashvla::model::rtc::RtcConfig {
            prefix_attention_schedule: self.rtc_schedule,
            max_guidance_weight: self.rtc_max_guidance_weight as f32,
            execution_horizon: self.rtc_execution_horizon,
        })
    }
}
