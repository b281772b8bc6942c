"""Convert the shared human kitchen demos to a local LeRobotDataset v3.

Usage:
    python -m lerobot_maseil.kitchen.convert --out DIR [--demos PATH] [--orders MBLS,MKSH] [--overwrite]
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from lerobot_maseil.command_line import run_command
from lerobot_maseil.io_utils import claim_output_dir
from lerobot_maseil.kitchen.dataset import OUTPUT_KIND, default_demos_path, load_human_demos, write_kitchen_dataset
from lerobot_maseil.kitchen.kinematics import STATE_FEATURES
from lerobot_maseil.kitchen.tasks import NAMED_TASK_ORDERS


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


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, type=Path, help="dataset root to create")
    parser.add_argument("--demos", type=Path, default=None, help="directory of demo .npz (default: shared demos)")
    parser.add_argument(
        "--orders", default=None, help=f"comma-separated named orders, from {sorted(NAMED_TASK_ORDERS)} (default: all)"
    )
    parser.add_argument("--repo-id", default="local/franka_kitchen_human")
    parser.add_argument("--max-episodes-per-order", type=int, default=None)
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument(
        "--state-features", choices=STATE_FEATURES, default="joints", help="observation.state (kinematics.py)"
    )
    args = parser.parse_args(argv)
    orders = None if args.orders is None else [o.strip() for o in args.orders.split(",") if o.strip()]
    root = convert_human_demos(
        args.out, args.demos, orders, args.repo_id, args.max_episodes_per_order, args.overwrite, args.state_features
    )
    print(f"wrote {root}")


def cli() -> None:
    """The console script: `main` with one-line errors (lerobot_maseil.command_line)."""
    run_command(main, "lerobot-maseil-kitchen-convert")


if __name__ == "__main__":
    cli()
