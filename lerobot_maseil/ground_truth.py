"""Labelled skill boundaries, for diagnostics only: the method never reads them in training, adaptation or
its defaults. They score a segmentation (boundary F1 in `lerobot-maseil-segment`, the benchmarks) and feed
the diagnostic `lerobot-maseil-adapt --changepoints_column` that measures what segmentation costs.

A labelled dataset marks with a boolean column (the kitchen datasets: `subtask_boundary`) the frame at
which each subtask is credited complete, so that skill k + 1 starts there. The true boundaries are those
frames, except frame 0 and the last completion when fewer than `end_margin` frames of the episode follow
it (default 40, 3.2 s at 12.5 Hz): then no further skill follows it, the demonstrator only stops, and no
segmenter can place a segment there.

What the skills mean is measured against the labelled subtask of each frame (the kitchen datasets:
`subtask_index`): the normalised mutual information between the frames' skill ids and their subtasks, 1
when each skill is one subtask (or a stable part of one, for every subtask it splits), 0 when skill ids say
nothing about the subtask.
"""

from __future__ import annotations

import numpy as np

SUBTASK_BOUNDARY = "subtask_boundary"  # the column of the kitchen datasets (kitchen/dataset.py writes it)
SUBTASK_INDEX = "subtask_index"  # the labelled subtask of each frame (kitchen/dataset.py writes it)
DEFAULT_END_MARGIN = 40


def true_boundaries(subtask_boundary: np.ndarray, end_margin: int = DEFAULT_END_MARGIN) -> list[int]:
    """Ground-truth skill switches of one episode from its boolean boundary column (T,) (see the module)."""
    if end_margin < 0:
        raise ValueError(f"end_margin: expected >= 0, got {end_margin}")
    flags = np.asarray(subtask_boundary)
    flags = (np.stack(flags) if flags.dtype == object else flags).astype(bool).reshape(-1)
    steps = [int(t) for t in np.flatnonzero(flags) if t > 0]
    if steps and len(flags) - 1 - steps[-1] < end_margin:
        steps = steps[:-1]
    return steps


def normalized_mutual_information(labels: np.ndarray, other: np.ndarray) -> float:
    """NMI = 2 I(a; b) / (H(a) + H(b)) of two labelings of the same frames (any integer ids), in [0, 1].

    The arithmetic-mean normalisation: symmetric, 1 for the same partition under any renaming of ids, 0 for
    independent ones. Two constant labelings are the same partition (1); one constant against a varying one
    shares no information (0).
    """
    a, b = np.asarray(labels).reshape(-1), np.asarray(other).reshape(-1)
    if a.shape != b.shape or a.size == 0:
        raise ValueError(f"labels: expected two non-empty labelings of the same frames, got {a.shape} and {b.shape}")
    _, a_ids = np.unique(a, return_inverse=True)
    _, b_ids = np.unique(b, return_inverse=True)
    joint = np.zeros((a_ids.max() + 1, b_ids.max() + 1))
    np.add.at(joint, (a_ids, b_ids), 1.0)
    joint /= a.size
    p_a, p_b = joint.sum(1), joint.sum(0)
    h_a, h_b = -(p_a * np.log(p_a)).sum(), -(p_b * np.log(p_b)).sum()  # every marginal entry is > 0
    if h_a + h_b == 0:
        return 1.0
    nz = joint > 0
    information = (joint[nz] * np.log(joint[nz] / np.outer(p_a, p_b)[nz])).sum()
    return float(np.clip(2 * information / (h_a + h_b), 0.0, 1.0))
