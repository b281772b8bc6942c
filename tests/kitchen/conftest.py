"""Shared fixtures of the kitchen tests: the shared human demos (skipped when absent) and a tiny dataset."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_maseil.kitchen.dataset import default_demos_path, load_human_demos, write_kitchen_dataset
from lerobot_maseil.kitchen.tasks import NAMED_TASK_ORDERS


@pytest.fixture(scope="session")
def demos_path():
    path = default_demos_path()
    if not path.is_dir() or not any(path.glob("*.npz")):
        pytest.skip(f"shared kitchen demos not found at {path} (set MASEIL_KITCHEN_DEMOS to run these tests)")
    return path


@pytest.fixture(scope="session")
def human_episodes(demos_path):
    return load_human_demos(demos_path)


@pytest.fixture(scope="session")
def demo_files(demos_path):
    """{named order: dict of the npz arrays}, straight from the files, for independent checks."""
    by_order = {tuple(order): name for name, order in NAMED_TASK_ORDERS.items()}
    files = {}
    for file in sorted(demos_path.glob("*.npz")):
        with np.load(file) as data:
            arrays = {k: data[k] for k in data.files}
        files[by_order[tuple(str(x) for x in arrays["task_order"])]] = arrays
    return files


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, human_episodes):
    """A LeRobotDataset of the first 2 MBLS episodes and the episodes written."""
    episodes = [ep for ep in human_episodes if ep.task_order == NAMED_TASK_ORDERS["MBLS"]][:2]
    root = tmp_path_factory.mktemp("kitchen") / "tiny"
    write_kitchen_dataset(episodes, root, "local/kitchen_tiny")
    return root, episodes
