"""Pre/post-processors of EndoWAM: LeRobot's default policy pipelines.

Pre: rename -> add batch dim -> device -> normalise; post: unnormalise -> cpu. Normalisation covers
only `input_features` + `output_features`: images are IDENTITY (each latent encoder maps [0, 1]
itself), the state MEAN_STD, the action IDENTITY (bin centres are the env's [-1, 1] units). The
supervision-only EndoMotion features are not input features (see `EndoWAMConfig`), so they and
their `_is_pad` masks pass through untouched. There is no tokenizer step: the task string goes to
the model, which embeds it once per instruction.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_endowam import EndoWAMConfig


def make_endowam_pre_post_processors(
    config: EndoWAMConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_default_pre_post_processors(config, dataset_stats)
