"""A NaN / inf frame is named (column, episode, frame) before training, adaptation or segmentation starts."""

from __future__ import annotations

import numpy as np
import pytest
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.dataset_checks import check_dataset_finite, check_finite
from tests.checkpoints import tiny_checkpoint
from tests.cli import BIN, TINY_POLICY, run_cli

BAD = "column 'action' is NaN or inf at episode 1, frame 7 (entries [2]); 1 such frame(s) in episode(s) [1]"


def test_check_finite_names_the_first_bad_frame_and_counts_the_rest():
    values = np.zeros((6, 3), np.float32)
    values[4, 1], values[5, 0] = np.inf, np.nan
    episode, frame = np.array([0, 0, 0, 2, 2, 2]), np.array([0, 1, 2, 0, 1, 2])
    check_finite({"x": values[:4]}, episode[:4], frame[:4], "here")
    with pytest.raises(
        ValueError,
        match=r"here: column 'x' is NaN or inf at episode 2, frame 1 \(entries \[1\]\); "
        r"2 such frame\(s\) in episode\(s\) \[2\]",
    ):
        check_finite({"x": values}, episode, frame, "here")


@pytest.fixture(scope="module")
def bad_dataset(tmp_path_factory):
    """Three random kitchen-shaped episodes, one NaN in episode 1's action at frame 7, and a checkpoint."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_maseil.kitchen.dataset import write_kitchen_dataset
    from lerobot_maseil.kitchen.tasks import KitchenEpisode

    rng = np.random.default_rng(0)
    episodes = [
        KitchenEpisode(
            rng.normal(0, 0.1, (40, 30)).astype(np.float32),
            rng.uniform(-1, 1, (40, 9)).astype(np.float32),
            ("microwave", "kettle"),
            "scripted",
        )
        for _ in range(3)
    ]
    episodes[1].actions[7, 2] = np.nan
    base = tmp_path_factory.mktemp("nan")
    root = write_kitchen_dataset(episodes, base / "ds", "local/ds", progress=False)
    meta = LeRobotDatasetMetadata("local/ds", root=root)
    clean = {k: {s: np.nan_to_num(np.asarray(v)) for s, v in stats.items()} for k, stats in meta.stats.items()}
    checkpoint = tiny_checkpoint(root, base / "trained", "local/ds", clean)
    return root, checkpoint


def test_adapt_and_segment_name_the_bad_frame_before_any_work(bad_dataset, tmp_path):
    from lerobot_maseil.policy.adapt_checkpoint import adapt_checkpoint
    from lerobot_maseil.segment_dataset import segment_dataset

    root, checkpoint = bad_dataset
    with pytest.raises(
        ValueError,
        match=f"--dataset.root={root}: {BAD}".replace("(", r"\(")
        .replace(")", r"\)")
        .replace("[", r"\[")
        .replace("]", r"\]"),
    ):
        adapt_checkpoint(checkpoint, root, [0, 1], tmp_path / "a")
    adapt_checkpoint(checkpoint, root, [0, 2], tmp_path / "a")  # the clean episodes adapt
    with pytest.raises(ValueError, match=r"column 'action' is NaN or inf at episode 1, frame 7"):
        segment_dataset(checkpoint, root, tmp_path / "s", repo_id="local/ds", progress=False)
    segment_dataset(checkpoint, root, tmp_path / "s", repo_id="local/ds", episodes=[0, 2], progress=False)
    with pytest.raises(ValueError, match=r"dataset .*: column 'action' is NaN or inf at episode 1, frame 7"):
        check_dataset_finite(root, [OBS_STATE, OBS_ENV_STATE, ACTION])


@pytest.mark.slow
def test_lerobot_train_stops_before_the_first_step_naming_the_bad_frame(bad_dataset, tmp_path):
    root, _ = bad_dataset
    result = run_cli(
        [
            str(BIN / "lerobot-train"),
            "--dataset.repo_id=local/ds",
            f"--dataset.root={root}",
            *TINY_POLICY,
            "--steps=1",
            "--batch_size=2",
            "--num_workers=0",
            "--wandb.enable=false",
            f"--output_dir={tmp_path / 'train'}",
        ],
        tmp_path,
        ok=False,
    )
    assert result.returncode != 0
    assert f"training dataset {root}: {BAD}" in result.stderr
    assert "step:1 " not in result.stdout + result.stderr
