"""Fixtures every test folder shares."""

from __future__ import annotations

import os
from pathlib import Path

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


NO_DEMOS = "shared kitchen demos not found at"


def require_demos() -> Path:
    """The shared human kitchen demos. Absent, the tests that need them skip, saying why (a local checkout
    without ../shared), except under CI (CI=true), which is given them: there their absence fails."""
    path = default_demos_path()
    if not path.is_dir() or not any(path.glob("*.npz")):
        message = f"{NO_DEMOS} {path} (set MASEIL_KITCHEN_DEMOS to run these tests)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI=true: {message}", pytrace=False)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def demos_path():
    return require_demos()


def pytest_terminal_summary(terminalreporter, config):
    config._maseil_demo_skips = sum(NO_DEMOS in str(r.longrepr) for r in terminalreporter.stats.get("skipped", []))


def pytest_unconfigure(config):
    """After pytest's own closing line, say how many tests the absent demos skipped, so that a run which
    skips them is not read as the whole suite passing."""
    skipped = getattr(config, "_maseil_demo_skips", 0)
    if skipped:
        config.get_terminal_writer().line(
            f"{skipped} tests skipped: {NO_DEMOS} {default_demos_path()} (set MASEIL_KITCHEN_DEMOS); they train, adapt "
            "and evaluate on the real demos",
            yellow=True,
            bold=True,
        )
