"""Shared pieces of the flashvla_rs tests: fixture paths, their inputs as observation dicts, and
the `flashvla` binary (FLASHVLA_BIN, default target/debug/flashvla) for the predict parity."""

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from safetensors import safe_open

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "fixtures" / "lerobot"

# Mesa's WSI complains on stderr without it; compute does not need it.
os.environ.setdefault("XDG_RUNTIME_DIR", "/tmp")
# The kernel variants stay the deterministic defaults (no tuning measured or read from a cache).
os.environ.setdefault("FLASHVLA_TUNE", "off")

# GPU tests run on whatever adapter FLASHVLA_* picks (lavapipe in CI) and fail, never skip,
# without one: "gpu" is an error when no adapter exists ("auto" would fall back to the twins).
BACKENDS = ["cpu", "gpu"]


def device_of(backend: str) -> str:
    return "cpu" if backend == "cpu" else "gpu"


def fixture(name: str) -> Path:
    return FIXTURES / name


def read_inputs(path: Path):
    """A `flashvla predict` inputs file: (tensors, metadata)."""
    with safe_open(str(path), "np") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, (f.metadata() or {})


def observation(tensors: dict, meta: dict, use_tokens: bool = True) -> dict:
    """The inputs file as a LeRobot-named observation dict (tokens, or the task string)."""
    obs = {k: v for k, v in tensors.items() if k.startswith("observation.images.")}
    obs["observation.state"] = tensors["observation.state"]
    if use_tokens and "observation.language.tokens" in tensors:
        obs["observation.language.tokens"] = tensors["observation.language.tokens"]
        obs["observation.language.attention_mask"] = tensors["observation.language.attention_mask"]
    else:
        obs["task"] = meta["task"]
    return obs


def flashvla_bin() -> Path:
    b = Path(os.environ.get("FLASHVLA_BIN", ROOT / "target" / "debug" / "flashvla"))
    if not b.exists():
        pytest.fail(f"{b} is missing: build it with `cargo build` (or set FLASHVLA_BIN)")
    return b


def predict(checkpoint: Path, inputs: Path, out: Path, *args: str) -> dict:
    """`flashvla predict` on the same files; returns its outputs."""
    cmd = [str(flashvla_bin()), "predict", "--checkpoint", str(checkpoint), "--inputs", str(inputs),
           "--out", str(out), *args]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, f"{' '.join(cmd)} failed:\n{r.stdout}\n{r.stderr}"
    tensors, _ = read_inputs(out)
    return tensors


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.fixture
def rng():
    return np.random.default_rng(7)
