#!/usr/bin/env python3
"""Records Meta-World's scripted experts into a LeRobotDataset, offline.

    python train/record_demos.py --config train/configs/demos.json

Each task's episodes use seeds `seed + e` (e = 0 .. episodes-1) for the object layout, so the same
config gives the same dataset. The evaluation (`eval/closed_loop.py`) draws its seeds from a
disjoint range. An episode is kept from reset up to and including its first successful step.
Episodes in which the expert fails within Meta-World's 500 steps, or within the task's entry in
`episode_limits` (the hard protocol's limits, `train/configs/demos-hard.json`), are skipped and
counted.

With `action_noise` > 0 the executed action is the expert's plus Gaussian noise (DART-style), while
the recorded label stays the expert's clean action. The policy then sees the small
state deviations it will cause itself, labelled with the expert's correction. The noise is seeded
per episode as well.

Frames are written with LeRobot's own `LeRobotDataset.create` / `add_frame` / `save_episode` /
`finalize`, as PNG images rather than video, because decoding video dominates the data loading on a
2-core machine.
"""

import argparse
import json
import os
import shutil
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import mw  # noqa: E402

DEFAULTS = {
    "tasks": ["reach-v3", "push-v3", "button-press-topdown-v3", "drawer-open-v3"],
    "episodes_per_task": 100,
    "seed": 0,
    "image_size": 64,
    "action_noise": 0.1,
    "episode_limits": {},
    "out": "train/out/metaworld-demos",
    "repo_id": "flashvla/metaworld-demos",
}


def load_config(path, defaults):
    cfg = dict(defaults)
    if path:
        with open(path) as f:
            given = json.load(f)
        unknown = sorted(set(given) - set(defaults) - {"_comment"})
        if unknown:
            raise SystemExit(f"{path}: unknown keys {unknown}; known: {sorted(defaults)}")
        cfg.update(given)
    cfg.pop("_comment", None)
    return cfg


def episode_limits(cfg):
    """Each task's step limit: its `episode_limits` entry, else Meta-World's 500."""
    given = cfg.get("episode_limits", {})
    stray = sorted(set(given) - set(cfg["tasks"]))
    if stray:
        raise SystemExit(f"episode_limits names {stray}, which are not among the tasks {cfg['tasks']}")
    bad = {t: n for t, n in given.items() if not 1 <= n <= mw.MAX_STEPS}
    if bad:
        raise SystemExit(f"episode_limits {bad}: each must lie in 1..{mw.MAX_STEPS} (Meta-World's own limit)")
    return {t: given.get(t, mw.MAX_STEPS) for t in cfg["tasks"]}


def features(image_size):
    return {
        mw.IMAGE_KEY: {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (mw.STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (mw.ACTION_DIM,), "names": None},
    }


def record_episode(task, seed, noise_std, max_steps=mw.MAX_STEPS):
    """One expert episode; returns its frames, or None when the expert does not succeed within
    `max_steps`."""
    frames = []

    def observe(state, label):
        frames.append({mw.IMAGE_KEY: task.image(), "observation.state": state.copy(), "action": label,
                       "task": task.prompt})

    success, _ = mw.expert_episode(task, seed, noise_std, max_steps, observe)
    return frames if success else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", help="JSON file overriding " + ", ".join(DEFAULTS))
    ap.add_argument("--out", help="dataset folder (replaces config 'out')")
    ap.add_argument("--episodes", type=int, help="episodes per task (replaces config)")
    args = ap.parse_args()
    cfg = load_config(args.config, DEFAULTS)
    if args.out:
        cfg["out"] = args.out
    if args.episodes:
        cfg["episodes_per_task"] = args.episodes
    limits = episode_limits(cfg)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    out = cfg["out"]
    if os.path.exists(out):
        shutil.rmtree(out)
    ds = LeRobotDataset.create(cfg["repo_id"], fps=mw.FPS, features=features(cfg["image_size"]), root=out,
                               robot_type="sawyer", use_videos=False)
    summary = {"config": cfg, "tasks": {}}
    start = time.time()
    for name in cfg["tasks"]:
        task = mw.Task(name, cfg["image_size"])
        kept, failed, frames_total = 0, [], 0
        bar = tqdm(range(cfg["episodes_per_task"]), desc=f"{name:>24}", unit="ep")
        for e in bar:
            seed = cfg["seed"] + e
            frames = record_episode(task, seed, cfg["action_noise"], limits[name])
            if frames is None:
                failed.append(seed)
                continue
            for fr in frames:
                ds.add_frame(fr)
            ds.save_episode()
            kept += 1
            frames_total += len(frames)
            bar.set_postfix(kept=kept, failed=len(failed), mean_len=f"{frames_total / kept:.0f}")
        task.close()
        summary["tasks"][name] = {"prompt": mw.PROMPTS[name], "episodes": kept, "frames": frames_total,
                                  "episode_limit": limits[name], "expert_failed_seeds": failed}
    ds.finalize()
    summary["seconds"] = round(time.time() - start, 1)
    with open(os.path.join(out, "recording.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print(json.dumps(summary["tasks"], indent=1))
    print(f"wrote {out} in {summary['seconds']} s")


if __name__ == "__main__":
    main()
