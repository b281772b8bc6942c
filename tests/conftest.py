"""Fixtures every test folder shares."""

from __future__ import annotations

import pytest
import torch

from lerobot_maseil.kitchen.dataset import default_demos_path


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Test tensors are tiny: on a shared 2-core runner extra OpenMP threads spin-wait and slow tests ~30x."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def demos_path():
    """The shared human kitchen demos; tests that need them skip, saying why, when they are absent."""
    path = default_demos_path()
    if not path.is_dir() or not any(path.glob("*.npz")):
        pytest.skip(f"shared kitchen demos not found at {path} (set MASEIL_KITCHEN_DEMOS to run these tests)")
    return path
