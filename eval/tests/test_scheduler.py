"""The simulated-clock scheduler keeps flashvla's controller semantics (runtime/control/mod.rs):
which steps launch an inference, with which observation, and which chunk each step executes."""

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from scheduler import Scheduler  # noqa: E402


def run(e, d, steps, rows=12, hold_first=0, skip_stale=False):
    """Drives a scheduler whose inference k returns rows tagged (k, row, launch step)."""
    launches = []

    def infer(obs):
        k = len(launches)
        launches.append(obs)
        return [(k, r, obs) for r in range(rows)], k < hold_first

    s = Scheduler(e, d, infer, skip_stale)
    actions = []
    for t in range(steps):
        a, hold = s.act(lambda: t)
        actions.append((a, hold))
    return s, launches, actions


@pytest.mark.parametrize("e", [1, 3, 8])
def test_synchronous_infers_at_every_boundary_and_uses_the_result_at_once(e):
    s, launches, actions = run(e, 0, 5 * e)
    assert launches == list(range(0, 5 * e, e))
    for t, ((k, r, launched_at), _) in enumerate(actions):
        assert (k, r) == (t // e, t % e) and launched_at == t - r


@pytest.mark.parametrize("e,d", [(8, 1), (8, 2), (8, 4), (5, 5), (3, 1)])
def test_async_launches_after_e_minus_d_and_the_chunk_arrives_d_steps_later(e, d):
    steps = 6 * e
    s, launches, actions = run(e, d, steps)
    # The first step has nothing running: it launches and executes at once. Then every chunk's
    # step E - d launches the next, with that step's observation.
    want = [0] + [c * e + (e - d) for c in range(steps // e) if c * e + (e - d) < steps]
    assert launches == want, launches
    for t, ((k, r, launched_at), _) in enumerate(actions):
        chunk = t // e
        assert r == t % e, "every chunk is consumed from row 0, E rows"
        if chunk == 0:
            assert launched_at == 0
        else:
            # The chunk executing now was launched d steps before its first row ran.
            assert launched_at == chunk * e - d, (t, launched_at)
    # Every inference but possibly the last is executed.
    assert s.inferences == len(launches)


def test_cold_start_hold_chunks_run_e_steps_each():
    e, d, n = 8, 2, 4
    s, launches, actions = run(e, d, 6 * e, hold_first=n - 1)
    holds = [h for _, h in actions]
    # Inference 0 at step 0, 1 at step 6, 2 at step 14: the first three chunks are holds.
    assert holds[: 3 * e] == [True] * (3 * e) and not any(holds[3 * e:])
    assert s.hold_chunks == 3


def test_skip_stale_consumes_rows_d_to_d_plus_e():
    s, _, actions = run(8, 2, 24, skip_stale=True)
    assert [r for (k, r, _), _ in actions[8:16]] == list(range(2, 10))


def test_bad_settings_are_errors():
    with pytest.raises(ValueError, match="0 <= d <= E"):
        Scheduler(4, 5, lambda o: None)
    with pytest.raises(ValueError, match="at least 1"):
        Scheduler(0, 0, lambda o: None)
    s = Scheduler(8, 1, lambda o: ([[0.0]] * 4, False))
    with pytest.raises(ValueError, match="cannot serve E = 8"):
        s.act(lambda: None)


@pytest.mark.parametrize("e,d", [(8, 0), (8, 2), (8, 6), (4, 4)])
def test_rtc_hands_over_the_unexecuted_rows_and_consumes_rows_d_to_d_plus_e(e, d):
    """RTC: launch k >= 1 gets the rows of chunk k - 1 not yet executed at its launch step, with
    d. Chunk 0 was waited for and runs from row 0, so launch 1 (at step E - d) gets its rows from
    E - d; later chunks run rows [d, d + E) (d = 0: from 0), so their leftovers start at row E."""
    rows = 16
    calls = []

    def infer(obs, rtc=None):
        k = len(calls)
        calls.append(rtc)
        return [(k, r) for r in range(rows)], False

    s = Scheduler(e, d, infer, rtc=True)
    actions = [s.act(lambda: None)[0] for _ in range(5 * e)]
    assert calls[0] is None
    for k, rtc in enumerate(calls[1:], start=1):
        left, delay = rtc
        start = e - d if k == 1 else e
        assert delay == d and left == [(k - 1, r) for r in range(start, rows)], (k, left)
    assert [r for _, r in actions[:e]] == list(range(e))
    assert [r for _, r in actions[e:2 * e]] == list(range(d, d + e))


def test_rtc_needs_room_for_d_plus_e_rows():
    s = Scheduler(8, 4, lambda o, rtc=None: ([[0.0]] * 10, False), rtc=True)
    for _ in range(8):  # the first chunk was waited for: rows 0..8 of 10 serve
        s.act(lambda: None)
    with pytest.raises(ValueError, match="after skipping d = 4"):
        s.act(lambda: None)
