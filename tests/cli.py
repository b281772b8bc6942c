"""Running the real command-line tools in tests: offline, one thread, in the test's own folders."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent  # the venv's console scripts (lerobot-train, lerobot-maseil-*, ...)
# A MASEIL small enough for lerobot-train to take a few steps in seconds.
TINY_POLICY = [
    "--policy.type=maseil",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--policy.chunk_size=32",
    "--policy.max_run_length=16",
    "--policy.n_skills=3",
    "--policy.n_phi=8",
    "--policy.segmenter_hidden_dims=[16]",
    "--policy.primitive_hidden_dims=[16]",
    "--policy.lstm_hidden_dim=16",
    "--policy.lstm_n_layers=1",
    "--policy.embedding_dim=4",
]


def run_cli(args: list[str], cwd: Path, ok: bool = True, timeout: int = 300) -> subprocess.CompletedProcess:
    """Run a command with the hub offline and LeRobot's cache under `cwd`; with `ok`, assert it succeeded."""
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_LEROBOT_HOME": str(cwd / "hf_lerobot"),
        "WANDB_MODE": "disabled",
        "OMP_NUM_THREADS": "1",  # tiny ops: more threads on a loaded machine are ~30x slower
    }
    result = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    if ok:
        assert result.returncode == 0, f"{args[0]} failed:\n{result.stdout[-3000:]}\n{result.stderr[-5000:]}"
    return result


def convert_tiny_kitchen(tmp_path: Path, demos_path: Path) -> Path:
    """Convert 2 MBLS human episodes with the real converter CLI; returns the dataset root."""
    data = tmp_path / "kitchen_ds"
    run_cli(
        [
            str(BIN / "lerobot-maseil-kitchen-convert"),
            "--out",
            str(data),
            "--demos",
            str(demos_path),
            "--orders",
            "MBLS",
            "--max-episodes-per-order",
            "2",
        ],
        tmp_path,
    )
    return data
