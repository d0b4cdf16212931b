//! Kernel timing: GPU timestamps around one compute pass when the adapter has `TIMESTAMP_QUERY`
//! and is a GPU, wall clock around submit-and-wait otherwise. Profiles time every dispatch of a
//! pass on its own the same way ([`TimingMethod`]): timestamps around each dispatch, or one
//! dispatch per submit.
//!
//! CPU adapters get the wall clock even when they offer timestamps: lavapipe's are host time
//! anyway, and on Mesa 22.3 they stop tracking compute once a pass has written a storage image
//! (linear's `pack_x`): every later pass read ~10 µs however long it ran.

use super::Dispatch;
use super::Gpu;
use crate::error::{Error, Result};
use std::time::Duration;
use web_time::Instant;

impl Gpu {
    /// Time for `reps` back-to-back repetitions of `dispatches`, all in one compute pass and one
    /// submit (so per-submit overhead is amortised; with timestamps it is excluded entirely).
    pub fn time(&self, dispatches: &[&Dispatch], reps: u64) -> Result<Duration> {
        if self.caps.timestamp && !self.caps.is_cpu {
            self.time_with_timestamps(dispatches, reps)
        } else {
            let t = Instant::now();
            self.run_repeated(dispatches, reps, None)?;
            Ok(t.elapsed())
        }
    }

    fn run_repeated(
        &self,
        dispatches: &[&Dispatch],
        reps: u64,
        timestamps: Option<(&wgpu::QuerySet, &wgpu::Buffer, &wgpu::Buffer)>,
    ) -> Result<()> {
        let idx = self.scoped("timing run", || {
            let mut enc = self
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
            {
                let tw = timestamps.map(|(qs, _, _)| wgpu::ComputePassTimestampWrites {
                    query_set: qs,
                    beginning_of_pass_write_index: Some(0),
                    end_of_pass_write_index: Some(1),
                });
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: None,
                    timestamp_writes: tw,
                });
                for _ in 0..reps {
                    for d in dispatches {
                        d.encode(&mut pass);
                    }
                }
            }
            if let Some((qs, resolve, readback)) = timestamps {
                enc.resolve_query_set(qs, 0..2, resolve, 0);
                enc.copy_buffer_to_buffer(resolve, 0, readback, 0, 16);
            }
            self.submit([enc.finish()])
        })?;
        self.wait(idx)
    }

    fn time_with_timestamps(&self, dispatches: &[&Dispatch], reps: u64) -> Result<Duration> {
        let qs = self.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("timing"),
            ty: wgpu::QueryType::Timestamp,
            count: 2,
        });
        let resolve = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamp resolve"),
            size: 16,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let readback = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("timestamp readback"),
            size: 16,
            usage: wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.run_repeated(dispatches, reps, Some((&qs, &resolve, &readback)))?;
        let raw = self.read_bytes(&readback)?;
        let t0 = u64::from_le_bytes(raw[0..8].try_into().unwrap());
        let t1 = u64::from_le_bytes(raw[8..16].try_into().unwrap());
        if t1 < t0 {
            return Err(Error::Gpu {
                context: "timing".into(),
                message: "timestamps went backwards".into(),
            });
        }
        let ns = (t1 - t0) as f64 * self.queue.get_timestamp_period() as f64;
        Ok(Duration::from_nanos(ns as u64))
    }
}

/// How a profile timed each dispatch ([`Gpu::dispatch_timing`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum TimingMethod {
    /// GPU timestamps written before and after each dispatch (one compute pass per dispatch,
    /// the whole pass in one submit): GPUs with `TIMESTAMP_QUERY`.
    Timestamps,
    /// One dispatch per submit, the wall clock around its submit and wait: CPU adapters (whose
    /// timestamps are host time, and unreliable on lavapipe) and adapters without timestamps.
    /// Each time includes one submit's round trip.
    SplitSubmits,
}

impl TimingMethod {
    /// A sentence for report headers.
    pub fn describe(self) -> &'static str {
        match self {
            TimingMethod::Timestamps => {
                "GPU timestamps around each dispatch (one compute pass per dispatch, one submit per repetition)"
            }
            TimingMethod::SplitSubmits => {
                "split submits (one dispatch per submit, wall clock around submit + wait; includes a submit round trip each)"
            }
        }
    }
}

/// Timestamp queries one set holds (wgpu's limit), two per dispatch.
const QUERIES: usize = wgpu::QUERY_SET_MAX_QUERIES as usize;

impl Gpu {
    /// How profiles time each dispatch on this adapter: timestamps on a GPU that grants them,
    /// split submits otherwise (the rule [`Gpu::time`] follows).
    pub fn dispatch_timing(&self) -> TimingMethod {
        if self.caps.timestamp && !self.caps.is_cpu {
            TimingMethod::Timestamps
        } else {
            TimingMethod::SplitSubmits
        }
    }

    /// Times each of `steps` on its own (each encoded without its `pre` step: pass
    /// [`Dispatch::steps`]), in order, one warm-up repetition then `reps` more: per step, its
    /// `reps` times. Running them in order computes what the pass computes, so the buffers hold
    /// the same values afterwards.
    pub(crate) fn time_each(&self, steps: &[&Dispatch], reps: usize) -> Result<Vec<Vec<Duration>>> {
        let mut out = vec![Vec::with_capacity(reps); steps.len()];
        for rep in 0..=reps {
            let times = match self.dispatch_timing() {
                TimingMethod::Timestamps => self.stamp_each(steps)?,
                TimingMethod::SplitSubmits => self.submit_each(steps)?,
            };
            if rep > 0 {
                for (o, t) in out.iter_mut().zip(times) {
                    o.push(t);
                }
            }
        }
        Ok(out)
    }

    /// One submit per step, each encoded beforehand: the wall clock around submit and wait.
    fn submit_each(&self, steps: &[&Dispatch]) -> Result<Vec<Duration>> {
        let cmds = self.scoped("profile", || {
            steps
                .iter()
                .map(|d| self.one_pass(&[*d]))
                .collect::<Vec<_>>()
        })?;
        self.flush_queued_writes();
        let mut t = Vec::with_capacity(steps.len());
        for cmd in cmds {
            let started = Instant::now();
            let idx = self.submit([cmd]);
            self.wait(idx)?;
            t.push(started.elapsed());
        }
        Ok(t)
    }

    /// Timestamps before and after each step, one compute pass per step; one submit per
    /// `QUERIES / 2` steps.
    fn stamp_each(&self, steps: &[&Dispatch]) -> Result<Vec<Duration>> {
        let period = self.queue.get_timestamp_period() as f64;
        let mut t = Vec::with_capacity(steps.len());
        for group in steps.chunks(QUERIES / 2) {
            let n = 2 * group.len();
            let qs = self.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("profile"),
                ty: wgpu::QueryType::Timestamp,
                count: n as u32,
            });
            let resolve = self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("profile resolve"),
                size: 8 * n as u64,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let idx = self.scoped("profile", || {
                let mut enc = self
                    .device
                    .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
                for (i, d) in group.iter().enumerate() {
                    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: None,
                        timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                            query_set: &qs,
                            beginning_of_pass_write_index: Some(2 * i as u32),
                            end_of_pass_write_index: Some(2 * i as u32 + 1),
                        }),
                    });
                    d.encode_alone(&mut pass);
                }
                enc.resolve_query_set(&qs, 0..n as u32, &resolve, 0);
                self.submit([enc.finish()])
            })?;
            self.wait(idx)?;
            let raw = self.read_bytes(&resolve)?;
            for pair in raw.chunks_exact(16) {
                let t0 = u64::from_le_bytes(pair[0..8].try_into().expect("8 bytes"));
                let t1 = u64::from_le_bytes(pair[8..16].try_into().expect("8 bytes"));
                let ns = t1.saturating_sub(t0) as f64 * period;
                t.push(Duration::from_nanos(ns as u64));
            }
        }
        Ok(t)
    }

    /// Wall time of `steps` in one compute pass and one submit (encoded beforehand), from the
    /// submit to the end of the wait: one warm-up, then `reps` times.
    pub(crate) fn time_pass_wall(&self, steps: &[&Dispatch], reps: usize) -> Result<Vec<Duration>> {
        self.time_submits(reps, || self.scoped("profile", || self.one_pass(steps)))
    }

    /// `steps` in one compute pass of a new command buffer, each without its `pre` step.
    fn one_pass(&self, steps: &[&Dispatch]) -> wgpu::CommandBuffer {
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
            for d in steps {
                d.encode_alone(&mut pass);
            }
        }
        enc.finish()
    }

    /// Round trip of an empty submission (submit, wait): the floor under every split-submit
    /// time. One warm-up, then `reps` times.
    pub(crate) fn time_empty_submit(&self, reps: usize) -> Result<Vec<Duration>> {
        self.time_submits(reps, || {
            Ok(self
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None })
                .finish())
        })
    }

    /// Wall time from submit to the end of the wait of the command buffer `record` makes: one
    /// warm-up, then `reps` timed.
    fn time_submits(
        &self,
        reps: usize,
        record: impl Fn() -> Result<wgpu::CommandBuffer>,
    ) -> Result<Vec<Duration>> {
        let mut out = Vec::with_capacity(reps);
        for rep in 0..=reps {
            let cmd = record()?;
            self.flush_queued_writes();
            let started = Instant::now();
            let idx = self.submit([cmd]);
            self.wait(idx)?;
            if rep > 0 {
                out.push(started.elapsed());
            }
        }
        Ok(out)
    }
}
