//! The adapter's practical peaks: the pure-FMA and copy probes, and the FMA probe paired with a
//! kernel for a fraction of the peak measured back to back.

use crate::error::{Error, Result};
use crate::gpu::{Dispatch, Gpu, Tensor};
use crate::kernels::roofline;
use std::time::Duration;

/// The adapter's measured peaks.
#[derive(Clone, Copy, Debug)]
pub struct Roofline {
    pub fma_gflops: f64,
    pub copy_gbs: f64,
}

/// Measures the pure-FMA and copy probes (median of 5 runs after a warm-up; the fastest FMA
/// variant).
pub fn measure_roofline(gpu: &Gpu) -> Result<Roofline> {
    let fma = FmaDispatches::new(gpu)?;
    let n = 16 << 20; // 64 MiB each way
    let a = gpu.zeros(&[n])?;
    let b = gpu.zeros(&[n])?;
    let cp = roofline::copy(gpu, &a, &b)?;
    // The median of 5 runs after a warm-up: the statistic the benchmarks report for kernels too,
    // so a kernel's fraction of the peak compares like with like on a noisy machine. Four
    // repetitions per run keep a wall-clock timer's submit overhead small.
    let median = |d: &Dispatch| -> Result<f64> {
        gpu.time(&[d], 1)?;
        let mut t: Vec<Duration> = (0..5).map(|_| gpu.time(&[d], 4)).collect::<Result<_>>()?;
        t.sort();
        Ok(t[2].as_secs_f64() / 4.0)
    };
    let mut fma_gflops = 0f64;
    for d in &fma.all {
        fma_gflops = fma_gflops.max(d.flops / median(d)? / 1e9);
    }
    Ok(Roofline {
        fma_gflops,
        copy_gbs: cp.bytes / median(&cp)? / 1e9,
    })
}

/// The FMA probe as a ready dispatch, for measuring a kernel's fraction of the peak in pairs:
/// probe, kernel, probe, kernel... each ratio from two timings a few milliseconds apart, so a
/// shared machine's slow spells fall on both sides of it (see the kernel benchmark).
pub struct FmaProbe {
    probes: FmaDispatches,
    best: usize,
}

/// The FMA probe in each of its loop shapes (`roofline::FMA_SHAPES`), about 1 GFLOP per run
/// whatever the shape, and the buffers they use.
struct FmaDispatches {
    all: Vec<Dispatch>,
    _bufs: [Tensor; 2],
}

impl FmaDispatches {
    fn new(gpu: &Gpu) -> Result<FmaDispatches> {
        let inv = 64 * 256;
        let src = gpu.upload(&[0.5, 0.25, 0.125, 0.0625], &[4])?;
        let dst = gpu.zeros(&[inv * 4])?;
        let all = roofline::FMA_SHAPES
            .into_iter()
            .map(|shape| {
                let iters =
                    ((1u64 << 30) as f64 / (inv as f64 * shape.flops_per_trip())).max(1.0) as u32;
                roofline::fma_peak(gpu, &src, &dst, inv, iters, shape)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(FmaDispatches {
            all,
            _bufs: [src, dst],
        })
    }
}

impl FmaProbe {
    /// The probe shape that ran fastest here (best of 3 after a warm-up).
    pub fn new(gpu: &Gpu) -> Result<FmaProbe> {
        let probes = FmaDispatches::new(gpu)?;
        let mut best: Option<(f64, usize)> = None;
        for (i, d) in probes.all.iter().enumerate() {
            gpu.time(&[d], 1)?;
            let t = (0..3)
                .map(|_| gpu.time(&[d], 1))
                .collect::<Result<Vec<_>>>()?
                .into_iter()
                .min()
                .unwrap_or_default();
            let rate = d.flops / t.as_secs_f64().max(1e-9);
            if best.is_none_or(|(r, _)| rate > r) {
                best = Some((rate, i));
            }
        }
        let (_, best) = best.ok_or_else(|| Error::Input("no FMA probe shape".into()))?;
        Ok(FmaProbe { probes, best })
    }

    /// The median over `pairs` of (kernel GFLOP/s ÷ probe GFLOP/s), each pair one probe run and
    /// the best of two runs of `kernel` (its warm-up included, like every other timing here).
    pub fn paired_fraction(
        &self,
        gpu: &Gpu,
        kernel: &[&Dispatch],
        flops: f64,
        pairs: usize,
    ) -> Result<f64> {
        gpu.time(kernel, 1)?;
        let mut r = Vec::with_capacity(pairs);
        for _ in 0..pairs.max(1) {
            let probe = &self.probes.all[self.best];
            let tp = gpu.time(&[probe], 1)?.as_secs_f64();
            let tk = gpu.time(kernel, 1)?.min(gpu.time(kernel, 1)?).as_secs_f64();
            r.push((flops / tk.max(1e-12)) / (probe.flops / tp.max(1e-12)));
        }
        r.sort_by(|a, b| a.total_cmp(b));
        Ok(r[r.len() / 2])
    }
}
