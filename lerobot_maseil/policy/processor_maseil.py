"""Pre/post-processing of the MASEIL policy: LeRobot's standard pipelines (as ACT's in 0.6.1).

Pre: rename -> add batch dim -> device -> normalise (MEAN_STD of state, environment state and action, per
`MaseilConfig.normalization_mapping`). Post: unnormalise the action -> cpu. LeRobot's factory finds this
function by naming convention (`make_<type>_pre_post_processors` in the sibling `processor_*` module).

The only MASEIL-specific part is in the statistics: `MaseilConfig.normalization_eps` is added to the
standard deviation of every observation feature before the standard normaliser gets them
(`lerobot_maseil.normalization`, shared with the goal_bc baseline, says why and why in the stats).
Fine-tuning from a checkpoint on a new dataset without --resume makes lerobot-train pass that dataset's raw
stats, which drops the floor (LeRobot's default behaviour).
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_maseil.normalization import floor_observation_std
from lerobot_maseil.policy.configuration_maseil import MaseilConfig


def make_maseil_pre_post_processors(
    config: MaseilConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The (preprocessor, postprocessor) pair of a MASEIL policy, normalising with `dataset_stats`.

    Without stats there is nothing to normalise with, and LeRobot would build a pipeline that passes raw
    values to a policy trained on normalised ones: refused. The usual way to get here is a checkpoint's
    config read with `PreTrainedConfig.from_pretrained`, which leaves `pretrained_path` None (LeRobot issue
    #4647), so that `make_pre_post_processors(config, pretrained_path=config.pretrained_path)` builds new
    processors instead of loading the checkpoint's."""
    if not dataset_stats:
        raise ValueError(
            "make_maseil_pre_post_processors: no dataset_stats, so the processors would not normalise and the policy "
            "would act on raw values. To load a checkpoint's processors pass its path: "
            "make_pre_post_processors(config, pretrained_path=<checkpoint>) (PreTrainedConfig.from_pretrained leaves "
            "config.pretrained_path None, LeRobot #4647); to make new ones pass the training dataset's stats"
        )
    stats = floor_observation_std(config, dataset_stats)
    return make_default_pre_post_processors(config, stats, normalizer_device=config.device)
