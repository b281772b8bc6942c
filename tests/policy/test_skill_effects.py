"""skill_effects="clustered" on a real LeRobotDataset: the training episodes' segment effects, and the policy
that lerobot-train builds from the dataset's metadata fitted to them."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.bayes import segmentation
from lerobot_maseil.dataset_checks import read_columns
from lerobot_maseil.kitchen.dataset import load_human_demos, write_kitchen_dataset
from lerobot_maseil.kitchen.tasks import NAMED_TASK_ORDERS, ROBOT_QPOS_DIM
from lerobot_maseil.policy import MaseilConfig, MaseilPolicy, skill_effects


@pytest.fixture(scope="module")
def three_demos(tmp_path_factory, demos_path):
    """A LeRobotDataset of three human demos of two orders, its metadata and the episodes."""
    episodes = load_human_demos(demos_path)
    chosen = [ep for ep in episodes if ep.task_order == NAMED_TASK_ORDERS["MBLS"]][:2]
    chosen += [ep for ep in episodes if ep.task_order == NAMED_TASK_ORDERS["MKTL"]][:1]
    root = tmp_path_factory.mktemp("kitchen") / "three"
    write_kitchen_dataset(chosen, root, "local/kitchen_three", progress=False)
    return root, LeRobotDatasetMetadata("local/kitchen_three", root=root), chosen


def config_of(meta, **overrides) -> MaseilConfig:
    features = {
        OBS_STATE: PolicyFeature(FeatureType.STATE, tuple(meta.features[OBS_STATE]["shape"])),
        OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, tuple(meta.features[OBS_ENV_STATE]["shape"])),
    }
    kwargs = dict(
        input_features=features,
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, tuple(meta.features[ACTION]["shape"]))},
        device="cpu",
        n_object_dims=21,
        n_skills=5,
        segmentation_rule="effect",
        skill_effect_weight=1.0,
        skill_effects="clustered",
    )
    kwargs.update(overrides)
    return MaseilConfig(**kwargs)


def test_dataset_effects_are_each_episodes_effect_segments_one_by_one(three_demos):
    """Every episode on its own, from the npz arrays: object state over (std + eps), the effect rule's cuts,
    each segment's last minus first step; the dataset's effects are these, in episode order."""
    root, meta, episodes = three_demos
    config = config_of(meta)
    std = np.asarray(meta.stats[OBS_ENV_STATE]["std"])[:21] + config.normalization_eps
    expected = []
    for episode in episodes:
        objects = torch.from_numpy(episode.states[:, ROBOT_QPOS_DIM:].astype(np.float64) / std)[None]
        cuts = segmentation.effect_changepoints(
            objects,
            config.effect_step_change,
            config.effect_min_motion,
            config.effect_max_pause,
            config.min_segment_length,
            noise_scale=config.effect_noise_scale,
        )[0]
        bounds = [0, *torch.nonzero(cuts)[:, 0].tolist(), objects.shape[1]]
        expected += [objects[0, end - 1] - objects[0, start] for start, end in zip(bounds, bounds[1:])]
    effects = skill_effects.dataset_effects(config, read_columns(root, [OBS_ENV_STATE]), meta.stats)
    assert effects.shape == (len(expected), 21) and len(expected) >= 3 * len(episodes)
    torch.testing.assert_close(effects, torch.stack(expected))


def test_the_policy_built_from_the_dataset_holds_its_effect_clusters(three_demos):
    """MaseilPolicy(config, dataset_meta) (what lerobot-train's make_policy calls) fits the effect models: skill
    0 at zero, each other skill's mean the mean of the dataset effects nearest it, and trains at once."""
    root, meta, _ = three_demos
    torch.manual_seed(0)
    policy = MaseilPolicy(config_of(meta), dataset_meta=meta)
    means = policy.model.effect_model.prior_mean
    assert bool(policy.model.skill_effects_fitted) and torch.equal(means[0], torch.zeros(21))
    effects = skill_effects.dataset_effects(policy.config, read_columns(root, [OBS_ENV_STATE]), meta.stats).to(
        means.dtype
    )
    nearest = torch.cdist(effects, means).argmin(-1)
    assert len(set(nearest.tolist())) == policy.config.n_skills  # every cluster holds segments
    for j in range(1, policy.config.n_skills):
        torch.testing.assert_close(means[j], effects[nearest == j].mean(0))


def test_too_few_segments_for_the_skills_is_refused(three_demos):
    root, meta, _ = three_demos
    with pytest.raises(ValueError, match="fewer than n_skills = 40"):
        MaseilPolicy(config_of(meta, n_skills=40), dataset_meta=meta)
