"""A tiny untrained MASEIL checkpoint on a dataset's features, saved as lerobot-train saves one."""

from __future__ import annotations

from pathlib import Path

import torch
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE


def tiny_checkpoint(dataset_root: Path, out: Path, repo_id: str, stats: dict | None = None, **overrides) -> Path:
    """Config from the dataset's features (and `overrides` of the small sizes below), weights with seed 0,
    processors normalising with `stats` (default: the dataset's own), all under `out`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_maseil.policy import MaseilConfig, MaseilPolicy, make_maseil_pre_post_processors

    meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    features = dataset_to_policy_features(meta.features)
    sizes = dict(
        chunk_size=16,
        max_run_length=8,
        n_skills=3,
        n_phi=6,
        segmenter_hidden_dims=[8],
        primitive_hidden_dims=[8],
        lstm_hidden_dim=8,
        lstm_n_layers=1,
        embedding_dim=4,
        min_segment_length=4,
    )
    config = MaseilConfig(
        input_features={k: features[k] for k in (OBS_STATE, OBS_ENV_STATE) if k in features},
        output_features={ACTION: features[ACTION]},
        device="cpu",
        **(sizes | overrides),
    )
    config.set_dataset_feature_metadata(meta.features)  # as LeRobot's make_policy does
    torch.manual_seed(0)
    MaseilPolicy(config).save_pretrained(out)
    for processor in make_maseil_pre_post_processors(config, meta.stats if stats is None else stats):
        processor.save_pretrained(out)
    return out
