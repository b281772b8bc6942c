"""The observation std floor that MASEIL and the goal_bc baseline add to their datasets' statistics.

Kitchen training sets hold dimensions that barely move (the goal entry of an object every training order
includes, objects no training order touches). With LeRobot's own eps (1e-8) such a dimension of a new task
normalises to ~1e8 and broke the adaptation's Cholesky; the floor (`normalization_eps` of the policy's
config) is added to the std of every observation feature. It lives in the stats, not in the normaliser
step, so that the action is untouched, the pipeline stays LeRobot's own single normaliser (which
`lerobot-train --resume` rebuilds by its registry name) and the saved stats carry it to every reload.
"""

from __future__ import annotations

from typing import Any

import torch


def floor_observation_std(config, stats: dict[str, dict[str, Any]] | None) -> dict | None:
    """A copy of `stats` with `config.normalization_eps` added to the std of every feature in
    `config.input_features` (the observations; the action keeps its std)."""
    if stats is None:
        return None
    out = {key: dict(values) for key, values in stats.items()}
    for key in config.input_features:
        if key in out and "std" in out[key]:
            out[key]["std"] = torch.as_tensor(out[key]["std"]) + config.normalization_eps
    return out
