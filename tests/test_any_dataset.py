"""MASEIL on a dataset that is not the kitchen: a state-only LeRobotDataset (no environment state, no kitchen
flag) trains, adapts, segments and acts through the same CLIs (issue 20)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.demos.toy_dataset import ACTION_DIM, STATE_DIM, toy_episodes, write_toy_dataset
from lerobot_maseil.ground_truth import SUBTASK_INDEX
from lerobot_maseil.policy.checkpoint import load_checkpoint
from tests.cli import BIN
from tests.cli import run_cli as run

SWITCH = 60  # the toy's 120-step episodes change law here


def test_the_toy_episodes_switch_law_halfway():
    episodes = toy_episodes(episodes=3, steps=120, seed=0)
    for episode in episodes:
        s, a, skill = episode[OBS_STATE], episode[ACTION], episode[SUBTASK_INDEX]
        assert s.shape == (120, STATE_DIM) and a.shape == (120, ACTION_DIM)
        np.testing.assert_array_equal(skill, np.arange(120) >= SWITCH)
    # One linear law per half, the same in every episode: least squares on one episode's half fits the others.
    for half in (slice(0, SWITCH), slice(SWITCH, 120)):
        law = np.linalg.lstsq(episodes[0][OBS_STATE][half], episodes[0][ACTION][half], rcond=None)[0]
        other = episodes[1][OBS_STATE][half] @ law - episodes[1][ACTION][half]
        assert np.abs(other).max() < 0.2
    first = np.linalg.lstsq(episodes[0][OBS_STATE][:SWITCH], episodes[0][ACTION][:SWITCH], rcond=None)[0]
    assert np.abs(episodes[1][OBS_STATE][SWITCH:] @ first - episodes[1][ACTION][SWITCH:]).max() > 1.0


def train_on_toy(tmp, data, out, steps: int, *args: str):
    """lerobot-train of MASEIL on the toy with no kitchen flag (`args`: more of its arguments)."""
    return run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=maseil",
            "--dataset.repo_id=local/toy",
            f"--dataset.root={data}",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            f"--steps={steps}",
            "--batch_size=4",
            f"--save_freq={steps}",
            "--num_workers=0",
            "--wandb.enable=false",
            f"--output_dir={out}",
            *args,
        ],
        tmp,
    )


@pytest.fixture(scope="module")
def trained_on_toy(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("toy")
    data = write_toy_dataset(tmp / "toy", episodes=12, steps=120, seed=0)
    train_on_toy(tmp, data, tmp / "train", 200)
    return tmp, data, tmp / "train" / "checkpoints" / "last" / "pretrained_model"


@pytest.mark.slow
def test_a_state_only_dataset_trains_with_sizes_from_its_features(trained_on_toy):
    _, _, checkpoint = trained_on_toy
    config = json.loads((checkpoint / "config.json").read_text())
    assert OBS_ENV_STATE not in config["input_features"] and config["n_object_dims"] == 0
    assert config["input_features"][OBS_STATE]["shape"] == [STATE_DIM]
    assert config["output_features"][ACTION]["shape"] == [ACTION_DIM]


@pytest.fixture(scope="module")
def segmented_toy(trained_on_toy):
    tmp, data, checkpoint = trained_on_toy
    out = tmp / "segmented"
    run(
        [
            str(BIN / "lerobot-maseil-segment"),
            f"--policy.path={checkpoint}",
            f"--dataset.root={data}",
            f"--output_dir={out}",
            "--tolerance=3",
        ],
        tmp,
    )
    return json.loads((out / "segmentation" / "summary.json").read_text())


@pytest.mark.slow
def test_the_segmentation_finds_the_switch_of_a_state_only_dataset(segmented_toy):
    assert segmented_toy["n_episodes"] == 12 and segmented_toy["ground_truth"]
    assert segmented_toy["boundary_score"]["f1"] >= 0.9  # the switch at step 60, within +-3 steps


@pytest.mark.slow
def test_the_skill_ids_follow_the_two_laws(segmented_toy):
    """With the default skill_posterior="exact" (the paper's PCOC-weighted NELBO puts both laws on one skill):
    every cut episode's first segment has one skill, its second another, the same in every episode."""
    halves = [e["segment_skills"][:2] for e in segmented_toy["episodes"] if len(e["segment_skills"]) >= 2]
    assert len(halves) >= 10
    first, second = zip(*halves)
    assert len(set(first)) == 1 and len(set(second)) == 1 and first[0] != second[0]
    # 0.79 measured (one episode of 12 is not cut, so its second half carries the first law's id); collapse: 0.0
    assert segmented_toy["skill_subtask_nmi"] >= 0.75


@pytest.mark.slow
def test_a_state_only_policy_adapts_and_acts(trained_on_toy):
    tmp, data, checkpoint = trained_on_toy
    adapted = tmp / "adapted"
    run(
        [
            str(BIN / "lerobot-maseil-adapt"),
            f"--policy.path={checkpoint}",
            f"--dataset.root={data}",
            "--episodes=0,1,2",
            f"--output_dir={adapted}",
        ],
        tmp,
    )
    record = json.loads((adapted / "adaptation.json").read_text())
    assert record["episode_lengths"] == [120, 120, 120] and len(record["plan_skills"]) >= 1
    # The adapted policy acts on observation.state alone and, replaying a demo's states, follows its law:
    # its actions are far closer to the demo's than to the other law's.
    policy, preprocessor, postprocessor = load_checkpoint(adapted)
    demo = toy_episodes(episodes=1, steps=120, seed=0)[0]
    policy.reset()
    with torch.no_grad():
        actions = np.stack(
            [
                postprocessor(
                    policy.select_action(preprocessor({OBS_STATE: torch.as_tensor(demo[OBS_STATE][t : t + 1])}))
                ).numpy()[0]
                for t in range(120)
            ]
        )
    assert actions.shape == (120, ACTION_DIM) and np.isfinite(actions).all()
    error = np.abs(actions - demo[ACTION]).mean()
    assert error < 0.5 * np.abs(demo[ACTION]).mean()


@pytest.mark.slow
def test_episodes_shorter_than_the_window_train_on_their_padded_windows(trained_on_toy):
    tmp, data, _ = trained_on_toy
    out = tmp / "long_windows"
    # The toy's episodes have 120 steps: every window of 200 is padded.
    result = train_on_toy(tmp, data, out, 2, "--policy.chunk_size=200", "--log_freq=1")
    losses = [float(x) for x in re.findall(r" loss:(-?[\d.]+)", result.stdout + result.stderr)]
    assert len(losses) == 2 and all(np.isfinite(losses))
    config = json.loads((out / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert config["chunk_size"] == 200
