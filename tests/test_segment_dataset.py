"""The segmentation stage end to end: a tiny MASEIL checkpoint + 3 converted kitchen episodes -> a new dataset.

The checkpoint is built directly (MaseilPolicy(MaseilConfig(...)) with its processors normalising by the
dataset's stats, saved as lerobot-train saves a pretrained_model), not trained: these tests check the
stage, not the segmentation quality (that is measured separately on held-out human demos).
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.bayes import segmentation
from tests.checkpoints import tiny_checkpoint
from tests.conftest import require_demos

pytestmark = pytest.mark.slow
BIN = Path(sys.executable).parent
REPO_ID = "local/kitchen3"
ORIGINAL_COLUMNS = [
    OBS_STATE,
    OBS_ENV_STATE,
    ACTION,
    "subtask_index",
    "subtask_boundary",
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
]
NEW_COLUMNS = ["segment_index", "segment_boundary", "skill_index", "changepoint_prob"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = require_demos()
    from lerobot_maseil.kitchen.convert import convert_human_demos

    root = tmp_path_factory.mktemp("segment") / "kitchen3"
    convert_human_demos(root, path, orders=["MBLS", "MKTL", "KBLH"], repo_id=REPO_ID, max_episodes_per_order=1)
    return root


@pytest.fixture(scope="module")
def checkpoint(dataset, tmp_path_factory):
    sizes = dict(
        chunk_size=32,
        max_run_length=80,
        n_phi=8,
        segmenter_hidden_dims=[16],
        primitive_hidden_dims=[16],
        lstm_hidden_dim=16,
        k_segments=4,
        changepoint_threshold=0.3,
        min_segment_length=15,
    )
    return tiny_checkpoint(dataset, tmp_path_factory.mktemp("ckpt") / "pretrained_model", REPO_ID, **sizes)


def tree_hashes(root: Path) -> dict[str, str]:
    files = sorted(p for p in root.rglob("*") if p.is_file())
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def frames_of(root: Path) -> pd.DataFrame:
    files = sorted((root / "data").glob("*/*.parquet"))
    df = pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)
    return df.sort_values("index", kind="stable").reset_index(drop=True)


def expected_truth(flags: np.ndarray, end_margin: int = 40) -> list[int]:
    steps = [int(t) for t in np.flatnonzero(flags) if t > 0]
    return steps[:-1] if steps and len(flags) - 1 - steps[-1] < end_margin else steps


def check_new_columns(df: pd.DataFrame) -> None:
    for _, ep in df.groupby("episode_index"):
        ep = ep.sort_values("frame_index")
        seg = ep["segment_index"].to_numpy()
        start = ep["segment_boundary"].to_numpy().astype(bool)
        prob = ep["changepoint_prob"].to_numpy()
        skill = ep["skill_index"].to_numpy()
        assert seg[0] == 0 and start[0]
        # segment_index increments by exactly 1 where segment_boundary is True, and nowhere else.
        np.testing.assert_array_equal(np.diff(seg), start[1:].astype(np.int64))
        assert np.all((prob >= 0) & (prob <= 1)) and abs(prob[0] - 1) < 1e-5
        for s in np.unique(seg):  # one skill per segment
            assert len(np.unique(skill[seg == s])) == 1
        assert np.all((skill >= 0) & (skill < 3))


def test_segment_dataset_writes_a_consistent_new_dataset(dataset, checkpoint, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_maseil.ground_truth import normalized_mutual_information
    from lerobot_maseil.segment_dataset import segment_dataset

    before = tree_hashes(dataset)
    out = tmp_path / "segmented"
    result = segment_dataset(checkpoint, dataset, out, repo_id=REPO_ID, rule="smoothed", plots=2, progress=False)
    assert tree_hashes(dataset) == before  # the input is never modified
    assert result.output_dir == out.resolve() and not list(tmp_path.glob(".segmented.*"))

    src = LeRobotDataset(REPO_ID, root=dataset)
    new = LeRobotDataset(result.repo_id, root=out)
    assert new.meta.total_episodes == src.meta.total_episodes == 3
    assert new.meta.total_frames == src.meta.total_frames == len(new)
    assert set(new.meta.features) == set(src.meta.features) | set(NEW_COLUMNS)
    assert new.meta.features["segment_index"]["dtype"] == "int64"
    assert new.meta.features["changepoint_prob"]["dtype"] == "float32"
    item = new[0]
    assert {"segment_index", "segment_boundary", "skill_index", "changepoint_prob"} <= set(item)
    assert item["segment_index"].dtype == torch.int64 and item["changepoint_prob"].dtype == torch.float32

    a, b = frames_of(dataset), frames_of(out)
    for col in ORIGINAL_COLUMNS:
        np.testing.assert_array_equal(np.stack(a[col].to_numpy()), np.stack(b[col].to_numpy()), err_msg=col)
    check_new_columns(b)

    summary = json.loads((out / "segmentation" / "summary.json").read_text())
    assert summary == json.loads(json.dumps(result.summary))
    plots = sorted((out / "segmentation" / "plots").glob("*.png"))
    assert [p.name for p in plots] == ["episode_000000.png", "episode_000001.png"]
    assert all(p.stat().st_size > 10_000 for p in plots)

    # Summary agrees with the written columns and with segmentation.boundary_score on the same boundaries.
    total = segmentation.BoundaryScore(0, 0, 0)
    for item in summary["episodes"]:
        ep = b[b["episode_index"] == item["episode_index"]].sort_values("frame_index")
        detected = (np.flatnonzero(ep["segment_boundary"].to_numpy()[1:]) + 1).tolist()
        truth = expected_truth(a[a["episode_index"] == item["episode_index"]]["subtask_boundary"].to_numpy())
        assert item["changepoints"] == detected and item["true_boundaries"] == truth
        assert item["n_segments"] == len(detected) + 1 == ep["segment_index"].max() + 1
        score = segmentation.boundary_score(detected, truth, 10)
        assert item["f1"] == pytest.approx(score.f1) and item["precision"] == pytest.approx(score.precision)
        assert item["recall"] == pytest.approx(score.recall)
        total = total + score
    assert summary["boundary_score"]["f1"] == pytest.approx(total.f1)
    assert summary["boundary_score"]["true_positives"] == total.true_positives
    # What the skills mean, from the written skill_index and the labelled subtask_index of the same frames.
    nmi = normalized_mutual_information(b["skill_index"].to_numpy(), np.stack(a["subtask_index"].to_numpy()))
    assert summary["skill_subtask_nmi"] == pytest.approx(nmi)

    # Refuses to overwrite; replaces with overwrite=True (here with the paper's rule).
    with pytest.raises(FileExistsError, match="overwrite"):
        segment_dataset(checkpoint, dataset, out, repo_id=REPO_ID, progress=False)
    again = segment_dataset(checkpoint, dataset, out, repo_id=REPO_ID, rule="map_drop", overwrite=True, progress=False)
    assert again.summary["segmentation"] == {"rule": "map_drop", "zeta": 5}
    check_new_columns(frames_of(out))
    assert not (out / "segmentation" / "plots").exists()
    assert tree_hashes(dataset) == before


@pytest.mark.parametrize("rule", ["smoothed", "effect"])
def test_batched_padded_episodes_match_one_at_a_time(dataset, checkpoint, rule):
    from lerobot_maseil.policy.checkpoint import load_checkpoint
    from lerobot_maseil.segment_dataset import (
        _column,
        _read_frames,
        configure_rule,
        segment_episodes,
    )

    policy, pre, _ = load_checkpoint(checkpoint)
    configure_rule(policy.config, rule)
    df = _read_frames(dataset)
    episodes = [
        {k: _column(df, k)[(df["episode_index"] == e).to_numpy()] for k in (OBS_STATE, OBS_ENV_STATE, ACTION)}
        for e in range(3)
    ]
    assert len({len(ep[ACTION]) for ep in episodes}) > 1  # so the batch really pads
    together = segment_episodes(policy, pre, episodes, batch_size=3, progress=False)
    alone = segment_episodes(policy, pre, episodes, batch_size=1, progress=False)
    for x, y in zip(together, alone, strict=True):
        np.testing.assert_array_equal(x.segment_boundary, y.segment_boundary)
        np.testing.assert_array_equal(x.skill_index, y.skill_index)
        np.testing.assert_allclose(x.changepoint_prob, y.changepoint_prob, atol=1e-4)
    # A 1-step episode is refused with a clear message.
    one = {k: v[:1] for k, v in episodes[0].items()}
    with pytest.raises(ValueError, match="fewer than 2 steps"):
        segment_episodes(policy, pre, [episodes[1], one], progress=False)


def test_console_script_k_segments_on_chosen_episodes(dataset, checkpoint, tmp_path):
    out = tmp_path / "seg_k"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(tmp_path / "hf"), "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [
            str(BIN / "lerobot-maseil-segment"),
            f"--policy.path={checkpoint}",
            f"--dataset.root={dataset}",
            f"--dataset.repo_id={REPO_ID}",
            f"--output_dir={out}",
            "--rule",
            "k_segments",
            "--k",
            "4",
            "--episodes",
            "0",
            "2",
            "--plots",
            "1",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-4000:]
    assert "boundary P/R/F1 (+-10)" in result.stdout and "segmenting episodes" in result.stderr  # tqdm bar
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    new = LeRobotDataset(f"{REPO_ID}_segmented", root=out)
    src = frames_of(dataset)
    assert new.meta.total_episodes == 2
    assert new.meta.total_frames == int(src["episode_index"].isin([0, 2]).sum())
    df = frames_of(out)
    check_new_columns(df)
    assert df.groupby("episode_index")["segment_index"].max().tolist() == [3, 3]  # exactly K = 4 segments
    for new_index, source_index in enumerate([0, 2]):  # original columns of the kept episodes, unchanged
        x = src[src["episode_index"] == source_index]
        y = df[df["episode_index"] == new_index]
        np.testing.assert_array_equal(np.stack(x[ACTION].to_numpy()), np.stack(y[ACTION].to_numpy()))
    summary = json.loads((out / "segmentation" / "summary.json").read_text())
    assert [e["source_episode_index"] for e in summary["episodes"]] == [0, 2]
    assert summary["segmentation"] == {
        "rule": "k_segments",
        "k_segments": 4,
        "min_segment_length": 15,
    }  # config default
    assert len(list((out / "segmentation" / "plots").glob("*.png"))) == 1


def test_clear_errors(dataset, checkpoint, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.act.configuration_act import ACTConfig

    from lerobot_maseil.segment_dataset import segment_dataset

    with pytest.raises(FileNotFoundError, match="dataset.root"):
        segment_dataset(checkpoint, tmp_path / "nope", tmp_path / "o1", progress=False)
    with pytest.raises(FileNotFoundError, match="policy.path"):
        segment_dataset(tmp_path / "no_ckpt", dataset, tmp_path / "o2", progress=False)
    act_dir = tmp_path / "act"
    ACTConfig(device="cpu").save_pretrained(act_dir)
    with pytest.raises(ValueError, match="'act' checkpoint"):
        segment_dataset(act_dir, dataset, tmp_path / "o3", progress=False)
    with pytest.raises(ValueError, match="rule|segmentation_rule"):
        segment_dataset(checkpoint, dataset, tmp_path / "o4", repo_id=REPO_ID, rule="bogus", progress=False)
    with pytest.raises(ValueError, match="episodes"):
        segment_dataset(checkpoint, dataset, tmp_path / "o5", repo_id=REPO_ID, episodes=[7], progress=False)

    # A dataset without observation.environment_state.
    lacking = tmp_path / "lacking"
    features = {
        OBS_STATE: {"dtype": "float32", "shape": (9,), "names": None},
        ACTION: {"dtype": "float32", "shape": (9,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id="local/lacking", fps=10, features=features, root=lacking, use_videos=False)
    for _ in range(3):
        ds.add_frame({OBS_STATE: np.zeros(9, np.float32), ACTION: np.zeros(9, np.float32), "task": "t"})
    ds.save_episode()
    ds.finalize()
    with pytest.raises(ValueError, match="lacks features.*observation.environment_state"):
        segment_dataset(checkpoint, lacking, tmp_path / "o6", repo_id="local/lacking", progress=False)
    assert not any((tmp_path / f"o{i}").exists() for i in range(1, 7))


def test_overwrite_never_deletes_the_checkpoint_or_a_folder_it_did_not_write(dataset, checkpoint, tmp_path):
    """The dataset was already guarded; the checkpoint (and its run folder) were not, nor foreign folders."""
    from lerobot_maseil.segment_dataset import segment_dataset

    before = tree_hashes(checkpoint.parent)
    for out in (checkpoint, checkpoint.parent, dataset, dataset / "meta"):
        with pytest.raises(ValueError, match="the input --(policy.path|dataset.root)"):
            segment_dataset(checkpoint, dataset, out, repo_id=REPO_ID, overwrite=True, progress=False)
    assert tree_hashes(checkpoint.parent) == before
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "cat.jpg").write_bytes(b"\xff\xd8")
    with pytest.raises(FileExistsError, match="not written by lerobot-maseil"):
        segment_dataset(checkpoint, dataset, foreign, repo_id=REPO_ID, overwrite=True, progress=False)
    assert (foreign / "cat.jpg").exists()
