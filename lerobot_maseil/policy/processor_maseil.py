"""Pre/post-processing of the MASEIL policy: LeRobot's standard pipelines (as ACT's in 0.6.1).

Pre: rename -> add batch dim -> device -> normalise (MEAN_STD of state, environment state and action, per
`MaseilConfig.normalization_mapping`). Post: unnormalise the action -> cpu. LeRobot's factory finds this
function by naming convention (`make_<type>_pre_post_processors` in the sibling `processor_*` module).

The only MASEIL-specific part is in the statistics: `MaseilConfig.normalization_eps` is added to the
standard deviation of every observation feature before the standard normaliser gets them (see the config
field for why). It lives in the stats, not in the step's eps, so that (1) the action is untouched (LeRobot
unnormalises with x * std + mean, without eps), (2) the pipeline stays LeRobot's own single normaliser,
which `lerobot-train --resume` re-configures by its registry name, and (3) the saved stats carry it to every
reload. Fine-tuning from a checkpoint on a new dataset without --resume makes lerobot-train pass that
dataset's raw stats, which drops the floor (LeRobot's default behaviour).
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_maseil.policy.configuration_maseil import MaseilConfig


def floor_observation_std(config: MaseilConfig, stats: dict[str, dict[str, Any]] | None) -> dict | None:
    """A copy of the dataset stats with `normalization_eps` added to the std of every observation feature."""
    if stats is None:
        return None
    out = {key: dict(values) for key, values in stats.items()}
    for key in config.input_features:
        if key in out and "std" in out[key]:
            out[key]["std"] = torch.as_tensor(out[key]["std"]) + config.normalization_eps
    return out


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
