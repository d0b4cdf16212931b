"""The `flashvla` policy type's config."""

from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig


@PreTrainedConfig.register_subclass("flashvla")
@dataclass
class FlashVLAConfig(PreTrainedConfig):
    """A flashvla checkpoint as a LeRobot policy.

    checkpoint: the checkpoint directory (canonical, LeRobot, openpi or FlashVLA layout).
    backend: where flashvla runs it: "auto" (the GPU FLASHVLA_* picks, else the CPU twins), "gpu"
        (that GPU or an error), "cpu" (the CPU twins) or
        an adapter name. (LeRobot's own `device` is where tensors are handed back: keep "cpu"
        unless the rest of your pipeline wants them elsewhere.)
    mode: "auto" (streaming for FlashVLA checkpoints, isolated for stock ones), "streaming" or
        "isolated".
    n_action_steps: actions executed per chunk from the queue; None takes the whole chunk.
    seed: the streaming decoder's noise seed (isolated chunks draw their noise from torch's
        global generator, as LeRobot's own SmolVLA and pi0.5 do).
    tokenizer: a tokenizer.json (or its directory) where the checkpoint has none.
    rtc_config: LeRobot's Real-Time Chunking settings (isolated mode), as SmolVLA's and pi0.5's
        configs carry them: with it enabled, `predict_action_chunk(..., inference_delay=,
        prev_chunk_left_over=, execution_horizon=)` guides the chunk towards the leftover.
    """

    checkpoint: str | None = None
    backend: str = "auto"
    mode: str = "auto"
    n_action_steps: int | None = None
    seed: int = 0
    tokenizer: str | None = None
    rtc_config: RTCConfig | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.mode not in ("auto", "streaming", "isolated"):
            raise ValueError(f"mode {self.mode!r}: expected 'auto', 'streaming' or 'isolated'")
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise ValueError(f"n_action_steps {self.n_action_steps}: expected at least 1")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self):
        raise NotImplementedError("the flashvla policy runs inference only; train with LeRobot's own policy")

    def get_scheduler_preset(self):
        return None

    def validate_features(self) -> None:
        # The checkpoint carries its own cameras, state and action dims; flashvla checks every
        # observation against them.
        return None
