"""`FlashVLAPolicy`: a flashvla checkpoint as a LeRobot `PreTrainedPolicy`.

`select_action` keeps LeRobot's action-queue semantics: when the queue is empty one inference
fills it with `n_action_steps` rows of a chunk, and each call pops one row. A stock checkpoint
decodes an isolated chunk per inference (noise drawn from torch's global generator exactly as
LeRobot's SmolVLA and pi0.5 draw it, so a seed gives the same actions); a FlashVLA checkpoint
streams, one tick and one popped chunk per inference (the first N - 1 after `reset()` are the cold
start's hold action). Observations reach flashvla raw: its own preprocessing is LeRobot's.

With `init` set the policy is instead the PyTorch model of `trainable.py` (LeRobot's SmolVLA or
π0.5 with FlashVLA's additions): `forward` returns the multi-buffer loss for LeRobot's trainer, the
same queue semantics stream in PyTorch over preprocessed batches, and `save_pretrained` writes
the checkpoint flashvla streams beside LeRobot's files.
"""

import json
from collections import deque
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

import flashvla_rs
from lerobot.policies.common.flow_matching import sample_noise
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_STATE

from .configuration_flashvla import FlashVLAConfig

OBS_IMAGES = "observation.images."


def _numpy(x):
    """A CPU tensor as numpy without a copy (when it is contiguous); anything else as-is."""
    if isinstance(x, Tensor):
        x = x.detach()
        if x.device.type != "cpu":
            x = x.cpu()
        if x.dtype == torch.bfloat16 or x.dtype == torch.float16:
            x = x.float()
        return x.numpy()
    return x


class FlashVLAPolicy(PreTrainedPolicy):
    config_class = FlashVLAConfig
    name = "flashvla"

    def __init__(self, config: FlashVLAConfig, dataset_stats=None, dataset_meta=None, *, _weights=None,
                 _draws=0, **kwargs):
        super().__init__(config)
        self.config = config
        self.torch_model = None
        if config.trains:
            from .trainable import TorchFlashVLA

            self.torch_model = TorchFlashVLA(config, dataset_stats, dataset_meta, weights=_weights, draws=_draws)
            self.streaming = True
            self.n_action_steps = min(config.n_action_steps or config.chunk_size, config.chunk_size)
            self.reset()
            return
        if not config.checkpoint:
            raise ValueError(
                "the flashvla policy needs a checkpoint directory: --policy.checkpoint=DIR "
                "(FlashVLAConfig(checkpoint=...)), or --policy.init=DIR to fine-tune one"
            )
        self.flashvla = flashvla_rs.Policy(config.checkpoint, device=config.backend, tokenizer=config.tokenizer)
        if config.mode == "streaming" and not self.flashvla.streaming:
            raise ValueError(
                f"{config.checkpoint} is a stock checkpoint: it decodes isolated (mode='isolated' or 'auto')"
            )
        self.streaming = self.flashvla.streaming if config.mode == "auto" else config.mode == "streaming"
        rows = self.flashvla.stream_chunk_size if self.streaming else self.flashvla.chunk_size
        self.n_action_steps = min(config.n_action_steps or rows, rows)
        self.streamer = self.flashvla.streamer(seed=config.seed) if self.streaming else None
        if self._rtc_enabled():
            if self.streaming:
                raise ValueError("RTC guides isolated decoding: use mode='isolated' with rtc_config")
            r = config.rtc_config
            self.flashvla.set_rtc(r.prefix_attention_schedule.value, r.max_guidance_weight, r.execution_horizon)
        # No trainable weights live in torch; LeRobot reads a parameter's device in places.
        self._anchor = torch.nn.Parameter(torch.zeros(0), requires_grad=False)
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: FlashVLAConfig | None = None, **kwargs):
        """A directory saved by `save_pretrained` (its config.json names the checkpoint), or a
        checkpoint directory itself (canonical, LeRobot, openpi or FlashVLA layout)."""
        from . import trainable

        path = Path(pretrained_name_or_path)
        if config is None:
            config_json = path / "config.json"
            saved_type = json.loads(config_json.read_text()).get("type") if config_json.is_file() else None
            if saved_type == "flashvla":
                config = FlashVLAConfig.from_pretrained(path)
            else:
                config = FlashVLAConfig(checkpoint=str(path))
        # A saved fine-tune names its checkpoint relative to itself.
        for key in ("init", "checkpoint"):
            value = getattr(config, key)
            if value and not Path(value).is_absolute() and (path / value).is_dir():
                setattr(config, key, str(path / value))
        if config.trains:
            # Its weights, and its draw count (an exact resume), are the saved fine-tune's where
            # there is one (lerobot-train --resume), else the init checkpoint's.
            saved = path / trainable.CHECKPOINT_DIR
            weights = str(saved) if saved.is_dir() else None
            policy = cls(config, kwargs.get("dataset_stats"), kwargs.get("dataset_meta"), _weights=weights,
                         _draws=trainable.saved_draws(path))
            policy.to(config.device or "cpu")
            policy.eval()
            return policy
        if not config.checkpoint:
            config.checkpoint = str(path)
        return cls(config)

    def _save_pretrained(self, save_directory: Path, state_dict=None) -> None:
        # The weights stay in the checkpoint the config names: the config is written, and the
        # processor pipelines beside it, so `--policy.path=DIR` (lerobot-eval, lerobot-record:
        # make_pre_post_processors(pretrained_path=DIR)) finds them as it finds a native policy's.
        from .processor_flashvla import make_flashvla_pre_post_processors

        if self.torch_model is not None:
            # The flashvla config names the checkpoint saved beside it (relative, so the folder
            # can move); lerobot-train writes its processors next to it.
            import copy

            from .trainable import CHECKPOINT_DIR

            saved = copy.copy(self.config)
            saved.init = CHECKPOINT_DIR
            saved._save_pretrained(save_directory)
            self.torch_model.save(str(save_directory))
            return
        self.config._save_pretrained(save_directory)
        pre, post = make_flashvla_pre_post_processors(self.config)
        pre.save_pretrained(save_directory)
        post.save_pretrained(save_directory)

    def _inference_only(self):
        return ValueError("a flashvla policy with `checkpoint` runs inference only on flashvla: fine-tune with "
                          "--policy.init=<a SmolVLA or π0.5 checkpoint> instead")

    def get_optim_params(self) -> dict:
        if self.torch_model is None:
            raise self._inference_only()
        return self.torch_model.optim_params()

    def forward(self, batch, reduction: str = "mean"):
        """FlashVLA's multi-buffer joint loss on a preprocessed batch (LeRobot's SmolVLA
        processors; `action` holds N·C future actions)."""
        if self.torch_model is None:
            raise self._inference_only()
        loss = self.torch_model.loss(batch, reduction=reduction)
        return loss, {"loss": loss.mean().item()}

    def supports_rtc(self) -> bool:
        """Isolated decoding takes LeRobot's RTC keyword arguments; a stream has no chunk to guide."""
        return not self.streaming

    def _rtc_enabled(self) -> bool:
        return self.config.rtc_config is not None and self.config.rtc_config.enabled

    def reset(self):
        """A new episode: the action queue empties and the stream restarts (its cold start)."""
        self._queue = deque(maxlen=self.n_action_steps)
        if self.torch_model is not None:
            self.torch_model.reset()
        elif self.streamer is not None:
            self.streamer.reset()

    def _observation(self, batch: dict) -> dict:
        obs = {k: _numpy(v) for k, v in batch.items() if k.startswith(OBS_IMAGES)}
        if OBS_STATE not in batch:
            raise ValueError(f"the batch has no `{OBS_STATE}`")
        obs[OBS_STATE] = _numpy(batch[OBS_STATE])
        task = batch.get("task")
        if task is None:
            raise ValueError("the batch has no `task` (the prompt flashvla builds and tokenizes)")
        obs["task"] = task
        return obs

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict, noise: Tensor | None = None, **kwargs) -> Tensor:
        """`[1, rows, action_dim]` un-normalised actions: one isolated chunk, or one streaming
        tick's chunk (the hold action during the cold start).

        With `rtc_config` enabled, LeRobot's RTC keywords (`inference_delay`,
        `prev_chunk_left_over`, `execution_horizon`) guide the isolated chunk; the leftover is in
        this method's own (un-normalised) action space, which is what LeRobot's action queue
        keeps as the "original" actions of this policy. Without it they are ignored, as by
        LeRobot's own policies.

        The PyTorch policy (`init`) takes a preprocessed batch and returns one streaming tick's
        chunk normalised, as LeRobot's own policies do (its postprocessor un-normalises)."""
        if self.torch_model is not None:
            if noise is not None:
                raise ValueError("a streaming policy draws its own noise (FlashVLAConfig.seed)")
            return self.torch_model.tick(batch)[None]
        rtc = {}
        left = kwargs.get("prev_chunk_left_over")
        if self._rtc_enabled() and left is not None:
            rtc = dict(inference_delay=kwargs.get("inference_delay"),
                       prev_chunk_left_over=np.ascontiguousarray(_numpy(left), dtype=np.float32),
                       execution_horizon=kwargs.get("execution_horizon"))
        obs = self._observation(batch)
        if self.streaming:
            if noise is not None:
                raise ValueError("a streaming policy draws its own noise (FlashVLAConfig.seed)")
            actions = self.flashvla_step(obs).actions
        else:
            if noise is None:
                shape = (1, self.flashvla.chunk_size, self.flashvla.max_action_dim)
                noise = sample_noise(shape, "cpu")
            n = _numpy(noise)
            if n.ndim == 3:
                if n.shape[0] != 1:
                    raise ValueError(f"noise of batch {n.shape[0]}: flashvla decodes one observation at a time")
                n = n[0]
            actions = self.flashvla.predict_action_chunk(obs, noise=np.ascontiguousarray(n, dtype=np.float32), **rtc)
        return torch.from_numpy(actions)[None].to(self.config.device or "cpu")

    def flashvla_step(self, obs: dict) -> flashvla_rs.Step:
        """One streaming tick on `obs` (flashvla's names)."""
        return self.streamer.step(obs)

    @torch.no_grad()
    def select_action(self, batch: dict, noise: Tensor | None = None, **kwargs) -> Tensor:
        """One `[1, action_dim]` action: LeRobot's queue, refilled by one inference when empty."""
        if len(self._queue) == 0:
            chunk = self.predict_action_chunk(batch, noise=noise)
            self._queue.extend(chunk.transpose(0, 1)[: self.n_action_steps])
        return self._queue.popleft()
