//! The native Vulkan tick runner (not in the browser build: WebGPU has no Vulkan handles).

use super::expert::ExpertPass;
use super::ticks::{collect_wgpu, HostCost, TickArgs, TickRunner, Ticket};
use super::Buffers;
use crate::error::Result;
use crate::gpu::native::{Replay, ReplaySpec, TickInputs};
use crate::gpu::{Dispatch, Gpu};
use std::time::Duration;
use web_time::Instant;

/// The native Vulkan path: the pass recorded once per parity and noise source, replayed.
pub(crate) struct NativeTicks {
    replay: Replay,
}

impl NativeTicks {
    /// Records `pass` (the same dispatch lists [`ExpertPass::list`] gives the wgpu path).
    pub fn record(gpu: &Gpu, bufs: &Buffers, pass: &ExpertPass) -> Result<NativeTicks> {
        let list = |cur: usize, noise: bool| -> Vec<&Dispatch> { pass.list(cur, noise).collect() };
        let replay = Replay::new(
            gpu,
            &ReplaySpec {
                lists: [
                    [list(0, false), list(0, true)],
                    [list(1, false), list(1, true)],
                ],
                inputs: TickInputs {
                    levels: &bufs.levels.buffer,
                    state: &bufs.state.buffer,
                    noise: &bufs.noise.buffer,
                },
                popped: &bufs.popped.buffer,
                popped_bytes: bufs.popped.bytes(),
            },
        )?;
        Ok(NativeTicks { replay })
    }
}

impl TickRunner for NativeTicks {
    fn name(&self) -> &'static str {
        "vulkan-native"
    }

    fn submit(
        &mut self,
        gpu: &Gpu,
        _: &Buffers,
        _: &ExpertPass,
        parity: usize,
        a: &TickArgs,
    ) -> Result<(Ticket, HostCost)> {
        a.state.check()?;
        let started = Instant::now();
        let inputs = TickInputs {
            levels: Some(bytemuck::cast_slice(a.levels)),
            state: Some(bytemuck::bytes_of(a.state)),
            noise: a.noise.map(bytemuck::cast_slice),
        };
        self.replay
            .submit(gpu, parity, inputs, a.noise.is_some(), a.pop)?;
        // Nothing is encoded: the tick's host cost is the input copy and the submit.
        let cost = HostCost {
            encode: Duration::ZERO,
            encode_submit: started.elapsed(),
        };
        let t = Ticket {
            parity,
            submission: None,
            pops: a.pop,
        };
        Ok((t, cost))
    }

    fn collect(
        &mut self,
        gpu: &Gpu,
        bufs: &Buffers,
        t: Ticket,
        out: Option<&mut [f32]>,
    ) -> Result<()> {
        // A tick submitted through wgpu before this replay was recorded.
        if let Some(submission) = t.submission {
            return collect_wgpu(gpu, bufs, submission, t.parity, t.pops, out);
        }
        self.replay.wait(t.parity)?;
        if let (true, Some(out)) = (t.pops, out) {
            self.replay.read(t.parity, out)?;
        }
        Ok(())
    }
}
