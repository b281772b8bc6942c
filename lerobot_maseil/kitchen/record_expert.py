"""Record scripted-expert demonstrations of Franka Kitchen task orders as a local LeRobotDataset.

    lerobot-maseil-kitchen-record --out DIR --task-orders MBLS,MKSH --episodes-per-order 10   (the command)
    record(sample_feasible_orders(50, seed=0), out, action_noise=0.05)                          (the library)

Only successful episodes (every subtask of the order credited, in order) are written; the returned summary
(and the printout) says how many rollouts were tried and which failed. Orders the expert cannot do
(`expert.infeasible_reason`) are refused with a ValueError rather than recorded as failures.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from lerobot_maseil.io_utils import claim_output_dir
from lerobot_maseil.kitchen.dataset import OUTPUT_KIND, write_kitchen_dataset
from lerobot_maseil.kitchen.expert import (
    infeasible_reason,
    make_env,
    rollout_expert,
)
from lerobot_maseil.kitchen.kinematics import check_state_features
from lerobot_maseil.kitchen.tasks import KitchenEpisode, resolve_task_order

DEFAULT_MAX_STEPS = 600  # 4-subtask episodes take ~250-400 steps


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


if __name__ == "__main__":  # the old name of `lerobot-maseil-kitchen-record`, kept for one release
    from lerobot_maseil.tools.kitchen_record import cli

    cli()
