//! The stock (isolated) decoder: one chunk from pure noise in S Euler steps, every observation,
//! optionally guided towards the previous chunk's leftover (RTC, [`crate::model::rtc`]).

use super::decoder::Decoder;
use super::{check_noise, Chunk, Policy};
use crate::error::Result;
use crate::guard::check_chunk;
use crate::kernels::flow::gaussian_ref;
use crate::model::rtc::{Guide, Leftover, RtcConfig, RtcRequest};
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
    rtc: RtcConfig,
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
            rtc: RtcConfig::default(),
        })
    }

    /// RTC's fixed settings for later [`IsolatedDecoder::decode_rtc`] calls (LeRobot's
    /// `RTCConfig`; its defaults until set). Refuses a non-positive guidance cap.
    pub fn set_rtc_config(&mut self, cfg: RtcConfig) -> Result<()> {
        cfg.validate()?;
        self.rtc = cfg;
        Ok(())
    }

    /// The RTC settings in use.
    pub fn rtc_config(&self) -> RtcConfig {
        self.rtc
    }

    /// [`IsolatedDecoder::decode`] with RTC guidance towards `rtc`'s leftover (LeRobot's
    /// `predict_action_chunk(…, inference_delay, prev_chunk_left_over, execution_horizon)`). The
    /// chunk is whole: dropping its first `inference_delay` rows, as LeRobot's action queue does,
    /// is the caller's.
    pub fn decode_rtc(
        &mut self,
        obs: &Observation,
        noise: Option<&[f32]>,
        seed: u64,
        rtc: &RtcRequest,
    ) -> Result<Chunk> {
        let x = self.decode_normalized_rtc(obs, noise, seed, Some(rtc))?;
        self.un_normalize_checked(&x)
    }

    /// One chunk from pure noise (`noise` `[H, max_action_dim]`, or Philox at `seed`), S Euler
    /// steps t = 1, 1 − 1/S, …, 1/S, with the family's own suffix mask (π0.5 bidirectional,
    /// SmolVLA token-causal). Returns un-normalised actions `[H][action_dim]`, checked: a
    /// non-finite or out-of-bounds chunk is [`crate::Error::UnsafeAction`].
    pub fn decode(&mut self, obs: &Observation, noise: Option<&[f32]>, seed: u64) -> Result<Chunk> {
        let x = self.decode_normalized(obs, noise, seed)?;
        self.un_normalize_checked(&x)
    }

    /// The un-normalised chunk of a normalised `[H, max_action_dim]` one, checked.
    pub(crate) fn un_normalize_checked(&self, x: &[f32]) -> Result<Chunk> {
        let chunk = self.policy.un_normalize(x);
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
        self.decode_normalized_rtc(obs, noise, seed, None)
    }

    /// [`IsolatedDecoder::decode_normalized`], guided by `rtc` when given.
    pub fn decode_normalized_rtc(
        &mut self,
        obs: &Observation,
        noise: Option<&[f32]>,
        seed: u64,
        rtc: Option<&RtcRequest>,
    ) -> Result<Vec<f32>> {
        let guide = rtc.map(|r| self.guide(r)).transpose()?;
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
        dec.euler_steps(h, steps, seed, guide.as_ref())?;
        let x = dec.read_buffer()?;
        self.last_decode = t1.elapsed();
        check_chunk(&x, cfg.max_action_dim, None)?;
        Ok(x)
    }
}

impl IsolatedDecoder {
    /// The guide for `r`: its leftover normalised (a raw one with the policy's action
    /// statistics), padded to the chunk, and its prefix weights.
    fn guide(&self, r: &RtcRequest) -> Result<Guide> {
        let cfg = self.policy.config();
        let dim = cfg.action_dim;
        let normalized: Vec<f32> = match r.leftover {
            Leftover::Normalized(x) => x.to_vec(),
            Leftover::Raw(x) => x
                .iter()
                .enumerate()
                .map(|(i, &v)| cfg.action_norm.normalize(i % dim, v))
                .collect(),
        };
        Guide::new(
            &self.rtc,
            &normalized,
            dim,
            r.inference_delay,
            r.execution_horizon,
            cfg.isolated.chunk_size,
            cfg.max_action_dim,
        )
    }
}
