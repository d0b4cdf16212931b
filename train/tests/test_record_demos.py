"""record_demos.py's per-task episode limits (the hard protocol's), without LeRobot or rendering.

Run: `python -m pytest train/tests` (numpy, Meta-World and pytest only).
"""

import os
import sys

import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import mw  # noqa: E402
import record_demos as R  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_limits_default_to_metaworlds_and_take_the_configs():
    easy = R.load_config(os.path.join(ROOT, "train/configs/demos.json"), R.DEFAULTS)
    assert set(R.episode_limits(easy).values()) == {mw.MAX_STEPS}
    hard = R.load_config(os.path.join(ROOT, "train/configs/demos-hard.json"), R.DEFAULTS)
    limits = R.episode_limits(hard)
    assert list(limits) == hard["tasks"] and limits == hard["episode_limits"]


def test_bad_limits_are_errors():
    cfg = dict(R.DEFAULTS, tasks=["reach-v3"])
    with pytest.raises(SystemExit, match="not among the tasks"):
        R.episode_limits(dict(cfg, episode_limits={"push-v3": 100}))
    with pytest.raises(SystemExit, match="must lie in"):
        R.episode_limits(dict(cfg, episode_limits={"reach-v3": 501}))


def test_an_episode_past_its_limit_is_not_kept():
    class Blind(mw.Task):
        def image(self):  # no renderer: the frame's content does not matter here
            return None

    task = Blind("reach-v3", image_size=0)
    try:
        ok, steps = mw.expert_episode(task, 0, 0.1)
        assert ok and steps > 2
        assert len(R.record_episode(task, 0, 0.1, steps)) == steps
        assert R.record_episode(task, 0, 0.1, steps - 1) is None
    finally:
        task.close()
