"""Windowed LeRobotDataset reads as one Arrow slice per key instead of one row look-up per step (issue 18).

Why: a MASEIL sample is a window of `chunk_size` (250) consecutive steps of three keys. LeRobot 0.6's
`DatasetReader._query_hf_dataset` fetches them as `hf_dataset[key][indices]`: 250 rows through the
datasets formatter and 250 `torch.tensor` calls per key, 39 ms a sample on this machine (0.2 ms for one
frame), three times the model's own step. The windows it asks for are always a run of consecutive rows
clamped at the episode's ends (`_get_query_indices`), so the same values come out of one slice of the
memory-mapped Arrow column: ~0.3 ms a key.

`install()` (called when the plugin registers with LeRobot) wraps that method: every non-video key whose
row indices are non-decreasing by steps of 0 or 1 (every delta_timestamps window, clamped or not) is read
as one slice and indexed; anything else (images, strings, a dataset with an indices mapping, an irregular
query) goes to LeRobot's own code unchanged. Values, dtypes and shapes are those of LeRobot's path: floats
in torch's default dtype (LeRobot's `torch.tensor` of Python floats), integers int64, booleans bool; the
tests hold it to LeRobot's output on every key, at episode ends and with an episode filter. It speeds up
every policy that reads windows (ACT's action chunks, diffusion's horizon), not MASEIL alone.
`LEROBOT_MASEIL_FAST_WINDOWS=0` leaves LeRobot's method alone.
"""

from __future__ import annotations

import os

import numpy as np
import torch

ENV_SWITCH = "LEROBOT_MASEIL_FAST_WINDOWS"
_MARK = "_lerobot_maseil_fast_windows"


def window_rows(column, rows: np.ndarray) -> torch.Tensor | None:
    """`rows` (non-decreasing, steps of 0 or 1) of an Arrow ChunkedArray as one tensor, or None when the
    column is not numeric (or a fixed-width list of numbers), so that the caller falls back."""
    import pyarrow as pa

    lo, hi = int(rows[0]), int(rows[-1]) + 1
    piece = column.slice(lo, hi - lo)
    kind = piece.type
    if pa.types.is_list(kind) or pa.types.is_large_list(kind) or pa.types.is_fixed_size_list(kind):
        inner = kind.value_type
        if not _is_number(inner) or piece.null_count:
            return None
        chunks = [c for c in piece.chunks if len(c)]
        if pa.types.is_fixed_size_list(kind):
            width = kind.list_size
        else:
            lengths = np.concatenate([np.diff(c.offsets.to_numpy()) for c in chunks])
            if (lengths != lengths[0]).any():  # ragged lists: no (T, width) tensor, LeRobot's path decides
                return None
            width = int(lengths[0])
        flat = np.concatenate([c.flatten().to_numpy(zero_copy_only=False) for c in chunks])
        values = flat.reshape(hi - lo, width)
    elif _is_number(kind):
        if piece.null_count:
            return None
        values = piece.to_numpy()
    else:
        return None
    picked = values[rows - lo]
    if np.issubdtype(picked.dtype, np.floating):
        return torch.from_numpy(np.ascontiguousarray(picked)).to(torch.get_default_dtype())
    if picked.dtype == np.bool_:
        return torch.from_numpy(np.ascontiguousarray(picked))
    return torch.from_numpy(np.ascontiguousarray(picked.astype(np.int64)))


def _is_number(kind) -> bool:
    import pyarrow as pa

    return pa.types.is_floating(kind) or pa.types.is_integer(kind) or pa.types.is_boolean(kind)


def _consecutive_run(rows: list[int]) -> np.ndarray | None:
    rows = np.asarray(rows, dtype=np.int64)
    if rows.ndim != 1 or len(rows) == 0:
        return None
    steps = np.diff(rows)
    return rows if ((steps == 0) | (steps == 1)).all() else None


def install() -> bool:
    """Wrap LeRobot's DatasetReader._query_hf_dataset (once); False where it is switched off or LeRobot has
    no such method (another LeRobot version: its own path then runs)."""
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return False
    try:
        from lerobot.datasets.dataset_reader import DatasetReader
    except ImportError:
        return False
    original = getattr(DatasetReader, "_query_hf_dataset", None)
    if original is None or getattr(original, _MARK, False):
        return original is not None

    def _query_hf_dataset(self, query_indices: dict[str, list[int]]) -> dict:
        hf = self.hf_dataset
        if hf is None or getattr(hf, "_indices", None) is not None:
            return original(self, query_indices)
        result, rest = {}, {}
        for key, q_idx in query_indices.items():
            if key in self._meta.video_keys:
                continue
            mapping = self._absolute_to_relative_idx
            rows = _consecutive_run(q_idx if mapping is None else [mapping[i] for i in q_idx])
            window = None if rows is None or key not in hf.column_names else window_rows(hf.data.column(key), rows)
            if window is None:
                rest[key] = q_idx
            else:
                result[key] = window
        if rest:
            result.update(original(self, rest))
        return result

    setattr(_query_hf_dataset, _MARK, True)
    _query_hf_dataset.__wrapped__ = original
    DatasetReader._query_hf_dataset = _query_hf_dataset
    return True


def uninstall() -> None:
    """Put LeRobot's own method back (tests compare the two)."""
    from lerobot.datasets.dataset_reader import DatasetReader

    method = DatasetReader._query_hf_dataset
    if getattr(method, _MARK, False):
        DatasetReader._query_hf_dataset = method.__wrapped__
