"""The packed training sample's rules, checked token by token against the reference's statement of
them (`shared/reference/flashvla-reference.md` §4), independent of the training loop and of torch.

Run: `python -m pytest train/tests` (numpy and pytest only).
"""

import itertools
import os
import sys

import numpy as np
import pytest

# The rules live in the LeRobot plugin (its training side packs with them); the module is numpy
# only, so it is imported on its own, without the plugin package (which needs LeRobot).
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "python", "lerobot_plugin",
                                "lerobot_policy_flashvla"))

import packing  # noqa: E402

SHAPES = [(2, 1), (2, 3), (3, 2), (4, 8), (5, 3)]


def prefix(rng, b=2, p=7):
    """A SmolVLA-like prefix: image and language tokens (mark 0), some language padding, and a
    final state token (mark 1), per sample."""
    valid = np.ones((b, p), bool)
    for s in range(b):
        n_pad = rng.integers(0, 3)
        valid[s, p - 1 - n_pad:p - 1] = False  # language padding before the state token
    marks = np.zeros((b, p), np.int64)
    marks[:, -1] = 1
    return valid, marks


def who(n, c, p, g):
    """(kind, config, slot) of global token g."""
    if g < p:
        return "prefix", None, None
    i = g - p
    return "suffix", i // (n * c), (i % (n * c)) // c


@pytest.mark.parametrize("n,c", SHAPES)
@pytest.mark.parametrize("chunk_causal", [True, False])
def test_mask_rules(n, c, chunk_causal):
    rng = np.random.default_rng(n * 10 + c)
    valid, marks = prefix(rng)
    b, p = valid.shape
    m = packing.packed_attention_mask(valid, marks, n, c, chunk_causal)
    t = p + n * n * c
    assert m.shape == (b, t, t)
    for s, q, k in itertools.product(range(b), range(t), range(t)):
        kq, cq, sq = who(n, c, p, q)
        kk, ck, sk = who(n, c, p, k)
        q_pad = kq == "suffix" and sq > cq
        k_pad = kk == "suffix" and sk > ck
        got = m[s, q, k]
        if q_pad or k_pad:
            assert not got, "pads never attend and are never attended"
        elif kq == "prefix" and kk == "suffix":
            assert not got, "the prefix never sees action tokens"
        elif kk == "prefix":
            want = valid[s, k] and valid[s, q] if kq == "prefix" else valid[s, k]
            if kq == "prefix" and k == p - 1 and q != p - 1:
                want = False  # images and language do not see the state token
            assert got == want
        else:
            # Both real action tokens.
            if cq != ck:
                assert not got, "config k's queries never see another config's action tokens"
            elif chunk_causal:
                assert got == (sk <= sq), "slot i sees slots j <= i of its config, never j > i"
            else:
                assert got == (sk == sq), "the ablation sees its own slot only"


@pytest.mark.parametrize("n,c", SHAPES)
@pytest.mark.parametrize("chunk_causal", [True, False])
def test_each_config_is_an_inference_call(n, c, chunk_causal):
    """Config k's rows and columns (with the prefix) are exactly the mask of cold-start call k
    (k+1 real slots), and its positions are that call's positions."""
    rng = np.random.default_rng(7)
    valid, marks = prefix(rng)
    b, p = valid.shape
    packed = packing.packed_attention_mask(valid, marks, n, c, chunk_causal)
    pos = packing.packed_positions(valid, n, c)
    for k in range(n):
        cols = np.r_[0:p, p + k * n * c:p + (k + 1) * n * c]
        sub = packed[:, cols][:, :, cols]
        want = packing.inference_mask(valid, marks, n, c, real=k + 1, chunk_causal=chunk_causal)
        np.testing.assert_array_equal(sub, want)
        # Inference: suffix positions = valid prefix count + cumsum(suffix valid) - 1.
        real = (np.arange(n * c) // c) < k + 1
        want_pos = valid.sum(1, keepdims=True) + np.cumsum(real)[None] - 1
        np.testing.assert_array_equal(pos[:, p + k * n * c:p + (k + 1) * n * c], want_pos)
    np.testing.assert_array_equal(pos[:, :p], np.cumsum(valid, 1) - 1)


@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_times_inside_their_segments(n):
    rng = np.random.default_rng(n)
    t = packing.sample_times(rng, 4000, n)
    assert t.shape == (4000, n, n)
    for k, i in itertools.product(range(n), range(n)):
        if i > k:
            assert np.all(t[:, k, i] == 1.0), "pads at t = 1"
            continue
        lo, hi = packing.segment(n, k, i)
        assert np.all((t[:, k, i] >= lo) & (t[:, k, i] <= hi)), (k, i)
        # Beta(1.5, 1) has mean 0.6: the draw sits 0.6 of the way up its segment on average.
        frac = (t[:, k, i] - lo) / (hi - lo)
        assert abs(frac.mean() - 0.6) < 0.03
    # Independent draws per (sample, config, slot).
    real = t[:, np.tril_indices(n)[0], np.tril_indices(n)[1]]
    if real.shape[1] > 1:
        corr = np.corrcoef(real.T)
        assert np.all(np.abs(corr[~np.eye(len(corr), dtype=bool)]) < 0.1)


@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_inference_uses_the_segments_upper_edge(n):
    """u = 1 gives each real slot the upper edge of its segment, which is the inference grid of the
    call with k+1 real slots (up to the 0.999·t + 0.001 squeeze)."""
    t = packing.per_chunk_times(np.ones((1, n, n)), n)
    for k in range(n):
        grid = packing.inference_times(n, k + 1)
        np.testing.assert_allclose(t[0, k, :k + 1], grid[:k + 1] * packing.TIME_SCALE + packing.TIME_OFFSET)
    np.testing.assert_allclose(packing.inference_times(n, n), (np.arange(n) + 1) / n)


@pytest.mark.parametrize("n,c", SHAPES)
def test_targets_and_loss_mask(n, c):
    rng = np.random.default_rng(3)
    b, a = 3, 4
    actions = rng.normal(size=(b, n * c, a)).astype(np.float32)
    is_pad = np.zeros((b, n * c), bool)
    is_pad[1, n * c - c - 1:] = True  # sample 1's episode ends inside its last slots
    targets, loss = packing.packed_targets(actions, is_pad, n, c)
    for k, i, j in itertools.product(range(n), range(n), range(c)):
        tok = k * n * c + i * c + j
        if i <= k:
            np.testing.assert_array_equal(targets[:, tok], actions[:, i * c + j])
            np.testing.assert_array_equal(loss[:, tok], ~is_pad[:, i * c + j])
        else:
            assert np.all(targets[:, tok] == 0) and not loss[:, tok].any()
    with pytest.raises(ValueError, match="N·C"):
        packing.packed_targets(actions[:, :-1], is_pad[:, :-1], n, c)
