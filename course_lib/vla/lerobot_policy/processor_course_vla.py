"""The pre/post-processors of ``course_vla``: batching and devices, no normalisation.

LeRobot's policies normalise inputs and actions in these pipelines with dataset statistics. The course
VLA turns states and actions into tokens with its own tokenizers (``state_tokenizer.json``,
``action_tokenizer.json``), and its actions come out in LeRobot units, so the pipelines keep only the
steps ``lerobot-eval`` and ``lerobot-rollout`` address by name (renaming, device).
"""

from __future__ import annotations

from typing import Any

from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
)
from lerobot.processor.factory import make_policy_processor_pipelines

from course_lib.vla.lerobot_policy.configuration_course_vla import CourseVLAConfig


def make_course_vla_pre_post_processors(config: CourseVLAConfig, dataset_stats: dict | None = None) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> batch -> device in, back to the CPU out; ``dataset_stats`` is ignored (see the module docstring)."""
    return make_policy_processor_pipelines(
        input_steps=[RenameObservationsProcessorStep(rename_map={}), AddBatchDimensionProcessorStep(),
                     DeviceProcessorStep(device=config.device)],
        output_steps=[DeviceProcessorStep(device="cpu")],
    )
