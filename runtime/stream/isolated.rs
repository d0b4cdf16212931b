//! The stock (isolated) decoder: one chunk from pure noise in S Euler steps, every observation.

use super::{check_noise, Chunk, Engine, Policy};
use crate::error::Result;
use crate::guard::check_chunk;
use crate::kernels::flow::{gaussian_ref, FlowState};
use crate::model::reference::SuffixSpec;
use crate::model::schedule::{DecodeMode, Schedule};
use crate::model::{prepare_state, Observation};
use crate::plan::GpuDecoder;
use std::time::Duration;
use web_time::Instant;

/// The stock decoder, reusable across observations.
pub struct IsolatedDecoder {
    policy: Policy,
    gpu: Option<GpuDecoder>,
    schedule: Schedule,
    /// Phases of the last `decode`: the prefill, and the S denoising steps (action decoding).
    pub last_prefill: Duration,
    /// See `last_prefill`.
    pub last_decode: Duration,
}

impl IsolatedDecoder {
    pub(crate) fn new(policy: Policy) -> Result<IsolatedDecoder> {
        let gpu = match &policy.inner.engine {
            Engine::Gpu { gpu, model } => Some(GpuDecoder::new(gpu, model, DecodeMode::Isolated)?),
            Engine::Cpu(_) => None,
        };
        let schedule = Schedule::new(policy.config(), DecodeMode::Isolated);
        Ok(IsolatedDecoder {
            policy,
            gpu,
            schedule,
            last_prefill: Duration::ZERO,
            last_decode: Duration::ZERO,
        })
    }

    /// One chunk from pure noise (`noise` `[H, max_action_dim]`, or Philox at `seed`), S Euler
    /// steps t = 1, 1 − 1/S, …, 1/S, with the family's own suffix mask (π0.5 bidirectional,
    /// SmolVLA token-causal). Returns un-normalised actions `[H][action_dim]`, checked: a
    /// non-finite or out-of-bounds chunk is [`crate::Error::UnsafeAction`].
    pub fn decode(&mut self, obs: &Observation, noise: Option<&[f32]>, seed: u64) -> Result<Chunk> {
        let x = self.decode_normalized(obs, noise, seed)?;
        let chunk = self.policy.un_normalize(&x);
        check_chunk(
            &chunk.concat(),
            self.policy.config().action_dim,
            self.policy.bounds.as_deref(),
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
        let p = self.policy.clone();
        let cfg = p.config();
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
        let x = match (&mut self.gpu, &p.inner.engine) {
            (Some(dec), _) => {
                dec.set_buffer(&x0)?;
                let t0 = Instant::now();
                dec.observe(&obs.images, &obs.tokens, &state)?;
                self.last_prefill = t0.elapsed();
                let levels: Vec<Vec<u32>> = (0..steps).map(|s| vec![s as u32; h]).collect();
                let t1 = Instant::now();
                for (s, lv) in levels.iter().enumerate() {
                    dec.tick(lv, &FlowState::euler(seed, s as u32 + 1, 1), None, None)?;
                }
                let x = dec.read_buffer()?;
                self.last_decode = t1.elapsed();
                x
            }
            (None, Engine::Cpu(oracle)) => {
                let mut x = x0;
                let t0 = Instant::now();
                let prefix = oracle.prefill(&obs.images, &obs.tokens, &state)?;
                self.last_prefill = t0.elapsed();
                let t1 = Instant::now();
                let tables = oracle.time_tables(&self.schedule.t);
                for s in 0..steps {
                    let spec = SuffixSpec {
                        levels: vec![s as u32; h],
                        block_len: self.schedule.block_len,
                        suffix_keys: self.schedule.suffix_keys,
                    };
                    let v = oracle.expert(&tables, &prefix, &x, &spec)?;
                    let dt = self.schedule.delta[0];
                    for (xi, vi) in x.iter_mut().zip(&v) {
                        *xi -= dt * vi;
                    }
                }
                self.last_decode = t1.elapsed();
                x
            }
            (None, Engine::Gpu { .. }) => unreachable!("a GPU policy builds a GPU decoder"),
        };
        check_chunk(&x, cfg.max_action_dim, None)?;
        Ok(x)
    }
}
