#!/usr/bin/env python3
"""The scripted experts as controls: success and episode lengths, clean and DART-noised.

    python eval/expert_check.py --config eval/configs/hard.json        # the protocol's tasks, checked
    python eval/expert_check.py --tasks stick-pull-v3 assembly-v3 --seed-base 20000 --episodes 50

Each episode runs Meta-World's scripted expert exactly as the demonstrations do
(`mw.expert_episode`, the env of `train/mw.py`): clean, and with the demonstrations' Gaussian action
noise (seeded per episode, DART-style). Lengths are steps to the first success. A zero-action
policy on the same seeds checks that doing nothing does not succeed. No policy and no images are
involved: these are controls of the tasks, not results of any mode.

Expert episodes always run to Meta-World's own limit (500 steps), so the lengths, and the episode
limit the protocol's rule proposes from them (`proposed_limit`), do not depend on any limit. With
`--config` the tasks (the protocol's and its reserves), seeds, episode limits, noise and floor come
from the protocol file; success within each task's limit is reported too, and the check fails
unless every task's expert reaches the floor within its limit, clean and noised, no limit is under
the rule's, and no zero-action episode succeeds within the limit.
"""

import argparse
import json
import math
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "train"))

import numpy as np  # noqa: E402

import mw  # noqa: E402
from closed_loop import wilson  # noqa: E402

# The demonstrations' action noise (train/configs/demos.json) and the protocol's default rule for
# the episode limit: 1.5 x the expert's p95 length (the longer of clean and noised), rounded up to
# 10 steps, plus the streaming cold start (N - 1) * E, at most Meta-World's 500 steps.
NOISE = 0.1
LIMIT_FACTOR = 1.5
COLD_START = 24


def proposed_limit(p95, factor=LIMIT_FACTOR, cold_start=COLD_START):
    return min(mw.MAX_STEPS, 10 * math.ceil(factor * p95 / 10) + cold_start)


def lengths(steps):
    s = np.asarray(steps, dtype=float)
    if not len(s):
        return None
    return {"mean": round(float(s.mean()), 1), "p50": float(np.percentile(s, 50)),
            "p95": float(np.percentile(s, 95)), "max": int(s.max())}


def zero_action_successes(task, seeds, max_steps):
    wins = 0
    for s in seeds:
        task.reset(s)
        for _ in range(max_steps):
            _, ok, trunc = task.step(np.zeros(mw.ACTION_DIM, np.float32))
            if ok or trunc:
                break
        wins += ok
    return wins


def check_task(name, seeds, noise, limit=None, zero=True):
    """The expert's clean and noised runs and the zero-action control of one task. Expert episodes
    run to Meta-World's own limit, so lengths (and the proposed limit) do not depend on `limit`;
    success within `limit` is reported beside them."""
    task = mw.Task(name, image_size=0)
    out = {}
    t0 = time.time()
    try:
        for label, std in (("clean", 0.0), ("noised", noise)):
            runs = [(s, *mw.expert_episode(task, s, std)) for s in seeds]
            wins = [n for _, ok, n in runs if ok]
            r = {"noise_std": std, "episodes": len(runs), "successes": len(wins), "success_rate": len(wins) / len(runs),
                 "ci95": [round(x, 4) for x in wilson(len(wins), len(runs))], "steps_to_success": lengths(wins),
                 "failed_seeds": [s for s, ok, _ in runs if not ok]}
            if limit is not None:
                within = sum(n <= limit for n in wins)
                r["within_limit"] = {"limit": limit, "successes": within, "success_rate": within / len(runs),
                                     "ci95": [round(x, 4) for x in wilson(within, len(runs))]}
            out[label] = r
        if zero:
            out["zero_action"] = {"successes": zero_action_successes(task, seeds, limit or mw.MAX_STEPS),
                                  "episodes": len(seeds), "steps": limit or mw.MAX_STEPS}
    finally:
        task.close()
    p95 = [out[k]["steps_to_success"]["p95"] for k in ("clean", "noised") if out[k]["steps_to_success"]]
    out["proposed_limit"] = proposed_limit(max(p95)) if p95 else None
    out["seconds"] = round(time.time() - t0, 1)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", help="a protocol file (eval/configs/hard.json): its tasks, reserves, seeds and limits")
    ap.add_argument("--tasks", nargs="*", help="Meta-World tasks (replaces the config's)")
    ap.add_argument("--seed-base", type=int, default=20_000)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--noise", type=float, default=NOISE, help="the demonstrations' action noise σ")
    ap.add_argument("--no-zero", action="store_true", help="skip the zero-action control")
    ap.add_argument("--out", help="results JSON")
    args = ap.parse_args()
    limits, floor = {}, None
    if args.config:
        with open(args.config) as f:
            proto = json.load(f)
        tasks = proto["tasks"] + proto.get("reserves", [])
        limits = proto["episode_limits"]
        ev = proto["seeds"]["eval"]
        seeds = list(range(ev["start"], ev["start"] + ev["per_task"]))
        noise = proto["demos"]["action_noise"]
        floor = proto["expert_floor"]
    else:
        tasks, noise = None, args.noise
        seeds = list(range(args.seed_base, args.seed_base + args.episodes))
    if args.tasks:
        if args.config and set(args.tasks) - set(tasks):
            raise SystemExit(f"{sorted(set(args.tasks) - set(tasks))} not in {args.config}'s tasks or reserves")
        tasks = args.tasks
    if not tasks:
        raise SystemExit("no tasks: give --config or --tasks")
    results = {"seeds": [seeds[0], seeds[-1]], "noise_std": noise, "mujoco_gl": os.environ.get("MUJOCO_GL"), "tasks": {}}
    for name in tasks:
        r = check_task(name, seeds, noise, limits.get(name), zero=not args.no_zero)
        results["tasks"][name] = r
        c, n = r["clean"], r["noised"]
        fmt = lambda x: (f"{100 * x['success_rate']:5.1f}%"
                         + (f" ({100 * x['within_limit']['success_rate']:.0f}% within limit)" if "within_limit" in x else "")
                         + " len p50/p95/max "
                         + ("/".join(f"{x['steps_to_success'][k]:g}" for k in ("p50", "p95", "max")) if x["steps_to_success"] else "-"))
        print(f"{name:>22}: clean {fmt(c)} | noised σ={noise:g} {fmt(n)} | zero "
              f"{r.get('zero_action', {}).get('successes', '-')}/{len(seeds)} | limit "
              f"{limits.get(name, '-')} (rule: {r['proposed_limit']}) | {r['seconds']} s", flush=True)
    results["command"] = " ".join(["python", "eval/expert_check.py"] + sys.argv[1:])
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)
        print(f"wrote {args.out}")
    if floor is not None:
        bad = [f"{name} {k} {100 * r[k]['within_limit']['success_rate']:.0f}%" for name, r in results["tasks"].items()
               for k in ("clean", "noised") if r[k]["within_limit"]["success_rate"] < floor]
        bad += [f"{name} limit {limits[name]} under the rule's {r['proposed_limit']}" for name, r in results["tasks"].items()
                if r["proposed_limit"] and limits[name] < r["proposed_limit"]]
        bad += [f"{name} zero-action {r['zero_action']['successes']}" for name, r in results["tasks"].items()
                if r.get("zero_action", {}).get("successes")]
        if bad:
            raise SystemExit(f"FAILED: below the expert floor {floor:.0%} or solved by zero actions: " + "; ".join(bad))
        print(f"every task's expert reaches {floor:.0%} clean and noised within its limit, every limit follows the "
              "rule, and zero actions never succeed")


if __name__ == "__main__":
    main()
