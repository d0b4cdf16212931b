//! The stock (isolated) decoder: one chunk from pure noise in S Euler steps, every observation.

use super::decoder::Decoder;
use super::{check_noise, Chunk, Policy};
use crate::error::Result;
use crate::guard::check_chunk;
use crate::kernels::flow::gaussian_ref;
use crate::model::schedule::DecodeMode;
use crate::model::{prepare_state, Observation};
use std::time::Duration;
use web_time::Instant;

/// The stock decoder, reusable across observations.
pub struct IsolatedDecoder {
    policy: Policy,
    decoder: Box<dyn Decoder>,
    /// Phases of the last `decode`: the prefill, and the S denoising steps (action decoding).
    pub last_prefill: Duration,
    /// See `last_prefill`.
    pub last_decode: Duration,
}

impl IsolatedDecoder {
    pub(crate) fn new(policy: Policy) -> Result<IsolatedDecoder> {
        let decoder = policy
            .inner
            .engine
            .decoder(policy.config(), DecodeMode::Isolated)?;
        Ok(IsolatedDecoder {
            policy,
            decoder,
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
        let dec = &mut self.decoder;
        dec.set_buffer(&x0)?;
        let t0 = Instant::now();
        dec.observe(&obs.images, &obs.tokens, &state)?;
        self.last_prefill = t0.elapsed();
        let t1 = Instant::now();
        dec.euler_steps(h, steps, seed)?;
        let x = dec.read_buffer()?;
        self.last_decode = t1.elapsed();
        check_chunk(&x, cfg.max_action_dim, None)?;
        Ok(x)
    }
}
