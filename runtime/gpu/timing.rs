//! Kernel timing: GPU timestamps around one compute pass when the adapter has `TIMESTAMP_QUERY`
//! and is a GPU, wall clock around submit-and-wait otherwise.
//!
//! CPU adapters get the wall clock even when they offer timestamps: lavapipe's are host time
//! anyway, and on Mesa 22.3 they stop tracking compute once a pass has written a storage image
//! (linear's `pack_x`): every later pass read ~10 µs however long it ran.

use super::Dispatch;
use super::Gpu;
use crate::error::{Error, Result};
use std::time::{Duration, Instant};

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
