#!/usr/bin/env python3
"""One isolated action chunk from Python, four ways, on the same checkpoint and inputs, in one run:

- the flashvla_rs wheel in-process (`Policy.predict_action_chunk`), on the GPU and the CPU twins;
- `flashvla predict` as a subprocess (what a Python script without the wheel does: every call
  loads the checkpoint again);
- a round trip to `flashvla serve` (openpi's websocket protocol, msgpack-numpy frames);
- LeRobot's own PyTorch policy on the CPU (`predict_action_chunk` plus its pre/postprocessors).

Prints a markdown table (median and p90 over --reps calls after a warm-up; the subprocess row
over fewer calls). Needs the wheel and LeRobot (the python/requirements-test.txt environment)
plus `websockets` and `msgpack` for the server row, and a release `flashvla` binary.

    target/py-venv/bin/python tools/python_latency.py --flashvla target/release/flashvla \\
        --checkpoint tests/fixtures/lerobot/smolvla_tiny
"""

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python" / "tests"))


def stats(samples_s):
    ms = sorted(s * 1e3 for s in samples_s)
    p90 = ms[min(len(ms) - 1, int(round(0.9 * (len(ms) - 1))))]
    return statistics.median(ms), p90, len(ms)


def timed(f, reps, warmup=2):
    for _ in range(warmup):
        f()
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f()
        out.append(time.perf_counter() - t0)
    return out


def serve_round_trips(flashvla, ckpt, obs, noise, reps, env):
    """Round trips to `flashvla serve` over loopback with a key set naming LeRobot's keys."""
    import msgpack
    import websockets.sync.client

    def pack(o):
        if isinstance(o, np.ndarray):
            return {b"__ndarray__": True, b"data": o.tobytes(), b"dtype": o.dtype.str, b"shape": o.shape}
        return o

    def unpack(o):
        if b"__ndarray__" in o:
            return np.ndarray(buffer=o[b"data"], dtype=np.dtype(o[b"dtype"]), shape=o[b"shape"])
        return o

    cams = [k for k in obs if k.startswith("observation.images.")]
    keys = {"name": "lerobot", "state": ["observation.state"],
            "images": [{"key": k, "camera": k} for k in cams], "prompt": "task", "noise": "noise"}
    with tempfile.TemporaryDirectory() as tmp:
        kf = Path(tmp) / "keys.json"
        kf.write_text(json.dumps(keys))
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        server = subprocess.Popen([flashvla, "serve", "--checkpoint", str(ckpt), "--port", str(port),
                                   "--keys", str(kf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                  env=env)
        try:
            deadline = time.time() + 120
            while True:
                try:
                    ws = websockets.sync.client.connect(f"ws://127.0.0.1:{port}", max_size=None,
                                                        compression=None)
                    break
                except OSError:
                    if time.time() > deadline or server.poll() is not None:
                        raise RuntimeError("flashvla serve did not come up")
                    time.sleep(0.2)
            with ws:
                ws.recv()  # metadata
                req = msgpack.packb({**obs, "noise": noise}, default=pack)

                def call():
                    ws.send(req)
                    reply = msgpack.unpackb(ws.recv(), object_hook=unpack)
                    if "actions" not in reply and b"actions" not in reply:
                        raise RuntimeError(f"server error: {reply}")
                    return reply

                first = call()
                samples = timed(call, reps)
                return samples, first
        finally:
            server.terminate()
            server.wait()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=str(ROOT / "tests/fixtures/lerobot/smolvla_tiny"))
    ap.add_argument("--flashvla", default=str(ROOT / "target/release/flashvla"))
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--process-reps", type=int, default=5)
    a = ap.parse_args()
    ckpt = Path(a.checkpoint).resolve()
    env = {**os.environ, "XDG_RUNTIME_DIR": os.environ.get("XDG_RUNTIME_DIR", "/tmp")}
    os.environ.update(env)

    import flashvla_rs
    from conftest import observation, read_inputs

    tensors, meta = read_inputs(ckpt / "inputs.safetensors")
    noise = tensors["noise"]
    obs = observation(tensors, meta, use_tokens=False)  # raw: images, state, task string
    rows = []

    ref = None
    for device, label in [("auto", "flashvla_rs wheel, in-process, GPU"), ("cpu", "flashvla_rs wheel, in-process, CPU twins")]:
        t0 = time.perf_counter()
        p = flashvla_rs.Policy(ckpt, device=device)
        load = time.perf_counter() - t0
        out = p.predict_action_chunk(obs, noise=noise)
        ref = out if ref is None else ref
        where = p.adapter or "CPU twins"
        rows.append((label, where, *stats(timed(lambda: p.predict_action_chunk(obs, noise=noise), a.reps)),
                     f"load {load * 1e3:.0f} ms"))

    with tempfile.TemporaryDirectory() as tmp:
        outp = Path(tmp) / "out.safetensors"
        cmd = [a.flashvla, "predict", "--checkpoint", str(ckpt), "--inputs", str(ckpt / "inputs.safetensors"),
               "--out", str(outp), "--mode", "isolated", "--backend", "gpu"]

        def run_predict():
            subprocess.run(cmd, check=True, capture_output=True, env=env)

        samples = timed(run_predict, a.process_reps, warmup=1)
        got, _ = read_inputs(outp)
        same = np.array_equal(got["action"], ref)
        rows.append(("`flashvla predict` subprocess (load + decode), GPU", "same", *stats(samples),
                     "bit-identical to the wheel" if same else "DIFFERS from the wheel"))

    try:
        samples, reply = serve_round_trips(a.flashvla, ckpt, obs, noise, a.reps, env)
        acts = reply.get("actions", reply.get(b"actions"))
        err = float(np.abs(np.asarray(acts) - ref).max())
        rows.append(("`flashvla serve` round trip (loopback websocket), GPU", "same", *stats(samples),
                     f"max abs diff to the wheel {err:.1e}"))
    except ImportError as e:
        rows.append(("`flashvla serve` round trip", "-", float("nan"), float("nan"), 0, f"skipped: {e}"))

    import torch

    import lerobot_native

    import contextlib

    with contextlib.redirect_stdout(sys.stderr):  # LeRobot's load messages stay out of the table
        native, pre, post = lerobot_native.load(ckpt)
    raw = {k: torch.from_numpy(v.copy()) for k, v in tensors.items() if k.startswith("observation.images.")}
    raw["observation.state"] = torch.from_numpy(tensors["observation.state"].copy())
    raw["task"] = meta["task"]
    tnoise = torch.from_numpy(noise.copy())[None]

    def lerobot():
        with torch.no_grad():
            return post(native.predict_action_chunk(pre(dict(raw)), noise=tnoise.clone()))

    err = float(np.abs(lerobot()[0].numpy() - ref).max())
    rows.append((f"LeRobot {__import__('lerobot').__version__} PyTorch policy, CPU",
                 f"torch {torch.__version__}, {torch.get_num_threads()} threads", *stats(timed(lerobot, a.reps)),
                 f"max abs diff to the wheel {err:.1e}"))

    print(f"Checkpoint `{ckpt.relative_to(ROOT) if ckpt.is_relative_to(ROOT) else ckpt}`, one isolated chunk "
          f"from fixed noise; {platform.machine()}, {os.cpu_count()} CPUs; medians of {a.reps} calls after a "
          f"warm-up ({a.process_reps} for the subprocess).\n")
    print("| path | device | median ms | p90 ms | calls | note |")
    print("|---|---|---:|---:|---:|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.2f} | {r[3]:.2f} | {r[4]} | {r[5]} |")


if __name__ == "__main__":
    main()
