//! Per-dispatch profiles of the step plan's passes ([`crate::Streamer::profile`],
//! `flashvla bench --profile`): every GPU dispatch of a vision pass (one camera), a prefill and a
//! streaming tick timed on its own, grouped by kernel family and by layer, with each group's
//! share, GFLOP/s and fraction of the FMA probe's peak, and the gap between the sum of the
//! dispatches and the wall time of the whole pass, all measured in one run.
//!
//! How each dispatch is timed is the adapter's [`TimingMethod`]: GPU timestamps where a GPU grants
//! them, else one dispatch per submit (CPU adapters such as lavapipe, whose timestamps are host
//! time and unreliable), which adds one submit round trip to every dispatch: the profile reports
//! that round trip (an empty submit's), so a reader can tell a small kernel from the floor.

use crate::error::{Error, Result};
use crate::gpu::TimingMethod;
use serde::Serialize;
use std::fmt::Write as _;

/// What [`crate::Streamer::profile`] measures.
#[derive(Clone, Copy, Debug)]
pub struct ProfileOptions {
    /// Timed repetitions of every dispatch and of every whole pass (after one warm-up); each
    /// time reported is the median (1–1000).
    pub reps: usize,
    /// Measure the FMA probe's peak (the kernel benchmark's probe, `check::measure_roofline`)
    /// first, for the "% of peak" columns; a few seconds on a CPU adapter.
    pub peak: bool,
    /// Time the dispatches and passes; `false` lists them with their FLOP and byte counts only
    /// (every time 0), which needs one observation's work and no more (`bench --count`).
    pub timed: bool,
}

impl Default for ProfileOptions {
    fn default() -> Self {
        ProfileOptions {
            reps: 5,
            peak: true,
            timed: true,
        }
    }
}

impl ProfileOptions {
    /// Rejects a repetition count outside 1–1000.
    pub fn check(&self) -> Result<()> {
        if !(1..=1000).contains(&self.reps) {
            return Err(Error::Input(format!(
                "profile repetitions must be 1..=1000, got {}",
                self.reps
            )));
        }
        Ok(())
    }
}

/// One GPU dispatch of a profiled pass (a linear's `pack_x` is a dispatch of its own).
#[derive(Clone, Debug, Serialize)]
pub struct DispatchTime {
    /// Kernel family: `linear`, `linear/pack_x`, `attention`, `norm/rms`, `rope`, `flow`, ...
    pub family: &'static str,
    /// Where in the pass: `vision.3`, `prefix.embed`, `vlm.0`, `expert.in`, `expert.7`, `flow`.
    pub stage: String,
    /// The launcher's label (shapes, variant).
    pub label: String,
    /// FLOPs the launcher counts for it (0: a copy or layout change, no FLOP count).
    pub flops: f64,
    /// Bytes it must move at least (weights, inputs and outputs once), as the launcher counts.
    pub bytes: f64,
    /// Median time, milliseconds.
    pub ms: f64,
}

impl DispatchTime {
    /// `stage family`, the dispatch's stable name.
    pub fn name(&self) -> String {
        format!("{} {}", self.stage, self.family)
    }
}

/// One profiled pass.
#[derive(Clone, Debug, Serialize)]
pub struct PassProfile {
    /// `vision` (one camera's tower and connector), `prefill` (prefix embedding, image-token
    /// gathers, VLM layers) or `tick` (expert pass and flow step).
    pub name: &'static str,
    /// Every GPU dispatch of the pass, in order.
    pub dispatches: Vec<DispatchTime>,
    /// Median wall time of the whole pass in one compute pass and one submit (submit to the end
    /// of the wait), milliseconds, in the same run.
    pub wall_ms: f64,
}

/// A row of a grouped table.
#[derive(Clone, Debug, Serialize)]
pub struct Group {
    /// The family or the stage.
    pub name: String,
    /// Dispatches in the group.
    pub dispatches: usize,
    /// Their summed median times, milliseconds.
    pub ms: f64,
    /// Percent of the pass's summed dispatch time.
    pub share: f64,
    /// FLOPs over time; `None` when no dispatch of the group has a FLOP count.
    pub gflops: Option<f64>,
    /// `gflops` as a percent of the FMA probe's peak (when measured).
    pub peak_pct: Option<f64>,
}

impl PassProfile {
    /// FLOPs of the pass, as the launchers count them.
    pub fn flops(&self) -> f64 {
        self.dispatches.iter().map(|d| d.flops).sum()
    }

    /// Bytes the pass must move, as the launchers count them.
    pub fn bytes(&self) -> f64 {
        self.dispatches.iter().map(|d| d.bytes).sum()
    }

    /// Sum of the dispatches' median times, milliseconds.
    pub fn sum_ms(&self) -> f64 {
        self.dispatches.iter().map(|d| d.ms).sum()
    }

    /// Wall time of the whole pass minus the sum of its dispatches, milliseconds: positive when
    /// the pass costs more than its dispatches alone.
    pub fn gap_ms(&self) -> f64 {
        self.wall_ms - self.sum_ms()
    }

    /// Grouped by kernel family, largest time first.
    pub fn by_family(&self, peak_gflops: Option<f64>) -> Vec<Group> {
        let mut g = self.group(|d| d.family.to_string(), peak_gflops);
        g.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        g
    }

    /// Grouped by stage (layer), in pass order.
    pub fn by_stage(&self, peak_gflops: Option<f64>) -> Vec<Group> {
        self.group(|d| d.stage.clone(), peak_gflops)
    }

    /// Groups in order of first appearance.
    fn group(&self, key: impl Fn(&DispatchTime) -> String, peak: Option<f64>) -> Vec<Group> {
        let total = self.sum_ms();
        let mut rows: Vec<(String, usize, f64, f64)> = Vec::new();
        for d in &self.dispatches {
            let k = key(d);
            match rows.iter_mut().find(|r| r.0 == k) {
                Some(r) => {
                    r.1 += 1;
                    r.2 += d.ms;
                    r.3 += d.flops;
                }
                None => rows.push((k, 1, d.ms, d.flops)),
            }
        }
        rows.into_iter()
            .map(|(name, dispatches, ms, flops)| row(name, dispatches, ms, flops, total, peak))
            .collect()
    }

    /// The whole pass as one row.
    pub fn total(&self, peak_gflops: Option<f64>) -> Group {
        let flops = self.dispatches.iter().map(|d| d.flops).sum();
        let ms = self.sum_ms();
        row(
            "total".into(),
            self.dispatches.len(),
            ms,
            flops,
            ms,
            peak_gflops,
        )
    }
}

fn row(name: String, n: usize, ms: f64, flops: f64, total: f64, peak: Option<f64>) -> Group {
    let gflops = (flops > 0.0 && ms > 0.0).then(|| flops / (ms * 1e-3) / 1e9);
    Group {
        name,
        dispatches: n,
        ms,
        share: if total > 0.0 { 100.0 * ms / total } else { 0.0 },
        gflops,
        peak_pct: gflops.zip(peak).map(|(g, p)| 100.0 * g / p),
    }
}

/// A profile of one observation's vision pass and prefill and one streaming tick, measured in
/// one run.
#[derive(Clone, Debug, Serialize)]
pub struct Profile {
    /// The adapter, as [`crate::Gpu::describe`] names it.
    pub adapter: String,
    /// The kernel variants the profiled plan was recorded with ([`crate::gpu::Tuning::describe`]).
    pub variants: Option<String>,
    /// How each dispatch was timed.
    pub method: TimingMethod,
    /// Timed repetitions behind every median.
    pub reps: usize,
    /// The FMA probe's peak in this run (GFLOP/s), when measured.
    pub fma_gflops: Option<f64>,
    /// Median round trip of an empty submit (split submits only), milliseconds: part of every
    /// dispatch's time under that method.
    pub empty_submit_ms: Option<f64>,
    /// `vision` (policies with cameras), `prefill`, `tick`.
    pub passes: Vec<PassProfile>,
}

impl Profile {
    /// The pass named `name`.
    pub fn pass(&self, name: &str) -> Option<&PassProfile> {
        self.passes.iter().find(|p| p.name == name)
    }

    /// The profile as Markdown: a header (adapter, method, peak), then per pass its sum, wall
    /// time and gap, a table by kernel family and one by stage.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        let peak = self.fma_gflops;
        let _ = writeln!(s, "adapter: {}", self.adapter);
        if let Some(v) = &self.variants {
            let _ = writeln!(s, "kernel variants of the plan: {v}");
        }
        let _ = writeln!(
            s,
            "timing: {}; median of {} repetitions after a warm-up",
            self.method.describe(),
            self.reps
        );
        if let Some(e) = self.empty_submit_ms {
            let _ = writeln!(s, "empty submit round trip: {e:.3} ms");
        }
        match peak {
            Some(p) => {
                let _ = writeln!(s, "FMA probe peak (this run): {p:.1} GFLOP/s");
            }
            None => {
                let _ = writeln!(s, "FMA probe peak: not measured");
            }
        }
        for p in &self.passes {
            let (sum, wall) = (p.sum_ms(), p.wall_ms);
            let _ = writeln!(
                s,
                "\n#### {}: {} dispatches; sum of dispatches {sum:.3} ms, whole pass {wall:.3} ms \
                 (one submit); wall − sum {:+.3} ms, wall / sum {:.2}\n",
                p.name,
                p.dispatches.len(),
                p.gap_ms(),
                if sum > 0.0 { wall / sum } else { f64::NAN },
            );
            if let Some(e) = self.empty_submit_ms {
                let n = p.dispatches.len() as f64;
                let _ = writeln!(
                    s,
                    "sum less one empty submit round trip per dispatch: {:.3} ms\n",
                    sum - n * e
                );
            }
            table(&mut s, "family", &p.by_family(peak), &p.total(peak));
            s.push('\n');
            table(&mut s, "stage", &p.by_stage(peak), &p.total(peak));
        }
        let _ = writeln!(
            s,
            "\n–: no FLOP count (copies and layout changes: pack_x, im2col, pixel_shuffle)."
        );
        s
    }
}

fn table(s: &mut String, key: &str, rows: &[Group], total: &Group) {
    let _ = writeln!(
        s,
        "| {key} | dispatches | time (ms) | share | GFLOP/s | % FMA peak |"
    );
    let _ = writeln!(s, "|---|--:|--:|--:|--:|--:|");
    let fmt = |g: &Group, bold: bool| {
        let b = if bold { "**" } else { "" };
        format!(
            "| {b}{}{b} | {} | {:.3} | {:.1}% | {} | {} |",
            g.name,
            g.dispatches,
            g.ms,
            g.share,
            g.gflops.map_or("–".into(), |x| format!("{x:.2}")),
            g.peak_pct.map_or("–".into(), |x| format!("{x:.1}%")),
        )
    };
    for g in rows {
        let _ = writeln!(s, "{}", fmt(g, false));
    }
    let _ = writeln!(s, "{}", fmt(total, true));
}

#[cfg(test)]
mod tests {
    use super::*;

    fn d(family: &'static str, stage: &str, ms: f64, flops: f64) -> DispatchTime {
        DispatchTime {
            bytes: 0.0,
            family,
            stage: stage.into(),
            label: String::new(),
            flops,
            ms,
        }
    }

    #[test]
    fn groups_sum_to_the_pass_and_shares_to_100() {
        let p = PassProfile {
            name: "tick",
            dispatches: vec![
                d("linear", "expert.0", 2.0, 2e6),
                d("linear/pack_x", "expert.0", 1.0, 0.0),
                d("linear", "expert.1", 1.0, 1e6),
            ],
            wall_ms: 3.5,
        };
        let f = p.by_family(Some(10.0));
        assert_eq!(f[0].name, "linear");
        assert_eq!(f[0].dispatches, 2);
        assert!((f[0].gflops.unwrap() - 1.0).abs() < 1e-9);
        assert!((f[0].peak_pct.unwrap() - 10.0).abs() < 1e-9);
        assert!(f[1].gflops.is_none());
        let st = p.by_stage(None);
        assert_eq!(st.len(), 2);
        assert_eq!(st[0].name, "expert.0");
        let share: f64 = st.iter().map(|g| g.share).sum();
        assert!((share - 100.0).abs() < 1e-9);
        assert!((p.gap_ms() - -0.5).abs() < 1e-12);
        assert!(ProfileOptions {
            reps: 0,
            peak: false,
            timed: true
        }
        .check()
        .is_err());
    }
}
