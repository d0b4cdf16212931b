"""Type stubs of flashvla_rs (the extension module ``flashvla_rs._native``)."""

from collections.abc import Mapping
from os import PathLike
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

__version__: str

#: An observation in LeRobot's names: ``observation.images.<camera>`` (uint8 ``[H, W, 3]`` or
#: float32 ``[3, H, W]`` in [0, 1], a batch of 1 allowed), ``observation.state`` (raw), and
#: ``task`` (a string or a list of one) or ``observation.language.tokens`` (+ ``attention_mask``).
#: numpy arrays (or anything ``numpy.asarray`` takes, CPU torch tensors included) that are
#: C-contiguous and of the right dtype are read in place.
Observation = Mapping[str, Any]
FloatArray = npt.NDArray[np.float32]

class FlashVLAError(Exception): ...
class InputError(FlashVLAError): ...
class ConfigError(FlashVLAError): ...
class CheckpointError(FlashVLAError): ...
class GpuError(FlashVLAError): ...
class UnsafeActionError(FlashVLAError): ...
class WorkerError(FlashVLAError): ...

class Policy:
    """A checkpoint (canonical, LeRobot, openpi or FlashVLA layout) loaded on a device."""

    def __init__(
        self,
        path: str | PathLike[str],
        device: str = "auto",
        tokenizer: str | PathLike[str] | None = None,
    ) -> None:
        """``device``: ``"auto"`` (the adapter FLASHVLA_* picks, else the CPU twins with a
        notice), ``"gpu"`` (that adapter, an error without one), ``"cpu"`` (the CPU twins), or a
        case-insensitive substring of an adapter name."""
    def predict_action_chunk(
        self,
        observation: Observation,
        noise: npt.ArrayLike | None = None,
        seed: int = 0,
    ) -> FloatArray:
        """Isolated decoding: ``[chunk_size, action_dim]`` un-normalised actions from ``noise``
        (``[chunk_size, max_action_dim]``) or Philox noise at ``seed``."""
    def streamer(self, seed: int = 0, stock: bool = False) -> Streamer:
        """FlashVLA's streaming decoder (``stock=True`` streams a stock checkpoint anyway)."""
    @property
    def family(self) -> Literal["smolvla", "pi05"]: ...
    @property
    def streaming(self) -> bool: ...
    @property
    def backend(self) -> Literal["gpu", "cpu"]: ...
    @property
    def adapter(self) -> str | None: ...
    @property
    def action_dim(self) -> int: ...
    @property
    def max_action_dim(self) -> int: ...
    @property
    def state_dim(self) -> int: ...
    @property
    def chunk_size(self) -> int: ...
    @property
    def num_steps(self) -> int: ...
    @property
    def stream_chunk_size(self) -> int: ...
    @property
    def num_slots(self) -> int: ...
    @property
    def cameras(self) -> list[str]: ...
    @property
    def empty_cameras(self) -> int: ...
    @property
    def path(self) -> str: ...

class Step:
    """One streaming tick's result."""

    @property
    def kind(self) -> Literal["hold", "chunk"]: ...
    @property
    def is_hold(self) -> bool: ...
    @property
    def actions(self) -> FloatArray:
        """``[stream_chunk_size, action_dim]`` un-normalised."""

class Streamer:
    """One episode at a time of FlashVLA's streaming decoding."""

    def reset(self, noise: npt.ArrayLike | None = None) -> None: ...
    def set_next_noise(self, noise: npt.ArrayLike) -> None: ...
    def observe(self, observation: Observation) -> None: ...
    def step(self, observation: Observation | None = None) -> Step:
        """Encode ``observation`` (if given), run one tick: a chunk, or the cold start's hold."""
    @property
    def is_cold(self) -> bool: ...
    @property
    def chunk_size(self) -> int: ...

ActionSource = Literal["policy", "cold_hold", "deadline_miss", "fault"]

class Controller:
    """The async controller (horizon E, delay d) over an inference worker thread."""

    def __init__(
        self,
        path: str | PathLike[str],
        horizon: int,
        delay: int,
        device: str = "auto",
        skip_stale: bool = False,
        period: float | None = None,
        seed: int = 0,
        hold: npt.ArrayLike | None = None,
        mode: Literal["streaming", "isolated"] | None = None,
    ) -> None: ...
    def act(self, observation: Observation) -> tuple[FloatArray, ActionSource]:
        """This step's ``[action_dim]`` action and where it came from; never waits for an
        inference except at an episode's first step (and every boundary when delay = 0)."""
    def reset(self) -> None: ...
    def metrics(self) -> dict[str, Any]: ...
    def take_error(self) -> str | None: ...
    @property
    def in_flight(self) -> bool: ...
