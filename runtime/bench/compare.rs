//! `flashvla bench --compare-tuning`: a bench preset's passes under the default kernel variants
//! and under the tuner's choice, in one run (the README's tuned-against-defaults table).

use super::{preset, preset_policy, presets, profile};
use crate::error::Result;
use crate::Profile;
use std::time::Duration;

/// One pass under the defaults and under the measured tuning ([`compare_tuning`]).
#[derive(Clone, Debug, serde::Serialize)]
pub struct TunedStage {
    /// `vision`, `prefill` or `tick`.
    pub pass: &'static str,
    /// Median wall time of the pass under [`crate::gpu::Tuning::defaults`], milliseconds.
    pub defaults_ms: f64,
    /// The same under the tuner's choice.
    pub tuned_ms: f64,
    /// `tuned_ms / defaults_ms`.
    pub ratio: f64,
}

/// What `flashvla bench --compare-tuning` reports.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TuningComparison {
    /// The adapter, as [`crate::Gpu::describe`] names it.
    pub adapter: String,
    /// The bench preset.
    pub preset: String,
    /// The device's defaults (with its knobs).
    pub defaults: crate::gpu::Tuning,
    /// What the tuner chose at the preset's shapes, and every candidate it measured.
    pub tune: crate::tune::Report,
    /// Each pass under both.
    pub stages: Vec<TunedStage>,
}

/// Builds preset `name` under the device's default tuning and profiles its passes, measures the
/// candidates at the preset's shapes within `budget`, rebuilds the preset under the result and
/// profiles it again, all in one run (policies are built, so plans take the tuning in force).
/// The defaults are timed both before and after the tuned policy, and the faster of the two
/// runs counts, so drift on a noisy machine does not flatter the tuner. The device is left with
/// the tuned choice.
pub fn compare_tuning(
    gpu: std::sync::Arc<crate::Gpu>,
    name: &str,
    budget: Duration,
    reps: usize,
    progress: &mut dyn FnMut(&str),
) -> Result<TuningComparison> {
    let Some(cfg) = preset(name) else {
        return Err(crate::Error::Input(format!(
            "unknown preset {name:?}; presets: {}",
            presets().join(", ")
        )));
    };
    let defaults = gpu.knobs_over(crate::gpu::Tuning::defaults(gpu.caps(), gpu.info().backend));
    let profile_under = |t: crate::gpu::Tuning| -> Result<Profile> {
        gpu.set_tuning(t);
        let policy = preset_policy(Some(gpu.clone()), name)?.expect("a known preset");
        profile(&policy, reps)
    };
    progress("profiling under the default variants");
    let before = profile_under(defaults)?;
    progress("measuring the candidates at the preset's shapes");
    gpu.set_tuning(defaults);
    let shapes = crate::tune::ShapeSet::of_config(name, &cfg);
    let report = crate::tune::measure(
        &gpu,
        &shapes,
        budget,
        &crate::tune::verify_against_twin,
        &mut |_, _| {},
    )?;
    let tuned = gpu.knobs_over(report.tuning);
    progress("profiling under the tuned variants");
    let after = profile_under(tuned)?;
    progress("profiling under the default variants again");
    let again = profile_under(defaults)?;
    gpu.set_tuning(tuned);
    let stages = after
        .passes
        .iter()
        .map(|p| {
            let wall = |prof: &Profile| prof.pass(p.name).map_or(f64::NAN, |q| q.wall_ms);
            let defaults_ms = wall(&before).min(wall(&again));
            TunedStage {
                pass: p.name,
                defaults_ms,
                tuned_ms: p.wall_ms,
                ratio: p.wall_ms / defaults_ms,
            }
        })
        .collect();
    Ok(TuningComparison {
        adapter: gpu.describe(),
        preset: name.to_string(),
        defaults,
        tune: report,
        stages,
    })
}

impl TuningComparison {
    /// The table the README carries.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "{} on {}\n\n| pass | defaults (ms) | tuned (ms) | tuned / defaults |\n|---|---:|---:|---:|\n",
            self.preset, self.adapter
        );
        for r in &self.stages {
            s += &format!(
                "| {} | {:.2} | {:.2} | {:.3} |\n",
                r.pass, r.defaults_ms, r.tuned_ms, r.ratio
            );
        }
        s += &format!(
            "\ndefaults: {}\ntuned:    {}\n",
            self.defaults.describe(),
            self.tune.tuning.describe()
        );
        s
    }
}
