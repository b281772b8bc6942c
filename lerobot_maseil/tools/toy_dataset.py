"""`lerobot-maseil-toy-dataset`: the toy switching dataset (two linear skills, known boundaries) as a local
LeRobotDataset v3 (lerobot_maseil.demos.toy_dataset does the work).

    lerobot-maseil-toy-dataset --out outputs/toy
    lerobot-train --policy.type=maseil --dataset.repo_id=local/toy --dataset.root=outputs/toy ...
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from lerobot_maseil.command_line import run_command
from lerobot_maseil.demos.toy_dataset import write_toy_dataset


def main(argv: Sequence[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--overwrite", action="store_true")
    a = parser.parse_args(argv)
    root = write_toy_dataset(a.out, a.episodes, a.steps, seed=a.seed, overwrite=a.overwrite)
    print(root)
    return root


def cli() -> None:
    """The console script: `main` with one-line errors (lerobot_maseil.command_line)."""
    run_command(main, "lerobot-maseil-toy-dataset")


if __name__ == "__main__":
    cli()
