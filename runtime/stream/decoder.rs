//! What runs a policy's passes, behind one trait: [`Decoder`], implemented by the replayed GPU
//! plan ([`GpuDecoder`]) and by the kernels' CPU twins ([`CpuDecoder`]). A decoder is built
//! from the policy's engine ([`Engine::decoder`]) and owns what it runs on (the GPU plan, or a
//! share of the CPU twins' weights), so a stream or an isolated decoder never has to match its
//! own state against the policy's engine: a CPU stream over GPU weights cannot be built.

use super::Engine;
use crate::config::PolicyConfig;
use crate::error::{Error, Result};
use crate::kernels::attention::SuffixKeys;
use crate::kernels::flow::{flow_step_ref, FlowMode, FlowState, Noise};
use crate::model::reference::{Oracle, PrefixCache, SuffixSpec};
use crate::model::rtc::Guide;
use crate::model::schedule::{DecodeMode, Schedule};
use crate::model::time::TimeTables;
use crate::model::{prepare_state, Observation};
use crate::plan::{GpuDecoder, Ticket};
use crate::profile::{Profile, ProfileOptions};
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

/// An awaited collect (the browser's path): boxed once per `step_async`, which allocates its
/// chunk anyway; the allocation-free tick path is the blocking `submit` / `collect`.
#[cfg(not(target_arch = "wasm32"))]
pub(crate) type Collecting<'a> = Pin<Box<dyn Future<Output = Result<()>> + Send + 'a>>;
/// An awaited collect (the browser's path; wgpu's futures there are not `Send`).
#[cfg(target_arch = "wasm32")]
pub(crate) type Collecting<'a> = Pin<Box<dyn Future<Output = Result<()>> + 'a>>;

/// A submitted streaming tick as the decoder left it.
pub(crate) struct Submitted {
    /// GPU: the pass in flight, collected by [`Decoder::collect`].
    pub ticket: Option<Ticket>,
    /// CPU twins: the popped chunk, computed at submit.
    pub popped: Option<Vec<f32>>,
}

/// The passes a stream or an isolated decoder runs, on whichever kernels the policy has.
/// The GPU-only inspection methods default to "nothing to report" for the CPU twins.
pub(crate) trait Decoder: Send {
    /// Replaces the action buffer (`[tokens, max_action_dim]`, normalised).
    fn set_buffer(&mut self, x: &[f32]) -> Result<()>;

    /// The action buffer.
    fn read_buffer(&self) -> Result<Vec<f32>>;

    /// Encodes an observation (vision towers, VLM prefill); later passes attend to it.
    fn observe(&mut self, images: &[Vec<f32>], tokens: &[u32], state: &[f32]) -> Result<()>;

    /// Isolated decoding: `steps` Euler steps over the buffer's `rows` tokens, t = 1, 1 − 1/S,
    /// …, 1/S, each guided towards `guide` (RTC) when one is given.
    fn euler_steps(
        &mut self,
        rows: usize,
        steps: usize,
        seed: u64,
        guide: Option<&Guide>,
    ) -> Result<()>;

    /// One streaming tick: an expert pass over the buffer at `levels` and a flow step; `pop`
    /// pops slot 0 as the tick's chunk.
    fn submit(
        &mut self,
        levels: &[u32],
        state: &FlowState,
        noise: Option<&[f32]>,
        pop: bool,
    ) -> Result<Submitted>;

    /// Waits for a submitted GPU tick and reads its chunk (`[C · max_action_dim]`) into `out`.
    fn collect(&mut self, ticket: Ticket, out: Option<&mut [f32]>) -> Result<()>;

    /// [`Decoder::collect`], awaited.
    fn collect_async<'a>(
        &'a mut self,
        ticket: Ticket,
        out: Option<&'a mut [f32]>,
    ) -> Collecting<'a>;

    /// Host time of the last tick's encoding, and of encoding + submitting it.
    fn last_encode_submit(&self) -> Option<(Duration, Duration)> {
        None
    }

    /// Wall time of the last observation's vision towers and of its prefill.
    fn last_observe_phases(&self) -> Option<(Duration, Duration)> {
        None
    }

    /// Best-of-`reps` host time to encode one tick without submitting it.
    fn measure_encode(&self, _reps: usize) -> Result<Option<Duration>> {
        Ok(None)
    }

    /// How ticks reach the GPU (`"vulkan-native"` or `"wgpu"`).
    fn replay(&self) -> Option<&'static str> {
        None
    }

    /// Allows or forbids native Vulkan replay.
    fn allow_native(&mut self, _on: bool) {}

    /// Dispatches one tick encodes.
    fn dispatches_per_tick(&self) -> usize {
        0
    }

    /// Dispatches of one camera's vision tower and connector.
    fn dispatches_per_vision_pass(&self) -> usize {
        0
    }

    /// Dispatches of an observation's prefill, the towers aside.
    fn dispatches_per_prefill(&self) -> usize {
        0
    }

    /// Observes `obs` and times every dispatch of a vision pass, the prefill and one tick.
    fn profile(
        &mut self,
        _cfg: &PolicyConfig,
        _obs: &Observation,
        _opts: &ProfileOptions,
    ) -> Result<Profile> {
        Err(Error::Input(
            "profile() times GPU dispatches, and this policy runs on the CPU twins: load it on a GPU".into(),
        ))
    }
}

impl Engine {
    /// A decoder over this engine's weights for `mode`.
    pub(crate) fn decoder(&self, cfg: &PolicyConfig, mode: DecodeMode) -> Result<Box<dyn Decoder>> {
        Ok(match self {
            Engine::Gpu { gpu, model } => Box::new(GpuDecoder::new(gpu, model, mode)?),
            Engine::Cpu(oracle) => Box::new(CpuDecoder::new(Arc::clone(oracle), cfg, mode)),
        })
    }
}

impl Decoder for GpuDecoder {
    fn set_buffer(&mut self, x: &[f32]) -> Result<()> {
        GpuDecoder::set_buffer(self, x)
    }

    fn read_buffer(&self) -> Result<Vec<f32>> {
        GpuDecoder::read_buffer(self)
    }

    fn observe(&mut self, images: &[Vec<f32>], tokens: &[u32], state: &[f32]) -> Result<()> {
        GpuDecoder::observe(self, images, tokens, state)
    }

    fn euler_steps(
        &mut self,
        rows: usize,
        steps: usize,
        seed: u64,
        guide: Option<&Guide>,
    ) -> Result<()> {
        if let Some(g) = guide {
            self.set_guide(&g.packed())?;
        }
        let levels: Vec<Vec<u32>> = (0..steps).map(|s| vec![s as u32; rows]).collect();
        for (s, lv) in levels.iter().enumerate() {
            self.tick(lv, &euler_state(seed, s, steps, guide), None, None)?;
        }
        Ok(())
    }

    fn submit(
        &mut self,
        levels: &[u32],
        state: &FlowState,
        noise: Option<&[f32]>,
        pop: bool,
    ) -> Result<Submitted> {
        Ok(Submitted {
            ticket: Some(GpuDecoder::submit(self, levels, state, noise, pop)?),
            popped: None,
        })
    }

    fn collect(&mut self, ticket: Ticket, out: Option<&mut [f32]>) -> Result<()> {
        GpuDecoder::collect(self, ticket, out)
    }

    fn collect_async<'a>(
        &'a mut self,
        ticket: Ticket,
        out: Option<&'a mut [f32]>,
    ) -> Collecting<'a> {
        Box::pin(GpuDecoder::collect_async(self, ticket, out))
    }

    fn last_encode_submit(&self) -> Option<(Duration, Duration)> {
        Some((self.last_host.encode, self.last_host.encode_submit))
    }

    fn last_observe_phases(&self) -> Option<(Duration, Duration)> {
        Some((self.last_vision, self.last_prefill))
    }

    fn measure_encode(&self, reps: usize) -> Result<Option<Duration>> {
        GpuDecoder::measure_encode(self, reps).map(Some)
    }

    fn replay(&self) -> Option<&'static str> {
        Some(GpuDecoder::replay(self))
    }

    fn allow_native(&mut self, on: bool) {
        GpuDecoder::allow_native(self, on)
    }

    fn dispatches_per_tick(&self) -> usize {
        GpuDecoder::dispatches_per_tick(self)
    }

    fn dispatches_per_vision_pass(&self) -> usize {
        GpuDecoder::dispatches_per_vision_pass(self)
    }

    fn dispatches_per_prefill(&self) -> usize {
        GpuDecoder::dispatches_per_prefill(self)
    }

    fn profile(
        &mut self,
        cfg: &PolicyConfig,
        obs: &Observation,
        opts: &ProfileOptions,
    ) -> Result<Profile> {
        let state = prepare_state(cfg, obs)?;
        GpuDecoder::profile(self, &obs.images, &obs.tokens, &state, opts)
    }
}

/// Isolated Euler step `s` of `steps`: its flow state, guided (RTC) at LeRobot's time for the
/// step when a guide is given.
fn euler_state(seed: u64, s: usize, steps: usize, guide: Option<&Guide>) -> FlowState {
    let state = FlowState::euler(seed, s as u32 + 1, 1);
    match guide {
        Some(g) => {
            let (t, w) = g.step(s, steps);
            state.guided(t, w)
        }
        None => state,
    }
}

/// The kernels' CPU twins (slow, exact: the GPU path's oracle) running one decode mode.
pub(crate) struct CpuDecoder {
    oracle: Arc<Oracle>,
    schedule: Schedule,
    tables: TimeTables,
    /// Streaming: the buffer's slots and rows per slot, and the expert's suffix keys.
    slots: usize,
    block_len: usize,
    suffix_keys: SuffixKeys,
    buffer: Vec<f32>,
    prefix: Option<PrefixCache>,
}

impl CpuDecoder {
    fn new(oracle: Arc<Oracle>, cfg: &PolicyConfig, mode: DecodeMode) -> CpuDecoder {
        let schedule = Schedule::new(cfg, mode);
        let tables = oracle.time_tables(&schedule.t);
        CpuDecoder {
            oracle,
            tables,
            slots: cfg.stream.num_slots,
            block_len: cfg.stream.chunk_size,
            suffix_keys: cfg.stream.suffix_keys(),
            schedule,
            buffer: Vec::new(),
            prefix: None,
        }
    }
}

fn observed(prefix: &Option<PrefixCache>) -> Result<&PrefixCache> {
    prefix
        .as_ref()
        .ok_or_else(|| Error::Input("step() before the first observe()".into()))
}

/// A ticket only the GPU plan issues, handed to a CPU-twin decoder (another stream's tick).
fn foreign_ticket() -> Error {
    Error::Input("this tick was submitted to a GPU stream; collect it there".into())
}

impl Decoder for CpuDecoder {
    fn set_buffer(&mut self, x: &[f32]) -> Result<()> {
        self.buffer = x.to_vec();
        Ok(())
    }

    fn read_buffer(&self) -> Result<Vec<f32>> {
        Ok(self.buffer.clone())
    }

    fn observe(&mut self, images: &[Vec<f32>], tokens: &[u32], state: &[f32]) -> Result<()> {
        self.prefix = Some(self.oracle.prefill(images, tokens, state)?);
        Ok(())
    }

    fn euler_steps(
        &mut self,
        rows: usize,
        steps: usize,
        seed: u64,
        guide: Option<&Guide>,
    ) -> Result<()> {
        let prefix = observed(&self.prefix)?;
        let packed = guide.map(Guide::packed);
        let mut x = self.buffer.clone();
        for s in 0..steps {
            let spec = SuffixSpec {
                levels: vec![s as u32; rows],
                block_len: self.schedule.block_len,
                suffix_keys: self.schedule.suffix_keys,
            };
            let v = self.oracle.expert(&self.tables, prefix, &x, &spec)?;
            let state = euler_state(seed, s, steps, guide);
            (x, _) = flow_step_ref(
                &x,
                &v,
                &self.schedule.delta,
                1,
                FlowMode::Euler,
                &state,
                packed.as_deref(),
            );
        }
        self.buffer = x;
        Ok(())
    }

    fn submit(
        &mut self,
        levels: &[u32],
        state: &FlowState,
        noise: Option<&[f32]>,
        pop: bool,
    ) -> Result<Submitted> {
        let prefix = observed(&self.prefix)?;
        let n = self.slots;
        let spec = SuffixSpec {
            levels: levels.to_vec(),
            block_len: self.block_len,
            suffix_keys: self.suffix_keys,
        };
        let v = self
            .oracle
            .expert(&self.tables, prefix, &self.buffer, &spec)?;
        let delta = vec![1.0 / n as f32; n];
        let mode = match noise {
            Some(b) => FlowMode::Shift(Noise::Buffer(b)),
            None => FlowMode::Shift(Noise::Philox),
        };
        let (next, popped) = flow_step_ref(&self.buffer, &v, &delta, n, mode, state, None);
        self.buffer = next;
        Ok(Submitted {
            ticket: None,
            popped: pop.then_some(popped),
        })
    }

    fn collect(&mut self, _ticket: Ticket, _out: Option<&mut [f32]>) -> Result<()> {
        Err(foreign_ticket())
    }

    fn collect_async<'a>(
        &'a mut self,
        _ticket: Ticket,
        _out: Option<&'a mut [f32]>,
    ) -> Collecting<'a> {
        Box::pin(std::future::ready(Err(foreign_ticket())))
    }
}
