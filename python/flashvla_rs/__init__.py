"""flashvla from Python: SmolVLA, pi0.5 and FlashVLA streaming policies on the Rust runtime.

    import flashvla_rs
    policy = flashvla_rs.Policy("path/to/checkpoint", device="auto")   # or "cpu", or an adapter name
    chunk = policy.predict_action_chunk({
        "observation.images.top": frame,          # uint8 [H, W, 3] or float32 [3, H, W] in [0, 1]
        "observation.state": state,               # raw, float32 [state_dim]
        "task": "pick up the cube",
    })                                            # float32 [chunk_size, action_dim], un-normalised

The import name is ``flashvla_rs`` (distribution ``flashvla-rs``) so that it never shadows the
reference implementation's own ``flashvla`` package.
"""

from ._native import (
    CheckpointError,
    ConfigError,
    Controller,
    FlashVLAError,
    GpuError,
    InputError,
    Policy,
    Step,
    Streamer,
    UnsafeActionError,
    WorkerError,
    __version__,
)

__all__ = [
    "Policy",
    "Streamer",
    "Step",
    "Controller",
    "FlashVLAError",
    "InputError",
    "ConfigError",
    "CheckpointError",
    "GpuError",
    "UnsafeActionError",
    "WorkerError",
    "__version__",
]
