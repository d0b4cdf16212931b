"""The plugin's training side: a SmolVLA or π0.5 checkpoint (stock or already FlashVLA)
fine-tuned into a streaming FlashVLA policy by LeRobot's own trainer (`lerobot-train
--policy.type=flashvla --policy.init=DIR`), and the same model streamed in PyTorch.

`TorchFlashVLA` holds LeRobot's `SmolVLAPolicy` or `PI05Policy` with FlashVLA's additions (the
family modules `smolvla_flashvla.py`, `pi05_flashvla.py`; the objective in `objective.py`). Its
features come
from the dataset, as LeRobot's own fine-tunes take them, and it is checked against the policy's
padded dims, cameras and horizon before any training step. It saves what `lerobot-train` writes
per checkpoint as two layers:

    pretrained_model/
      config.json                 the flashvla policy config (`init: flashvla_checkpoint`)
      policy_*processor*          the family's LeRobot processors (written by lerobot-train)
      flashvla_training.json      the training draws' count, for an exact resume
      flashvla_checkpoint/        the *-flashvla checkpoint flashvla streams as it is

`flashvla run --model pretrained_model` (and the wheel, and this plugin with
`--policy.checkpoint=pretrained_model`) follow `init` to `flashvla_checkpoint/`.
"""

import json
import logging
import os

import torch

from . import objective

CHECKPOINT_DIR = "flashvla_checkpoint"
TRAINING_STATE = "flashvla_training.json"


def family(init):
    """The family module (`smolvla_flashvla` or `pi05_flashvla`) of the checkpoint `init`."""
    if not os.path.isdir(init) or not os.path.isfile(os.path.join(init, "config.json")):
        raise ValueError(f"init {init!r} is not a checkpoint directory (no config.json): pass a SmolVLA or π0.5 "
                         "checkpoint saved by LeRobot")
    with open(os.path.join(init, "config.json")) as f:
        kind = json.load(f).get("type")
    if kind in ("smolvla", "smolvla-flashvla"):
        from . import smolvla_flashvla

        return smolvla_flashvla
    if kind in ("pi05", "pi05-flashvla"):
        from . import pi05_flashvla

        return pi05_flashvla
    raise ValueError(f"{init}: policy type {kind!r} cannot be fine-tuned into FlashVLA (expected smolvla, pi05, "
                     "smolvla-flashvla or pi05-flashvla)")


def family_config(config):
    """The init checkpoint's SmolVLAConfig with the run's settings: the dataset's features (as
    LeRobot's fine-tunes take them), chunk C, the executed rows, the optimiser presets. Checks the
    dataset's features against the policy first."""
    cfg, extra = family(config.init).read_config(config.init)
    check_features(config, cfg)
    horizon = config.num_buffer_slots * config.chunk_size
    if horizon > cfg.chunk_size and "num_buffer_slots" not in extra:
        # The paper's guideline: N·C close to the pretrained chunk length.
        logging.warning(f"N·C = {horizon} future actions exceed {config.init}'s chunk of {cfg.chunk_size}: the "
                        "buffer decodes further ahead than the policy was trained to")
    cfg.input_features = as_policy_keys(config, config.input_features)
    cfg.output_features = dict(config.output_features)
    cfg.normalization_mapping = dict(config.normalization_mapping)
    cfg.chunk_size = config.chunk_size
    cfg.n_action_steps = min(config.n_action_steps or config.chunk_size, config.chunk_size)
    cfg.device = config.device or "cpu"
    return cfg, extra


def check_features(config, cfg):
    """The dataset's features (on `config`, set by LeRobot's make_policy) against the policy `cfg`:
    errors that say what to change, raised before any training step."""
    from lerobot.configs.types import FeatureType

    unknown = sorted(set(config.camera_map) - set(config.input_features))
    if unknown:
        raise ValueError(f"camera_map names {unknown}, which the dataset does not have "
                         f"(its features: {sorted(config.input_features)})")
    feats = as_policy_keys(config, {**config.input_features, **config.output_features})
    if not feats:
        raise ValueError("the flashvla policy has no input/output features: lerobot-train sets them from the "
                         "dataset (--dataset.repo_id / --dataset.root)")

    def of(kind):
        return {k: f for k, f in feats.items() if f.type == kind}

    action, state, cams = of(FeatureType.ACTION), of(FeatureType.STATE), of(FeatureType.VISUAL)
    if len(action) != 1 or len(state) != 1:
        raise ValueError(f"the dataset must have one action and one state feature; it has actions {sorted(action)} "
                         f"and states {sorted(state)}")
    a_dim, s_dim = next(iter(action.values())).shape[0], next(iter(state.values())).shape[0]
    if a_dim > cfg.max_action_dim:
        raise ValueError(f"the dataset's actions have {a_dim} dims but {config.init} pads actions to max_action_dim="
                         f"{cfg.max_action_dim}: fine-tune a checkpoint with max_action_dim >= {a_dim}")
    if s_dim > cfg.max_state_dim:
        raise ValueError(f"the dataset's state has {s_dim} dims but {config.init} pads the state to max_state_dim="
                         f"{cfg.max_state_dim}: fine-tune a checkpoint with max_state_dim >= {s_dim}")
    if not cams:
        raise ValueError("the dataset has no camera (no observation.images.* feature): the policy needs at least one")
    trained = sorted(k for k, f in cfg.input_features.items() if f.type == FeatureType.VISUAL
                     and "empty_camera_" not in k)
    if trained and sorted(cams) != trained:
        raise ValueError(f"{config.init} was trained on cameras {trained}; the dataset has {sorted(cams)}: map them "
                         "with --policy.camera_map='{\"<dataset key>\": \"<policy key>\"}' or record those cameras")
    for k, f in cams.items():
        if len(f.shape) != 3 or f.shape[0] != 3:
            raise ValueError(f"camera {k} has shape {list(f.shape)}; expected [3, H, W]")


def check_horizon(config, dataset_meta):
    """N·C future actions a sample against the dataset's episodes: a horizon longer than every
    episode never trains a full buffer."""
    horizon = config.num_buffer_slots * config.chunk_size
    if dataset_meta is None:
        return
    try:
        lengths = [int(x) for x in dataset_meta.episodes["length"]]
    except (KeyError, TypeError, AttributeError):
        return
    if lengths and horizon > max(lengths):
        raise ValueError(f"num_buffer_slots x chunk_size = {config.num_buffer_slots} x {config.chunk_size} = {horizon} "
                         f"future actions a sample, but the dataset's longest episode has {max(lengths)} frames: "
                         "lower num_buffer_slots or chunk_size")


class TorchFlashVLA(torch.nn.Module):
    """LeRobot's SmolVLA or π0.5 with FlashVLA's additions, trained on the multi-buffer objective
    and streamed in PyTorch. `weights` (a checkpoint of the init's family) defaults to
    `config.init`; a resumed run passes its own `flashvla_checkpoint/`."""

    def __init__(self, config, dataset_stats=None, dataset_meta=None, weights=None, draws=0):
        super().__init__()
        self.config = config
        family_cfg, extra = family_config(config)
        check_horizon(config, dataset_meta)
        self.family = F = family(config.init)
        weights = weights or config.init
        if family(weights) is not F:
            raise ValueError(f"{weights} is not a checkpoint of {config.init}'s family")
        streaming = "num_buffer_slots" in F.read_config(weights)[1]
        # A stock checkpoint's weights load first, then FlashVLA's additions (SmolVLA's FiLM at
        # zero: the stock policy unchanged); a FlashVLA checkpoint has them already.
        self.policy = F.build_policy(family_cfg, streaming=streaming)
        F.load_weights(self.policy, weights)
        if not streaming and hasattr(F, "install_film"):
            F.install_film(self.policy)
        # Keyed as the policy names the features (`camera_map` applied).
        self.dataset_stats = as_policy_keys(config, dataset_stats) if dataset_stats else _saved_stats(weights)
        if config.key_generation == "per_sample":
            self.draws = objective.KeyedDraws(config.seed, draws)
        else:
            import numpy as np

            self.draws = objective.BatchDraws(np.random.default_rng(config.seed),
                                              torch.Generator().manual_seed(config.seed))
        self.stream = None
        self._normalizer = None

    # -- training --------------------------------------------------------------------------

    def loss(self, batch, reduction="mean"):
        c = self.config
        loss = self.family.flashvla_loss(self.policy, batch, c.num_buffer_slots, c.chunk_size, self.draws,
                                         c.chunk_causal, reduction=reduction)
        if self.training and isinstance(self.draws, objective.KeyedDraws):
            self.draws.count += 1
        return loss

    def optim_params(self):
        return self.policy.get_optim_params()

    # -- streaming in PyTorch --------------------------------------------------------------

    def reset(self):
        c = self.config
        self.stream = objective.TorchStream(self.family, self.policy, c.num_buffer_slots, c.chunk_size,
                                            c.chunk_causal, seed=c.seed)

    def hold(self, batch):
        """The cold start's hold action [C, action_dim], normalised: the action that un-normalises
        to zero (zero_delta) or to the current state (current_state)."""
        from lerobot.processor.normalize_processor import NormalizerProcessorStep

        dim = self.policy.config.action_feature.shape[0]
        if self.dataset_stats is None:
            raise ValueError("the PyTorch stream needs the dataset's statistics for its hold action")
        if self._normalizer is None:  # built once: every cold-start tick asks
            self._normalizer = NormalizerProcessorStep(
                features={**self.policy.config.input_features, **self.policy.config.output_features},
                norm_map=self.policy.config.normalization_mapping, stats=self.dataset_stats)
        step = self._normalizer
        if self.config.cold_start_mode == "current_state":
            raw = step._normalize_observation({"observation.state": batch["observation.state"][:1]},
                                              inverse=True)["observation.state"][0, :dim]
        else:
            raw = torch.zeros(dim)
        held = step._normalize_action(raw[None].float(), inverse=False)[0]
        return held[None].expand(self.config.chunk_size, dim).clone()

    @torch.no_grad()
    def tick(self, batch):
        """One streaming tick on a preprocessed batch of one: the popped chunk, or the hold action
        during the cold start, [C, action_dim] normalised."""
        if self.stream is None:
            self.reset()
        chunk = self.stream.step(batch)
        return chunk if chunk is not None else self.hold(batch)

    # -- checkpoints -----------------------------------------------------------------------

    def save(self, d):
        """`d`/flashvla_checkpoint (the FlashVLA checkpoint, with processors made from the run's
        dataset statistics) and `d`/flashvla_training.json."""
        c = self.config
        pre, post = self.family.make_processors(self.policy.config, self.dataset_stats)
        self.family.save_checkpoint(self.policy, pre, post, os.path.join(d, CHECKPOINT_DIR), c.num_buffer_slots,
                                    c.chunk_causal, c.cold_start_mode)
        count = self.draws.count if isinstance(self.draws, objective.KeyedDraws) else None
        with open(os.path.join(d, TRAINING_STATE), "w") as f:
            json.dump({"draws": count, "key_generation": c.key_generation}, f)


def _saved_stats(d):
    """The normalisation statistics a checkpoint's postprocessor holds (None without one)."""
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
    from lerobot.processor.pipeline import PolicyProcessorPipeline

    if not os.path.isfile(os.path.join(d, "policy_postprocessor.json")):
        return None
    post = PolicyProcessorPipeline.from_pretrained(d, config_filename="policy_postprocessor.json",
                                                   to_transition=policy_action_to_transition,
                                                   to_output=transition_to_policy_action)
    for step in post.steps:
        if getattr(step, "stats", None):
            return step.stats
    return None


def saved_draws(d):
    """The draw count a saved checkpoint `d` resumes from (0 where none was saved)."""
    p = os.path.join(d, TRAINING_STATE)
    if not os.path.isfile(p):
        return 0
    with open(p) as f:
        return json.load(f).get("draws") or 0


def as_policy_keys(config, by_dataset_key):
    """`by_dataset_key` keyed as the policy names its features: `camera_map` applied."""
    return {config.camera_map.get(k, k): v for k, v in by_dataset_key.items()}


def processors(config, dataset_stats):
    """The family's LeRobot processors for a fresh fine-tune: its tokenizer and the normaliser
    with the dataset's statistics."""
    from lerobot.processor import RenameObservationsProcessorStep

    cfg, _ = family_config(config)
    if dataset_stats is None:
        logging.warning("no dataset statistics: the normaliser passes values through")
    stats = as_policy_keys(config, dataset_stats or {}) or None
    pre, post = family(config.init).make_processors(cfg, stats)
    for step in pre.steps:
        if isinstance(step, RenameObservationsProcessorStep):
            step.rename_map = dict(config.camera_map)
    return pre, post
