//! Tick runners: how a recorded `ExpertPass` reaches the GPU every tick. One interface, two
//! implementations: `WgpuTicks` re-encodes the pass through wgpu every tick (every backend);
//! `NativeTicks` records it once into Vulkan command buffers and replays them
//! (`gpu::native`: no host allocation, no per-dispatch host work; `native_ticks.rs`, native
//! targets only).

use super::expert::ExpertPass;
use super::Buffers;
use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::kernels::flow::FlowState;
use std::time::Duration;
use web_time::Instant;

/// A submitted tick whose popped chunk (if any) has not been read yet.
#[must_use = "collect the tick to read its chunk and free its readback slot"]
pub struct Ticket {
    pub(crate) parity: usize,
    /// The wgpu submission, or `None` for a natively replayed tick (its parity names its fence).
    pub(super) submission: Option<wgpu::SubmissionIndex>,
    pub(crate) pops: bool,
}

/// What one tick writes: each token's noise level, the flow state, optional caller noise.
pub(crate) struct TickArgs<'a> {
    pub levels: &'a [u32],
    pub state: &'a FlowState,
    pub noise: Option<&'a [f32]>,
    pub pop: bool,
}

/// Host time of a tick's encoding alone, and of encoding + submit.
#[derive(Clone, Copy, Debug, Default)]
pub struct HostCost {
    /// Encoding the pass (zero for a replayed tick: nothing is encoded).
    pub encode: Duration,
    /// Encoding + submitting it (for a replay: the input copy and the submit).
    pub encode_submit: Duration,
}

/// Submits recorded passes and collects their chunks.
pub(crate) trait TickRunner: Send {
    /// `"wgpu"` or `"vulkan-native"`.
    fn name(&self) -> &'static str;
    /// Writes the tick's inputs and submits the pass for the buffer in x[`parity`].
    fn submit(
        &mut self,
        gpu: &Gpu,
        bufs: &Buffers,
        pass: &ExpertPass,
        parity: usize,
        a: &TickArgs,
    ) -> Result<(Ticket, HostCost)>;
    /// Waits for `t` and, if it popped, copies its chunk (`[C · max_action_dim]`) into `out`.
    fn collect(
        &mut self,
        gpu: &Gpu,
        bufs: &Buffers,
        t: Ticket,
        out: Option<&mut [f32]>,
    ) -> Result<()>;
}

/// The wgpu path: the pass re-encoded every tick.
#[derive(Default)]
pub(crate) struct WgpuTicks;

impl TickRunner for WgpuTicks {
    fn name(&self) -> &'static str {
        "wgpu"
    }

    fn submit(
        &mut self,
        gpu: &Gpu,
        bufs: &Buffers,
        pass: &ExpertPass,
        parity: usize,
        a: &TickArgs,
    ) -> Result<(Ticket, HostCost)> {
        gpu.write_buffer(&bufs.levels.buffer, 0, bytemuck::cast_slice(a.levels));
        bufs.state.write(gpu, a.state)?;
        if let Some(n) = a.noise {
            gpu.write_buffer(&bufs.noise.buffer, 0, bytemuck::cast_slice(n));
        }
        let bytes = bufs.popped.bytes();
        let staging = &bufs.staging[parity];
        let (idx, cost) = gpu.scoped("tick", || {
            let started = Instant::now();
            let mut enc = pass.encoder(gpu, parity, a.noise.is_some());
            if a.pop {
                enc.copy_buffer_to_buffer(&bufs.popped.buffer, 0, staging, 0, bytes);
            }
            let cmd = enc.finish();
            let encode = started.elapsed();
            let idx = gpu.submit([cmd]);
            let encode_submit = started.elapsed();
            (
                idx,
                HostCost {
                    encode,
                    encode_submit,
                },
            )
        })?;
        let t = Ticket {
            parity,
            submission: Some(idx),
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
        let Some(submission) = t.submission else {
            return Err(Error::Input(
                "a tick was collected after observe() rebuilt the plan".into(),
            ));
        };
        collect_wgpu(gpu, bufs, submission, t.parity, t.pops, out)
    }
}

/// Waits for a wgpu-submitted tick and maps its readback slot (blocking: native targets).
pub(super) fn collect_wgpu(
    gpu: &Gpu,
    bufs: &Buffers,
    submission: wgpu::SubmissionIndex,
    parity: usize,
    pops: bool,
    out: Option<&mut [f32]>,
) -> Result<()> {
    gpu.wait(submission.clone())?;
    let (true, Some(out)) = (pops, out) else {
        return Ok(());
    };
    let staging = &bufs.staging[parity];
    gpu.map_read_blocking(staging.slice(..bufs.popped.bytes()), submission)?;
    copy_out(bufs, parity, out)
}

/// [`collect_wgpu`] awaited: the browser's tick, whose chunk arrives with the mapping's promise.
pub(crate) async fn collect_wgpu_async(
    gpu: &Gpu,
    bufs: &Buffers,
    t: Ticket,
    out: Option<&mut [f32]>,
) -> Result<()> {
    let Some(submission) = t.submission else {
        return Err(Error::Input(
            "an awaited collect of a natively replayed tick; collect it with collect()".into(),
        ));
    };
    let (true, Some(out)) = (t.pops, out) else {
        gpu.take_deferred_error()?;
        return Ok(());
    };
    let staging = &bufs.staging[t.parity];
    gpu.map_read(staging.slice(..bufs.popped.bytes()), submission)
        .await?;
    copy_out(bufs, t.parity, out)
}

/// Copies the mapped readback slot `parity` into `out` and unmaps it.
fn copy_out(bufs: &Buffers, parity: usize, out: &mut [f32]) -> Result<()> {
    let staging = &bufs.staging[parity];
    {
        let view = staging
            .slice(..bufs.popped.bytes())
            .get_mapped_range()
            .map_err(|e| Error::Gpu {
                context: "readback".into(),
                message: format!("{e:?}"),
            })?;
        out.copy_from_slice(bytemuck::cast_slice(&view));
    }
    staging.unmap();
    Ok(())
}
