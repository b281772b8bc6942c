"""Write episodes of state-only frames as a local LeRobotDataset v3, atomically (nothing pushed): the one
writer of the project's generated datasets (the toy dataset, PushT expert demos)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from lerobot_maseil.ground_truth import SUBTASK_BOUNDARY, SUBTASK_INDEX
from lerobot_maseil.io_utils import claim_output_dir, replaced_directory


def write_episodes(
    root: str | Path,
    kind: str,
    features: dict[str, dict],
    episodes: Iterable[dict],
    fps: int,
    task: str,
    *,
    overwrite: bool = False,
) -> Path:
    """Each episode: {feature: (T, *shape) array} for every feature but the boundary, which is derived from
    `subtask_index` (T,) when the features have both ground-truth columns. Refuses an episode whose arrays
    disagree in length or hold NaN, before anything is written in place of `root`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    claim_output_dir(root, kind, overwrite=overwrite)
    with replaced_directory(root, kind) as tmp:
        dataset = LeRobotDataset.create(
            repo_id=f"local/{root.name}", fps=fps, features=features, root=tmp, use_videos=False
        )
        count = 0
        for index, episode in enumerate(episodes):
            frames = {key: np.asarray(value) for key, value in episode.items()}
            if SUBTASK_INDEX in frames and SUBTASK_BOUNDARY in features:
                skill = frames[SUBTASK_INDEX].reshape(-1)
                frames[SUBTASK_INDEX] = skill[:, None]
                frames[SUBTASK_BOUNDARY] = np.r_[False, skill[1:] != skill[:-1]][:, None]
            lengths = {key: len(value) for key, value in frames.items()}
            steps = next(iter(lengths.values()))
            if len(set(lengths.values())) != 1 or steps < 1:
                raise ValueError(f"episode {index}: expected arrays of one length >= 1, got {lengths}")
            bad = [k for k, v in frames.items() if v.dtype.kind == "f" and not np.isfinite(v).all()]
            if bad:
                raise ValueError(f"episode {index}: non-finite values in {bad}")
            dataset.save_episode(
                episode_data={
                    "size": steps,
                    "task": [task] * steps,
                    "episode_index": index,
                    "index": None,
                    "task_index": None,
                    "frame_index": np.arange(steps),
                    "timestamp": (np.arange(steps) / fps).astype(np.float32),
                    **frames,
                }
            )
            count += 1
        if count == 0:
            raise ValueError(f"{kind}: no episode to write")
        dataset.finalize()
    return root
