"""The `flashvla` policy's processors: raw observations go to flashvla's own preprocessing
(LeRobot's image prep, prompt format, tokenizer and normalisation, reimplemented in Rust and held
to LeRobot's), so the pipelines only rename keys (`--rename_map`, empty by default), add the batch
dimension and move tensors to the CPU; the actions come back un-normalised, so the postprocessor
only moves them to `config.device`. The step names are LeRobot's own (`rename_observations_processor`,
`device_processor`), so lerobot-eval's processor overrides apply to a saved flashvla policy."""

from typing import Any

from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    PolicyAction,
    RenameObservationsProcessorStep,
    PolicyProcessorPipeline,
)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from .configuration_flashvla import FlashVLAConfig


def make_flashvla_pre_post_processors(
    config: FlashVLAConfig,
    dataset_stats: dict[str, dict[str, Any]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """`dataset_stats` is ignored: the checkpoint's own normalisation statistics apply. A policy
    that fine-tunes (`init`) gets LeRobot's SmolVLA processors with the dataset's statistics."""
    if config.trains:
        from .trainable import processors

        return processors(config, dataset_stats)
    pre = PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](
        steps=[
            RenameObservationsProcessorStep(rename_map={}),
            AddBatchDimensionProcessorStep(),
            DeviceProcessorStep(device="cpu"),
        ],
        name=POLICY_PREPROCESSOR_DEFAULT_NAME,
    )
    post = PolicyProcessorPipeline[PolicyAction, PolicyAction](
        steps=[DeviceProcessorStep(device=config.device or "cpu")],
        name=POLICY_POSTPROCESSOR_DEFAULT_NAME,
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    return pre, post
