//! One episode's FlashVLA stream: the cold start, then a chunk every tick.

use super::decoder::Decoder;
use super::{check_noise, Policy, Step, StreamOptions};
use crate::config::ColdStartHold;
use crate::error::{Error, Result};
use crate::guard::check_chunk;
use crate::kernels::flow::{gaussian_ref, FlowState};
use crate::model::schedule::{level_pattern, DecodeMode};
use crate::model::{prepare_state, Observation};
use crate::plan::Ticket;
use crate::profile::{Profile, ProfileOptions};
use std::time::Duration;

/// A submitted, not yet collected tick.
#[must_use = "collect the tick to get its chunk"]
pub struct PendingStep {
    ticket: Option<Ticket>,
    /// CPU backend: the popped chunk, computed at submit.
    popped: Option<Vec<f32>>,
    chunk: bool,
}

/// One episode's streaming state. Owns what it needs (its policy's shared weights, its device
/// buffers): store it in a node, move it to a thread.
pub struct Streamer {
    policy: Policy,
    /// The GPU plan or the CPU twins, built from the policy's engine.
    decoder: Box<dyn Decoder>,
    seed: u64,
    /// Ticks since `reset()`.
    ticks: u32,
    observed: bool,
    raw_state: Vec<f32>,
    next_noise: Option<Vec<f32>>,
    /// Readback target for the popped chunk (reused every tick).
    popped: Vec<f32>,
    /// A chunk failed the action check: its buffer is not to be trusted, and the next tick
    /// starts the episode over (cold start).
    poisoned: bool,
    /// Token → noise-level index with `r` real slots, at index r − 1 ([`level_pattern`]).
    level_patterns: Vec<Vec<u32>>,
}

impl Streamer {
    pub(crate) fn new(policy: Policy, opts: StreamOptions) -> Result<Streamer> {
        let cfg = policy.config();
        let (n, c) = (cfg.stream.num_slots, cfg.stream.chunk_size);
        let decoder = policy.inner.engine.decoder(cfg, DecodeMode::Streaming)?;
        let popped = vec![0.0; c * cfg.max_action_dim];
        let level_patterns = (1..=n).map(|real| level_pattern(n, c, real)).collect();
        let mut s = Streamer {
            policy,
            decoder,
            seed: opts.seed,
            ticks: 0,
            observed: false,
            raw_state: Vec::new(),
            next_noise: None,
            popped,
            poisoned: false,
            level_patterns,
        };
        s.reset()?;
        Ok(s)
    }

    /// The policy this stream runs.
    pub fn policy(&self) -> &Policy {
        &self.policy
    }
}

impl Streamer {
    fn slot_len(&self) -> usize {
        let cfg = self.policy.config();
        cfg.stream.chunk_size * cfg.max_action_dim
    }

    /// Starts a new episode: the buffer is zero but for slot 0, which holds fresh noise.
    pub fn reset(&mut self) -> Result<()> {
        self.reset_with_noise(None)
    }

    /// [`Streamer::reset`] with slot 0's noise (`[C, max_action_dim]`) supplied by the caller, for
    /// parity checks against other implementations; `None` draws it from Philox at tick 0.
    pub fn reset_with_noise(&mut self, noise: Option<&[f32]>) -> Result<()> {
        let n = self.policy.config().stream.num_slots;
        let sl = self.slot_len();
        let mut init = vec![0.0; n * sl];
        match noise {
            Some(z) => init[..sl].copy_from_slice(check_noise(z, sl)?),
            None => init[..sl].copy_from_slice(&gaussian_ref(self.seed, 0, sl)),
        }
        self.decoder.set_buffer(&init)?;
        self.ticks = 0;
        self.poisoned = false;
        Ok(())
    }

    /// Feeds the latest observation: runs the VLM prefill once; every tick until the next
    /// observation reuses its K/V.
    pub fn observe(&mut self, obs: &Observation) -> Result<()> {
        let state = prepare_state(self.policy.config(), obs)?;
        self.decoder.observe(&obs.images, &obs.tokens, &state)?;
        self.observed = true;
        self.raw_state = obs.state.clone();
        Ok(())
    }

    /// Supplies the fresh noise (`[C, max_action_dim]`) the next tick puts into the buffer, instead
    /// of drawing it from Philox (for parity checks against other implementations).
    pub fn set_next_noise(&mut self, noise: &[f32]) -> Result<()> {
        self.next_noise = Some(check_noise(noise, self.slot_len())?.to_vec());
        Ok(())
    }

    /// Whether the next tick is still part of the cold start.
    pub fn is_cold(&self) -> bool {
        (self.ticks as usize) < self.policy.config().stream.num_slots - 1
    }

    /// One tick: an expert pass over the whole buffer and a flow step.
    pub fn step(&mut self) -> Result<Step> {
        let dim = self.policy.config().action_dim;
        let mut out = vec![0.0; self.policy.config().stream.chunk_size * dim];
        let chunk = self.step_into(&mut out)?;
        let rows = out.chunks(dim).map(<[f32]>::to_vec).collect();
        Ok(if chunk {
            Step::Chunk(rows)
        } else {
            Step::Hold(rows)
        })
    }

    /// [`Streamer::step`] into a caller's `[C · action_dim]` buffer (un-normalised actions):
    /// returns `true` for an executable chunk, `false` for the cold-start hold. On the GPU backend
    /// this is the allocation-light path a control loop calls every tick.
    pub fn step_into(&mut self, out: &mut [f32]) -> Result<bool> {
        let pending = self.submit()?;
        self.collect(pending, out)
    }

    /// Starts the next tick without waiting for it: on the GPU the pass is submitted and its
    /// chunk will land in a readback slot, so the caller can collect tick k while tick k + 1
    /// runs (submit k+1 before collecting k). At most [`crate::plan::RING`] ticks may be pending.
    pub fn submit(&mut self) -> Result<PendingStep> {
        if !self.observed {
            return Err(Error::Input("step() before the first observe()".into()));
        }
        if self.poisoned {
            self.reset()?;
        }
        let p = self.policy.clone();
        let cfg = p.config();
        let n = cfg.stream.num_slots;
        let cold = self.is_cold();
        let real = if cold { self.ticks as usize + 1 } else { n };
        let tick = self.ticks + 1;
        let state = if cold {
            FlowState::cold(self.seed, tick, real as u32)
        } else {
            FlowState::steady(self.seed, tick, n as u32)
        };
        let noise = self.next_noise.take();
        let levels = &self.level_patterns[real - 1];
        let submitted = self
            .decoder
            .submit(levels, &state, noise.as_deref(), !cold)?;
        self.ticks += 1;
        Ok(PendingStep {
            ticket: submitted.ticket,
            popped: submitted.popped,
            chunk: !cold,
        })
    }

    /// Finishes a [`Streamer::submit`]ted tick into `out` (`[C · action_dim]`, un-normalised):
    /// `true` for an executable chunk, `false` for the cold-start hold.
    ///
    /// Every chunk is checked ([`crate::guard`]): a NaN, an Inf or a value outside the action
    /// bounds is [`Error::UnsafeAction`], `out` then holds the (finite) hold action instead, and
    /// the next tick restarts the episode's cold start, since the buffer produced it.
    pub fn collect(&mut self, pending: PendingStep, out: &mut [f32]) -> Result<bool> {
        self.check_out(out)?;
        if let Some(t) = pending.ticket {
            self.decoder
                .collect(t, pending.chunk.then_some(&mut self.popped[..]))?;
        }
        self.finish(pending.popped, pending.chunk, out)
    }

    /// One tick, awaited: [`Streamer::submit`], then the popped chunk arrives through an awaited
    /// readback instead of a blocking one. The browser's `step` (nothing may block there); on
    /// native targets it computes exactly what [`Streamer::step`] does.
    pub async fn step_async(&mut self) -> Result<Step> {
        let dim = self.policy.config().action_dim;
        let mut out = vec![0.0; self.policy.config().stream.chunk_size * dim];
        let pending = self.submit()?;
        let chunk = self.collect_async(pending, &mut out).await?;
        let rows = out.chunks(dim).map(<[f32]>::to_vec).collect();
        Ok(if chunk {
            Step::Chunk(rows)
        } else {
            Step::Hold(rows)
        })
    }

    /// [`Streamer::collect`], awaited.
    pub async fn collect_async(&mut self, pending: PendingStep, out: &mut [f32]) -> Result<bool> {
        self.check_out(out)?;
        if let Some(t) = pending.ticket {
            self.decoder
                .collect_async(t, pending.chunk.then_some(&mut self.popped[..]))
                .await?;
        }
        self.finish(pending.popped, pending.chunk, out)
    }

    fn check_out(&self, out: &[f32]) -> Result<()> {
        let cfg = self.policy.config();
        let (c, dim) = (cfg.stream.chunk_size, cfg.action_dim);
        if out.len() != c * dim {
            return Err(Error::Input(format!(
                "step output holds {} values, expected {}",
                out.len(),
                c * dim
            )));
        }
        Ok(())
    }

    /// Un-normalises the popped chunk (or the hold) into `out` and checks it.
    fn finish(&mut self, popped: Option<Vec<f32>>, chunk: bool, out: &mut [f32]) -> Result<bool> {
        let p = self.policy.clone();
        let cfg = p.config();
        let (a, dim) = (cfg.max_action_dim, cfg.action_dim);
        if let Some(p) = popped {
            self.popped = p;
        }
        for (row, o) in out.chunks_mut(dim).enumerate() {
            for (i, v) in o.iter_mut().enumerate() {
                *v = if chunk {
                    cfg.action_norm.unnormalize(i, self.popped[row * a + i])
                } else {
                    self.hold_value(i)
                };
            }
        }
        if chunk {
            if let Err(e) = check_chunk(out, dim, self.policy.bounds.as_deref()) {
                self.poisoned = true;
                for o in out.chunks_mut(dim) {
                    for (i, v) in o.iter_mut().enumerate() {
                        *v = self.hold_value(i);
                    }
                }
                return Err(e);
            }
        }
        Ok(chunk)
    }

    /// Dim `i` of the hold action (un-normalised).
    fn hold_value(&self, i: usize) -> f32 {
        match self.policy.config().cold_start {
            // The normalised action that un-normalises to zero is, un-normalised, zero.
            ColdStartHold::ZeroDelta => 0.0,
            // The state mapped into action space (its first action_dim dims, in raw units).
            ColdStartHold::CurrentState => self.raw_state.get(i).copied().unwrap_or(0.0),
        }
    }

    /// The raw buffer (normalised actions, `[N·C, max_action_dim]`), for tests and inspection.
    pub fn buffer(&self) -> Result<Vec<f32>> {
        self.decoder.read_buffer()
    }

    /// Host time the last tick spent encoding its pass, and encoding + submitting it (GPU backend).
    pub fn last_encode_submit(&self) -> Option<(Duration, Duration)> {
        self.decoder.last_encode_submit()
    }

    /// Wall time of the last observation's vision towers and of its VLM prefill (GPU backend).
    pub fn last_observe_phases(&self) -> Option<(Duration, Duration)> {
        self.decoder.last_observe_phases()
    }

    /// Best-of-`reps` host time to encode one tick's pass without submitting it (GPU backend).
    pub fn measure_encode(&self, reps: usize) -> Result<Option<Duration>> {
        self.decoder.measure_encode(reps)
    }

    /// How ticks reach the GPU (GPU backend): `"vulkan-native"` — recorded once into Vulkan
    /// command buffers and replayed, zero host allocations — or `"wgpu"`, re-encoded per tick.
    /// Before the first tick a Vulkan streamer still reports `"wgpu"`.
    pub fn replay(&self) -> Option<&'static str> {
        self.decoder.replay()
    }

    /// Allows (default) or forbids native Vulkan replay for this streamer; call between ticks.
    /// [`crate::gpu::ReplayPath::Wgpu`] forbids it for the whole device.
    pub fn set_native_replay(&mut self, on: bool) {
        self.decoder.allow_native(on);
    }

    /// Dispatches one tick encodes (GPU backend; 0 on the CPU backend).
    pub fn dispatches_per_tick(&self) -> usize {
        self.decoder.dispatches_per_tick()
    }

    /// Dispatches of one camera's vision tower and connector (GPU backend, after the first
    /// observation; 0 otherwise or without cameras).
    pub fn dispatches_per_vision_pass(&self) -> usize {
        self.decoder.dispatches_per_vision_pass()
    }

    /// Dispatches of an observation's prefill, the towers aside (GPU backend, after the first
    /// observation; 0 otherwise).
    pub fn dispatches_per_prefill(&self) -> usize {
        self.decoder.dispatches_per_prefill()
    }

    /// Profiles this stream on the GPU: observes `obs` (as [`Streamer::observe`] does), then
    /// times every dispatch of a vision pass (the first camera), of the prefill and of one tick
    /// of the buffer as it stands, each on its own and each pass whole, in one run
    /// ([`crate::profile`]). The stream is left as `observe(obs)` alone leaves it: the next tick
    /// computes exactly what it would have without the profile.
    pub fn profile(&mut self, obs: &Observation, opts: &ProfileOptions) -> Result<Profile> {
        let profile = self.decoder.profile(self.policy.config(), obs, opts)?;
        self.observed = true;
        self.raw_state = obs.state.clone();
        Ok(profile)
    }
}
