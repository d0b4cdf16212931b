#!/usr/bin/env python3
"""Drives `flashvla serve` with openpi's own client (`openpi-client` from PyPI), a client nobody
here wrote: metadata, LIBERO and DROID observations, the cold-start flag, timing fields, an error
frame for a bad request, episodes inside one connection (`reset: true` and the
`{"__ctrl__": "episode_start"}` control frame reproduce an episode bit for bit), a browser Origin
refused, the optional token through openpi-client's own `api_key`, then a bounded soak that checks
every response and the server's memory.

Usage: tools/openpi_client_check.py PATH/TO/flashvla [--soak N]
Run by .ci/run inside a virtualenv with `openpi-client==0.1.2 typing_extensions` installed.
"""

import argparse
import os
import re
import subprocess
import sys
import time
import urllib.request

import numpy as np
import websockets.exceptions
import websockets.sync.client
from openpi_client import websocket_client_policy

checks = 0


def check(cond, what):
    global checks
    if not cond:
        raise AssertionError(what)
    checks += 1


def rss_kib(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def libero_obs(rng, k):
    return {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": np.cos(0.1 * k + np.arange(8, dtype=np.float32)).astype(np.float32),
        "prompt": "put the black bowl on the plate",
    }


def start_server(flashvla, env=None):
    server = subprocess.Popen(
        [flashvla, "serve", "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=env,
    )
    line = server.stdout.readline()
    m = re.search(r"ws://([\d.]+):(\d+)", line)
    check(m is not None, f"server did not print its address: {line!r}")
    return server, m.group(1), int(m.group(2))


def refused_with(status, uri, **kwargs):
    """Whether connecting is refused at the upgrade with this HTTP status."""
    try:
        websockets.sync.client.connect(uri, **kwargs).close()
    except websockets.exceptions.InvalidStatus as e:
        return e.response.status_code == status
    return False


def episodes_in_one_connection(host, port, rows, dim, cold):
    """One connection, three episodes of the same observations: the second starts with the
    control frame, the third with `reset: true` on its first observation. Same actions, bit for
    bit, and the same cold start."""
    client = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
    check(
        client.get_server_metadata().get("episode_reset") == ["reset", "__ctrl__:episode_start"],
        "metadata advertises episode_reset",
    )
    rng = np.random.default_rng(7)
    observations = [libero_obs(rng, k) for k in range(cold + 4)]

    def episode(first_reset=False):
        out = []
        for k, obs in enumerate(observations):
            obs = dict(obs, reset=True) if (k == 0 and first_reset) else obs
            r = client.infer(obs)
            check(r["hold"] == (k < cold), f"episode hold flag on request {k}")
            check(r["inference_index"] == k + 1, f"inference_index restarts ({r['inference_index']})")
            out.append(r["actions"])
        return out

    first = episode()
    ack = client.infer({"__ctrl__": "episode_start"})
    check(ack == {"__ctrl__": "ack", "episode_start": True}, f"control frame ack: {ack}")
    second = episode()
    third = episode(first_reset=True)
    for name, ep in (("episode_start", second), ("reset: true", third)):
        check(
            all(a.shape == (rows, dim) and np.array_equal(a, b) for a, b in zip(first, ep)),
            f"{name}: the episode reproduces the first bit for bit",
        )
    # Without a boundary the stream goes on (no second cold start).
    check(not client.infer(observations[0])["hold"], "no reset, no cold start")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("flashvla")
    ap.add_argument("--soak", type=int, default=5000)
    args = ap.parse_args()

    server, host, port = start_server(args.flashvla)
    try:

        with urllib.request.urlopen(f"http://{host}:{port}/healthz", timeout=10) as r:
            check(r.status == 200 and r.read() == b"OK\n", "healthz")

        client = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
        meta = client.get_server_metadata()
        check(meta.get("server") == "flashvla", f"metadata {meta}")
        rows, dim, cold = meta["action_horizon"], meta["action_dim"], meta["cold_start_requests"]

        rng = np.random.default_rng(0)
        for k in range(cold + 3):
            out = client.infer(libero_obs(rng, k))
            a = out["actions"]
            check(isinstance(a, np.ndarray) and a.dtype == np.float32, f"actions dtype {type(a)}")
            check(a.shape == (rows, dim), f"actions shape {a.shape}")
            check(np.isfinite(a).all(), "finite actions")
            check(out["hold"] == (k < cold), f"hold flag on request {k}")
            check(out["policy_timing"]["infer_ms"] > 0, "policy_timing.infer_ms")
            check(("prev_total_ms" in out["server_timing"]) == (k > 0), "server_timing.prev_total_ms")

        # DROID's key set on a fresh connection (auto-detected): 7 joints + 1 gripper.
        droid = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
        out = droid.infer(
            {
                "observation/exterior_image_1_left": np.zeros((224, 224, 3), np.uint8),
                "observation/wrist_image_left": np.zeros((224, 224, 3), np.uint8),
                "observation/joint_position": np.zeros(7, np.float32),
                "observation/gripper_position": np.zeros(1, np.float32),
                "prompt": "open the drawer",
            }
        )
        check(out["actions"].shape == (rows, dim) and out["hold"], "droid request")

        # A bad request: openpi's client raises on the server's error frame.
        bad = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
        try:
            bad.infer({"observation/state": np.zeros(8, np.float32)})
            check(False, "a request without a prompt must fail")
        except Exception as e:  # the client raises RuntimeError with the server's message
            check("missing key `prompt`" in str(e), f"error message: {e}")

        episodes_in_one_connection(host, port, rows, dim, cold)

        # A web page's websocket (browsers always send Origin) is refused at the upgrade.
        check(
            refused_with(403, f"ws://{host}:{port}", origin="http://evil.example"),
            "a browser Origin is refused with 403",
        )

        # The soak, on a new episode: every response well formed, memory flat, overhead measured.
        soak = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
        obs = libero_obs(rng, 0)
        overhead = []
        rss0 = None
        t_start = time.monotonic()
        for i in range(args.soak):
            obs["observation/state"] = np.cos(0.01 * i + np.arange(8, dtype=np.float32)).astype(np.float32)
            t = time.monotonic()
            out = soak.infer(obs)
            total_ms = (time.monotonic() - t) * 1e3
            a = out["actions"]
            if not (a.shape == (rows, dim) and np.isfinite(a).all() and out["hold"] == (i < cold)):
                raise AssertionError(f"soak response {i} malformed: {a.shape} hold={out['hold']}")
            overhead.append(total_ms - out["policy_timing"]["infer_ms"])
            if i == min(500, args.soak // 10):
                rss0 = rss_kib(server.pid)
        checks_soak = args.soak
        grown = rss_kib(server.pid) - rss0
        check(grown < 32 * 1024, f"server RSS grew by {grown} KiB during the soak")
        ov = np.array(overhead)
        print(
            f"soak: {checks_soak} requests in {time.monotonic() - t_start:.1f} s, server RSS growth {grown} KiB; "
            f"client overhead (round trip - policy infer_ms) p50 {np.percentile(ov, 50):.3f} ms, "
            f"p99 {np.percentile(ov, 99):.3f} ms"
        )
        check(server.poll() is None, "server still running")
    finally:
        server.terminate()
        server.wait(timeout=10)

    # The optional shared secret, sent by openpi-client's own `api_key` argument.
    env = dict(os.environ, FLASHVLA_SERVE_TOKEN="s3cret-token")
    server, host, port = start_server(args.flashvla, env)
    try:
        check(refused_with(401, f"ws://{host}:{port}"), "no token: refused with 401")
        check(
            refused_with(401, f"ws://{host}:{port}", additional_headers={"Authorization": "Api-Key wrong"}),
            "a wrong token: refused with 401",
        )
        keyed = websocket_client_policy.WebsocketClientPolicy(host=host, port=port, api_key="s3cret-token")
        out = keyed.infer(libero_obs(np.random.default_rng(1), 0))
        check(out["actions"].shape == (rows, dim), "with api_key: served")
    finally:
        server.terminate()
        server.wait(timeout=10)
    print(f"openpi-client: {checks} checks passed, 0 failed")


if __name__ == "__main__":
    try:
        main()
    except AssertionError as e:
        print(f"openpi-client check FAILED: {e}", file=sys.stderr)
        sys.exit(1)
