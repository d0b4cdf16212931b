//! FlashVLA streaming action decoding and the isolated baseline, on top of a [`Policy`].
//!
//! The buffer holds N slots × C actions × max_action_dim, slot 0 cleanest. A steady tick runs one
//! expert pass over all N·C tokens (slot i at t = (i+1)/N, chunk-wise causal attention), Euler
//! `x ← x − v/N`, pops slot 0 as the executable chunk, shifts left and puts fresh noise in slot
//! N−1. After `reset()` come N−1 cold ticks in which only the first k+1 slots are real (slot i at
//! t = (N−k+i)/N), nothing is popped, and slot k+1 receives fresh noise; each returns the hold
//! action. Both tick kinds are the same computation driven by a different per-tick state.
//!
//! Noise comes from Philox keyed by (seed, tick, element): `reset()` fills slot 0 at tick 0 and the
//! k-th step after it draws at tick k + 1, so the same seed gives the same stream.

use crate::error::{Error, Result};
use crate::gpu::Gpu;
use crate::guard::{check_chunk, ActionBounds, BoundsChoice};
use crate::kernels::attention::SuffixKeys;
use crate::kernels::flow::{flow_step_ref, gaussian_ref, FlowMode, FlowState, Noise};
use crate::model::config::{ColdStartHold, Family, PolicyConfig};
use crate::model::reference::{self, PrefixCache};
use crate::model::weights::Checkpoint;
use crate::model::{
    prepare_state, HostScope, HostWeights, Observation, SuffixSpec, TimeTables, WeightSource,
};
use crate::plan::{DecodeKind, GpuDecoder, GpuWeights};
use std::path::Path;
use std::time::{Duration, Instant};

/// Un-normalised actions, `[chunk][action_dim]`.
pub type Chunk = Vec<Vec<f32>>;

/// What one streaming tick produced.
#[derive(Clone, Debug, PartialEq)]
pub enum Step {
    /// Cold start: the hold action, repeated for the chunk.
    Hold(Chunk),
    /// An executable chunk.
    Chunk(Chunk),
}

impl Step {
    pub fn actions(&self) -> &Chunk {
        match self {
            Step::Hold(c) | Step::Chunk(c) => c,
        }
    }
    pub fn is_hold(&self) -> bool {
        matches!(self, Step::Hold(_))
    }
}

/// A loaded policy, on the GPU ([`Policy::load_on`]: the replayed step plan) or on the kernels'
/// CPU twins ([`Policy::load`], `--backend cpu`: slow, exact, the GPU path's oracle).
pub struct Policy<'g> {
    pub config: PolicyConfig,
    /// Where it was loaded from, and (LeRobot layouts) how its prompts are built.
    pub source: Option<(
        std::path::PathBuf,
        Option<crate::model::layouts::PromptInfo>,
    )>,
    weights: HostWeights,
    gpu: Option<(&'g Gpu, GpuWeights)>,
    /// What every chunk must stay inside ([`crate::guard`]); `None`: finiteness only.
    bounds: Option<ActionBounds>,
}

/// Stream settings chosen by the caller.
#[derive(Clone, Copy, Debug, Default)]
pub struct StreamOptions {
    pub seed: u64,
}

impl Policy<'static> {
    /// Loads `dir` for the CPU-twin backend.
    pub fn load(dir: impl AsRef<Path>) -> Result<Policy<'static>> {
        let ck = Checkpoint::open(dir)?;
        let weights = HostWeights::load(&ck)?;
        Ok(Policy {
            source: Some((ck.dir.clone(), ck.prompt.clone())),
            bounds: default_bounds(&ck.config)?,
            config: ck.config,
            weights,
            gpu: None,
        })
    }
}

impl<'g> Policy<'g> {
    /// A policy from weights already in memory, on `gpu` or (None) on the CPU twins.
    pub fn from_weights(
        gpu: Option<&'g Gpu>,
        config: PolicyConfig,
        weights: HostWeights,
    ) -> Result<Policy<'g>> {
        config.validate()?;
        let gpu = match gpu {
            Some(g) => Some((g, GpuWeights::upload(g, &config, &weights)?)),
            None => None,
        };
        Ok(Policy {
            bounds: default_bounds(&config)?,
            config,
            source: None,
            weights,
            gpu,
        })
    }

    /// Loads `dir` onto `gpu`: weights streamed from the mapped file and uploaded once, matrices
    /// in their stored precision; the host keeps only the time conditioning and token table.
    pub fn load_on(gpu: &'g Gpu, dir: impl AsRef<Path>) -> Result<Policy<'g>> {
        let ck = Checkpoint::open(dir)?;
        let mut p = Policy::from_source(Some(gpu), ck.config.clone(), &ck)?;
        p.source = Some((ck.dir.clone(), ck.prompt.clone()));
        Ok(p)
    }

    /// A policy whose weights come from `src` one tensor at a time: on `gpu` (the host keeping
    /// only the time conditioning and token table) or, with `None`, all on the host for the CPU
    /// twins.
    pub fn from_source(
        gpu: Option<&'g Gpu>,
        config: PolicyConfig,
        src: &dyn WeightSource,
    ) -> Result<Policy<'g>> {
        config.validate()?;
        let (weights, gpu) = match gpu {
            Some(g) => (
                HostWeights::from_source(&config, src, HostScope::HostSide)?,
                Some((g, GpuWeights::upload(g, &config, src)?)),
            ),
            None => (
                HostWeights::from_source(&config, src, HostScope::All)?,
                None,
            ),
        };
        Ok(Policy {
            bounds: default_bounds(&config)?,
            config,
            source: None,
            weights,
            gpu,
        })
    }

    /// The action bounds every chunk is checked against (`None`: finiteness only). By default
    /// they come from the checkpoint's statistics ([`BoundsChoice::default`]).
    pub fn action_bounds(&self) -> Option<&ActionBounds> {
        self.bounds.as_ref()
    }

    /// Chooses the action bounds (before making streamers or decoders: they read them).
    pub fn set_action_bounds(&mut self, choice: &BoundsChoice) -> Result<()> {
        self.bounds = choice.resolve(&self.config.action_norm, self.config.action_dim)?;
        Ok(())
    }

    /// The device the policy runs on (None: the CPU twins).
    pub fn gpu(&self) -> Option<&'g Gpu> {
        self.gpu.as_ref().map(|(g, _)| *g)
    }

    /// Bytes of weights on the GPU (0 on the CPU backend).
    pub fn gpu_weight_bytes(&self) -> u64 {
        self.gpu.as_ref().map_or(0, |(_, w)| w.bytes())
    }

    pub fn backend(&self) -> &'static str {
        if self.gpu.is_some() {
            "gpu"
        } else {
            "cpu"
        }
    }

    /// A streaming decoder for one episode (its plan is built here, not per tick).
    pub fn streamer(&self, opts: StreamOptions) -> Result<Streamer<'_, 'g>> {
        let n = self.config.stream.num_slots;
        let engine = match &self.gpu {
            Some((gpu, _)) => Engine::Gpu(GpuDecoder::new(
                gpu,
                &self.config,
                &self.weights,
                DecodeKind::Streaming,
            )?),
            None => {
                let t: Vec<f32> = (0..n).map(|l| (l + 1) as f32 / n as f32).collect();
                Engine::Cpu {
                    tables: TimeTables::new(&self.config, &self.weights, &t),
                    buffer: Vec::new(),
                    prefix: None,
                }
            }
        };
        let popped = vec![0.0; self.config.stream.chunk_size * self.config.max_action_dim];
        let mut s = Streamer {
            policy: self,
            engine,
            seed: opts.seed,
            ticks: 0,
            observed: false,
            raw_state: Vec::new(),
            next_noise: None,
            popped,
            poisoned: false,
            level_patterns: (1..=n)
                .map(|real| level_pattern(n, self.config.stream.chunk_size, real))
                .collect(),
        };
        s.reset()?;
        Ok(s)
    }

    fn un_normalize(&self, rows: &[f32]) -> Chunk {
        let (a, dim) = (self.config.max_action_dim, self.config.action_dim);
        rows.chunks(a)
            .map(|r| {
                (0..dim)
                    .map(|i| self.config.action_norm.unnormalize(i, r[i]))
                    .collect()
            })
            .collect()
    }

    /// The stock decoder for one observation; see [`IsolatedDecoder::decode`].
    pub fn decode_isolated(
        &self,
        obs: &Observation,
        noise: Option<&[f32]>,
        seed: u64,
    ) -> Result<Chunk> {
        self.isolated_decoder()?.decode(obs, noise, seed)
    }

    /// A reusable isolated decoder (its GPU plan is built once).
    pub fn isolated_decoder(&self) -> Result<IsolatedDecoder<'_, 'g>> {
        let gpu = match &self.gpu {
            Some((gpu, _)) => Some(GpuDecoder::new(
                gpu,
                &self.config,
                &self.weights,
                DecodeKind::Isolated,
            )?),
            None => None,
        };
        Ok(IsolatedDecoder {
            policy: self,
            gpu,
            last_prefill: Duration::ZERO,
            last_decode: Duration::ZERO,
        })
    }
}

fn default_bounds(cfg: &PolicyConfig) -> Result<Option<ActionBounds>> {
    BoundsChoice::default().resolve(&cfg.action_norm, cfg.action_dim)
}

/// The stock decoder, reusable across observations.
pub struct IsolatedDecoder<'p, 'g> {
    policy: &'p Policy<'g>,
    gpu: Option<GpuDecoder>,
    /// Phases of the last `decode`: the prefill, and the S denoising steps (action decoding).
    pub last_prefill: Duration,
    pub last_decode: Duration,
}

impl IsolatedDecoder<'_, '_> {
    /// One chunk from pure noise (`noise` `[H, max_action_dim]`, or Philox at `seed`), S Euler
    /// steps t = 1, 1 − 1/S, …, 1/S, with the family's own suffix mask (π0.5 bidirectional,
    /// SmolVLA token-causal). Returns un-normalised actions `[H][action_dim]`, checked: a
    /// non-finite or out-of-bounds chunk is [`Error::UnsafeAction`].
    pub fn decode(&mut self, obs: &Observation, noise: Option<&[f32]>, seed: u64) -> Result<Chunk> {
        let x = self.decode_normalized(obs, noise, seed)?;
        let chunk = self.policy.un_normalize(&x);
        check_chunk(
            &chunk.concat(),
            self.policy.config.action_dim,
            self.policy.bounds.as_ref(),
        )?;
        Ok(chunk)
    }

    /// [`IsolatedDecoder::decode`] before un-normalisation: `[H, max_action_dim]` as the model
    /// emits it (LeRobot's `action` before its postprocessor). Checked finite; the caller
    /// un-normalising it checks the bounds ([`crate::guard::check_chunk`]).
    pub fn decode_normalized(
        &mut self,
        obs: &Observation,
        noise: Option<&[f32]>,
        seed: u64,
    ) -> Result<Vec<f32>> {
        let p = self.policy;
        let cfg = &p.config;
        let (h, steps, a) = (
            cfg.isolated.chunk_size,
            cfg.isolated.num_steps,
            cfg.max_action_dim,
        );
        let state = prepare_state(cfg, obs)?;
        let x0 = match noise {
            Some(n) => check_noise(n, h * a)?.to_vec(),
            None => gaussian_ref(seed, 0, h * a),
        };
        let x = match (&mut self.gpu, &p.gpu) {
            (Some(dec), Some((gpu, gw))) => {
                dec.set_buffer(gpu, &x0)?;
                let t0 = Instant::now();
                dec.observe(gpu, cfg, gw, &p.weights, &obs.images, &obs.tokens, &state)?;
                self.last_prefill = t0.elapsed();
                let levels: Vec<Vec<u32>> = (0..steps).map(|s| vec![s as u32; h]).collect();
                let t1 = Instant::now();
                for (s, lv) in levels.iter().enumerate() {
                    dec.tick(
                        gpu,
                        lv,
                        &FlowState::euler(seed, s as u32 + 1, 1),
                        None,
                        None,
                    )?;
                }
                let x = dec.read_buffer(gpu)?;
                self.last_decode = t1.elapsed();
                x
            }
            _ => {
                let mut x = x0;
                let t0 = Instant::now();
                let prefix = reference::prefill(cfg, &p.weights, &obs.images, &obs.tokens, &state);
                self.last_prefill = t0.elapsed();
                let t1 = Instant::now();
                let t: Vec<f32> = (0..steps)
                    .map(|s| (steps - s) as f32 / steps as f32)
                    .collect();
                let tables = TimeTables::new(cfg, &p.weights, &t);
                let block_len = match cfg.family {
                    Family::Pi05 => h,
                    Family::Smolvla => 1,
                };
                for s in 0..steps {
                    let spec = SuffixSpec {
                        levels: vec![s as u32; h],
                        block_len,
                        suffix_keys: SuffixKeys::UpToOwnBlock,
                    };
                    let v = reference::expert(cfg, &p.weights, &tables, &prefix, &x, &spec);
                    let dt = 1.0 / steps as f32;
                    for (xi, vi) in x.iter_mut().zip(&v) {
                        *xi -= dt * vi;
                    }
                }
                self.last_decode = t1.elapsed();
                x
            }
        };
        check_chunk(&x, cfg.max_action_dim, None)?;
        Ok(x)
    }
}

/// The noise level of each of the `n · c` buffer tokens when the first `real` slots are real.
fn level_pattern(n: usize, c: usize, real: usize) -> Vec<u32> {
    (0..n * c)
        .map(|tok| {
            let slot = tok / c;
            (if slot < real { n - real + slot } else { n - 1 }) as u32
        })
        .collect()
}

/// Largest |value| accepted in caller noise: it is standard normal, which never comes near 100 σ
/// (noise of 1e30 gave actions of 1e30).
pub const MAX_NOISE: f32 = 100.0;

fn check_noise(n: &[f32], len: usize) -> Result<&[f32]> {
    if n.len() != len {
        return Err(Error::Input(format!(
            "noise has {} values, expected {len}",
            n.len()
        )));
    }
    if n.iter().any(|v| !v.is_finite()) {
        return Err(Error::Input("noise contains NaN or Inf".into()));
    }
    if let Some(i) = n.iter().position(|v| v.abs() > MAX_NOISE) {
        return Err(Error::Input(format!(
            "noise[{i}] = {} is not standard normal noise (|noise| ≤ {MAX_NOISE})",
            n[i]
        )));
    }
    Ok(n)
}

/// A submitted, not yet collected tick.
#[must_use = "collect the tick to get its chunk"]
pub struct PendingStep {
    ticket: Option<crate::plan::Ticket>,
    /// CPU backend: the popped chunk, computed at submit.
    popped: Option<Vec<f32>>,
    chunk: bool,
}

enum Engine {
    Cpu {
        tables: TimeTables,
        buffer: Vec<f32>,
        prefix: Option<PrefixCache>,
    },
    Gpu(GpuDecoder),
}

/// One episode's streaming state.
pub struct Streamer<'p, 'g> {
    policy: &'p Policy<'g>,
    engine: Engine,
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
    /// Token → noise-level index with `r` real slots, at index r − 1: slot i of r sits at
    /// t = (n − r + 1 + i)/n, i.e. level n − r + i; padding slots take the last level (chunk-wise
    /// causal attention keeps them from every real token, and the flow step zeroes them).
    level_patterns: Vec<Vec<u32>>,
}

impl Streamer<'_, '_> {
    fn slot_len(&self) -> usize {
        self.policy.config.stream.chunk_size * self.policy.config.max_action_dim
    }

    /// Starts a new episode: the buffer is zero but for slot 0, which holds fresh noise.
    pub fn reset(&mut self) -> Result<()> {
        self.reset_with_noise(None)
    }

    /// [`Streamer::reset`] with slot 0's noise (`[C, max_action_dim]`) supplied by the caller, for
    /// parity checks against other implementations; `None` draws it from Philox at tick 0.
    pub fn reset_with_noise(&mut self, noise: Option<&[f32]>) -> Result<()> {
        let n = self.policy.config.stream.num_slots;
        let sl = self.slot_len();
        let mut init = vec![0.0; n * sl];
        match noise {
            Some(z) => init[..sl].copy_from_slice(check_noise(z, sl)?),
            None => init[..sl].copy_from_slice(&gaussian_ref(self.seed, 0, sl)),
        }
        match (&mut self.engine, &self.policy.gpu) {
            (Engine::Gpu(dec), Some((gpu, _))) => dec.set_buffer(gpu, &init)?,
            (Engine::Cpu { buffer, .. }, _) => *buffer = init,
            _ => unreachable!("the engine follows the policy's backend"),
        }
        self.ticks = 0;
        self.poisoned = false;
        Ok(())
    }

    /// Feeds the latest observation: runs the VLM prefill once; every tick until the next
    /// observation reuses its K/V.
    pub fn observe(&mut self, obs: &Observation) -> Result<()> {
        let p = self.policy;
        let state = prepare_state(&p.config, obs)?;
        match (&mut self.engine, &p.gpu) {
            (Engine::Gpu(dec), Some((gpu, gw))) => dec.observe(
                gpu,
                &p.config,
                gw,
                &p.weights,
                &obs.images,
                &obs.tokens,
                &state,
            )?,
            (Engine::Cpu { prefix, .. }, _) => {
                *prefix = Some(reference::prefill(
                    &p.config,
                    &p.weights,
                    &obs.images,
                    &obs.tokens,
                    &state,
                ))
            }
            _ => unreachable!("the engine follows the policy's backend"),
        }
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
        (self.ticks as usize) < self.policy.config.stream.num_slots - 1
    }

    /// One tick: an expert pass over the whole buffer and a flow step.
    pub fn step(&mut self) -> Result<Step> {
        let cfg = &self.policy.config;
        let mut out = vec![0.0; cfg.stream.chunk_size * cfg.action_dim];
        let chunk = self.step_into(&mut out)?;
        let rows = out.chunks(cfg.action_dim).map(<[f32]>::to_vec).collect();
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
        let p = self.policy;
        let cfg = &p.config;
        let (n, c) = (cfg.stream.num_slots, cfg.stream.chunk_size);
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
        let ticket = match (&mut self.engine, &p.gpu) {
            (Engine::Gpu(dec), Some((gpu, _))) => (
                Some(dec.submit(gpu, levels, &state, noise.as_deref(), !cold)?),
                None,
            ),
            (
                Engine::Cpu {
                    tables,
                    buffer,
                    prefix,
                },
                _,
            ) => {
                let prefix = prefix.as_ref().expect("observed");
                let spec = SuffixSpec {
                    levels: levels.clone(),
                    block_len: c,
                    suffix_keys: cfg.stream.suffix_keys(),
                };
                let v = reference::expert(cfg, &p.weights, tables, prefix, buffer, &spec);
                let delta = vec![1.0 / n as f32; n];
                let mode = match &noise {
                    Some(b) => FlowMode::Shift(Noise::Buffer(&b[..])),
                    None => FlowMode::Shift(Noise::Philox),
                };
                let (next, popped) = flow_step_ref(buffer, &v, &delta, n, mode, &state);
                *buffer = next;
                (None, (!cold).then_some(popped))
            }
            _ => unreachable!("the engine follows the policy's backend"),
        };
        self.ticks += 1;
        Ok(PendingStep {
            ticket: ticket.0,
            popped: ticket.1,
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
        let cfg = &self.policy.config;
        let (c, a, dim) = (cfg.stream.chunk_size, cfg.max_action_dim, cfg.action_dim);
        if out.len() != c * dim {
            return Err(Error::Input(format!(
                "step output holds {} values, expected {}",
                out.len(),
                c * dim
            )));
        }
        if let (Some(t), Engine::Gpu(dec), Some((gpu, _))) =
            (pending.ticket, &mut self.engine, &self.policy.gpu)
        {
            dec.collect(gpu, t, pending.chunk.then_some(&mut self.popped[..]))?;
        }
        if let Some(p) = pending.popped {
            self.popped = p;
        }
        for (row, o) in out.chunks_mut(dim).enumerate() {
            for (i, v) in o.iter_mut().enumerate() {
                *v = if pending.chunk {
                    cfg.action_norm.unnormalize(i, self.popped[row * a + i])
                } else {
                    self.hold_value(i)
                };
            }
        }
        if pending.chunk {
            if let Err(e) = check_chunk(out, dim, self.policy.bounds.as_ref()) {
                self.poisoned = true;
                for o in out.chunks_mut(dim) {
                    for (i, v) in o.iter_mut().enumerate() {
                        *v = self.hold_value(i);
                    }
                }
                return Err(e);
            }
        }
        Ok(pending.chunk)
    }

    /// Dim `i` of the hold action (un-normalised).
    fn hold_value(&self, i: usize) -> f32 {
        match self.policy.config.cold_start {
            // The normalised action that un-normalises to zero is, un-normalised, zero.
            ColdStartHold::ZeroDelta => 0.0,
            // The state mapped into action space (its first action_dim dims, in raw units).
            ColdStartHold::CurrentState => self.raw_state.get(i).copied().unwrap_or(0.0),
        }
    }

    /// The raw buffer (normalised actions, `[N·C, max_action_dim]`), for tests and inspection.
    pub fn buffer(&self) -> Result<Vec<f32>> {
        match (&self.engine, &self.policy.gpu) {
            (Engine::Gpu(dec), Some((gpu, _))) => dec.read_buffer(gpu),
            (Engine::Cpu { buffer, .. }, _) => Ok(buffer.clone()),
            _ => unreachable!("the engine follows the policy's backend"),
        }
    }

    /// Host time the last tick spent encoding its pass, and encoding + submitting it (GPU backend).
    pub fn last_encode_submit(&self) -> Option<(Duration, Duration)> {
        match &self.engine {
            Engine::Gpu(dec) => Some((dec.last_encode, dec.last_encode_submit)),
            Engine::Cpu { .. } => None,
        }
    }

    /// Wall time of the last observation's vision towers and of its VLM prefill (GPU backend).
    pub fn last_observe_phases(&self) -> Option<(Duration, Duration)> {
        match &self.engine {
            Engine::Gpu(dec) => Some((dec.last_vision, dec.last_prefill)),
            Engine::Cpu { .. } => None,
        }
    }

    /// Best-of-`reps` host time to encode one tick's pass without submitting it (GPU backend).
    pub fn measure_encode(&self, reps: usize) -> Result<Option<Duration>> {
        match (&self.engine, &self.policy.gpu) {
            (Engine::Gpu(dec), Some((gpu, _))) => dec.measure_encode(gpu, reps).map(Some),
            _ => Ok(None),
        }
    }

    /// How ticks reach the GPU (GPU backend): `"vulkan-native"` — recorded once into Vulkan
    /// command buffers and replayed, zero host allocations — or `"wgpu"`, re-encoded per tick.
    /// Before the first tick a Vulkan streamer still reports `"wgpu"`.
    pub fn replay(&self) -> Option<&'static str> {
        match &self.engine {
            Engine::Gpu(dec) => Some(dec.replay()),
            Engine::Cpu { .. } => None,
        }
    }

    /// Allows (default) or forbids native Vulkan replay for this streamer; call between ticks.
    /// `FLASHVLA_REPLAY=wgpu` forbids it process-wide.
    pub fn set_native_replay(&mut self, on: bool) {
        if let Engine::Gpu(dec) = &mut self.engine {
            dec.allow_native(on);
        }
    }

    /// Dispatches one tick encodes (GPU backend; 0 on the CPU backend).
    pub fn dispatches_per_tick(&self) -> usize {
        match &self.engine {
            Engine::Gpu(dec) => dec.dispatches_per_tick(),
            Engine::Cpu { .. } => 0,
        }
    }
}
