"""The labelled M-step of the ladder's rows 3-5: its loss against a step-by-step evaluation, its label windows,
and its command line end to end (train, then adapt on the true segments with the true skill ids)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_maseil.bayes import alpaca, pcoc
from lerobot_maseil.experiments.labelled_training import LabelWindows, labelled_loss
from lerobot_maseil.kitchen.dataset import write_kitchen_dataset
from lerobot_maseil.kitchen.tasks import SUBTASKS, KitchenEpisode
from lerobot_maseil.policy.adapt_checkpoint import adapt_checkpoint
from tests.policy.test_adapt import DA, DE, DS, make_policy


@pytest.mark.parametrize("prior_weight", [0.0, 0.4])
def test_the_loss_is_each_segments_evidence_under_its_own_head_and_pcocs_class_error(prior_weight):
    """reconstruction = -sum over segments of the chain-rule predictive log-probability of its actions under
    its labelled head, per real step; classification = the mean -log q(label | segment); with
    skill_prior_weight, prior_nll = the same with every step predicted from the head's prior alone."""
    policy = make_policy(skill_prior_weight=prior_weight)
    model = policy.model
    g = torch.Generator().manual_seed(3)
    batch, steps = 2, 20
    state, env, action = (torch.randn(batch, steps, d, generator=g) for d in (DS, DE, DA))
    mask = torch.ones(batch, steps, dtype=torch.bool)
    mask[1, 15:] = False
    label = torch.tensor([[0] * 6 + [2] * 9 + [1] * 5, [1] * 4 + [0] * 16])
    loss, info = labelled_loss(model, state, env, action, mask, label)

    pieces = [(0, 0, 6, 0), (0, 6, 15, 2), (0, 15, 20, 1), (1, 0, 4, 1), (1, 4, 15, 0)]  # (window, start, end, z)
    prior = model.primitive_prior()
    total, alone, wrong = 0.0, 0.0, []
    with torch.no_grad():
        for b, s, e, z in pieces:
            phi = model.primitive_features(state[b, s:e], env[b, s:e])
            stats = prior_alone = alpaca.prior_stats(prior.head(z))
            for t in range(e - s):
                total += float(alpaca.log_predictive_prob(stats, prior.noise_var[z], phi[t], action[b, s + t]))
                alone += float(alpaca.log_predictive_prob(prior_alone, prior.noise_var[z], phi[t], action[b, s + t]))
                stats = alpaca.recursive_update(stats, phi[t], action[b, s + t])
            seq = model.hierarchy_inputs(state[b, s:e], env[b, s:e], action[b, s:e])[None]
            out, _ = model.lstm(seq)
            log_q = pcoc.class_log_posterior(model.pcoc(), model.pcoc.noise_var, model.projection(out[:, -1]))[0]
            wrong.append(-float(log_q[z]))
    assert info["reconstruction"] == pytest.approx(-total / 35, rel=1e-4)
    assert info["classification"] == pytest.approx(np.mean(wrong), rel=1e-4)
    assert info["segments_per_window"] == 2.5
    prior_nll = -alone / 35 if prior_weight else 0.0
    assert info.get("prior_nll", 0.0) == pytest.approx(prior_nll, rel=1e-4)
    expected = info["reconstruction"] + info["classification"] + prior_weight * prior_nll
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    with pytest.raises(ValueError, match=r"labels: expected ids in \[0, n_skills=3\)"):
        labelled_loss(model, state, env, action, mask, label + 1)


def _episode(length: int, microwave_done: int, seed: int) -> KitchenEpisode:
    """A kitchen episode whose microwave is open from `microwave_done` on (labels: microwave, then kettle)."""
    rng = np.random.default_rng(seed)
    states = rng.normal(0, 0.01, (length, 30)).astype(np.float32)
    states[microwave_done:, 22] = -0.75
    actions = rng.uniform(-1, 1, (length, 9)).astype(np.float32)
    return KitchenEpisode(states, actions, ("microwave", "kettle"), "scripted")


@pytest.fixture(scope="module")
def labelled_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("labelled") / "ds"
    write_kitchen_dataset([_episode(60, 10, 0), _episode(25, 18, 1)], root, "local/labelled")
    return root


def test_label_windows_are_the_dataset_labels_clamped_at_the_episode_end(labelled_dataset):
    dataset = LeRobotDataset("local/labelled", root=labelled_dataset)
    windows = LabelWindows(dataset, "subtask_index")
    microwave, kettle = SUBTASKS.index("microwave"), SUBTASKS.index("kettle")
    anchors = torch.tensor([0, 8, 56, 60, 80])  # episode 1 holds global frames 60..84
    got = windows.window(anchors, 6)
    assert got[0].tolist() == [microwave] * 6
    assert got[1].tolist() == [microwave] * 2 + [kettle] * 4
    assert got[2].tolist() == [kettle] * 6  # frames 56..59, then the episode's last frame (59) repeated
    assert got[3].tolist() == [microwave] * 6
    assert got[4].tolist() == [kettle] * 6  # frames 80..84, then 84
    with pytest.raises(ValueError, match="no such column"):
        LabelWindows(dataset, "skill_of_the_day")


@pytest.mark.slow
def test_the_command_line_trains_a_checkpoint_that_adapts_on_true_segments_and_ids(labelled_dataset, tmp_path):
    out = tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "lerobot_maseil.experiments.labelled_training",
        "--policy.type=maseil",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.chunk_size=12",
        "--policy.max_run_length=6",
        "--policy.min_segment_length=3",
        "--dataset.repo_id=local/labelled",
        f"--dataset.root={labelled_dataset}",
        "--wandb.enable=false",
        "--steps=3",
        "--log_freq=1",
        "--batch_size=2",
        f"--output_dir={out}",
    ]
    done = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert [line.split()[2] for line in done.stdout.splitlines() if "labelled M-step step:" in line] == [
        "step:1",
        "step:2",
        "step:3",
    ]
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((checkpoint / "config.json").read_text())["type"] == "maseil"

    result = adapt_checkpoint(
        checkpoint,
        labelled_dataset,
        [0],
        tmp_path / "adapted",
        changepoints_column="subtask_boundary",
        skills_column="subtask_index",
    )
    assert result.plan.skills.tolist() == [SUBTASKS.index("microwave"), SUBTASKS.index("kettle")]
    assert result.plan.r_max.tolist() == [10, 50]
    record = json.loads((tmp_path / "adapted" / "adaptation.json").read_text())
    assert record["skills_column"] == "subtask_index" and record["changepoints_column"] == "subtask_boundary"
