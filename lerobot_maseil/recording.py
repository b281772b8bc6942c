"""Write episodes of state-only frames as a local LeRobotDataset v3, atomically (nothing pushed): the one
writer of the project's generated datasets (the toy dataset, PushT expert demos)."""

from __future__ import annotations

import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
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
    with replaced_directory(root, kind) as tmp, without_the_empty_image_pass():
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


_IMAGE_PASS_LOCK = threading.RLock()


def embed_images_if_any(dataset, lerobot_embed_images):
    """LeRobot's `embed_images` where a feature of `dataset` stores external bytes (images, video, audio);
    else `dataset` itself, which is what that pass returns for it (`datasets.table.embed_table_storage` keeps
    every other column as it is)."""
    from datasets.features.features import require_storage_embed

    if any(require_storage_embed(feature) for feature in dataset.features.values()):
        return lerobot_embed_images(dataset)
    return dataset


@contextmanager
def without_the_empty_image_pass() -> Iterator[None]:
    """Within the block, LeRobot's `save_episode` skips its image-embedding pass on episodes that hold no
    image. That pass is a per-frame `datasets.map` run on every episode, images or not: profiled on the
    kitchen demos it was 84 % of writing an episode (21.5 of 25.4 s for 8 human demos), and on a state-only
    dataset it returns the table it was given. Held under a lock, so that writers in threads take turns (as
    LeRobot's writer needs anyway)."""
    from lerobot.datasets import dataset_writer

    with _IMAGE_PASS_LOCK:
        original = dataset_writer.embed_images
        dataset_writer.embed_images = lambda dataset: embed_images_if_any(dataset, original)
        try:
            yield
        finally:
            dataset_writer.embed_images = original
