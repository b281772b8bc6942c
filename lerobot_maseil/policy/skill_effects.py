"""The skills' effect models fitted once to the training data (`MaseilConfig.skill_effects="clustered"`).

Learnt by gradient alongside the heads, the effect models drift into each other: a skill's Gaussian widens
to cover a second object, and then a segment's name is a coin between two skills (issue 14: skills 5 and 6
of the 229-order checkpoints each cover several objects). Fitted instead, before training, to the
clusters of what the training episodes' segments do to the objects (the effect rule's cuts, which need no
learnt parameter), and held there, each skill is one kind of object change, found without labels.
"""

from __future__ import annotations

import numpy as np
import torch
from lerobot.utils.constants import OBS_ENV_STATE
from torch import Tensor

from lerobot_maseil.bayes import clustering
from lerobot_maseil.dataset_checks import EPISODE_INDEX, FRAME_INDEX
from lerobot_maseil.policy import estep


def dataset_effects(config, columns: dict[str, np.ndarray], stats: dict) -> Tensor:
    """o_end - o_start of every segment of every episode of a LeRobotDataset, cut by the effect rule, in the units
    the model sees (the object state over its std + `normalization_eps`), (S, n_object_dims). `columns`: the
    dataset's frames as `dataset_checks.read_columns` gives them, with the environment state among the keys."""
    from lerobot_maseil.policy.modeling_maseil import gather_segments  # modeling imports this module

    n_objects = config.n_object_dims
    if OBS_ENV_STATE not in stats or "std" not in stats[OBS_ENV_STATE]:
        raise ValueError(f"skill_effects='clustered': the dataset's stats have no std of {OBS_ENV_STATE}")
    if OBS_ENV_STATE not in columns:
        raise ValueError(f"skill_effects='clustered': the dataset's columns hold no {OBS_ENV_STATE}")
    objects = np.asarray(columns[OBS_ENV_STATE], dtype=np.float64)[:, :n_objects]
    std = np.asarray(stats[OBS_ENV_STATE]["std"], dtype=np.float64).reshape(-1)[:n_objects]
    objects = objects / (std + config.normalization_eps)
    order = np.lexsort((columns[FRAME_INDEX], columns[EPISODE_INDEX]))  # each episode's frames in time order
    episode = columns[EPISODE_INDEX][order]
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    lengths = np.diff(np.r_[starts, len(order)])
    padded = np.zeros((len(starts), int(lengths.max()), n_objects))
    mask = np.arange(padded.shape[1])[None, :] < lengths[:, None]  # (E, T_max)
    padded[mask] = objects[order]  # row-major fill of the mask matches the frames' episode-then-time order
    values, mask = torch.from_numpy(padded), torch.from_numpy(mask)
    changepoints = estep.effect_cut(config, values, mask)
    return gather_segments(values, changepoints, mask).change()


def fit_effect_clusters(effects: Tensor, n_skills: int, min_std: float) -> tuple[Tensor, Tensor]:
    """Means (N, d) and variances (N, d) of k-means clusters of segment effects (S, d), the first held at zero
    (the segments that move nothing: reaches, windows cut before the contact); each variance is its cluster's
    per-dimension spread, at least min_std^2 (a cluster of identical effects would otherwise claim every
    segment near it by thousands of nats)."""
    if effects.shape[0] < n_skills:
        raise ValueError(
            f"skill_effects='clustered': the training episodes have {effects.shape[0]} segments, fewer than "
            f"n_skills = {n_skills}; record more episodes or lower n_skills"
        )
    centroids, labels = clustering.kmeans(effects, n_skills, fixed=effects.new_zeros(1, effects.shape[1]))
    one_hot = torch.nn.functional.one_hot(labels, n_skills).to(effects.dtype)  # (S, N)
    counts = one_hot.sum(0).clamp(min=1)[:, None]  # (N, 1)
    spread = (one_hot.T @ (effects.square())) / counts - centroids.square()  # E[e^2] - c^2 per cluster, (N, d)
    return centroids, spread.clamp(min=min_std**2)
