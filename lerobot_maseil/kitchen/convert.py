"""Convert the shared human kitchen demos to a local LeRobotDataset v3 (the library under
`lerobot-maseil-kitchen-convert`, lerobot_maseil.tools.kitchen_convert)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from lerobot_maseil.io_utils import claim_output_dir
from lerobot_maseil.kitchen.dataset import OUTPUT_KIND, default_demos_path, load_human_demos, write_kitchen_dataset


def convert_human_demos(
    out: str | Path,
    demos: str | Path | None = None,
    orders: Sequence[str] | None = None,
    repo_id: str = "local/franka_kitchen_human",
    max_episodes_per_order: int | None = None,
    overwrite: bool = False,
    state_features: str = "joints",
) -> Path:
    """Load the npz demos (optionally some orders, the first n episodes of each) and write them to `out`
    (never over the demos, nor over a directory that is not a kitchen dataset written here).
    `state_features="kinematic"` adds the end-effector features to observation.state (kinematics.py)."""
    demos = Path(demos) if demos is not None else default_demos_path()
    guard = {"inputs": {"--demos": demos}, "flag": "--out"}
    claim_output_dir(out, OUTPUT_KIND, overwrite=overwrite, **guard)  # before loading anything
    episodes = load_human_demos(demos, orders=orders)
    if max_episodes_per_order is not None:
        if max_episodes_per_order < 1:
            raise ValueError(f"max_episodes_per_order: must be >= 1, got {max_episodes_per_order}")
        kept, seen = [], {}
        for ep in episodes:
            seen[ep.task_order] = seen.get(ep.task_order, 0) + 1
            if seen[ep.task_order] <= max_episodes_per_order:
                kept.append(ep)
        episodes = kept
    return write_kitchen_dataset(episodes, out, repo_id, overwrite=overwrite, state_features=state_features, **guard)
