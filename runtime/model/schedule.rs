//! What a decoder runs, by [`DecodeMode`]: the noise levels of its expert passes, the buffer's
//! shape and the suffix mask. Written once here for the CPU twins and the GPU plan alike.

use crate::config::PolicyConfig;
use crate::kernels::attention::SuffixKeys;

/// How a chunk is decoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum DecodeMode {
    /// FlashVLA streaming: N chunks at staggered noise levels, one expert pass per tick, N − 1
    /// cold (hold) ticks after a reset.
    Streaming,
    /// The stock decoder: a whole chunk from pure noise in S Euler steps.
    Isolated,
}

impl DecodeMode {
    /// The checkpoint's own mode: streaming for FlashVLA fine-tunes, isolated for stock ones.
    pub fn of(cfg: &PolicyConfig) -> DecodeMode {
        if cfg.streaming {
            DecodeMode::Streaming
        } else {
            DecodeMode::Isolated
        }
    }

    /// `streaming` or `isolated`.
    pub fn name(self) -> &'static str {
        match self {
            DecodeMode::Streaming => "streaming",
            DecodeMode::Isolated => "isolated",
        }
    }
}

/// A decoder's fixed shape: buffer tokens, slots, the noise level of each level index, the Euler
/// step per slot and the suffix mask.
#[derive(Clone, Debug, PartialEq)]
pub struct Schedule {
    /// Suffix tokens per expert pass (N·C streaming, H isolated).
    pub tokens: usize,
    /// Slots of the flow step (N streaming, 1 isolated).
    pub n_slots: usize,
    /// The noise level t of each level index: streaming (l + 1)/N (slot i of a full buffer is at
    /// level i), isolated t = 1, 1 − 1/S, …, 1/S (step s at level s).
    pub t: Vec<f32>,
    /// Each slot's Euler step Δ (x ← x − Δ·v).
    pub delta: Vec<f32>,
    /// Suffix tokens per attention block: C streaming (chunk-wise), and isolated the family's own
    /// mask, π0.5 bidirectional (H), SmolVLA token-causal (1).
    pub block_len: usize,
    /// Which suffix keys a query sees.
    pub suffix_keys: SuffixKeys,
}

/// `s` Euler steps from t = 1 as bf16 arithmetic takes them: dt = bf16(1/s), each next t
/// bf16(t − dt). Returns the step times and dt.
fn bf16_times(s: usize) -> (Vec<f32>, f32) {
    let round = |x: f32| half::bf16::from_f32(x).to_f32();
    let dt = round(1.0 / s as f32);
    let t = std::iter::successors(Some(1f32), |&t| Some(round(t - dt)))
        .take(s)
        .collect();
    (t, dt)
}

impl Schedule {
    /// `mode`'s schedule for `cfg`.
    pub fn new(cfg: &PolicyConfig, mode: DecodeMode) -> Schedule {
        match mode {
            DecodeMode::Streaming => {
                let (n, c) = (cfg.stream.num_slots, cfg.stream.chunk_size);
                Schedule {
                    tokens: n * c,
                    n_slots: n,
                    t: (0..n).map(|l| (l + 1) as f32 / n as f32).collect(),
                    delta: vec![1.0 / n as f32; n],
                    block_len: c,
                    suffix_keys: cfg.stream.suffix_keys(),
                }
            }
            DecodeMode::Isolated => {
                let (h, s) = (cfg.isolated.chunk_size, cfg.isolated.num_steps);
                let (t, dt) = if cfg.isolated.bf16_times {
                    bf16_times(s)
                } else {
                    let t = (0..s).map(|i| (s - i) as f32 / s as f32).collect();
                    (t, 1.0 / s as f32)
                };
                Schedule {
                    tokens: h,
                    n_slots: 1,
                    t,
                    delta: vec![dt],
                    block_len: crate::families::of(cfg.family).isolated_block_len(h),
                    suffix_keys: SuffixKeys::UpToOwnBlock,
                }
            }
        }
    }

    /// Values in one slot (`tokens / n_slots` actions of `max_action_dim`).
    pub fn slot_len(&self, cfg: &PolicyConfig) -> usize {
        self.tokens / self.n_slots * cfg.max_action_dim
    }
}

/// The noise level of each of the `n · c` buffer tokens when the first `real` slots are real:
/// slot i of r sits at t = (n − r + 1 + i)/n, i.e. level n − r + i; padding slots take the last
/// level (chunk-wise causal attention keeps them from every real token, and the flow step zeroes
/// them).
pub fn level_pattern(n: usize, c: usize, real: usize) -> Vec<u32> {
    (0..n * c)
        .map(|tok| {
            let slot = tok / c;
            (if slot < real { n - real + slot } else { n - 1 }) as u32
        })
        .collect()
}
