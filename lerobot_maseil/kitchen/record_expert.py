"""Record scripted-expert demonstrations of Franka Kitchen task orders as a local LeRobotDataset.

    python -m lerobot_maseil.kitchen.record_expert --out DIR --task-orders MBLS,MKSH --episodes-per-order 10
    python -m lerobot_maseil.kitchen.record_expert --out DIR --random-orders 50 --seed 0 --action-noise 0.05

Only successful episodes (every subtask of the order credited, in order) are written; the returned summary
(and the printout) says how many rollouts were tried and which failed. Orders the expert cannot do
(`expert.infeasible_reason`) are refused with a ValueError rather than recorded as failures.
"""

from __future__ import annotations

import argparse
import json
import warnings
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from lerobot_maseil.command_line import run_command
from lerobot_maseil.io_utils import claim_output_dir
from lerobot_maseil.kitchen.dataset import OUTPUT_KIND, write_kitchen_dataset
from lerobot_maseil.kitchen.expert import (
    ACTION_LABELS,
    infeasible_reason,
    make_env,
    rollout_expert,
    sample_feasible_orders,
)
from lerobot_maseil.kitchen.kinematics import STATE_FEATURES, check_state_features
from lerobot_maseil.kitchen.tasks import NAMED_TASK_ORDERS, KitchenEpisode, resolve_task_order

DEFAULT_MAX_STEPS = 600  # 4-subtask episodes take ~250-400 steps


def parse_task_orders(spec: str) -> list[tuple[str, ...]]:
    """'MBLS,MKSH' (named orders) or 'microwave,kettle;light switch,slide cabinet' (explicit, ';'-separated)."""
    tokens = [t.strip() for t in spec.split(",") if t.strip()]
    if tokens and all(t in NAMED_TASK_ORDERS for t in tokens):
        return [NAMED_TASK_ORDERS[t] for t in tokens]
    orders = [resolve_task_order(part) for part in spec.split(";") if part.strip()]
    if not orders:
        raise ValueError(f"--task-orders: no task order in {spec!r}")
    return orders


def record(
    orders: Sequence[Sequence[str]],
    out: Path,
    *,
    episodes_per_order: int = 1,
    action_noise: float = 0.05,
    action_label: str = "applied",
    seed: int = 0,
    max_steps: int = DEFAULT_MAX_STEPS,
    repo_id: str = "local/kitchen_scripted",
    overwrite: bool = False,
    write: bool = True,
    state_features: str = "joints",
) -> dict:
    """Roll out the expert `episodes_per_order` times per order and write the successful episodes to `out`.

    Rollout k of order i uses env/noise seed `seed + 1000 * i + k`. Returns a summary dict (also saved as
    `out/expert_rollouts.json` next to the dataset when written).
    """
    if episodes_per_order < 1:
        raise ValueError(f"episodes_per_order: expected >= 1, got {episodes_per_order}")
    check_state_features(state_features)
    orders = [resolve_task_order(o) for o in orders]
    if not orders:
        raise ValueError("orders: expected at least one task order")
    for order in orders:
        reason = infeasible_reason(order)
        if reason:
            raise ValueError(f"task order {list(order)} is not feasible for the scripted expert: {reason}")
    if write:
        claim_output_dir(out, OUTPUT_KIND, overwrite=overwrite, flag="--out")  # before minutes of rollouts
    warnings.filterwarnings("ignore", module="gymnasium")
    kept: list[KitchenEpisode] = []
    rollouts = []
    envs: dict = {}
    bar = tqdm(total=len(orders) * episodes_per_order, desc="expert rollouts", unit="ep")
    for i, order in enumerate(orders):
        key = tuple(sorted(order))
        if key not in envs:
            envs[key] = make_env(order, max_steps + 1)
        for k in range(episodes_per_order):
            ep_seed = seed + 1000 * i + k
            episode, info = rollout_expert(
                order,
                seed=ep_seed,
                action_noise=action_noise,
                action_label=action_label,
                max_steps=max_steps,
                env=envs[key],
            )
            rollouts.append({"order": list(order), "seed": ep_seed, **info})
            if info["success"]:
                kept.append(episode)
            bar.update(1)
            bar.set_postfix(kept=len(kept), failed=len(rollouts) - len(kept))
    bar.close()
    for env in envs.values():
        env.close()
    summary = {
        "rollouts": len(rollouts),
        "successful": len(kept),
        "failed": [{k: r[k] for k in ("order", "seed", "score", "phase")} for r in rollouts if not r["success"]],
        "lengths": [r["length"] for r in rollouts],  # steps each rollout took (to its last subtask, or stopped)
        "action_noise": action_noise,
        "action_label": action_label,
        "out": str(out),
        "written": False,
    }
    if write and kept:
        write_kitchen_dataset(kept, out, repo_id, overwrite=overwrite, flag="--out", state_features=state_features)
        (Path(out) / "expert_rollouts.json").write_text(json.dumps(summary | {"episodes": rollouts}, indent=1))
        summary["written"] = True
    return summary


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description="Record scripted Franka Kitchen demos as a LeRobotDataset.")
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
    run_command(main, "lerobot-maseil-kitchen-record-expert")


if __name__ == "__main__":
    cli()
