"""`lerobot-maseil-kitchen-record`: scripted-expert Franka Kitchen demos as a local LeRobotDataset v3
(lerobot_maseil.kitchen.record_expert does the work).

    lerobot-maseil-kitchen-record --out DIR --task-orders MBLS,MKSH --episodes-per-order 10
    lerobot-maseil-kitchen-record --out DIR --random-orders 50 --seed 0 --action-noise 0.05

Only successful episodes (every subtask of the order credited, in order) are written; the printout says how
many rollouts were tried and which failed. Orders the expert cannot do are refused before any rollout.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from lerobot_maseil.command_line import run_command
from lerobot_maseil.kitchen.expert import ACTION_LABELS, sample_feasible_orders
from lerobot_maseil.kitchen.kinematics import STATE_FEATURES
from lerobot_maseil.kitchen.record_expert import DEFAULT_MAX_STEPS, record
from lerobot_maseil.kitchen.tasks import parse_task_orders


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--task-orders", type=str, help="named orders 'MBLS,MKSH' or 'a,b;c,d' explicit orders")
    src.add_argument("--random-orders", type=int, help="number of random feasible 4-subtask orders")
    parser.add_argument("--seed", type=int, default=0, help="order sampling and rollout seed")
    parser.add_argument("--episodes-per-order", type=int, default=1)
    parser.add_argument("--action-noise", type=float, default=0.05)
    parser.add_argument(
        "--action-label",
        choices=ACTION_LABELS,
        default="applied",
        help="record the applied (noisy) action or the expert's clean one (DART)",
    )
    parser.add_argument("--max-steps", type=int, default=DEFAULT_MAX_STEPS)
    parser.add_argument("--repo-id", type=str, default="local/kitchen_scripted")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument(
        "--state-features", choices=STATE_FEATURES, default="joints", help="observation.state (kinematics.py)"
    )
    args = parser.parse_args(argv)
    if args.task_orders is not None:
        orders = parse_task_orders(args.task_orders)
    else:
        orders = sample_feasible_orders(args.random_orders, args.seed)
    summary = record(
        orders,
        args.out,
        episodes_per_order=args.episodes_per_order,
        action_noise=args.action_noise,
        action_label=args.action_label,
        seed=args.seed,
        max_steps=args.max_steps,
        repo_id=args.repo_id,
        overwrite=args.overwrite,
        state_features=args.state_features,
    )
    print(
        f"{summary['successful']}/{summary['rollouts']} successful episodes"
        + (f" written to {args.out}" if summary["written"] else " (nothing written)")
    )
    for f in summary["failed"]:
        print(f"  failed: {f['order']} seed {f['seed']} score {f['score']} ({f['phase']})")
    return summary


def cli() -> None:
    """The console script: `main` with one-line errors (lerobot_maseil.command_line)."""
    run_command(main, "lerobot-maseil-kitchen-record")


if __name__ == "__main__":
    cli()
