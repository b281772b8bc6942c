"""Pre/post-processing of the MASEIL policy: LeRobot's standard pipelines (as ACT's in 0.6.1).

Pre: rename -> add batch dim -> device -> normalise (MEAN_STD of state, environment state and action, per
`MaseilConfig.normalization_mapping`). Post: unnormalise the action -> cpu. LeRobot's factory finds this
function by naming convention (`make_<type>_pre_post_processors` in the sibling `processor_*` module).
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_maseil.policy.configuration_maseil import MaseilConfig


def make_maseil_pre_post_processors(
    config: MaseilConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The (preprocessor, postprocessor) pair of a MASEIL policy, normalising with `dataset_stats`."""
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
