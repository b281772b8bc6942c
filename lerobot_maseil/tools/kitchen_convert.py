"""`lerobot-maseil-kitchen-convert`: the shared human kitchen demos as a local LeRobotDataset v3
(lerobot_maseil.kitchen.convert does the work).

    lerobot-maseil-kitchen-convert --out DIR [--demos PATH] [--orders MBLS,MKSH] [--overwrite]
        [--state-features joints|kinematic]
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from lerobot_maseil.command_line import run_command
from lerobot_maseil.kitchen.convert import convert_human_demos
from lerobot_maseil.kitchen.kinematics import STATE_FEATURES
from lerobot_maseil.kitchen.tasks import NAMED_TASK_ORDERS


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
