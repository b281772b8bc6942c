"""`lerobot-maseil-pusht-record`: scripted PushT demos as a local LeRobotDataset v3 in the layout of LeRobot's
`--env.type=pusht --env.obs_type=environment_state_agent_pos` (lerobot_maseil.pusht.dataset does the work).

    lerobot-maseil-pusht-record --out outputs/pusht_demos --episodes 50
    lerobot-maseil-pusht-record --out outputs/pusht_adapt --episodes 5 --seed 100000   # other start states

Only rollouts whose final coverage reaches --min-coverage are written.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from lerobot_maseil.command_line import run_command
from lerobot_maseil.pusht.dataset import record


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0, help="first reset seed (rollout k resets with seed + k)")
    parser.add_argument("--min-coverage", type=float, default=0.8)
    parser.add_argument("--max-rollouts", type=int, default=None)
    parser.add_argument("--overwrite", action="store_true")
    a = parser.parse_args(argv)
    summary = record(
        a.out, a.episodes, seed=a.seed, min_coverage=a.min_coverage, max_rollouts=a.max_rollouts, overwrite=a.overwrite
    )
    print(json.dumps(summary, indent=1))
    return summary


def cli() -> None:
    """The console script: `main` with one-line errors (lerobot_maseil.command_line)."""
    run_command(main, "lerobot-maseil-pusht-record")


if __name__ == "__main__":
    cli()
