"""Labelled skill boundaries, for diagnostics only: the method never reads them in training, adaptation or
its defaults. They score a segmentation (boundary F1 in `lerobot-maseil-segment`, the benchmarks) and feed
the diagnostic `lerobot-maseil-adapt --changepoints_column` that measures what segmentation costs.

A labelled dataset marks with a boolean column (the kitchen datasets: `subtask_boundary`) the frame at
which each subtask is credited complete, so that skill k + 1 starts there. The true boundaries are those
frames, except frame 0 and the last completion when fewer than `end_margin` frames of the episode follow
it (default 40, 3.2 s at 12.5 Hz): then no further skill follows it, the demonstrator only stops, and no
segmenter can place a segment there.
"""

from __future__ import annotations

import numpy as np

SUBTASK_BOUNDARY = "subtask_boundary"  # the column of the kitchen datasets (kitchen/dataset.py writes it)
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
