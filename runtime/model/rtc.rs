//! Real-Time Chunking (RTC) for isolated decoding, as LeRobot 0.6.1 implements it
//! (`lerobot/policies/rtc/modeling_rtc.py`, `RTCProcessor.denoise_step`).
//!
//! A new chunk is decoded while the robot still executes the previous one. RTC steers the new
//! chunk's first rows towards the previous chunk's *leftover* (the rows not yet executed when the
//! inference was launched), so the switch between chunks is smooth. At every Euler step, with
//! LeRobot's time `t` running 1 → 1/S and velocity `v`:
//!
//! ```text
//! x̂₁  = x − t·v                       (the step's estimate of the clean chunk)
//! err = (leftover − x̂₁) ⊙ W            (W: one prefix weight per row, broadcast over dims)
//! v′  = v − g(t)·err                   (g: the guidance weight, ≤ max_guidance_weight)
//! x  ← x − Δ·v′                        (Δ = 1/S)
//! ```
//!
//! **No gradient flows through the denoiser.** LeRobot writes the correction as
//! `torch.autograd.grad(x̂₁, x, err)`, but it computes `v` *before* `x.requires_grad_(True)`, so
//! `v` is a constant of that graph: ∂x̂₁/∂x is the identity and the "gradient" is `err` itself.
//! So the guidance is closed-form and cheap (one element-wise pass per step, fused into the flow
//! kernel: `shaders/flow.wgsl`), not the vector-Jacobian product through the expert that the RTC
//! paper's ΠGDM guidance describes. flashvla matches LeRobot's code, not the paper.
//!
//! The leftover is in the model's normalised action space, `[rows, action_dim]`; it is padded with
//! zeros to `[H, max_action_dim]` (LeRobot pads both ways), and the zero padding is guided too:
//! the padded action dims are pulled to 0 with the same weights. The guide for a step is built
//! once per decode ([`Guide`]); the per-step weight is [`guidance_weight`].

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// How the prefix weights fall from 1 to 0 over the execution horizon (LeRobot's
/// `RTCAttentionSchedule`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum PrefixSchedule {
    /// 1 for the first `inference_delay` rows, 0 after.
    Zeros,
    /// 1 up to the execution horizon, 0 after.
    Ones,
    /// 1 for the delayed rows, then linear down to 0 at the horizon (LeRobot's default).
    #[default]
    Linear,
    /// As `Linear`, each falling weight w taken to w·(eʷ − 1)/(e − 1).
    Exp,
}

impl PrefixSchedule {
    /// The name LeRobot's config uses (`LINEAR`, …), lower-cased.
    pub fn name(self) -> &'static str {
        match self {
            PrefixSchedule::Zeros => "zeros",
            PrefixSchedule::Ones => "ones",
            PrefixSchedule::Linear => "linear",
            PrefixSchedule::Exp => "exp",
        }
    }

    /// Parses [`PrefixSchedule::name`] (any case, so LeRobot's `LINEAR` too).
    pub fn parse(s: &str) -> Result<PrefixSchedule> {
        Ok(match s.to_ascii_lowercase().as_str() {
            "zeros" => PrefixSchedule::Zeros,
            "ones" => PrefixSchedule::Ones,
            "linear" => PrefixSchedule::Linear,
            "exp" => PrefixSchedule::Exp,
            _ => {
                return Err(Error::Input(format!(
                    "RTC prefix schedule `{s}` is not one of zeros, ones, linear, exp"
                )))
            }
        })
    }
}

/// RTC's fixed settings (LeRobot's `RTCConfig`; its defaults).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RtcConfig {
    /// How the prefix weights fall off.
    pub prefix_attention_schedule: PrefixSchedule,
    /// The largest guidance weight g(t) (LeRobot: 10).
    pub max_guidance_weight: f32,
    /// Rows of the new chunk guided towards the leftover, unless a request names its own
    /// (LeRobot: 10). Capped by the leftover's length.
    pub execution_horizon: usize,
}

impl Default for RtcConfig {
    fn default() -> Self {
        RtcConfig {
            prefix_attention_schedule: PrefixSchedule::Linear,
            max_guidance_weight: 10.0,
            execution_horizon: 10,
        }
    }
}

impl RtcConfig {
    /// Refuses a non-positive or non-finite guidance cap (LeRobot refuses ≤ 0 too).
    pub fn validate(&self) -> Result<()> {
        let g = self.max_guidance_weight;
        if !(g.is_finite() && g > 0.0) {
            return Err(Error::Input(format!(
                "RTC max_guidance_weight must be a positive number, got {g}"
            )));
        }
        Ok(())
    }
}

/// The previous chunk's rows not yet executed, `[rows, action_dim]` row-major.
#[derive(Clone, Copy, Debug)]
pub enum Leftover<'a> {
    /// As the policy returned them to the robot (un-normalised).
    Raw(&'a [f32]),
    /// In the model's normalised action space (LeRobot's `prev_chunk_left_over`).
    Normalized(&'a [f32]),
}

/// One decode's RTC inputs (LeRobot's `predict_action_chunk` keyword arguments).
#[derive(Clone, Copy, Debug)]
pub struct RtcRequest<'a> {
    /// The previous chunk's leftover.
    pub leftover: Leftover<'a>,
    /// d: rows the robot executes while this chunk is decoded (weights 1 for them).
    pub inference_delay: usize,
    /// This request's horizon, instead of [`RtcConfig::execution_horizon`].
    pub execution_horizon: Option<usize>,
}

/// LeRobot's `get_prefix_weights(start, end, total)`: one weight per chunk row.
pub fn prefix_weights(
    schedule: PrefixSchedule,
    start: usize,
    end: usize,
    total: usize,
) -> Vec<f32> {
    let start = start.min(end);
    let falling = |exp: bool| -> Vec<f32> {
        let mut w = linear_weights(start, end, total);
        if exp {
            let denom = (std::f64::consts::E - 1.0) as f32;
            for x in &mut w {
                *x *= x.exp_m1() / denom;
            }
        }
        // Trailing zeros to `total`, then leading ones: LeRobot's order, which decides the
        // length when `end > total`.
        w.extend(std::iter::repeat_n(0.0, total.saturating_sub(end)));
        let mut out = vec![1.0; start.min(total)];
        out.extend(w);
        out
    };
    match schedule {
        PrefixSchedule::Zeros => (0..total).map(|i| (i < start) as u8 as f32).collect(),
        PrefixSchedule::Ones => (0..total).map(|i| (i < end) as u8 as f32).collect(),
        PrefixSchedule::Linear => falling(false),
        PrefixSchedule::Exp => falling(true),
    }
}

/// `torch.linspace(1, 0, n + 2)[1:-1]` over the rows between `start` and `min(end, total)`, in
/// f32 as torch computes it (from both ends towards the middle).
fn linear_weights(start: usize, end: usize, total: usize) -> Vec<f32> {
    let n = total.min(end) as i64 - start as i64;
    if end <= start || n <= 0 {
        return Vec::new();
    }
    let steps = n as usize + 2;
    let step = (0.0f32 - 1.0) / (steps - 1) as f32;
    let half = steps / 2;
    (1..steps - 1)
        .map(|i| {
            if i < half {
                1.0 + step * i as f32
            } else {
                0.0 - step * (steps - 1 - i) as f32
            }
        })
        .collect()
}

/// LeRobot's time at Euler step `s` of `steps`: `1 + s·(−1/steps)` in f64 (Python floats).
pub fn step_time(s: usize, steps: usize) -> f64 {
    1.0 + s as f64 * (-1.0 / steps as f64)
}

/// g(t) at LeRobot time `time` (1 = pure noise): with τ = 1 − t, `min((1 − τ)/τ ·
/// ((1 − τ)² + τ²)/(1 − τ)², max)`, infinite values taken to `max`, in f32 as torch does.
pub fn guidance_weight(time: f64, max: f32) -> f32 {
    let tau = (1.0 - time) as f32;
    let one_minus = 1.0 - tau;
    let sq = one_minus * one_minus;
    let inv_r2 = (sq + tau * tau) / sq;
    let posinf = |x: f32| if x == f32::INFINITY { max } else { x };
    let c = posinf(one_minus / tau);
    posinf(c * inv_r2).min(max)
}

/// A decode's guidance target and weights, each `[H, max_action_dim]` (the padded leftover, and
/// each row's prefix weight broadcast over its dims), and the guidance cap.
#[derive(Clone, Debug, PartialEq)]
pub struct Guide {
    /// The leftover, normalised and zero-padded.
    pub target: Vec<f32>,
    /// Row r's prefix weight at every element of row r.
    pub weights: Vec<f32>,
    /// [`RtcConfig::max_guidance_weight`].
    pub max_guidance_weight: f32,
}

impl Guide {
    /// The guide for a chunk of `rows` × `max_action_dim` from a *normalised* leftover of
    /// `action_dim` columns. Errors name what is wrong: a ragged or over-long leftover, a
    /// non-finite value, a delay past the chunk.
    pub fn new(
        cfg: &RtcConfig,
        leftover: &[f32],
        action_dim: usize,
        inference_delay: usize,
        execution_horizon: Option<usize>,
        rows: usize,
        max_action_dim: usize,
    ) -> Result<Guide> {
        cfg.validate()?;
        if action_dim == 0 || !leftover.len().is_multiple_of(action_dim) {
            return Err(Error::Input(format!(
                "RTC leftover has {} values, not whole rows of action_dim {action_dim}",
                leftover.len()
            )));
        }
        let left_rows = leftover.len() / action_dim;
        if left_rows > rows {
            return Err(Error::Input(format!(
                "RTC leftover has {left_rows} rows, more than the chunk's {rows}"
            )));
        }
        if let Some(i) = leftover.iter().position(|v| !v.is_finite()) {
            return Err(Error::Input(format!(
                "RTC leftover[{i}] = {} is not finite",
                leftover[i]
            )));
        }
        if inference_delay > rows {
            return Err(Error::Input(format!(
                "RTC inference_delay {inference_delay} is past the chunk's {rows} rows"
            )));
        }
        // A horizon past the leftover has nothing to merge with (LeRobot caps it the same way).
        let horizon = execution_horizon
            .unwrap_or(cfg.execution_horizon)
            .min(left_rows);
        let w = prefix_weights(
            cfg.prefix_attention_schedule,
            inference_delay,
            horizon,
            rows,
        );
        debug_assert_eq!(w.len(), rows);
        let mut target = vec![0.0; rows * max_action_dim];
        for (r, row) in leftover.chunks(action_dim).enumerate() {
            target[r * max_action_dim..r * max_action_dim + action_dim].copy_from_slice(row);
        }
        let weights = w
            .iter()
            .flat_map(|&x| std::iter::repeat_n(x, max_action_dim))
            .collect();
        Ok(Guide {
            target,
            weights,
            max_guidance_weight: cfg.max_guidance_weight,
        })
    }

    /// `[2, H, max_action_dim]`: the target then the weights, as the flow kernel binds them.
    pub fn packed(&self) -> Vec<f32> {
        [self.target.as_slice(), self.weights.as_slice()].concat()
    }

    /// (time, g) for Euler step `s` of `steps`: the step's LeRobot time as f32 and its weight.
    pub fn step(&self, s: usize, steps: usize) -> (f32, f32) {
        let t = step_time(s, steps);
        (t as f32, guidance_weight(t, self.max_guidance_weight))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_follow_lerobot_schedules() {
        // Hand-evaluated from modeling_rtc.py: start = d = 2, end = horizon = 5, total = 8.
        assert_eq!(
            prefix_weights(PrefixSchedule::Zeros, 2, 5, 8),
            [1., 1., 0., 0., 0., 0., 0., 0.]
        );
        assert_eq!(
            prefix_weights(PrefixSchedule::Ones, 2, 5, 8),
            [1., 1., 1., 1., 1., 0., 0., 0.]
        );
        let lin = prefix_weights(PrefixSchedule::Linear, 2, 5, 8);
        let want = [1., 1., 0.75, 0.5, 0.25, 0., 0., 0.];
        assert!(
            lin.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-7),
            "{lin:?}"
        );
        let exp = prefix_weights(PrefixSchedule::Exp, 2, 5, 8);
        let e1 = std::f32::consts::E - 1.0;
        for (i, w) in [0.75f32, 0.5, 0.25].iter().enumerate() {
            assert!((exp[2 + i] - w * w.exp_m1() / e1).abs() < 1e-6);
        }
        // start ≥ end: ones for the delay, nothing falls.
        assert_eq!(
            prefix_weights(PrefixSchedule::Linear, 3, 3, 5),
            [1., 1., 1., 0., 0.]
        );
        // A horizon past the chunk: the weights still cover exactly the chunk.
        assert_eq!(prefix_weights(PrefixSchedule::Linear, 1, 9, 4).len(), 4);
    }

    #[test]
    fn guidance_weight_is_capped_and_follows_lerobot() {
        // t = 1: τ = 0, c = inf → the cap.
        assert_eq!(guidance_weight(1.0, 10.0), 10.0);
        // t = 0.9: c = 9, inv_r2 = (0.81 + 0.01)/0.81.
        let g = guidance_weight(step_time(1, 10), 10.0);
        assert!((g - 9.0 * 0.82 / 0.81).abs() < 1e-4, "{g}");
        // t = 0.5: c = 1, inv_r2 = 2, the smallest weight; it grows again towards t = 0
        // (t = 0.1: 0.82 / 0.09), where the cap takes over.
        assert!((guidance_weight(0.5, 10.0) - 2.0).abs() < 1e-6);
        assert!((guidance_weight(0.1, 10.0) - 0.82 / 0.09).abs() < 1e-4);
        assert_eq!(guidance_weight(0.01, 10.0), 10.0);
    }

    #[test]
    fn guide_pads_and_refuses_bad_leftovers() {
        let cfg = RtcConfig {
            execution_horizon: 3,
            ..RtcConfig::default()
        };
        let g = Guide::new(&cfg, &[1., 2., 3., 4.], 2, 1, None, 4, 3).unwrap();
        assert_eq!(g.target, [1., 2., 0., 3., 4., 0., 0., 0., 0., 0., 0., 0.]);
        // Horizon 3 capped to the leftover's 2 rows: [1, 0.5·…]: linspace over 1 row = 0.5.
        assert_eq!(&g.weights[..6], &[1., 1., 1., 0.5, 0.5, 0.5]);
        assert!(g.weights[6..].iter().all(|&w| w == 0.0));
        assert_eq!(g.packed().len(), 24);
        for (bad, dim, d, msg) in [
            (vec![1.0; 3], 2, 0, "whole rows"),
            (vec![1.0; 10], 2, 0, "more than the chunk"),
            (vec![f32::NAN, 0.0], 2, 0, "not finite"),
            (vec![0.0; 2], 2, 5, "past the chunk"),
        ] {
            let e = Guide::new(&cfg, &bad, dim, d, None, 4, 3).unwrap_err();
            assert!(e.to_string().contains(msg), "{e}");
        }
        let zero = RtcConfig {
            max_guidance_weight: 0.0,
            ..cfg
        };
        assert!(Guide::new(&zero, &[0.0; 2], 2, 0, None, 4, 3).is_err());
    }
}
