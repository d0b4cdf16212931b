"""FlashVLA's multi-buffer packed training sample: layout, attention mask, positions and times.

NumPy only, so CI tests these rules without torch (`train/tests/test_packing.py`), and the training
loop (`train.py`) uses exactly the arrays tested. The rules are the reference implementation's
(`shared/reference/flashvla-reference.md` §4, "Multi-buffer packed training mask"):

- The sequence is [prefix ; config 0 ; ... ; config N-1], each config N·C action tokens, slot-major.
- Config k is cold-start call k of an inference stream: its first k+1 slots are real (targets
  a[t : t+(k+1)C]) and the rest are pads (zeros, masked). Config N-1 is the steady state.
- Every slot's first token carries block mark 1, and the block index is the cumulative sum of the
  marks over the whole sequence. A token may attend a key iff both are valid and
  block(key) <= block(query). A suffix query may attend suffix keys of its own config only.
  With `chunk_causal=False` (the paper's no-causal ablation) a suffix query sees suffix keys of
  its own slot only: block-diagonal instead of chunk-causal.
- Positions: the prefix uses cumsum(valid) - 1. Each config restarts at the number of valid prefix
  tokens plus its own cumsum(valid) - 1, so every config sees the positions of an inference call.
- Times: u ~ Beta(1.5, 1) per (sample, config, slot). Real slot i of config k gets
  t = ((N - (k+1) + i)/N + u/N)·0.999 + 0.001, inside its segment; pads get t = 1. Inference uses
  each segment's upper edge, (N - (k+1) + i + 1)/N.
"""

import numpy as np

BETA_ALPHA, BETA_BETA = 1.5, 1.0
TIME_SCALE, TIME_OFFSET = 0.999, 0.001


def suffix_layout(n, c):
    """Per packed suffix token (N·N·C of them): its config, slot and whether the slot is real."""
    idx = np.arange(n * n * c)
    config = idx // (n * c)
    slot = (idx % (n * c)) // c
    return config, slot, slot <= config


def inference_times(n, real):
    """The time of each of the N slots at a streaming tick with `real` real slots (cold start when
    real < N): the upper edge of that slot's training segment; pads at t = 1."""
    return np.array([(n - real + 1 + i) / n if i < real else 1.0 for i in range(n)])


def segment(n, k, i):
    """The (low, high) bounds of real slot i of config k's sampled time."""
    low = (n - (k + 1) + i) / n
    return low * TIME_SCALE + TIME_OFFSET, (low + 1.0 / n) * TIME_SCALE + TIME_OFFSET


def per_chunk_times(u, n):
    """Times [B, N (config), N (slot)] from Beta draws `u` of that shape; pads at 1."""
    k = np.arange(n)[:, None]
    i = np.arange(n)[None, :]
    t = ((n - (k + 1) + i) / n + u / n) * TIME_SCALE + TIME_OFFSET
    return np.where(i <= k, t, 1.0)


def sample_times(rng, batch, n):
    """Per-chunk training times [B, N, N] drawn with `rng` (a numpy Generator)."""
    return per_chunk_times(rng.beta(BETA_ALPHA, BETA_BETA, size=(batch, n, n)), n)


def token_times(times, c):
    """[B, N, N] per-slot times -> [B, N·N·C] per-token times (slot-major)."""
    return np.repeat(times.reshape(times.shape[0], -1), c, axis=1)


def packed_targets(actions, actions_is_pad, n, c):
    """Targets [B, N·N·C, A] and the loss mask [B, N·N·C] from the dataset's N·C future actions.

    Config k's real slots hold a[t : t+(k+1)C] and its pads zeros; the loss covers real slots whose
    action lies inside the episode (LeRobot's `action_is_pad` marks the ones past its end)."""
    b, h, a = actions.shape
    if h != n * c:
        raise ValueError(f"the dataset gives {h} future actions a sample; N·C = {n}·{c} = {n * c} are needed")
    config, slot, real = suffix_layout(n, c)
    src = slot * c + np.arange(n * n * c) % c  # which future action each packed token holds
    targets = np.where(real[None, :, None], actions[:, src], 0.0).astype(actions.dtype)
    loss_mask = real[None, :] & ~actions_is_pad[:, src]
    return targets, loss_mask


def block_mask(valid, marks):
    """The mask algebra every variant shares (LeRobot's `make_att_2d_masks`): [B, T, T] (query,
    key), allowed iff both tokens are valid and cumsum(marks)[key] <= cumsum(marks)[query]."""
    block = np.cumsum(marks.astype(np.int64), axis=1)
    return (block[:, None, :] <= block[:, :, None]) & valid[:, :, None] & valid[:, None, :]


def packed_attention_mask(prefix_valid, prefix_marks, n, c, chunk_causal=True):
    """Boolean [B, T, T] (query, key) mask over [prefix ; N configs], T = P + N·N·C.

    `prefix_valid` [B, P] marks real prefix tokens; `prefix_marks` [B, P] are LeRobot's block marks of
    the prefix (SmolVLA's state token has 1)."""
    b, p = prefix_valid.shape
    config, slot, real = suffix_layout(n, c)
    s = len(config)
    first = (np.arange(s) % c) == 0
    marks = np.concatenate([prefix_marks, np.broadcast_to(first, (b, s))], axis=1)
    valid = np.concatenate([prefix_valid.astype(bool), np.broadcast_to(real, (b, s))], axis=1)
    allowed = block_mask(valid, marks)
    # Suffix-to-suffix: the same config only (the cross-config block); for the ablation, the same
    # slot only.
    same = config[:, None] == config[None, :]
    if not chunk_causal:
        same &= slot[:, None] == slot[None, :]
    allowed[:, p:, p:] &= same[None]
    return allowed


def packed_positions(prefix_valid, n, c):
    """Position ids [B, P + N·N·C]: the prefix's cumsum(valid) - 1, then each config restarting at
    the number of valid prefix tokens."""
    b, p = prefix_valid.shape
    config, slot, real = suffix_layout(n, c)
    prefix_pos = np.cumsum(prefix_valid.astype(np.int64), axis=1) - 1
    per_config = np.cumsum(real.reshape(n, n * c).astype(np.int64), axis=1).reshape(-1) - 1
    suffix_pos = prefix_valid.sum(axis=1, keepdims=True) + per_config[None, :]
    return np.concatenate([prefix_pos, suffix_pos], axis=1)


def inference_mask(prefix_valid, prefix_marks, n, c, real, chunk_causal=True):
    """The mask one inference call (a tick with `real` real slots of N) uses, for comparison with
    one config of the packed mask: the prefix as in prefill, the buffer's N·C queries over
    [prefix ; buffer]. [B, P + N·C, P + N·C]."""
    b, p = prefix_valid.shape
    tok_slot = np.arange(n * c) // c
    tok_real = tok_slot < real
    first = (np.arange(n * c) % c) == 0
    marks = np.concatenate([prefix_marks, np.broadcast_to(first, (b, n * c))], axis=1)
    valid = np.concatenate([prefix_valid.astype(bool), np.broadcast_to(tok_real, (b, n * c))], axis=1)
    allowed = block_mask(valid, marks)
    if not chunk_causal:
        allowed[:, p:, p:] &= (tok_slot[:, None] == tok_slot[None, :])[None]
    return allowed


def require_stream_fields(d, extra):
    """A `*-flashvla` config's buffer settings, as flashvla's loader reads them: `num_buffer_slots`
    and `cold_start_mode` required; `chunk_causal` (flashvla's own field) absent means causal, as in
    FlashVLA's released configs."""
    missing = [k for k in ("num_buffer_slots", "cold_start_mode") if k not in extra]
    if missing:
        raise ValueError(f"{d}/config.json lacks {missing}, which a FlashVLA checkpoint carries")
    extra.setdefault("chunk_causal", True)
