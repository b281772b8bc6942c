"""Fixtures of the kitchen tests: the human demos as episodes and as raw arrays, and a tiny dataset."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_maseil.kitchen.dataset import load_human_demos, write_kitchen_dataset
from lerobot_maseil.kitchen.tasks import NAMED_TASK_ORDERS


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
