//! The GPU step plan ("graph replay" in wgpu), split by phase: [`upload`] puts the weights on the
//! device once; [`prefill`] and [`expert`] record the forward pass ([`crate::model::forward`])
//! into dispatch lists once per prefix layout; [`ticks`] submits the expert pass every tick, by
//! wgpu re-encoding or native Vulkan replay. What changes per tick — the tokens' noise levels and
//! the flow step's state (mode, tick, valid slots) — goes into fixed buffers.
//!
//! The action buffer ping-pongs between two tensors (the flow step moves slots, so it cannot work
//! in place): the plan holds the expert input and flow dispatches for both directions and shares
//! everything in between. Dispatches depend on the prefix length P (attention extents,
//! positions), so they are rebuilt when an observation's P differs from the last one; the action
//! buffer survives that.

pub mod expert;
#[cfg(vulkan_replay)]
mod native_ticks;
pub mod prefill;
mod profiling;
pub(crate) mod recorder;
pub mod ticks;
pub mod upload;
pub mod vision;

pub use ticks::{HostCost, Ticket};
pub use upload::GpuModel;

use crate::error::{Error, Result};
use crate::gpu::{Gpu, Tensor};
use crate::kernels::flow::{FlowState, FlowStateBuffer};
use crate::model::schedule::{DecodeMode, Schedule};
use crate::model::time::TimeTables;
use crate::model::PrefixLayout;
use expert::ExpertPass;
#[cfg(vulkan_replay)]
use native_ticks::NativeTicks;
use prefill::Prefill;
use std::sync::Arc;
use std::time::Duration;
use ticks::{TickArgs, TickRunner, WgpuTicks};

/// Readback slots (ticks that may be in flight with a pending readback).
pub const RING: usize = 2;
// Readback slots are keyed by the ping-pong parity of the action buffer.
const _: () = assert!(
    RING == 2,
    "gpu::native::Replay assumes two slots, one per parity"
);

/// P-independent state of a decoder: the ping-pong action buffer, per-tick inputs, tables.
pub(crate) struct Buffers {
    pub schedule: Schedule,
    pub x: [Tensor; 2],
    pub popped: Tensor,
    pub levels: Tensor,
    pub delta: Tensor,
    pub noise: Tensor,
    pub state: FlowStateBuffer,
    /// Isolated decoders: the RTC guide (`[2, H, A]`: target, weights) the flow step binds;
    /// a step's state turns it on ([`crate::kernels::flow::FlowState::guided`]).
    pub guide: Option<Tensor>,
    pub norm_table: Option<Tensor>,
    pub action_time_bias: Option<Tensor>,
    pub site_stride: usize,
    /// Readback ring: tick k copies its popped chunk into slot k % RING, so the host can read
    /// tick k while tick k + 1 runs.
    pub staging: Vec<wgpu::Buffer>,
    in_use: [bool; RING],
}

/// A policy's decoder on the GPU: prefill + expert pass + flow step, replayed per tick.
pub struct GpuDecoder {
    gpu: Arc<Gpu>,
    model: Arc<GpuModel>,
    bufs: Buffers,
    prefill: Option<Prefill>,
    /// The vision tower (built at the first observation of a policy with cameras).
    vision: Option<vision::VisionEncoder>,
    pass: Option<ExpertPass>,
    runner: Box<dyn TickRunner>,
    /// Whether ticks may move to the native replay (off after a failed recording, or when
    /// forbidden).
    native_allowed: bool,
    cur: usize,
    /// Host cost of the last tick.
    pub last_host: HostCost,
    /// Wall time of the last observation's vision towers (all cameras) and of its VLM prefill.
    pub last_vision: Duration,
    /// See `last_vision`.
    pub last_prefill: Duration,
    /// The kernel variants the plan was recorded with (the device's tuning then; a later
    /// `set_tuning` changes only plans recorded after it).
    plan_tuning: Option<crate::gpu::Tuning>,
    /// With a suffix state token: `[state's level ; the tick's levels]`, reused every tick.
    suffix_levels: Vec<u32>,
}

impl GpuDecoder {
    /// A decoder in `mode` over `model`'s weights.
    pub fn new(gpu: &Arc<Gpu>, model: &Arc<GpuModel>, mode: DecodeMode) -> Result<GpuDecoder> {
        let cfg = &model.cfg;
        let a = cfg.max_action_dim;
        let schedule = Schedule::new(cfg, mode);
        let tables = TimeTables::new(cfg, &model.host, &schedule.t);
        let (tokens, n_slots) = (schedule.tokens, schedule.n_slots);
        let head = usize::from(cfg.suffix_state);
        let bytes = (schedule.slot_len(cfg) * 4) as u64;
        let staging = (0..RING)
            .map(|_| {
                gpu.device().create_buffer(&wgpu::BufferDescriptor {
                    label: Some("popped readback"),
                    size: bytes.max(16),
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                })
            })
            .collect();
        let n_levels = tables.t.len();
        let bufs = Buffers {
            x: [gpu.zeros(&[tokens, a])?, gpu.zeros(&[tokens, a])?],
            popped: gpu.zeros(&[tokens / n_slots, a])?,
            // A suffix state token's level comes first (`GpuDecoder::submit`).
            levels: gpu.upload_u32(&vec![0; head + tokens], &[head + tokens])?,
            delta: gpu.upload(&schedule.delta, &[n_slots])?,
            noise: gpu.zeros(&[tokens / n_slots, a])?,
            state: FlowStateBuffer::try_new(gpu, &FlowState::euler(0, 0, n_slots as u32))?,
            guide: (mode == DecodeMode::Isolated)
                .then(|| gpu.zeros(&[2, tokens, a]))
                .transpose()?,
            norm_table: (tables.site_stride > 0)
                .then(|| gpu.upload(&tables.norm, &[n_levels, tables.norm.len() / n_levels]))
                .transpose()?,
            action_time_bias: (!tables.action_time_bias.is_empty())
                .then(|| gpu.upload(&tables.action_time_bias, &[n_levels, cfg.expert.width]))
                .transpose()?,
            site_stride: tables.site_stride,
            schedule,
            staging,
            in_use: [false; RING],
        };
        Ok(GpuDecoder {
            gpu: Arc::clone(gpu),
            model: Arc::clone(model),
            bufs,
            prefill: None,
            vision: None,
            pass: None,
            runner: Box::new(WgpuTicks),
            native_allowed: true,
            cur: 0,
            last_host: HostCost::default(),
            last_vision: Duration::ZERO,
            last_prefill: Duration::ZERO,
            plan_tuning: None,
            suffix_levels: vec![0; head * (1 + tokens)],
        })
    }

    /// Runs the prefill for one observation (model-ready images, prompt ids, the normalised
    /// padded state); records the plan first when the prefix layout changed.
    pub fn observe(&mut self, images: &[Vec<f32>], tokens: &[u32], state: &[f32]) -> Result<()> {
        let (gpu, model) = (&*self.gpu, &*self.model);
        let cfg = &model.cfg;
        if let (Some(vc), Some(vw), None) = (&cfg.vision, &model.weights.vision, &self.vision) {
            self.vision = Some(vision::VisionEncoder::new(gpu, vc, vw)?);
        }
        let layout = PrefixLayout::new(cfg, images.len(), tokens.len());
        if self.prefill.as_ref().map(|pf| pf.layout) != Some(layout) {
            // A replay binds the old pass's buffers: back to wgpu (dropping it waits for its
            // ticks) until the next tick records the new pass.
            if self.runner.name() != "wgpu" {
                self.runner = Box::new(WgpuTicks);
            }
            self.plan_tuning = Some(gpu.tuning());
            let pf = Prefill::build(gpu, model, layout, self.vision.as_ref())?;
            self.pass = Some(ExpertPass::build(gpu, model, &self.bufs, &pf)?);
            self.prefill = Some(pf);
        }
        let pf = self.prefill.as_ref().expect("built above");
        let (v, p) = pf.run(gpu, model, self.vision.as_ref(), images, tokens, state)?;
        (self.last_vision, self.last_prefill) = (v, p);
        Ok(())
    }

    /// The kernel variants the current plan was recorded with (after the first observation).
    pub fn plan_tuning(&self) -> Option<crate::gpu::Tuning> {
        self.plan_tuning
    }

    /// Replaces the action buffer (`[tokens, max_action_dim]`).
    pub fn set_buffer(&mut self, data: &[f32]) -> Result<()> {
        self.gpu.write(&self.bufs.x[self.cur], data)
    }

    /// Writes the RTC guide ([`crate::model::rtc::Guide::packed`]) the isolated flow step
    /// binds; a streaming decoder has none.
    pub fn set_guide(&mut self, packed: &[f32]) -> Result<()> {
        match &self.bufs.guide {
            Some(g) => self.gpu.write(g, packed),
            None => Err(Error::Input(
                "RTC guides isolated decoding; this decoder streams".into(),
            )),
        }
    }

    /// The action buffer.
    pub fn read_buffer(&self) -> Result<Vec<f32>> {
        self.gpu.read(&self.bufs.x[self.cur])
    }

    /// Number of dispatches one tick encodes (a linear's `pack_x` counts as one).
    pub fn dispatches_per_tick(&self) -> usize {
        self.pass.as_ref().map_or(0, ExpertPass::dispatches)
    }

    /// One tick, synchronously: [`GpuDecoder::submit`] then [`GpuDecoder::collect`].
    pub fn tick(
        &mut self,
        levels: &[u32],
        state: &FlowState,
        noise: Option<&[f32]>,
        out: Option<&mut [f32]>,
    ) -> Result<()> {
        let t = self.submit(levels, state, noise, out.is_some())?;
        self.collect(t, out)
    }

    /// Writes the tick's levels and flow state and submits the pass once, without waiting. With
    /// `pop`, the popped chunk is copied into the next readback slot; at most [`RING`] such
    /// ticks may be outstanding.
    pub fn submit(
        &mut self,
        levels: &[u32],
        state: &FlowState,
        noise: Option<&[f32]>,
        pop: bool,
    ) -> Result<Ticket> {
        let Some(pass) = &self.pass else {
            return Err(Error::Input("step() before the first observe()".into()));
        };
        if levels.len() != self.bufs.schedule.tokens {
            return Err(Error::Input(format!(
                "{} token levels for {} tokens",
                levels.len(),
                self.bufs.schedule.tokens
            )));
        }
        let gpu = &*self.gpu;
        // The first tick after a pass is built records it for the native replay, where allowed.
        #[cfg(vulkan_replay)]
        if self.runner.name() == "wgpu" && self.native_allowed && gpu.native().is_some() {
            match NativeTicks::record(gpu, &self.bufs, pass) {
                Ok(r) => self.runner = Box::new(r),
                Err(e) => {
                    tracing::warn!("native Vulkan replay unavailable ({e}); using wgpu");
                    self.native_allowed = false;
                }
            }
        }
        // Tick k starts from x[k % 2] and pops into readback slot k % 2: one parity keys the
        // ping-pong buffer, the readback slot and (natively) the inputs and the fence.
        let parity = self.cur;
        if pop && self.bufs.in_use[parity] {
            return Err(Error::Input(format!(
                "more than {RING} ticks with an uncollected chunk"
            )));
        }
        let levels = if self.suffix_levels.is_empty() {
            levels
        } else {
            // The state token takes the first action token's level.
            self.suffix_levels[0] = levels[0];
            self.suffix_levels[1..].copy_from_slice(levels);
            &self.suffix_levels
        };
        let args = TickArgs {
            levels,
            state,
            noise,
            pop,
        };
        let (ticket, cost) = self.runner.submit(gpu, &self.bufs, pass, parity, &args)?;
        self.last_host = cost;
        self.cur = 1 - self.cur;
        if pop {
            self.bufs.in_use[parity] = true;
        }
        Ok(ticket)
    }

    /// Waits for `t` and, if it popped, reads its chunk (`[C · max_action_dim]`) into `out`.
    pub fn collect(&mut self, t: Ticket, out: Option<&mut [f32]>) -> Result<()> {
        let (parity, pops) = (t.parity, t.pops);
        self.runner.collect(&self.gpu, &self.bufs, t, out)?;
        if pops {
            self.bufs.in_use[parity] = false;
        }
        Ok(())
    }

    /// [`GpuDecoder::collect`], awaited (the browser's path; a natively replayed tick is
    /// collected as `collect` does).
    pub async fn collect_async(&mut self, t: Ticket, out: Option<&mut [f32]>) -> Result<()> {
        let (parity, pops) = (t.parity, t.pops);
        if self.runner.name() == "wgpu" {
            ticks::collect_wgpu_async(&self.gpu, &self.bufs, t, out).await?;
        } else {
            self.runner.collect(&self.gpu, &self.bufs, t, out)?;
        }
        if pops {
            self.bufs.in_use[parity] = false;
        }
        Ok(())
    }

    /// How ticks reach the GPU: `"vulkan-native"` (recorded once, replayed) or `"wgpu"`
    /// (re-encoded every tick). Native replay starts at the first tick on a Vulkan device.
    pub fn replay(&self) -> &'static str {
        self.runner.name()
    }

    /// Allows (the default) or forbids native replay; call between ticks. Forbidding it makes
    /// every later tick re-encode through wgpu (for comparison and for debugging).
    pub fn allow_native(&mut self, on: bool) {
        self.native_allowed = on;
        if !on && self.runner.name() != "wgpu" {
            self.runner = Box::new(WgpuTicks);
        }
    }

    /// Host cost of encoding one tick's pass alone, best of `reps` (encoded, never submitted):
    /// separates flashvla's + wgpu's encoding from the submit and from a CPU adapter's worker
    /// threads still winding down after the previous tick.
    pub fn measure_encode(&self, reps: usize) -> Result<Duration> {
        let pass = self
            .pass
            .as_ref()
            .ok_or_else(|| Error::Input("no plan built yet: observe() first".into()))?;
        let mut best = Duration::MAX;
        for _ in 0..reps.max(1) {
            let started = web_time::Instant::now();
            let cmd = pass.encoder(&self.gpu, self.cur, false).finish();
            best = best.min(started.elapsed());
            drop(cmd);
        }
        Ok(best)
    }
}
