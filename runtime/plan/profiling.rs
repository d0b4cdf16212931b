//! Per-dispatch profiles of the plan's passes ([`GpuDecoder::profile`]): the vision tower (one
//! camera), the prefill and a streaming tick, every GPU dispatch timed on its own and every pass
//! timed whole, in one run ([`crate::profile`] groups and prints them).
//!
//! Each pass's dispatches run in their recorded order, one warm-up and then the timed
//! repetitions, so they compute what the pass computes: afterwards the device holds the
//! observation's prefix K/V as [`GpuDecoder::observe`] left them, and the action buffer the tick
//! starts from is untouched (the tick writes the other ping-pong buffer, which the next real tick
//! overwrites). Nothing here runs on the tick path.

use super::GpuDecoder;
use crate::check::measure_roofline;
use crate::error::{Error, Result};
use crate::gpu::{Dispatch, Gpu, TimingMethod};
use crate::profile::{DispatchTime, PassProfile, Profile, ProfileOptions};
use std::sync::Arc;
use std::time::Duration;

fn median_ms(mut v: Vec<Duration>) -> f64 {
    v.sort();
    v.get(v.len() / 2)
        .map_or(f64::NAN, |d| d.as_secs_f64() * 1e3)
}

/// The GPU dispatches of `list`, each `pre` step on its own.
fn flat<'a>(list: impl Iterator<Item = &'a Dispatch>) -> Vec<&'a Dispatch> {
    list.flat_map(Dispatch::steps).collect()
}

/// Times every dispatch of `steps` on its own, then the whole list as one pass.
fn profile_pass(
    gpu: &Gpu,
    name: &'static str,
    steps: &[&Dispatch],
    opts: &ProfileOptions,
) -> Result<PassProfile> {
    let reps = opts.reps;
    let zero = || vec![Duration::ZERO];
    let (times, wall) = if opts.timed {
        (
            gpu.time_each(steps, reps)?,
            gpu.time_pass_wall(steps, reps)?,
        )
    } else {
        (steps.iter().map(|_| zero()).collect(), zero())
    };
    let dispatches = steps
        .iter()
        .zip(times)
        .map(|(d, t)| DispatchTime {
            family: d.family,
            stage: d.stage.to_string(),
            label: d.label.clone(),
            flops: d.flops,
            bytes: d.bytes,
            ms: median_ms(t),
        })
        .collect();
    Ok(PassProfile {
        name,
        dispatches,
        wall_ms: median_ms(wall),
    })
}

impl GpuDecoder {
    /// Observes (`images`, `tokens`, `state` as [`GpuDecoder::observe`] takes them), then profiles
    /// the vision tower on the first camera (policies with cameras), the prefill and one tick of
    /// the buffer as it stands. The decoder's state afterwards is what the observation alone
    /// leaves: the next tick computes what it would have without the profile.
    pub fn profile(
        &mut self,
        images: &[Vec<f32>],
        tokens: &[u32],
        state: &[f32],
        opts: &ProfileOptions,
    ) -> Result<Profile> {
        opts.check()?;
        if self.bufs.in_use.iter().any(|&u| u) {
            return Err(Error::Input(
                "profile() while a submitted tick's chunk is uncollected: collect it first".into(),
            ));
        }
        let gpu = Arc::clone(&self.gpu);
        let reps = opts.reps;
        // The peak first, the same probe (and statistic) as the kernel benchmark.
        let fma_gflops = opts
            .peak
            .then(|| measure_roofline(&gpu).map(|r| r.fma_gflops))
            .transpose()?;
        self.observe(images, tokens, state)?;
        let mut passes = Vec::new();
        if let (Some(enc), Some(image)) = (&self.vision, images.first()) {
            enc.write_image(&gpu, image)?;
            let list = flat(enc.list().iter());
            passes.push(profile_pass(&gpu, "vision", &list, opts)?);
        }
        let pf = self.prefill.as_ref().expect("observe() built the prefill");
        let list = flat(pf.dispatches());
        passes.push(profile_pass(&gpu, "prefill", &list, opts)?);
        if images.len() > 1 {
            // The tower's output held the first camera's tokens for every image gather above:
            // the observation's own prefill again.
            let vision = self.vision.as_ref();
            pf.run(&gpu, &self.model, vision, images, tokens, state)?;
        }
        let pass = self.pass.as_ref().expect("built with the prefill");
        let list = flat(pass.list(self.cur, false));
        passes.push(profile_pass(&gpu, "tick", &list, opts)?);
        let method = gpu.dispatch_timing();
        let empty_submit_ms = (opts.timed && method == TimingMethod::SplitSubmits)
            .then(|| gpu.time_empty_submit(reps).map(median_ms))
            .transpose()?;
        Ok(Profile {
            variants: self.plan_tuning.map(|t| t.describe()),
            adapter: gpu.describe(),
            method,
            reps,
            fma_gflops,
            empty_submit_ms,
            passes,
        })
    }

    /// GPU dispatches of one vision pass (one camera's tower and connector; 0 without cameras
    /// or before the first observation).
    pub fn dispatches_per_vision_pass(&self) -> usize {
        self.vision.as_ref().map_or(0, |v| v.dispatches())
    }

    /// GPU dispatches of the prefill, the towers aside: the prefix embedding, each camera's
    /// image-token gather, the VLM layers (0 before the first observation).
    pub fn dispatches_per_prefill(&self) -> usize {
        self.prefill
            .as_ref()
            .map_or(0, |p| p.dispatches().map(Dispatch::count).sum())
    }
}
