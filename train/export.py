#!/usr/bin/env python3
"""Exports a trained run as the checkpoint flashvla ships, and the parity fixtures its tests use.

    python train/export.py --run train/out/stock    --name metaworld-stock
    python train/export.py --run train/out/flashvla --name metaworld-flashvla
    python train/export.py --run train/out/nocausal --name metaworld-nocausal

`weights/<name>/` gets the run's LeRobot checkpoint as flashvla loads it: `config.json` (type
`smolvla`, or `smolvla-flashvla` with `num_buffer_slots`, `use_adarms_time_cond` and
`chunk_causal`), `model.safetensors`, the processor files with the dataset's normalisation
statistics, and `tiny_smolvlm/` (the VLM config and tokenizer that `vlm_model_name` names).

`tests/fixtures/metaworld/<name>/` gets one real Meta-World observation (a push-v3 frame, its state
and prompt) in `flashvla predict`'s input format and what PyTorch makes of it:
- stock: LeRobot's own preprocessor -> `predict_action_chunk(noise)` -> postprocessor;
- FlashVLA runs: the reference stream over N + 1 ticks, each tick's velocity taken from the
  *training* forward (`policy.packed_velocity`: all N configs packed with the training mask, the
  tick's buffer in the config of its cold-start call, the other configs filled with junk). Before it
  is written, every tick is checked against the same tick run as an inference call over LeRobot's KV
  cache (`policy.tick_velocity`). The Rust tests then hold flashvla's tick to the training model.
"""

import argparse
import json
import os
import shutil
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import save_file  # noqa: E402

import mw  # noqa: E402
import policy as P  # noqa: E402

# The observation the fixtures hold: a seed outside the demonstrations' range.
FIXTURE_TASK, FIXTURE_SEED, FIXTURE_STEPS = "push-v3", 12345, 20


def copy_checkpoint(src, dst):
    shutil.rmtree(dst, ignore_errors=True)
    os.makedirs(dst)
    for f in sorted(os.listdir(src)):
        if f.endswith((".json", ".safetensors")):
            shutil.copy(os.path.join(src, f), dst)
    vlm = os.path.join(dst, P.VLM_DIR)
    os.makedirs(vlm)
    for f in ("config.json", "tokenizer.json", "tokenizer_config.json"):
        shutil.copy(os.path.join(src, P.VLM_DIR, f), vlm)


def observation():
    """A push-v3 observation a few expert steps into episode FIXTURE_SEED: image [3, H, W] in [0,1]
    (as LeRobot's dataset decodes a frame), raw state, prompt."""
    task = mw.Task(FIXTURE_TASK)
    state = task.reset(FIXTURE_SEED)
    for _ in range(FIXTURE_STEPS):
        state, _, _ = task.step(task.expert_action(state))
    img = torch.from_numpy(task.image()).permute(2, 0, 1).contiguous().float() / 255
    task.close()
    return {mw.IMAGE_KEY: img}, torch.from_numpy(state), task.prompt


def save_inputs(d, batch, images, state, task, noise):
    ids = batch["observation.language.tokens"][0]
    mask = batch["observation.language.attention_mask"][0]
    save_file({**images, "observation.state": state.contiguous(),
               "observation.language.tokens": ids.to(torch.int64).contiguous(),
               "observation.language.attention_mask": mask.to(torch.int64).contiguous(),
               "noise": noise.contiguous()},
              os.path.join(d, "inputs.safetensors"), metadata={"task": task})


def meta(name, **extra):
    import lerobot

    return {"generator": f"train/export.py --name {name}", "lerobot": lerobot.__version__,
            "torch": torch.__version__, **{k: str(v) for k, v in extra.items()}}


def stock_fixture(policy, pre, post, d, name, gen):
    images, state, task = observation()
    cfg = policy.config
    noise = torch.randn((1, cfg.chunk_size, cfg.max_action_dim), generator=gen)
    batch = pre({**{k: v.clone() for k, v in images.items()}, "observation.state": state.clone(), "task": task})
    normalized = policy.predict_action_chunk(batch, noise=noise.clone())
    action = post(normalized)
    save_inputs(d, batch, images, state, task, noise[0])
    save_file({"action": action[0].contiguous(), "action.normalized": normalized[0].contiguous()},
              os.path.join(d, "outputs.safetensors"), metadata=meta(name))
    print(f"stock fixture: action {tuple(action.shape[1:])}, first {action[0, 0].tolist()}")


def streaming_fixture(policy, pre, post, d, name, gen):
    images, state, task = observation()
    cfg = policy.config
    n, c, a = policy.flashvla["slots"], cfg.chunk_size, cfg.max_action_dim
    causal = policy.flashvla["chunk_causal"]
    ticks = n + 1  # the cold start, the first chunk, one shift
    noise0 = torch.randn((c, a), generator=gen)
    fresh = torch.randn((ticks, c, a), generator=gen)
    batch = pre({**{k: v.clone() for k, v in images.items()}, "observation.state": state.clone(), "task": task})
    x = torch.zeros(n * c, a)
    x[:c] = noise0
    out = {"noise.fresh": fresh.contiguous()}
    dim = cfg.output_features["action"].shape[0]
    for k in range(ticks):
        real = min(k + 1, n)
        # The tick's buffer in the config of its call; the other configs hold junk, which the
        # cross-config mask must keep out.
        packed = torch.randn((n, n * c, a), generator=gen) * 3
        packed[real - 1] = x
        v = P.packed_velocity(policy, batch, n, c, packed, causal)[real - 1]
        v_call = P.tick_velocity(policy, batch, n, c, x, real, causal)
        err = (v[:real * c] - v_call[:real * c]).abs().max().item()
        assert err < 1e-5, f"tick {k}: the training forward and the inference call differ by {err}"
        out[f"tick.{k}.v"] = v.contiguous()
        x = x - v / n
        if real < n:
            x[(real + 1) * c:] = 0
            x[real * c:(real + 1) * c] = fresh[k]
        else:
            chunk = x[:c, :dim].contiguous()
            out[f"tick.{k}.action.normalized"] = chunk
            out[f"tick.{k}.action"] = post(chunk[None])[0].contiguous()
            nxt = torch.zeros_like(x)
            nxt[:(n - 1) * c] = x[c:]
            nxt[(n - 1) * c:] = fresh[k]
            x = nxt
    save_inputs(d, batch, images, state, task, noise0)
    save_file(out, os.path.join(d, "outputs.safetensors"),
              metadata=meta(name, slots=n, ticks=ticks, chunk_causal=causal))
    print(f"streaming fixture: {ticks} ticks of N={n}, C={c} ({'chunk-causal' if causal else 'block-diagonal'}); "
          f"the training forward matches the inference call on every tick")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a train.py out folder")
    ap.add_argument("--name", required=True, help="the checkpoint's name under weights/")
    ap.add_argument("--seed", type=int, default=0, help="noise of the parity fixture")
    args = ap.parse_args()
    src = os.path.join(args.run, "checkpoint")
    if not os.path.isdir(src):
        raise SystemExit(f"{args.run} has no checkpoint/: the run has not finished")
    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    dst = os.path.join(ROOT, "weights", args.name)
    copy_checkpoint(src, dst)
    policy, pre, post = P.load_checkpoint(dst)
    with open(os.path.join(args.run, "run.json")) as f:
        run = json.load(f)
    info = {"name": args.name, "kind": run["kind"], "steps": run["steps"], "seed": run["seed"],
            "params": sum(p.numel() for p in policy.parameters()),
            "bytes": sum(os.path.getsize(os.path.join(dst, f)) for f in os.listdir(dst) if f.endswith(".safetensors"))}
    fx = os.path.join(ROOT, "tests", "fixtures", "metaworld", args.name)
    shutil.rmtree(fx, ignore_errors=True)
    os.makedirs(fx)
    with torch.no_grad():
        if hasattr(policy, "flashvla"):
            streaming_fixture(policy, pre, post, fx, args.name, gen)
        else:
            stock_fixture(policy, pre, post, fx, args.name, gen)
    print(json.dumps(info))
    print(f"wrote {dst} and {fx}")


if __name__ == "__main__":
    main()
