"""The hard protocol's statistics (eval/hypotheses.py) on synthetic results: the pooled paired
difference, the bootstrap interval, McNemar's exact test against hand-computed values, and the
verdicts at each hypothesis' threshold."""

import json
import math
import os
import sys

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))

import hypotheses as H  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(HERE))


def mode(rates, tasks, seeds, rng):
    """A mode whose task i fails a random subset of seeds, succeeding at rates[i]."""
    per = {}
    for t, r in zip(tasks, rates):
        fail = [s for s in seeds if rng.random() >= r]
        per[t] = {"episodes": len(seeds), "successes": len(seeds) - len(fail), "failed_seeds": fail}
    return {"tasks": per}


def results(modes, tasks, seeds):
    with open(os.path.join(ROOT, "eval/configs/hard.json")) as f:
        cfg = json.load(f)
    cfg["tasks"] = tasks
    return {"config": cfg, "seeds": [seeds[0], seeds[-1]], "modes": modes}


def test_mcnemar_matches_the_binomial_by_hand():
    a = np.array([1] * 10 + [0] * 2 + [1] * 5)
    b = np.array([0] * 10 + [1] * 2 + [1] * 5)
    only_a, only_b, p = H.mcnemar(a, b)
    assert (only_a, only_b) == (10, 2)
    assert p == pytest.approx(2 * (1 + 12 + 66) / 4096)
    assert H.mcnemar(a, a)[2] == 1.0


def test_expand_pairs_delays():
    assert H.expand("x-d{2,4} vs y-d{2,4}") == [("x-d2", "y-d2"), ("x-d4", "y-d4")]
    assert H.expand("a vs b") == [("a", "b")]
    with pytest.raises(ValueError):
        H.expand("x-d{2,4} vs y")


def test_identical_modes_differ_by_zero_and_a_better_mode_is_supported():
    tasks = ["t1", "t2", "t3"]
    seeds = list(range(20000, 20050))
    rng = np.random.default_rng(1)
    modes = {}
    for d in ("sync", "d2", "d4", "d6"):
        base = mode([0.5, 0.6, 0.4], tasks, seeds, rng)
        modes[f"flashvla-isolated-{d}"] = base
        modes[f"nocausal-streaming-{d}"] = base  # H2's B: identical to... its A below
        modes[f"flashvla-streaming-{d}"] = base
        # RTC far worse: H3 (streaming vs RTC, non-inferiority) must hold.
        modes[f"flashvla-rtc-{d}"] = mode([0.05, 0.05, 0.05], tasks, seeds, rng)
    modes["lerobot-isolated-sync"] = modes["flashvla-streaming-sync"]
    a = H.analyse(results(modes, tasks, seeds), resamples=2000)
    for name in ("H1", "H2"):
        assert a[name]["difference"] == 0.0 and a[name]["mcnemar"]["p"] == 1.0
        assert a[name]["ci95"] == [0.0, 0.0] and not a[name]["supported"]
    assert a["H3"]["difference"] > 0.3 and a["H3"]["supported"]
    assert a["H3"]["ci95"][0] > 0.2 and a["H3"]["mcnemar"]["p"] < 1e-6
    assert a["H4"]["supported"] and a["H4"]["point_within_5_points"]
    assert set(a["H3"]["per_delay"]) == {f"flashvla-streaming-{d} vs flashvla-rtc-{d}" for d in ("d2", "d4", "d6")}
    assert set(a["H3"]["per_task"]) == set(tasks)
    table = H.markdown(a)
    assert "not supported (CI not above 0)" in table and "supported (CI above −5 points)" in table


def test_the_interval_is_the_seed_bootstrap():
    """One task, one delay: A wins 30 of 50 more than B on the same seeds; the percentile interval
    is that of resampling the 50 per-seed differences, and it is deterministic (default_rng(0))."""
    a = np.zeros((1, 1, 50), np.int8)
    b = np.zeros((1, 1, 50), np.int8)
    a[0, 0, :30] = 1
    lo, hi = H.bootstrap(a, b, resamples=4000)
    assert (lo, hi) == H.bootstrap(a, b, resamples=4000)
    se = math.sqrt(0.6 * 0.4 / 50)
    assert lo == pytest.approx(0.6 - 1.96 * se, abs=0.03) and hi == pytest.approx(0.6 + 1.96 * se, abs=0.03)


def test_missing_modes_leave_a_hypothesis_incomplete():
    tasks, seeds = ["t1"], list(range(20000, 20050))
    rng = np.random.default_rng(0)
    a = H.analyse(results({"flashvla-isolated-d2": mode([0.5], tasks, seeds, rng)}, tasks, seeds), resamples=10)
    assert all("incomplete" in e for e in a.values())
    assert "not yet measured" in H.markdown(a)
