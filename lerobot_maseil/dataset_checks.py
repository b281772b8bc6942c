"""Checks of a LeRobotDataset's columns, made once before a tool reads them for training, adaptation or
segmentation, so that a bad frame is named (column, episode, frame) up front instead of failing deep inside
the core when, or if, a batch happens to sample it."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

EPISODE_INDEX, FRAME_INDEX = "episode_index", "frame_index"
# The columns a MASEIL policy can read, by the config property that gives each one's shape (None: the policy
# was trained without that column).
POLICY_COLUMNS = {OBS_STATE: "robot_state_feature", OBS_ENV_STATE: "env_state_feature", ACTION: "action_feature"}


def policy_columns(config) -> dict[str, str]:
    """The columns a policy with `config` reads (a state-only one: no environment state)."""
    return {k: attribute for k, attribute in POLICY_COLUMNS.items() if getattr(config, attribute) is not None}


def check_features(features: Mapping[str, dict], config, source: str) -> None:
    """Raise a ValueError naming each column a policy with `config` reads that the dataset (its `features`
    metadata) lacks or holds in another shape than the policy was trained on."""
    columns = policy_columns(config)
    missing = [k for k in columns if k not in features]
    if missing:
        raise ValueError(f"{source} lacks features {missing}; the policy reads {list(columns)}")
    for key, attribute in columns.items():
        trained = tuple(getattr(config, attribute).shape)
        if tuple(features[key]["shape"]) != trained:
            raise ValueError(
                f"{source}: feature {key} has shape {tuple(features[key]['shape'])}, the policy was "
                f"trained on {trained}"
            )


def check_finite(
    columns: Mapping[str, np.ndarray], episode_index: np.ndarray, frame_index: np.ndarray, source: str
) -> None:
    """Raise a ValueError naming the first NaN / inf of `columns` ({name: (N, ...) values of N frames}) by
    column, episode, frame and entry, with the count of such frames and the episodes that hold them; the
    message starts with `source` (where the columns come from) unless it is empty."""
    for key, values in columns.items():
        values = np.asarray(values).reshape(len(values), -1)  # (N, D)
        finite = np.isfinite(values)
        bad_rows = np.flatnonzero(~finite.all(axis=1))
        if len(bad_rows) == 0:
            continue
        first = bad_rows[0]
        entries = np.flatnonzero(~finite[first]).tolist()
        episodes = sorted(set(np.asarray(episode_index)[bad_rows].tolist()))
        raise ValueError(
            f"{source + ': ' if source else ''}column {key!r} is NaN or inf at episode {int(episode_index[first])}, frame "
            f"{int(frame_index[first])} (entries {entries[:8]}{' ...' if len(entries) > 8 else ''}); "
            f"{len(bad_rows)} such frame(s) in episode(s) {episodes[:10]}{' ...' if len(episodes) > 10 else ''}. "
            "Fix them, or drop those episodes (lerobot-edit-dataset --operation.type delete_episodes)"
        )


def read_columns(root: str | Path, keys: Sequence[str]) -> dict[str, np.ndarray]:
    """`keys` plus episode_index and frame_index of every frame of the dataset at `root`, in parquet-file
    order, each as an (N, ...) array; only these columns are read."""
    import pyarrow.parquet as pq

    files = sorted((Path(root) / "data").rglob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"dataset.root: no parquet files under {Path(root) / 'data'}")
    wanted = [*keys, EPISODE_INDEX, FRAME_INDEX]
    tables = [pq.read_table(f, columns=wanted) for f in files]
    out = {}
    for key in wanted:
        chunks = [t.column(key).to_numpy(zero_copy_only=False) for t in tables]
        values = np.concatenate(chunks)
        out[key] = np.stack(values) if values.dtype == object else values
    return out


def check_dataset_finite(root: str | Path, keys: Sequence[str], source: str = "dataset") -> dict[str, np.ndarray]:
    """`check_finite` over the columns `keys` of every frame of the LeRobotDataset at `root`; returns the columns
    read (`read_columns`), so that a caller needing them does not read the files again."""
    columns = read_columns(root, keys)
    check_finite({k: columns[k] for k in keys}, columns[EPISODE_INDEX], columns[FRAME_INDEX], f"{source} {root}")
    return columns
