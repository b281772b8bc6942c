"""Pre/post-processing of the MASEIL policy: LeRobot's standard pipelines (as ACT's in 0.6.1).

Pre: rename -> add batch dim -> device -> normalise (MEAN_STD of state, environment state and action, per
`MaseilConfig.normalization_mapping`; observations with `MaseilConfig.normalization_eps` added to their
standard deviations, the action with LeRobot's own eps). Post: unnormalise the action -> cpu. LeRobot's factory finds this
function by naming convention (`make_<type>_pre_post_processors` in the sibling `processor_*` module).
"""

from __future__ import annotations

from typing import Any

import torch
import dataclasses

from lerobot.configs.types import FeatureType
from lerobot.processor import PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from lerobot_maseil.policy.configuration_maseil import MaseilConfig


def make_maseil_pre_post_processors(
    config: MaseilConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The (preprocessor, postprocessor) pair of a MASEIL policy, normalising with `dataset_stats`."""
    s = make_default_policy_processor_steps(config, dataset_stats, normalizer_device=config.device)
    # Observations get `normalization_eps`; the action keeps LeRobot's eps, because LeRobot unnormalises with
    # x * std + mean (no eps), so a larger eps on the action would shrink every executed action. Each step
    # leaves the other's features alone through its norm_map (a missing type means identity), which is saved
    # with the pipeline, so a reloaded or stats-overridden pipeline keeps the split.
    norm_map = s.normalize.norm_map
    normalize_observations = dataclasses.replace(
        s.normalize, norm_map={t: m for t, m in norm_map.items() if t != FeatureType.ACTION}, eps=config.normalization_eps
    )
    normalize_action = dataclasses.replace(
        s.normalize, norm_map={t: m for t, m in norm_map.items() if t == FeatureType.ACTION}
    )
    return make_policy_processor_pipelines(
        input_steps=[s.rename_observations, s.add_batch_dim, s.to_device, normalize_observations, normalize_action],
        output_steps=[s.unnormalize, s.to_cpu],
    )
