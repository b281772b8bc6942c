"""A state-only LeRobotDataset where the skills are known: MASEIL on a dataset that is not the kitchen.

Each episode of `steps` steps follows one linear state-feedback law a = W_1 s, then switches to another,
a = W_2 s, halfway (the same two laws in every episode, different start states and noise). The state is
an AR(1) process that the actions do not steer (s' = 0.8 s + 0.6 noise, a tracking task): within a
segment it visits the whole state space, so a skill is its law, not the region the state happens to be in
(with state that the action drives into one of two attractors, a head can fit "W_1 in one region, W_2 in
the other" as well as a law does, and the skills come out as regions). The dataset has
`observation.state` (6), `action` (4) and, for scoring only, the kitchen-style ground-truth columns
`subtask_index` (0, then 1) and `subtask_boundary` (true at the switch), which no MASEIL training or
adaptation step reads: `lerobot-maseil-segment` scores its boundaries and skill ids against them.

    lerobot-maseil-toy-dataset --out outputs/toy   (lerobot_maseil.tools.toy_dataset)
    lerobot-train --policy.type=maseil --dataset.repo_id=local/toy --dataset.root=outputs/toy ...
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_maseil.ground_truth import SUBTASK_BOUNDARY, SUBTASK_INDEX
from lerobot_maseil.recording import write_episodes

OUTPUT_KIND = "toy switching dataset"
STATE_DIM, ACTION_DIM = 6, 4
TASK = "two linear skills, switching halfway"


def toy_features() -> dict[str, dict]:
    return {
        OBS_STATE: {"dtype": "float32", "shape": (STATE_DIM,), "names": [f"s{i}" for i in range(STATE_DIM)]},
        ACTION: {"dtype": "float32", "shape": (ACTION_DIM,), "names": [f"a{i}" for i in range(ACTION_DIM)]},
        SUBTASK_INDEX: {"dtype": "int64", "shape": (1,), "names": None},
        SUBTASK_BOUNDARY: {"dtype": "bool", "shape": (1,), "names": None},
    }


def toy_episodes(episodes: int = 12, steps: int = 120, seed: int = 0, noise: float = 0.02) -> list[dict]:
    """`episodes` dicts of (steps, d) float32 arrays: state, action, and the ground-truth skill (steps,)."""
    if episodes < 1 or steps < 4:
        raise ValueError(f"episodes, steps: expected >= 1 and >= 4, got {episodes}, {steps}")
    g = np.random.default_rng(seed)
    laws = g.normal(0.0, 1.0, (2, ACTION_DIM, STATE_DIM))  # W_1, W_2: the two skills
    switch = steps // 2
    out = []
    for _ in range(episodes):
        s = g.normal(0.0, 1.0, STATE_DIM)
        states, actions = [], []
        for t in range(steps):
            a = laws[int(t >= switch)] @ s + noise * g.normal(size=ACTION_DIM)
            states.append(s)
            actions.append(a)
            s = 0.8 * s + 0.6 * g.normal(size=STATE_DIM)
        skill = (np.arange(steps) >= switch).astype(np.int64)
        out.append(
            {
                OBS_STATE: np.asarray(states, np.float32),
                ACTION: np.asarray(actions, np.float32),
                SUBTASK_INDEX: skill,
            }
        )
    return out


def write_toy_dataset(
    root: str | Path, episodes: int = 12, steps: int = 120, fps: int = 10, seed: int = 0, overwrite: bool = False
) -> Path:
    """Write the toy dataset as a local LeRobotDataset v3 at `root` (atomically; nothing pushed)."""
    data = toy_episodes(episodes, steps, seed)
    return write_episodes(root, OUTPUT_KIND, toy_features(), data, fps, TASK, overwrite=overwrite)


if __name__ == "__main__":  # the old name of `lerobot-maseil-toy-dataset`, kept for one release
    from lerobot_maseil.tools.toy_dataset import cli

    cli()
