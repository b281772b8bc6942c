"""Pre/post-processing of goal_bc: LeRobot's standard pipelines with MASEIL's observation std floor."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_maseil.baselines.configuration_goal_bc import GoalBCConfig
from lerobot_maseil.normalization import floor_observation_std


def make_goal_bc_pre_post_processors(
    config: GoalBCConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_default_pre_post_processors(
        config, floor_observation_std(config, dataset_stats), normalizer_device=config.device
    )
