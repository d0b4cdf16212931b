#!/usr/bin/env python3
"""Trains a tiny SmolVLA on the Meta-World demonstrations: LeRobot's stock objective, or FlashVLA's
multi-buffer joint fine-tune (chunk-causal, or the no-causal ablation).

    python train/train.py --config train/configs/stock.json      [--resume] [--seed S] [--steps K]
    python train/train.py --config train/configs/flashvla.json
    python train/train.py --config train/configs/nocausal.json

A run writes into its `out` folder:
- `train_state.pt`: model, optimizer, scheduler and RNG states, saved every `save_every` steps,
  from which `--resume` continues;
- `loss.csv` and `loss.png`: the loss curve;
- `checkpoint/`: the trained policy in LeRobot's layout (`save_pretrained` of the policy and its
  processors), from which `export.py` writes the checkpoint flashvla runs.

The `stock` run trains LeRobot's `SmolVLAPolicy.forward` from scratch (random init, the VLM
included: there is no pretrained tiny SmolVLM). The FlashVLA runs start from the stock run's
checkpoint, as the paper fine-tunes a pretrained policy, add FlashVLA's FiLM time conditioning,
and train `policy.flashvla_loss`. The data comes through LeRobot's `LeRobotDataset` (with
`delta_timestamps` for the N·C future actions and its `action_is_pad`), and the batches pass through
LeRobot's own preprocessor (tokenizer, normaliser).
"""

import argparse
import copy
import csv
import json
import os
import shutil
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
# OpenMP threads that spin while waiting collapse throughput 10x on a shared 2-core machine.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

import mw  # noqa: E402
import policy as P  # noqa: E402

KINDS = ("stock", "flashvla", "nocausal")
REQUIRED = ("kind", "dataset", "out", "steps", "batch_size", "chunk_size", "n_action_steps", "optim", "seed")
# `model` (the tiny SmolVLM's dims) only for the stock run: a fine-tune inherits its checkpoint's.
OPTIONAL = {"model": None, "init": None, "slots": None, "log_every": 50, "save_every": 1000, "tasks": None, "threads": 2}


def load_run(path):
    with open(path) as f:
        run = json.load(f)
    run.pop("_comment", None)
    missing = [k for k in REQUIRED if k not in run]
    unknown = sorted(set(run) - set(REQUIRED) - set(OPTIONAL))
    if missing or unknown:
        raise SystemExit(f"{path}: missing keys {missing}, unknown keys {unknown}")
    if run["kind"] not in KINDS:
        raise SystemExit(f"{path}: kind {run['kind']!r} is not one of {KINDS}")
    for k, v in OPTIONAL.items():
        run.setdefault(k, v)
    if run["kind"] == "stock" and not run["model"]:
        raise SystemExit(f"{path}: the stock run needs `model`, the tiny SmolVLM's dimensions")
    if run["kind"] != "stock" and (not run["init"] or not run["slots"]):
        raise SystemExit(f"{path}: a FlashVLA run needs `init` (the stock run's out folder) and `slots` (N)")
    return run


def horizon(run):
    """Future actions a sample needs: H for stock, N·C for the packed FlashVLA sample."""
    return run["chunk_size"] * (run["slots"] if run["kind"] != "stock" else 1)


def tokenizer_corpus(tasks):
    """The prompts the tiny tokenizer is trained on: the easy prompts (mw.TASK_PROMPTS) where
    every task is among them, as the shipped checkpoints were made; else every known prompt."""
    if all(t in mw.TASK_PROMPTS for t in tasks):
        return sorted(mw.TASK_PROMPTS.values())
    return sorted(mw.PROMPTS.values())


def open_dataset(run):
    """The LeRobotDataset, checked against what this recipe expects."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = run["dataset"]
    if not os.path.isdir(os.path.join(root, "meta")):
        raise SystemExit(f"no LeRobot dataset at {root}: record it first with "
                         f"`python train/record_demos.py --config train/configs/demos.json`")
    ds = LeRobotDataset("flashvla/metaworld-demos", root=root,
                        delta_timestamps={"action": [i / mw.FPS for i in range(horizon(run))]})
    feats = ds.meta.features
    want = {mw.IMAGE_KEY: None, "observation.state": (mw.STATE_DIM,), "action": (mw.ACTION_DIM,)}
    for key, shape in want.items():
        if key not in feats:
            raise SystemExit(f"{root} has no feature {key!r} (it has {sorted(feats)}): not a Meta-World demo set")
        if shape and tuple(feats[key]["shape"]) != shape:
            raise SystemExit(f"{root}: {key} has shape {feats[key]['shape']}, expected {list(shape)}")
    tasks = list(ds.meta.tasks.index)
    if run["tasks"]:
        unknown = [t for t in run["tasks"] if t not in mw.PROMPTS]
        if unknown:
            raise SystemExit(f"tasks {unknown} have no prompt in mw.PROMPTS: add one")
        want_prompts = [mw.PROMPTS[t] for t in run["tasks"]]
        absent = [p for p in want_prompts if p not in tasks]
        if absent:
            raise SystemExit(f"{root} holds the tasks {tasks}, not {absent}: record them or fix `tasks`")
    return ds


def cache_dataset(ds):
    """Every sample of `ds` decoded once into memory (images as uint8), cached beside the dataset
    folder for the runs that read the same horizon."""
    root = ds.root.as_posix().rstrip("/")
    path = f"{root}.samples-h{len(ds.delta_timestamps['action'])}.pt"
    key = (ds.root.as_posix(), ds.num_frames, ds.num_episodes, len(ds.delta_timestamps["action"]))
    if os.path.exists(path):
        cached = torch.load(path, weights_only=False)
        if cached["key"] == key:
            return cached
    from tqdm import tqdm

    n = len(ds)
    first = ds[0]
    h = first["action"].shape[0]
    img = torch.empty((n, *first[mw.IMAGE_KEY].shape), dtype=torch.uint8)
    state = torch.empty((n, mw.STATE_DIM))
    action = torch.empty((n, h, mw.ACTION_DIM))
    pad = torch.empty((n, h), dtype=torch.bool)
    task = []
    for i in tqdm(range(n), desc="decoding samples", unit="frame"):
        s = ds[i]
        img[i] = (s[mw.IMAGE_KEY] * 255).round().to(torch.uint8)
        state[i], action[i], pad[i] = s["observation.state"], s["action"], s["action_is_pad"]
        task.append(s["task"])
    cached = {"key": key, "image": img, "state": state, "action": action, "action_is_pad": pad, "task": task}
    torch.save(cached, path)
    return cached


def batch_at(samples, idx):
    return {mw.IMAGE_KEY: samples["image"][idx].float() / 255, "observation.state": samples["state"][idx],
            "action": samples["action"][idx], "action_is_pad": samples["action_is_pad"][idx],
            "task": [samples["task"][i] for i in idx.tolist()]}


def make_policy(run, ds, out):
    """The stock policy from scratch, or a FlashVLA run's policy from the stock checkpoint."""
    from lerobot.utils.feature_utils import dataset_to_policy_features

    if run["kind"] == "stock":
        vlm_dir = os.path.join(out, "tiny_smolvlm")
        P.make_vlm(vlm_dir, run["model"], tokenizer_corpus(run["tasks"]))
        cfg = P.policy_config(run, dataset_to_policy_features(ds.meta.features), os.path.abspath(vlm_dir))
        policy, pre, post = P.build(cfg, ds.meta.stats)
        return policy, pre, post
    init = os.path.join(run["init"], "checkpoint")
    if not os.path.isdir(init):
        raise SystemExit(f"{run['init']} has no checkpoint/: train the stock run first")
    policy, pre, post = P.load_checkpoint(init)
    # A fine-tune of C-action chunks in N slots; the stock checkpoint's stats and tokenizer carry over.
    policy.config.chunk_size = run["chunk_size"]
    policy.config.n_action_steps = run["n_action_steps"]
    P.apply_optim(policy.config, run)
    P.install_film(policy)
    return policy, pre, post


def save_checkpoint(policy, pre, post, run, out):
    d = os.path.join(out, "checkpoint")
    tmp = d + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    policy.save_pretrained(tmp)
    pre.save_pretrained(tmp)
    post.save_pretrained(tmp)
    vlm = policy.config.vlm_model_name
    shutil.copytree(vlm, os.path.join(tmp, "tiny_smolvlm"))
    P.write_run_config(tmp, run)
    shutil.rmtree(d, ignore_errors=True)
    os.replace(tmp, d)
    return d


def plot(csv_path, png_path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps, loss = [], []
    with open(csv_path) as f:
        for row in csv.DictReader(f):
            steps.append(int(row["step"]))
            loss.append(float(row["loss"]))
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ax.plot(steps, loss, lw=0.8, alpha=0.4, label="per log interval")
    if len(loss) >= 10:
        k = max(len(loss) // 40, 2)
        smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1:], smooth, lw=1.6, label=f"moving mean of {k}")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("flow-matching loss")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--resume", action="store_true", help="continue from out/train_state.pt")
    ap.add_argument("--seed", type=int, help="replaces the config's seed")
    ap.add_argument("--steps", type=int, help="replaces the config's step count")
    ap.add_argument("--out", help="replaces the config's out folder")
    ap.add_argument("--dataset", help="replaces the config's dataset folder")
    args = ap.parse_args()
    run = load_run(args.config)
    for k in ("seed", "steps", "out", "dataset"):
        if getattr(args, k) is not None:
            run[k] = getattr(args, k)
    torch.set_num_threads(run["threads"])
    out = run["out"]
    state_path = os.path.join(out, "train_state.pt")
    if not args.resume and os.path.exists(state_path):
        raise SystemExit(f"{out} already holds a run: pass --resume to continue it, or remove the folder")
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "run.json"), "w") as f:
        json.dump(run, f, indent=1)

    torch.manual_seed(run["seed"])
    ds = open_dataset(run)
    samples = cache_dataset(ds)
    policy, pre, post = make_policy(run, ds, out)
    policy.train()
    cfg = policy.config
    optimizer = cfg.get_optimizer_preset().build(policy.parameters())
    scheduler = cfg.get_scheduler_preset().build(optimizer, run["steps"])
    gen = torch.Generator().manual_seed(run["seed"])
    rng = np.random.default_rng(run["seed"])
    step = 0
    if args.resume and os.path.exists(state_path):
        st = torch.load(state_path, weights_only=False)
        policy.load_state_dict(st["model"])
        optimizer.load_state_dict(st["optimizer"])
        scheduler.load_state_dict(st["scheduler"])
        gen.set_state(st["generator"])
        rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
        step = st["step"]
        print(f"resuming {out} at step {step}")

    def save_state():
        tmp = state_path + ".tmp"
        torch.save({"model": policy.state_dict(), "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                    "generator": gen.get_state(), "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                    "step": step}, tmp)
        os.replace(tmp, state_path)

    csv_path = os.path.join(out, "loss.csv")
    # `seconds` is the run's training wall time, summed over resumed segments (steps redone after
    # a stop between saves count once, in the segment that kept them).
    seconds_before = 0.0
    if step == 0:
        with open(csv_path, "w") as f:
            f.write("step,loss,lr,seconds\n")
    else:  # drop rows logged after the state we resumed from
        with open(csv_path) as f:
            rows = [r for r in f.read().splitlines()[1:] if int(r.split(",")[0]) <= step]
        seconds_before = float(rows[-1].split(",")[3]) if rows else 0.0
        with open(csv_path, "w") as f:
            f.write("step,loss,lr,seconds\n" + "".join(r + "\n" for r in rows))

    from tqdm import tqdm

    n, c = run["slots"], run["chunk_size"]
    # The shipped checkpoints' draws: times from `rng`, noise from `gen` (which also shuffles).
    draws = P.BatchDraws(rng, gen)
    params = [p for p in policy.parameters() if p.requires_grad]
    n_samples = len(samples["task"])
    perm, cursor = torch.randperm(n_samples, generator=gen), 0
    bar = tqdm(total=run["steps"], initial=step, desc=f"{run['kind']:>8}", unit="step", dynamic_ncols=True)
    acc, acc_n, started = 0.0, 0, time.time()
    while step < run["steps"]:
        if cursor + run["batch_size"] > n_samples:
            perm, cursor = torch.randperm(n_samples, generator=gen), 0
        idx = perm[cursor:cursor + run["batch_size"]]
        cursor += run["batch_size"]
        batch = pre(batch_at(samples, idx))
        if run["kind"] == "stock":
            loss, _ = policy.forward(batch)
        else:
            loss = P.flashvla_loss(policy, batch, n, c, draws, chunk_causal=run["kind"] == "flashvla")
        if not torch.isfinite(loss):
            raise SystemExit(f"step {step}: the loss is {loss.item()}; lower the learning rate or check the data")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.optimizer_grad_clip_norm)
        optimizer.step()
        scheduler.step()
        step += 1
        acc += loss.item()
        acc_n += 1
        bar.update(1)
        if step % run["log_every"] == 0 or step == run["steps"]:
            mean = acc / acc_n
            lr = scheduler.get_last_lr()[0]
            bar.set_postfix(loss=f"{mean:.4f}", lr=f"{lr:.1e}")
            with open(csv_path, "a") as f:
                f.write(f"{step},{mean:.6f},{lr:.3e},{seconds_before + time.time() - started:.1f}\n")
            acc, acc_n = 0.0, 0
        if step % run["save_every"] == 0 or step == run["steps"]:
            save_state()
            plot(csv_path, os.path.join(out, "loss.png"), f"{run['kind']} ({os.path.basename(out)})")
    bar.close()
    policy.eval()
    d = save_checkpoint(policy, pre, post, run, out)
    print(f"wrote {d}; loss curve {os.path.join(out, 'loss.png')}")


if __name__ == "__main__":
    main()
