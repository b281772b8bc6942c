"""PushT, the second environment (issue 20): the scripted expert, its dataset, and MASEIL's run there end to
end through lerobot-train, lerobot-maseil-adapt, lerobot-eval and lerobot-maseil-segment on tiny data."""

from __future__ import annotations

import json

import numpy as np
import pytest
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.ground_truth import SUBTASK_BOUNDARY, SUBTASK_INDEX
from lerobot_maseil.pusht.dataset import make_pusht_env, record, rollout
from lerobot_maseil.pusht.expert import ExpertSettings

SEED = 2  # a reset the expert solves (measured: coverage 0.967 in 93 steps; reset 0 stops at 0.46)


@pytest.fixture(scope="module")
def env():
    env = make_pusht_env()
    yield env
    env.close()


def test_the_expert_is_deterministic_and_pushes_the_block_to_its_goal(env):
    frames, reported = rollout(env, SEED)
    again, reported_again = rollout(env, SEED)
    for key in frames:
        np.testing.assert_array_equal(frames[key], again[key])
    assert reported["coverage"][-1] == reported_again["coverage"][-1]
    # Along the way the env's polygon overlap can differ in the last bit (same frames, same final coverage).
    np.testing.assert_allclose(reported["coverage"], reported_again["coverage"], rtol=0, atol=1e-12)
    assert reported["coverage"][-1] >= 0.8 and len(reported["coverage"]) == len(frames[ACTION])
    assert reported["is_success"][-1] == (reported["coverage"][-1] > 0.95)  # gym-pusht's success threshold
    # What the dataset's diagnostic labels say: it approaches first, then alternates approach and push.
    skills = frames[SUBTASK_INDEX]
    assert skills[0] == 0 and set(np.unique(skills)) == {0, 1}
    assert np.count_nonzero(np.diff(skills)) >= 2
    # Targets stay in the env's 512 x 512 workspace and move at most max_step a step, plus the clearance the
    # pusher closes where an approach hands over to its push.
    s = ExpertSettings()
    actions = frames[ACTION]
    assert actions.min() >= 0 and actions.max() <= 512
    assert np.linalg.norm(np.diff(actions, axis=0), axis=1).max() <= s.max_step + s.clearance + 1e-3


def test_the_dataset_has_lerobot_pusht_layout_and_keeps_only_good_rollouts(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    summary = record(tmp_path / "demos", 2, seed=SEED, min_coverage=0.8)
    assert summary["kept"] == 2 and summary["rollouts"] >= 2
    dataset = LeRobotDataset("local/demos", root=tmp_path / "demos")
    assert dataset.meta.total_episodes == 2 and dataset.fps == 10
    shapes = {k: tuple(dataset.meta.features[k]["shape"]) for k in (OBS_STATE, OBS_ENV_STATE, ACTION)}
    assert shapes == {OBS_STATE: (2,), OBS_ENV_STATE: (16,), ACTION: (2,)}  # the env's environment_state_agent_pos
    frames = dataset.hf_dataset.with_format("numpy")
    skill = np.asarray(frames[SUBTASK_INDEX]).reshape(-1)
    boundary = np.asarray(frames[SUBTASK_BOUNDARY]).reshape(-1)
    episode = np.asarray(frames["episode_index"]).reshape(-1)
    same_episode = episode[1:] == episode[:-1]
    np.testing.assert_array_equal(boundary[1:][same_episode], (skill[1:] != skill[:-1])[same_episode])
    assert not boundary[np.r_[True, ~same_episode]].any()  # no boundary on an episode's first frame


def test_a_bar_the_expert_cannot_reach_is_refused_before_anything_is_written(tmp_path):
    with pytest.raises(RuntimeError, match="lower --min-coverage"):
        record(tmp_path / "demos", 1, seed=SEED, min_coverage=1.0, max_rollouts=1)
    assert not (tmp_path / "demos").exists()


@pytest.mark.slow
def test_maseil_trains_adapts_evaluates_and_segments_on_pusht(tmp_path):
    from lerobot_maseil.experiments.pusht import main

    out, results = tmp_path / "run", tmp_path / "report"
    # MASEIL alone keeps the suite short; ACT and diffusion run through the same stages (the kitchen benchmark's
    # tests train them).
    report = main(["--quick", "--systems", "maseil", "--out", str(out), "--results", str(results)])
    table = report["table"]
    assert set(table) == {"expert", "start", "maseil"}
    run = report["runs"][0]
    expert = run["expert"]  # the scripted expert on lerobot-eval's resets, scored as lerobot-eval scores
    assert len(expert["max_rewards"]) == 2
    assert all(0.0 <= a <= b <= 1.0 for a, b in zip(expert["start_rewards"], expert["max_rewards"], strict=True))
    evaluated = run["eval"]["maseil"]
    assert len(evaluated["max_rewards"]) == 2  # --quick: 2 lerobot-eval episodes
    assert 0.0 <= table["maseil"]["mean_max_reward"] <= 1.0
    assert "--env.type=pusht" in evaluated["args"]
    assert table["maseil"]["parameters"] > 0
    # MASEIL was evaluated adapted: lerobot-eval read the checkpoint lerobot-maseil-adapt wrote.
    assert f"--policy.path={out / 'seed0' / 'adapt' / 'checkpoint'}" in run["eval"]["maseil"]["args"]
    assert run["adapt"]["episodes"] == [0, 1]  # --quick: the 2 adaptation demos, never trained on
    segmentation = table["maseil"]["segmentation"]
    assert 0.0 <= segmentation["f1"] <= 1.0 and segmentation["true_segments_per_demo"] >= 3
    written = json.loads(results.with_suffix(".json").read_text())
    assert written["table"] == json.loads(json.dumps(table))
    assert "| maseil |" in results.with_suffix(".md").read_text()
