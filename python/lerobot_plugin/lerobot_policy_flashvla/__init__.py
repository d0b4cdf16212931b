"""LeRobot policy plugin: ``--policy.type=flashvla --policy.checkpoint=DIR`` runs a SmolVLA, pi0.5
or FlashVLA checkpoint on flashvla's Rust runtime (``flashvla_rs``) inside LeRobot's own loops, and
``lerobot-train --policy.type=flashvla --policy.init=DIR`` fine-tunes a SmolVLA or pi0.5
checkpoint into a streaming FlashVLA one (``trainable.py``; the objective ``objective.py`` over
``packing.py``; the families ``smolvla_flashvla.py``, ``pi05_flashvla.py``).

LeRobot 0.6.1 discovers it by its distribution name (``lerobot_policy_*``) and imports it, which
registers the config; the policy and processors are found by LeRobot's naming convention
(``configuration_flashvla`` -> ``modeling_flashvla.FlashVLAPolicy`` and
``processor_flashvla.make_flashvla_pre_post_processors``).
"""

from .configuration_flashvla import FlashVLAConfig

__all__ = ["FlashVLAConfig", "FlashVLAPolicy", "make_flashvla_pre_post_processors"]


def __getattr__(name):
    # The policy and processors import torch-heavy LeRobot modules; load them when asked for.
    if name == "FlashVLAPolicy":
        from .modeling_flashvla import FlashVLAPolicy

        return FlashVLAPolicy
    if name == "make_flashvla_pre_post_processors":
        from .processor_flashvla import make_flashvla_pre_post_processors

        return make_flashvla_pre_post_processors
    raise AttributeError(name)
