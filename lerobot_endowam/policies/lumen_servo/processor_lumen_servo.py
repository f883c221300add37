"""Pre/post-processors of `lumen_servo`: LeRobot's default policy pipelines.

Pre: rename -> add batch dim -> device -> normalise; post: unnormalise -> cpu (as act/diffusion).
The config maps every feature type to IDENTITY, so (un)normalisation is a no-op and needs no
dataset statistics: the servo sees images in [0, 1] and emits commands in [-1, 1] unchanged.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_lumen_servo import LumenServoConfig


def make_lumen_servo_pre_post_processors(
    config: LumenServoConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_default_pre_post_processors(config, dataset_stats)
