"""The pre-registered hard-task protocol (`eval/configs/hard.json`) is well formed and says what
eval/README.md says it does: tasks from LeRobot's medium / hard / very-hard groups, seeds disjoint
from every demonstration seed, delays within E, every family at every delay, limits that follow
the rule over the recorded expert controls, and the hypotheses as the issue states them."""

import json
import os
import sys

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.join(ROOT, "eval"))
sys.path.insert(0, os.path.join(ROOT, "train"))

import mw  # noqa: E402
from expert_check import proposed_limit  # noqa: E402

# LeRobot's envs/metaworld_config.json, DIFFICULTY_TO_TASKS, the groups the protocol draws from.
LEROBOT_GROUPS = {
    "medium": ["basketball-v3", "bin-picking-v3", "box-close-v3", "coffee-pull-v3", "coffee-push-v3", "hammer-v3",
               "peg-insert-side-v3", "push-wall-v3", "soccer-v3", "sweep-v3", "sweep-into-v3"],
    "hard": ["assembly-v3", "hand-insert-v3", "pick-out-of-hole-v3", "pick-place-v3", "push-v3", "push-back-v3"],
    "very_hard": ["shelf-place-v3", "disassemble-v3", "stick-pull-v3", "stick-push-v3", "pick-place-wall-v3"],
}


def load(path):
    with open(os.path.join(ROOT, path)) as f:
        return json.load(f)


@pytest.fixture(scope="module")
def proto():
    return load("eval/configs/hard.json")


def seed_range(r, n=None):
    return set(range(r["start"], r["start"] + r["per_task"])) if "per_task" in r else set(range(r["start"], r["end"] + 1))


def test_tasks_are_four_to_six_from_lerobots_harder_groups(proto):
    tasks, reserves, out = proto["tasks"], proto["reserves"], proto.get("swapped_out", [])
    everything = tasks + reserves + out
    assert 4 <= len(tasks) <= 6 and len(set(everything)) == len(everything)
    for t in everything:
        group = proto["task_groups"][t]
        assert t in LEROBOT_GROUPS[group], (t, group)
        assert t in mw.PROMPTS and proto["task_stages"][t]
        assert mw._expert_class(t).__name__.endswith("V3Policy")


def test_seeds_are_disjoint_from_every_demonstration_seed(proto):
    s = proto["seeds"]
    ev, screen, demos = seed_range(s["eval"]), seed_range(s["screening"]), seed_range(s["demos"])
    assert len(ev) == proto["episodes"] == 50
    easy_demos, easy_eval = set(range(0, 100)), set(range(10_000, 10_050))
    assert not ev & (demos | easy_demos | screen | easy_eval)
    assert not screen & (demos | easy_demos | easy_eval)
    assert proto["lerobot_check"]["seed"] in screen


def test_delays_modes_and_hypotheses(proto):
    e, delays = proto["horizon"], proto["delays"]
    assert delays == [0, 1, 2, 4, 6] and all(0 <= d <= e for d in delays) and proto["rtc"]["execution_horizon"] == e
    names = [m["name"] for m in proto["modes"]]
    assert len(names) == len(set(names))
    families = {}
    for m in proto["modes"]:
        families.setdefault(m["family"], []).append(m["delay"])
    # LeRobot's stock policy runs synchronously only; every other family runs at every delay.
    assert families.pop("LeRobot PyTorch, stock isolated") == [0]
    assert len(families) == 4 and all(sorted(ds) == delays for ds in families.values())
    assert [m["name"] for m in proto["modes"] if m.get("rtc")] == [f"flashvla-rtc-{x}" for x in ("sync", "d1", "d2", "d4", "d6")]
    h = proto["hypotheses"]
    assert sorted(h) == ["H1", "H2", "H3", "H4"]
    assert h["H1"]["statement"] == "streaming at d >= 2 beats naive isolated async"
    assert h["H2"]["statement"] == "causal beats no-causal at d >= 2"
    assert h["H3"]["statement"] == "streaming matches or beats RTC at d >= 2"
    assert h["H4"]["statement"] == "streaming synchronous stays within 5 points of stock synchronous"
    for hyp in h.values():
        for name in hyp["comparison"].replace(" vs ", " ").split():
            if "{" in name:
                stem, ds = name.split("{")
                assert all(stem + d in names for d in ds.rstrip("}").split(",")), name
            else:
                assert name in names, name


def test_limits_follow_the_rule_over_the_recorded_expert_controls(proto):
    assert proposed_limit(110.1) == 194 and proposed_limit(96) == 174 and proposed_limit(400) == 500
    controls = load("eval/results/hard-expert.json")
    ev = proto["seeds"]["eval"]
    assert controls["seeds"] == [ev["start"], ev["start"] + ev["per_task"] - 1]
    assert controls["noise_std"] == proto["demos"]["action_noise"]
    for t in proto["tasks"] + proto["reserves"] + proto.get("swapped_out", []):
        limit, c = proto["episode_limits"][t], controls["tasks"][t]
        assert c["proposed_limit"] <= limit <= mw.MAX_STEPS, t
        for k in ("clean", "noised"):
            assert c[k]["within_limit"]["limit"] == limit
            assert c[k]["within_limit"]["success_rate"] >= proto["expert_floor"], (t, k)
        assert c["zero_action"]["successes"] == 0
        assert proto["expert_controls"][t]["clean"]["success_within_limit"] == c["clean"]["within_limit"]["success_rate"]


def test_expert_episode_is_seeded():
    task = mw.Task("reach-v3", image_size=0)
    try:
        clean = mw.expert_episode(task, 20_000)
        noised = [mw.expert_episode(task, 20_000, 0.1) for _ in range(2)]
    finally:
        task.close()
    assert clean[0] and noised[0] == noised[1] and noised[0][0]


def test_the_demo_config_records_what_the_protocol_says(proto):
    demos = load(proto["demos"]["config"])
    # Registered order (v1): the tasks, then the reserves; a swap moves a reserve into a task's place.
    registered = proto["versions"][0]
    assert registered["version"] == 1
    assert sorted(demos["tasks"]) == sorted(proto["tasks"] + proto["reserves"] + proto.get("swapped_out", []))
    assert demos["episode_limits"] == {t: proto["episode_limits"][t] for t in demos["tasks"]}
    assert demos["action_noise"] == proto["demos"]["action_noise"]
    assert demos["episodes_per_task"] == proto["demos"]["episodes_per_task"]
    used = set(range(demos["seed"], demos["seed"] + demos["episodes_per_task"]))
    assert used <= seed_range(proto["seeds"]["demos"])


def test_closed_loop_runs_the_protocols_seeds_limits_and_rtc_settings(proto):
    import closed_loop

    assert closed_loop.eval_seeds(proto) == list(range(20_000, 20_050))
    assert closed_loop.eval_seeds(load("eval/configs/benchmark.json"))[:2] == [10_000, 10_001]
    assert closed_loop.episode_limit(proto, "assembly-v3") == proto["episode_limits"]["assembly-v3"]
    assert closed_loop.episode_limit(load("eval/configs/benchmark.json"), "push-v3") == mw.MAX_STEPS
    # RTC modes serve with the protocol's RTC settings, under flashvla serve's flag names.
    r = proto["rtc"]
    assert closed_loop.rtc_args(proto) == [
        "--rtc", "--rtc-schedule", "linear", "--rtc-max-guidance-weight", str(r["max_guidance_weight"]),
        "--rtc-execution-horizon", str(r["execution_horizon"])]
    assert r["execution_horizon"] == proto["horizon"]
    rtc_modes = [m for m in proto["modes"] if m.get("rtc")]
    assert [m["delay"] for m in rtc_modes] == proto["delays"]
    assert all(m["runtime"] == "flashvla" and m["checkpoint"].endswith("hard-stock") for m in rtc_modes)


def test_every_version_is_listed_with_its_reason(proto):
    versions = proto["versions"]
    assert [v["version"] for v in versions] == list(range(1, proto["version"] + 1))
    assert all(v["change"] and v["reason"] and v["date"] for v in versions)


def test_the_headroom_swap_follows_the_registered_rule(proto):
    """v4: every task's screening rate from the recorded files; a task at >= 49/50 or <= 2/50 was
    swapped for the first untried reserve whose own rate lies strictly between, in its place; the
    mean lies in the target."""
    h = proto["headroom"]["result"]
    rates = {}
    for path in h["files"]:
        for t, r in load(path)["modes"]["flashvla-isolated-sync"]["tasks"].items():
            rates[t] = r["successes"]
            assert r["episodes"] == 50
    assert rates == h["successes_of_50"]
    registered = ["pick-place-wall-v3", "shelf-place-v3", "assembly-v3", "bin-picking-v3", "stick-push-v3"]
    reserves = ["disassemble-v3", "peg-insert-side-v3"]
    final = []
    for t in registered:
        while not 2 < rates[t] < 49:
            t = reserves.pop(0)
        final.append(t)
    assert final == proto["tasks"] and reserves == proto["reserves"]
    mean = sum(rates[t] for t in final) / (50 * len(final))
    assert 0.4 <= mean <= 0.9 and mean == pytest.approx(h["mean_after_swaps"])
