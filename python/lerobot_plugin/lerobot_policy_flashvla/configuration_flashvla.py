"""The `flashvla` policy type's config."""

from dataclasses import dataclass, field

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.optim import AdamWConfig, CosineDecayWithWarmupSchedulerConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig

KEY_GENERATIONS = ("per_sample", "batch")
COLD_START_MODES = ("zero_delta", "current_state")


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

    Fine-tuning (`init` set; `lerobot-train --policy.type=flashvla --policy.init=DIR`): the policy
    is then LeRobot's SmolVLA or π0.5 in PyTorch with FlashVLA's additions, trained on the
    multi-buffer objective and streamed in PyTorch; its saved checkpoints stream in flashvla as
    they are.
    init: a SmolVLA or π0.5 checkpoint directory in LeRobot's layout (stock or FlashVLA).
    num_buffer_slots, chunk_size: N slots of C actions (the paper's SmolVLA recipe: 5 x 10).
        n_action_steps is the execution horizon E (rows of each chunk executed; None: all C).
    chunk_causal: chunk-wise causal attention inside the buffer; False trains the paper's
        no-causal ablation (each slot sees the prefix and itself).
    cold_start_mode: the hold action of the N - 1 cold-start ticks ("zero_delta" or
        "current_state"), written into the checkpoint.
    camera_map: dataset camera key -> the key the init checkpoint was trained on, where the two
        name the same camera differently (LeRobot's `--rename_map` applies to `--policy.path`
        runs only).
    normalization_mapping: how the fine-tune normalises state and actions with the dataset's
        statistics (SmolVLA's default: mean/std; the paper uses quantiles on RoboTwin).
    key_generation: how the training draws (per-chunk times, noise) are keyed. "per_sample": each
        sample's from (seed, training step, its dataset index), so K processes draw what one
        process with the same global batch draws, and a resumed run what an unbroken one draws;
        "batch": one generator per run seeded with `seed`, as train/ trained the shipped
        Meta-World checkpoints (one process only).
    optimizer_*, scheduler_*: AdamW with cosine decay and warm-up, the paper's SmolVLA recipe
        (lr 1e-4, 1,000 warm-up steps, 20k steps).
    """

    checkpoint: str | None = None
    backend: str = "auto"
    mode: str = "auto"
    n_action_steps: int | None = None
    seed: int = 0
    tokenizer: str | None = None
    rtc_config: RTCConfig | None = None

    init: str | None = None
    num_buffer_slots: int = 5
    chunk_size: int = 10
    chunk_causal: bool = True
    cold_start_mode: str = "zero_delta"
    camera_map: dict[str, str] = field(default_factory=dict)
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=lambda: {
        "VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.MEAN_STD,
        "ACTION": NormalizationMode.MEAN_STD})
    key_generation: str = "per_sample"
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.95)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-10
    optimizer_grad_clip_norm: float = 10.0
    scheduler_warmup_steps: int = 1_000
    scheduler_decay_steps: int = 20_000
    scheduler_decay_lr: float = 2.5e-6

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.mode not in ("auto", "streaming", "isolated"):
            raise ValueError(f"mode {self.mode!r}: expected 'auto', 'streaming' or 'isolated'")
        if self.n_action_steps is not None and self.n_action_steps < 1:
            raise ValueError(f"n_action_steps {self.n_action_steps}: expected at least 1")
        if self.init and self.checkpoint:
            raise ValueError("set one of init (fine-tune in PyTorch) and checkpoint (run on flashvla), not both")
        if self.num_buffer_slots < 1 or self.chunk_size < 1:
            raise ValueError(f"num_buffer_slots {self.num_buffer_slots} and chunk_size {self.chunk_size} must be >= 1")
        if self.init and self.n_action_steps is not None and self.n_action_steps > self.chunk_size:
            raise ValueError(f"n_action_steps {self.n_action_steps} exceeds chunk_size {self.chunk_size}")
        if self.cold_start_mode not in COLD_START_MODES:
            raise ValueError(f"cold_start_mode {self.cold_start_mode!r}: expected one of {COLD_START_MODES}")
        if self.key_generation not in KEY_GENERATIONS:
            raise ValueError(f"key_generation {self.key_generation!r}: expected one of {KEY_GENERATIONS}")

    @property
    def trains(self) -> bool:
        """Whether this is the PyTorch (fine-tuning) policy rather than flashvla's runtime."""
        return bool(self.init)

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list | None:
        # The packed sample's N·C future actions (LeRobot pads past an episode's end).
        return list(range(self.num_buffer_slots * self.chunk_size)) if self.trains else None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self):
        if not self.trains:
            raise ValueError("a flashvla policy with `checkpoint` runs inference only: fine-tune with "
                             "--policy.init=<a SmolVLA or π0.5 checkpoint> instead")
        return AdamWConfig(lr=self.optimizer_lr, betas=self.optimizer_betas, eps=self.optimizer_eps,
                           weight_decay=self.optimizer_weight_decay, grad_clip_norm=self.optimizer_grad_clip_norm)

    def get_scheduler_preset(self):
        if not self.trains:
            return None
        return CosineDecayWithWarmupSchedulerConfig(peak_lr=self.optimizer_lr, decay_lr=self.scheduler_decay_lr,
                                                    num_warmup_steps=self.scheduler_warmup_steps,
                                                    num_decay_steps=self.scheduler_decay_steps)

    def validate_features(self) -> None:
        # The checkpoint carries its own cameras, state and action dims; flashvla checks every
        # observation against them.
        return None
