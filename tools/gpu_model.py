#!/usr/bin/env python3
"""Roofline lower bounds per pass from `flashvla bench --profile --count --json` (docs/gpu-model.md).

    flashvla bench --preset smolvla-full --backend gpu --profile --count --json > smolvla-full.json
    python3 tools/gpu_model.py smolvla-full.json pi05-full.json [--views 2]

For each pass of each file (vision: one camera's tower and connector; prefill; tick: one
streaming expert pass and flow step) it prints the FLOPs, the bytes and the dispatches the
launchers count, and on each device below the lower bound

    max(FLOPs / peak, bytes / bandwidth) + dispatches * launch

with the term that dominates: FLOP-, bandwidth- or launch-bound. `--views V` adds a row per file
for one policy invocation with V cameras: V vision passes, the prefill and one tick. The presets
have one camera, so that prefill is one view's prefix: with V views the VLM's GEMMs grow about
linearly in the prefix's tokens, and the row is a lower bound twice over.

The peaks are the vendors' published figures for the f32 vector units, what flashvla's WGSL
kernels run on (tensor cores are not reachable through wgpu 30 at these types: see
docs/gpu-model.md). The launch cost is a modelling assumption, not a measurement: the gap between
dependent compute dispatches in one command buffer, a few microseconds on desktop drivers.
"""

import argparse
import json
import sys

# name: (f32 TFLOP/s, memory GB/s, launch µs per dependent dispatch)
DEVICES = {
    "H100 SXM": (66.9, 3350.0, 3.0),
    "RTX 4090": (82.6, 1008.0, 3.0),
    "M2 Max (38-core)": (13.6, 400.0, 5.0),
    "Iris Xe (96 EU)": (2.1, 68.0, 8.0),
}


def passes(path):
    with open(path) as f:
        doc = json.load(f)
    prof = doc["profile"]
    out = []
    for p in prof["passes"]:
        ds = p["dispatches"]
        out.append({
            "name": p["name"],
            "flops": sum(d["flops"] for d in ds),
            "bytes": sum(d.get("bytes", 0.0) for d in ds),
            "dispatches": len(ds),
        })
    return doc.get("policy", path), out


def bound(row, dev):
    peak, bw, launch = DEVICES[dev]
    terms = {
        "FLOP": row["flops"] / (peak * 1e12) * 1e3,
        "bandwidth": row["bytes"] / (bw * 1e9) * 1e3,
    }
    work = max(terms.values())
    lau = row["dispatches"] * launch * 1e-3
    kind = max(terms, key=terms.get) if work >= lau else "launch"
    return work + lau, kind


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--views", type=int, default=0, help="add a per-invocation row with this many cameras")
    a = ap.parse_args()
    devs = list(DEVICES)
    print("| policy | pass | GFLOP | MB moved | dispatches | " + " | ".join(f"{d} (ms)" for d in devs) + " |")
    print("|---|---|---:|---:|---:|" + "---|" * len(devs))
    for path in a.files:
        name, rows = passes(path)
        if a.views:
            by = {r["name"]: r for r in rows}
            if "vision" in by:
                inv = {"name": f"invocation, {a.views} views (one view's prefill)", "flops": 0.0, "bytes": 0.0, "dispatches": 0}
                for r, times in ((by["vision"], a.views), (by["prefill"], 1), (by["tick"], 1)):
                    for k in ("flops", "bytes", "dispatches"):
                        inv[k] += r[k] * times
                rows = rows + [inv]
        for r in rows:
            cells = []
            for d in devs:
                ms, kind = bound(r, d)
                cells.append(f"{ms:.2f} {kind}")
            print(f"| {name} | {r['name']} | {r['flops'] / 1e9:.1f} | {r['bytes'] / 1e6:.1f} | {r['dispatches']} | "
                  + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
