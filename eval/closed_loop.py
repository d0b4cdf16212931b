#!/usr/bin/env python3
"""Closed-loop Meta-World success rates of the shipped policies, driven by flashvla.

    python eval/closed_loop.py --config eval/configs/benchmark.json   # the README table (hours)
    python eval/closed_loop.py --config eval/configs/ci.json          # the CI smoke (minutes)

Each mode runs every task on the same fixed seeds (disjoint from the demonstrations' seeds):
- `flashvla` modes run the checkpoint in `flashvla serve`, driven through openpi's own
  `openpi-client` (`WebsocketClientPolicy`), one connection per mode, with an episode boundary
  (`reset: true`) on each episode's first request;
- the `lerobot` mode runs the stock checkpoint in LeRobot's PyTorch policy (it needs torch; the
  evaluation of flashvla does not), with the same noise per inference as flashvla's isolated mode,
  so the two should execute the same actions. `--check-lerobot` compares them step by step.

The simulator's clock drives control: one env step is one control period, and an inference
launched at step k with that step's observation is usable at step k + d (`scheduler.py`, the
controller's E/d semantics). Reported per mode and task: success rate with a 95% Wilson interval,
mean episode length, actions executed per inference, per-chunk decoding latency (the server's
`infer_ms`) and wall time per episode. Results go to a JSON file; `--plot` draws success against d.
"""

import argparse
import json
import math
import os
import socket
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "train"))

import numpy as np  # noqa: E402

import mw  # noqa: E402
from scheduler import Scheduler  # noqa: E402

KEYS = os.path.join(HERE, "metaworld_keys.json")
EVAL_SEED_BASE = 10_000  # demonstrations use seeds 0..99


def eval_seeds(cfg, which="eval"):
    """The config's seeds: `episodes` of them from its `seeds.<which>.start` (the hard protocol's
    eval seeds 20000.., or its screening seeds 30000.. for the headroom check) or, for `eval`,
    from EVAL_SEED_BASE."""
    if which != "eval" and which not in cfg.get("seeds", {}):
        raise SystemExit(f"the config has no `seeds.{which}`")
    start = cfg.get("seeds", {}).get(which, {}).get("start", EVAL_SEED_BASE)
    return [start + i for i in range(cfg["episodes"])]


def episode_limit(cfg, task):
    """The task's step limit: the config's `episode_limits` entry (the hard protocol's) or
    Meta-World's 500."""
    return cfg.get("episode_limits", {}).get(task, mw.MAX_STEPS)


def wilson(successes, n, z=1.96):
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 0.0)
    p = successes / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, mid - half), min(1.0, mid + half))


def episode_noise(seed, index, rows, dims):
    """The noise of inference `index` of episode `seed`, shared by flashvla's isolated mode and
    LeRobot's so that the two decode the same chunk."""
    return np.random.default_rng([seed, index]).standard_normal((rows, dims)).astype(np.float32)


class FlashvlaServer:
    """`flashvla serve` on a free loopback port, for the lifetime of this object."""

    def __init__(self, binary, checkpoint, backend="gpu", seed=0, extra=()):
        self.port = _free_port()
        args = [binary, "serve", "--checkpoint", checkpoint, "--port", str(self.port), "--keys", KEYS,
                "--backend", backend, "--seed", str(seed), *extra]
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 300
        while time.time() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"flashvla serve exited: {self.proc.stderr.read()}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=1):
                    return
            except OSError:
                time.sleep(0.2)
        raise RuntimeError("flashvla serve did not start listening within 300 s")

    def close(self):
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FlashvlaPolicy:
    """A policy served by flashvla, through openpi-client. Episodes start with `reset: true` on
    their first request where the server advertises that episode boundary within a connection;
    otherwise every episode opens a connection of its own (each connection is an episode)."""

    def __init__(self, server, checkpoint, isolated_noise=False):
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        self.connect = lambda: WebsocketClientPolicy("127.0.0.1", server.port)
        self.client = self.connect()
        self.meta = self.client.get_server_metadata()
        self.reset_key = "reset" in self.meta.get("episode_reset", [])
        self.rows = int(self.meta["action_horizon"])
        with open(os.path.join(checkpoint, "config.json")) as f:
            self.dims = json.load(f)["max_action_dim"]
        self.isolated_noise = isolated_noise and self.meta["mode"] == "isolated"
        self.latencies_ms = []
        self._reset = True
        self.seed = 0
        self.index = 0
        self.episodes = 0

    def start(self, seed):
        if self.episodes and not self.reset_key:
            self.close()
            self.client = self.connect()
        self.episodes += 1
        self._reset, self.seed, self.index = self.reset_key, seed, 0

    def __call__(self, obs, rtc=None):
        """One inference; `rtc` = (leftover rows, d) from an RTC scheduler, sent as LeRobot's
        keyword arguments (`serve --rtc`)."""
        state, image, prompt = obs
        req = {"observation/state": state, "observation/image": image, "prompt": prompt}
        if rtc is not None:
            if "rtc" not in self.meta:
                raise RuntimeError("an RTC mode needs `flashvla serve --rtc`")
            left, delay = rtc
            req["prev_chunk_left_over"] = np.ascontiguousarray(left, dtype=np.float32)
            req["inference_delay"] = int(delay)
        if self._reset:
            req["reset"] = True
            self._reset = False
        if self.isolated_noise:
            req["noise"] = episode_noise(self.seed, self.index, self.rows, self.dims)
        self.index += 1
        reply = self.client.infer(req)
        self.latencies_ms.append(float(reply["policy_timing"]["infer_ms"]))
        return np.asarray(reply["actions"], dtype=np.float32), bool(reply["hold"])

    def close(self):
        self.client._ws.close()


class LeRobotPolicy:
    """The stock checkpoint in LeRobot's own PyTorch SmolVLA (preprocessor ->
    predict_action_chunk(noise) -> postprocessor), with flashvla's isolated noise."""

    def __init__(self, checkpoint):
        import policy as P
        import torch

        self.torch = torch
        torch.set_num_threads(1)
        self.policy, self.pre, self.post = P.load_checkpoint(checkpoint)
        cfg = self.policy.config
        self.rows, self.dims = cfg.chunk_size, cfg.max_action_dim
        self.latencies_ms = []
        self.seed, self.index = 0, 0

    def start(self, seed):
        self.seed, self.index = seed, 0
        self.policy.reset()

    def __call__(self, obs):
        torch = self.torch
        state, image, prompt = obs
        noise = torch.from_numpy(episode_noise(self.seed, self.index, self.rows, self.dims))[None]
        self.index += 1
        t0 = time.perf_counter()
        batch = self.pre({mw.IMAGE_KEY: torch.from_numpy(image).permute(2, 0, 1).float() / 255,
                          "observation.state": torch.from_numpy(state), "task": prompt})
        with torch.no_grad():
            chunk = self.post(self.policy.predict_action_chunk(batch, noise=noise))
        self.latencies_ms.append((time.perf_counter() - t0) * 1e3)
        return chunk[0].numpy().astype(np.float32), False

    def close(self):
        pass


def run_episode(task, seed, policy, horizon, delay, max_steps=mw.MAX_STEPS, record=False, rtc=False):
    """One episode on the simulator's clock; stops at the first success or at Meta-World's limit.
    With `rtc`, the scheduler hands each inference the executing chunk's leftover (scheduler.py)."""
    policy.start(seed)
    state = task.reset(seed)
    sched = Scheduler(horizon, delay, policy, rtc=rtc)
    actions = []
    t0 = time.perf_counter()
    success = False
    steps = 0
    for steps in range(1, max_steps + 1):
        a, _ = sched.act(lambda: (state, task.image(), task.prompt))
        if record:
            actions.append(np.array(a, dtype=np.float32))
        state, success, truncated = task.step(a)
        if success or truncated:
            break
    return {"seed": int(seed), "success": bool(success), "steps": steps, "inferences": sched.inferences,
            "hold_chunks": sched.hold_chunks, "wall_s": time.perf_counter() - t0,
            **({"actions": actions} if record else {})}


def summarize(episodes, latencies):
    n = len(episodes)
    wins = sum(e["success"] for e in episodes)
    lo, hi = wilson(wins, n)
    steps = sum(e["steps"] for e in episodes)
    infers = sum(e["inferences"] for e in episodes)
    return {"episodes": n, "successes": wins, "success_rate": wins / n if n else 0.0, "ci95": [lo, hi],
            "mean_length": steps / n if n else 0.0,
            "actions_per_inference": steps / infers if infers else 0.0,
            "latency_ms": {"mean": float(np.mean(latencies)), "p50": float(np.percentile(latencies, 50)),
                           "p90": float(np.percentile(latencies, 90))} if latencies else None,
            "wall_s_per_episode": float(np.mean([e["wall_s"] for e in episodes])) if n else 0.0,
            "failed_seeds": [e["seed"] for e in episodes if not e["success"]]}


def controls(tasks, seeds, limits=None):
    """The scripted expert and a zero-action policy on the same seeds and step limits: the task is
    solvable, and not solved by doing nothing."""
    out = {}
    for name in tasks:
        task = mw.Task(name, image_size=0)
        limit = (limits or {}).get(name, mw.MAX_STEPS)
        exp = zero = 0
        for s in seeds:
            state = task.reset(s)
            for _ in range(limit):
                state, ok, trunc = task.step(task.expert_action(state))
                if ok or trunc:
                    break
            exp += ok
            task.reset(s)
            for _ in range(limit):
                _, ok0, trunc = task.step(np.zeros(mw.ACTION_DIM, np.float32))
                if ok0 or trunc:
                    break
            zero += ok0
        task.close()
        out[name] = {"expert": exp / len(seeds), "zero_action": zero / len(seeds)}
    return out


def rtc_args(cfg):
    """`flashvla serve`'s RTC flags for the config's `rtc` settings (hard.json)."""
    r = cfg["rtc"]
    return ["--rtc", "--rtc-schedule", r["prefix_attention_schedule"].lower(),
            "--rtc-max-guidance-weight", str(r["max_guidance_weight"]),
            "--rtc-execution-horizon", str(r["execution_horizon"])]


def make_policy(mode, binary, backend, cfg=None):
    """(policy, server or None) for a mode entry; an RTC mode's server runs with the config's
    RTC settings."""
    ck = os.path.join(ROOT, mode["checkpoint"])
    if mode["runtime"] == "lerobot":
        if mode.get("rtc"):
            raise ValueError(f"{mode['name']}: RTC modes run on flashvla")
        return LeRobotPolicy(ck), None
    extra = rtc_args(cfg) if mode.get("rtc") else []
    server = FlashvlaServer(binary, ck, backend, extra=extra)
    return FlashvlaPolicy(server, ck, isolated_noise=True), server


def evaluate(cfg, binary, backend, only=None, log=print, seeds=None):
    seeds = seeds or eval_seeds(cfg)
    results = {"config": cfg, "backend": backend, "modes": {}}
    tasks = {name: mw.Task(name, cfg.get("image_size", 64)) for name in cfg["tasks"]}
    try:
        for mode in cfg["modes"]:
            if only and mode["name"] not in only:
                continue
            policy, server = make_policy(mode, binary, backend, cfg)
            try:
                per_task = {}
                t0 = time.time()
                for name, task in tasks.items():
                    policy.latencies_ms = []
                    eps = [run_episode(task, s, policy, cfg["horizon"], mode.get("delay", 0), episode_limit(cfg, name),
                                       rtc=bool(mode.get("rtc")))
                           for s in seeds]
                    per_task[name] = summarize(eps, policy.latencies_ms)
                    log(f"{mode['name']:>28} {name:>24}: {per_task[name]['successes']}/{len(eps)}"
                        f" (mean length {per_task[name]['mean_length']:.0f}, {time.time() - t0:.0f} s)")
                rates = [r["success_rate"] for r in per_task.values()]
                all_eps = sum(r["episodes"] for r in per_task.values())
                wins = sum(r["successes"] for r in per_task.values())
                results["modes"][mode["name"]] = {
                    **{k: mode[k] for k in mode if k != "name"}, "tasks": per_task,
                    "mean_success": float(np.mean(rates)), "ci95": list(wilson(wins, all_eps)),
                    "seconds": time.time() - t0}
            finally:
                policy.close()
                if server:
                    server.close()
    finally:
        for t in tasks.values():
            t.close()
    return results


def _check_episode(cfg):
    lc = cfg["lerobot_check"]
    return lc["task"], lc["seed"], os.path.join(ROOT, lc["checkpoint"]), os.path.join(ROOT, lc["reference"])


class _Recorder:
    """Wraps a policy and keeps every inference's observation and chunk."""

    def __init__(self, policy):
        self.policy, self.calls = policy, []
        self.latencies_ms = policy.latencies_ms

    def start(self, seed):
        self.policy.start(seed)

    def __call__(self, obs):
        rows, hold = self.policy(obs)
        self.calls.append((obs, rows))
        return rows, hold


def record_lerobot(cfg, log=print):
    """LeRobot's own closed-loop episode on the check episode (`cfg["lerobot_check"]`: checkpoint,
    task, seed), isolated and synchronous with flashvla's isolated noise: every inference's
    observation and chunk and every executed action, written to the reference file that
    `check_lerobot` compares flashvla against. Needs torch; the comparison does not."""
    name, seed, ck, ref_path = _check_episode(cfg)
    task = mw.Task(name, cfg.get("image_size", 64))
    rec = _Recorder(LeRobotPolicy(ck))
    try:
        ep = run_episode(task, seed, rec, cfg["horizon"], 0, episode_limit(cfg, name), record=True)
    finally:
        task.close()
    np.savez_compressed(ref_path, actions=np.stack(ep["actions"]), task=name, seed=seed, horizon=cfg["horizon"],
                        success=ep["success"], states=np.stack([o[0] for o, _ in rec.calls]),
                        images=np.stack([o[1] for o, _ in rec.calls]), prompt=rec.calls[0][0][2],
                        chunks=np.stack([r for _, r in rec.calls]))
    log(f"wrote {ref_path}: {len(ep['actions'])} steps, {len(rec.calls)} LeRobot inferences, "
        f"success {ep['success']}")


def check_lerobot(cfg, binary, backend, tol=1e-4, log=print):
    """flashvla against LeRobot's recorded episode, stock checkpoint, isolated, synchronous, the
    same noise per inference:
    - on LeRobot's own observations, every inference's executed rows (so every executed action)
      must agree within `tol`;
    - then flashvla runs the episode in closed loop itself: reported is the first step whose action
      differs by more than `tol` and whether outcome and length are the same. MuJoCo contact
      dynamics amplify float-rounding differences (~1e-6), so a long episode may drift apart
      without any error in the policy; the first check is the one held to `tol`."""
    name, seed, ck, ref_path = _check_episode(cfg)
    ref = np.load(ref_path)
    if str(ref["task"]) != name or int(ref["seed"]) != seed or int(ref["horizon"]) != cfg["horizon"]:
        raise SystemExit(f"{ref_path} holds {ref['task']} seed {ref['seed']} E {ref['horizon']}, not "
                         f"{name} seed {seed} E {cfg['horizon']}: re-record it with --record-lerobot")
    e = cfg["horizon"]
    task = mw.Task(name, cfg.get("image_size", 64))
    server = FlashvlaServer(binary, ck, backend)
    try:
        policy = FlashvlaPolicy(server, ck, isolated_noise=True)
        policy.start(seed)
        per_inference = []
        for state, image, chunk in zip(ref["states"], ref["images"], ref["chunks"]):
            ours, _ = policy((state, image, str(ref["prompt"])))
            per_inference.append(float(np.abs(ours[:e] - chunk[:e]).max()))
        ep = run_episode(task, seed, policy, e, 0, episode_limit(cfg, name), record=True)
        policy.close()
    finally:
        server.close()
        task.close()
    ours, theirs = np.stack(ep["actions"]), ref["actions"]
    n = min(len(ours), len(theirs))
    diff = np.abs(ours[:n] - theirs[:n]).max(axis=1)
    apart = np.nonzero(diff > tol)[0]
    worst = max(per_inference)
    ok = worst <= tol
    result = {"task": name, "seed": seed, "tolerance": tol, "inferences": len(per_inference),
              "teacher_forced_max_abs_diff": worst, "per_inference_max_abs_diff": per_inference,
              "agree": ok, "closed_loop": {
                  "steps_flashvla": len(ours), "steps_lerobot": len(theirs),
                  "success_flashvla": ep["success"], "success_lerobot": bool(ref["success"]),
                  "first_step_apart": int(apart[0]) if len(apart) else None,
                  "identical": len(apart) == 0 and len(ours) == len(theirs)}}
    cl = result["closed_loop"]
    log(f"flashvla vs LeRobot, {name} seed {seed}: on LeRobot's observations the executed actions of all "
        f"{len(per_inference)} inferences agree to {worst:.1e} (tolerance {tol:.0e}): {'yes' if ok else 'NO'}; "
        f"closed loop: {cl['steps_flashvla']} vs {cl['steps_lerobot']} steps, success {cl['success_flashvla']} vs "
        f"{cl['success_lerobot']}, " + ("identical actions throughout" if cl["identical"] else
                                        f"first step apart by > {tol:.0e}: {cl['first_step_apart']}"))
    return result


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = results["modes"]
    lines = {}
    for name, m in modes.items():
        fam = m.get("family", name)
        lines.setdefault(fam, []).append((m.get("delay", 0), m["mean_success"], m["ci95"]))
    fig, ax = plt.subplots(figsize=(6, 3.8), dpi=110)
    curves = [fam for fam, pts in sorted(lines.items()) if len(pts) > 1]
    for fam, pts in sorted(lines.items()):
        pts.sort()
        d = [p[0] for p in pts]
        y = [100 * p[1] for p in pts]
        if len(pts) > 1:
            # Families often lie within a point of each other: a small horizontal offset and the
            # 95% interval as error bars keep every line and its uncertainty visible.
            shift = 0.08 * (curves.index(fam) - (len(curves) - 1) / 2)
            err = [[100 * (p[1] - p[2][0]) for p in pts], [100 * (p[2][1] - p[1]) for p in pts]]
            ax.errorbar([x + shift for x in d], y, yerr=err, marker="os^vD"[curves.index(fam) % 5],
                        capsize=3, ms=5, label=fam)
        else:
            ax.axhline(y[0], ls="--", lw=1, label=f"{fam} (d = {d[0]})", color="gray" if "lerobot" in fam else None)
    ax.set_xlabel("delay d (control periods)")
    ax.set_ylabel("mean success (%)")
    ax.set_title(f"Meta-World, {results['config']['episodes']} seeds × {len(results['config']['tasks'])} tasks, E = {results['config']['horizon']}")
    # The axis starts 5-15 points under the lowest interval rather than at 0, so near-ceiling results
    # stay readable; the error bars show how much of any gap is noise.
    lowest = min(100 * p[2][0] for pts in lines.values() for p in pts)
    ax.set_ylim(max(0, 10 * ((lowest - 5) // 10)), 101)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--flashvla", default=os.path.join(ROOT, "target", "release", "flashvla"),
                    help="the flashvla binary")
    ap.add_argument("--backend", default="gpu", choices=["gpu", "cpu"])
    ap.add_argument("--modes", nargs="*", help="run only these modes")
    ap.add_argument("--episodes", type=int, help="replaces the config's episodes per task")
    ap.add_argument("--seeds", default="eval", choices=["eval", "screening"],
                    help="which of the config's seed sets (screening: the hard protocol's headroom check)")
    ap.add_argument("--tasks", nargs="*", help="replaces the config's tasks (a reserve's screening)")
    ap.add_argument("--skip-controls", action="store_true",
                    help="leave out the scripted-expert and zero-action controls (a run of one mode among many)")
    ap.add_argument("--out", help="results JSON (default: the config's out)")
    ap.add_argument("--plot", help="PNG of success against d")
    ap.add_argument("--check-lerobot", action="store_true",
                    help="compare flashvla-isolated with LeRobot's recorded actions step by step on one episode")
    ap.add_argument("--record-lerobot", action="store_true",
                    help="run LeRobot (torch) on that episode and record its actions as the reference")
    ap.add_argument("--merge", nargs="*", default=[], help="results JSON files whose modes join this run's")
    ap.add_argument("--floor", action="append", default=[], metavar="MODE=RATE",
                    help="fail unless MODE's mean success is at least RATE (0..1)")
    args = ap.parse_args()
    with open(args.config) as f:
        cfg = json.load(f)
    cfg.pop("_comment", None)
    if args.episodes:
        cfg["episodes"] = args.episodes
    if args.tasks:
        cfg["tasks"] = args.tasks
    seeds = eval_seeds(cfg, args.seeds)
    needs_flashvla = args.check_lerobot or any(
        m["runtime"] == "flashvla" and (not args.modes or m["name"] in args.modes) for m in cfg["modes"])
    if needs_flashvla and not os.path.exists(args.flashvla):
        raise SystemExit(f"no flashvla binary at {args.flashvla}: cargo build --release first")
    out = args.out or cfg.get("out")
    started = time.time()
    results = {"controls": {} if args.skip_controls else controls(cfg["tasks"], seeds, cfg.get("episode_limits")),
               "seed_set": args.seeds, "seeds": [seeds[0], seeds[-1]]}
    if not args.skip_controls:
        print("controls (scripted expert / zero actions):", json.dumps(results["controls"]))
    results.update(evaluate(cfg, args.flashvla, args.backend, args.modes, seeds=seeds))
    if args.record_lerobot:
        record_lerobot(cfg)
    if args.check_lerobot:
        results["lerobot_check"] = check_lerobot(cfg, args.flashvla, args.backend)
    for path in args.merge:
        with open(path) as f:
            results["modes"].update(json.load(f)["modes"])
    results["seconds"] = time.time() - started
    results["command"] = " ".join(["python", "eval/closed_loop.py"] + sys.argv[1:])
    if out:
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        with open(out, "w") as f:
            json.dump(results, f, indent=1)
        print(f"wrote {out}")
    if args.plot:
        plot(results, args.plot)
    for name, m in results["modes"].items():
        lo, hi = m["ci95"]
        print(f"{name:>28}: {100 * m['mean_success']:5.1f}% [{100 * lo:.0f}, {100 * hi:.0f}]")
    failed = []
    for c in results["controls"].values():
        if c["expert"] < cfg.get("expert_floor", 1.0) or c["zero_action"] > 0.0:
            failed.append(f"controls off: {results['controls']}")
            break
    for fl in args.floor:
        name, rate = fl.split("=")
        got = results["modes"].get(name, {}).get("mean_success")
        if got is None or got < float(rate):
            failed.append(f"{name}: mean success {got} below the floor {rate}")
    if args.check_lerobot and not results["lerobot_check"]["agree"]:
        failed.append("flashvla-isolated's actions differ from LeRobot's on LeRobot's own episode")
    if failed:
        raise SystemExit("FAILED: " + "; ".join(failed))


if __name__ == "__main__":
    main()
