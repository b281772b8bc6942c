"""lerobot_maseil.fast_windows: windowed LeRobotDataset reads give exactly LeRobot's own output."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import torch
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil import fast_windows
from lerobot_maseil.kitchen.dataset import KITCHEN_FPS, write_kitchen_dataset
from lerobot_maseil.kitchen.env import D4RL_INIT_STATE
from lerobot_maseil.kitchen.tasks import KitchenEpisode

ORDER = ("microwave", "kettle", "light switch", "slide cabinet")


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    rng = np.random.default_rng(0)
    episodes = [
        KitchenEpisode(
            (D4RL_INIT_STATE + rng.normal(0, 0.05, (n, 30))).astype(np.float32),
            rng.uniform(-1, 1, (n, 9)).astype(np.float32),
            ORDER,
            "scripted",
        )
        for n in (23, 7, 31)
    ]
    return write_kitchen_dataset(episodes, tmp_path_factory.mktemp("fw") / "ds", "local/fw", progress=False)


@pytest.fixture
def lerobot_path():
    """LeRobot's own method for the duration of a test; the plugin's wrapper afterwards, as the plugin leaves it."""
    fast_windows.uninstall()
    yield
    fast_windows.install()


def items(root, delta_steps, episodes=None):
    delta = {k: [d / KITCHEN_FPS for d in delta_steps] for k in (OBS_STATE, OBS_ENV_STATE, ACTION)}
    dataset = LeRobotDataset("local/fw", root=root, delta_timestamps=delta, episodes=episodes)
    return [dataset[i] for i in range(len(dataset))]


@pytest.mark.parametrize(
    "delta_steps, episodes",
    [
        (range(10), None),  # MASEIL's windows: clamped at every episode end
        (range(-4, 3), None),  # past and future steps (diffusion's observation horizon and action chunk)
        (range(40), [0, 2]),  # longer than an episode, with an episode filter (relative row indices)
        ([0, 2, 5], None),  # an irregular query: LeRobot's own path
    ],
)
def test_every_sample_equals_lerobots_own(dataset_root, lerobot_path, delta_steps, episodes):
    reference = items(dataset_root, delta_steps, episodes)
    assert fast_windows.install()
    fast = items(dataset_root, delta_steps, episodes)
    assert len(fast) == len(reference)
    for ours, theirs in zip(fast, reference, strict=True):
        assert ours.keys() == theirs.keys()
        for key, value in theirs.items():
            if isinstance(value, torch.Tensor):
                assert ours[key].dtype == value.dtype and ours[key].shape == value.shape, key
                assert torch.equal(ours[key], value), key
            else:
                assert ours[key] == value, key


def test_columns_of_every_numeric_kind_read_as_lerobot_converts_them(dataset_root):
    """int64 and bool (1,)-lists of the dataset, and scalar / float64 columns: LeRobot's torch.tensor of Python
    values (floats in the default dtype)."""
    from lerobot.datasets.io_utils import hf_transform_to_torch

    table = LeRobotDataset("local/fw", root=dataset_root).reader.hf_dataset.data
    columns = {
        "subtask_index": table.column("subtask_index"),
        "subtask_boundary": table.column("subtask_boundary"),
        "frame_index": table.column("frame_index"),
        "float64": pa.chunked_array([pa.array(np.linspace(0, 1, 20) / 3.0)] * 2),
        "list64": pa.chunked_array([pa.array([[x, -x] for x in np.linspace(0, 1, 20) / 7.0])] * 2),
    }
    rows = np.array([3, 4, 5, 6, 6, 6])  # a window clamped at its episode's last row
    for name, column in columns.items():
        expected = torch.stack(hf_transform_to_torch({name: column.take(pa.array(rows)).to_pylist()})[name])
        got = fast_windows.window_rows(column, rows)
        assert got.dtype == expected.dtype and torch.equal(got, expected), name
    crossing = np.arange(17, 24)  # across the two chunks of the made-up columns
    got = fast_windows.window_rows(columns["list64"], crossing)
    expected = torch.stack(hf_transform_to_torch({"x": columns["list64"].take(pa.array(crossing)).to_pylist()})["x"])
    assert torch.equal(got, expected)


def test_non_numeric_columns_and_switched_off_installs_leave_lerobot_alone(monkeypatch, lerobot_path):
    assert fast_windows.window_rows(pa.chunked_array([pa.array(["a", "b", "c"])]), np.array([0, 1])) is None
    ragged = pa.chunked_array([pa.array([[1.0], [1.0, 2.0]])])
    assert fast_windows.window_rows(ragged, np.array([0, 1])) is None
    own = DatasetReader._query_hf_dataset
    monkeypatch.setenv(fast_windows.ENV_SWITCH, "0")
    assert fast_windows.install() is False and DatasetReader._query_hf_dataset is own
    monkeypatch.delenv(fast_windows.ENV_SWITCH)
    assert fast_windows.install() is True and DatasetReader._query_hf_dataset is not own
    assert fast_windows.install() is True  # once: no wrapper around the wrapper
    assert DatasetReader._query_hf_dataset.__wrapped__ is own
