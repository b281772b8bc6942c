"""End-effector features (kitchen/kinematics.py) in the dataset and the env, and the ground-truth
current-subtask goal of the ladder's diagnostic rows."""

from __future__ import annotations

import numpy as np
import pytest
from lerobot.envs.utils import env_to_policy_features
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.dataset_checks import read_columns
from lerobot_maseil.kitchen.dataset import episode_frames, read_kitchen_episodes, write_kitchen_dataset
from lerobot_maseil.kitchen.env import D4RL_INIT_STATE, FrankaKitchenEnvConfig, make_kitchen_env
from lerobot_maseil.kitchen.kinematics import HANDLE_SITES, KINEMATIC_DIM, KINEMATIC_NAMES, kinematic_features
from lerobot_maseil.kitchen.tasks import (
    NAMED_TASK_ORDERS,
    SUBTASK_GOALS,
    SUBTASK_STATE_INDICES,
    SUBTASKS,
    goal_vector,
)


@pytest.fixture(scope="module")
def quiet_kinematic_env():
    env = make_kitchen_env(
        "MBLS",
        robot_noise_ratio=0.0,
        object_noise_ratio=0.0,
        episode_length=50,
        render_mode=None,
        state_features="kinematic",
        goal="current_subtask",
    )
    yield env
    env.close()


def test_features_are_the_sims_own_site_positions(quiet_kinematic_env):
    """At a set state (mj_forward), the features equal MuJoCo's site positions and frame in the live sim."""
    rng = np.random.default_rng(0)
    state = D4RL_INIT_STATE + np.r_[rng.uniform(-0.3, 0.3, 7), np.zeros(23)]
    state[list(SUBTASK_STATE_INDICES["microwave"])] = -0.4  # a half-open door moves its handle
    quiet_kinematic_env.set_state(state)
    data = quiet_kinematic_env._kitchen.data
    features = kinematic_features(state)
    ee = data.site("end_effector")
    np.testing.assert_allclose(features[:3], ee.xpos, atol=1e-5)
    np.testing.assert_allclose(features[3:9], ee.xmat.reshape(3, 3)[:, :2].T.reshape(-1), atol=1e-5)
    for k, site in enumerate(HANDLE_SITES):
        np.testing.assert_allclose(features[9 + 3 * k : 12 + 3 * k], data.site(site).xpos - ee.xpos, atol=1e-5)
    # The rotation code is two orthonormal columns, whatever the pose.
    x, y = features[3:6], features[6:9]
    np.testing.assert_allclose([x @ x, y @ y, x @ y], [1, 1, 0], atol=1e-5)


def test_batched_features_equal_one_state_at_a_time():
    rng = np.random.default_rng(1)
    states = D4RL_INIT_STATE + rng.normal(0, 0.1, (2, 3, 30)) * (np.arange(30) < 7)
    batched = kinematic_features(states)
    assert batched.shape == (2, 3, KINEMATIC_DIM) == (2, 3, len(KINEMATIC_NAMES)) and batched.dtype == np.float32
    for i in range(2):
        for j in range(3):
            np.testing.assert_array_equal(batched[i, j], kinematic_features(states[i, j]))
    # The hand moves with the arm joints, the handles with their objects only.
    moved = states[0, 0].copy()
    moved[0] += 0.2
    assert not np.allclose(kinematic_features(moved)[:3], batched[0, 0, :3])


def test_features_reject_a_state_of_the_wrong_size():
    with pytest.raises(ValueError, match="states: expected last dimension 30"):
        kinematic_features(np.zeros((4, 9)))


def test_env_observes_kinematics_of_its_observed_joints_and_the_current_subtask(quiet_kinematic_env):
    obs, _ = quiet_kinematic_env.reset(seed=0, options={"state": D4RL_INIT_STATE})
    assert obs["agent_pos"].shape == (9 + KINEMATIC_DIM,)
    np.testing.assert_allclose(obs["agent_pos"][:9], D4RL_INIT_STATE[:9], atol=1e-6)
    np.testing.assert_allclose(obs["agent_pos"][9:], kinematic_features(D4RL_INIT_STATE), atol=1e-5)
    np.testing.assert_array_equal(obs["environment_state"][21:], goal_vector(["microwave"]))
    # Starting with the microwave done, the env credits it and names the next subtask of MBLS.
    done = D4RL_INIT_STATE.copy()
    done[list(SUBTASK_STATE_INDICES["microwave"])] = SUBTASK_GOALS["microwave"]
    obs, info = quiet_kinematic_env.reset(seed=0, options={"state": done})
    assert info["score"] == 1
    np.testing.assert_array_equal(obs["environment_state"][21:], goal_vector(["bottom burner"]))
    # The config states the shape lerobot-eval builds the policy's features from.
    features = env_to_policy_features(FrankaKitchenEnvConfig(state_features="kinematic"))
    assert {k: tuple(f.shape) for k, f in features.items()} == {ACTION: (9,), OBS_STATE: (48,), OBS_ENV_STATE: (51,)}


def test_dataset_layouts_and_rewriting_from_a_written_dataset(tmp_path, tiny_dataset):
    root, episodes = tiny_dataset
    back = read_kitchen_episodes(root)
    assert [ep.task_order for ep in back] == [ep.task_order for ep in episodes]
    for a, b in zip(back, episodes, strict=True):
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.actions, b.actions)
    out = write_kitchen_dataset(
        back, tmp_path / "oracle", "local/x", state_features="kinematic", goal="current_subtask", progress=False
    )
    columns = read_columns(out, [OBS_STATE, OBS_ENV_STATE, "subtask_index"])
    frames = [episode_frames(ep, "kinematic", "current_subtask") for ep in episodes]
    np.testing.assert_array_equal(columns[OBS_STATE], np.concatenate([f[OBS_STATE] for f in frames]))
    np.testing.assert_allclose(
        columns[OBS_STATE][:, 9:], kinematic_features(np.concatenate([ep.states for ep in episodes])), atol=1e-6
    )
    goals = np.stack([goal_vector([SUBTASKS[int(i)]]) for i in columns["subtask_index"].reshape(-1)])
    np.testing.assert_array_equal(columns[OBS_ENV_STATE][:, 21:], goals)
    # Every subtask of MBLS is somebody's current subtask, in order.
    order = NAMED_TASK_ORDERS["MBLS"]
    seen = list(
        dict.fromkeys(SUBTASKS[int(i)] for i in columns["subtask_index"].reshape(-1)[: len(episodes[0].actions)])
    )
    assert seen == list(order)


def test_unknown_layouts_are_refused_before_anything_is_written(tmp_path, tiny_dataset):
    _, episodes = tiny_dataset
    with pytest.raises(ValueError, match="state_features: expected one of"):
        write_kitchen_dataset(episodes, tmp_path / "a", "local/x", state_features="pixels")
    with pytest.raises(ValueError, match="goal: expected one of"):
        write_kitchen_dataset(episodes, tmp_path / "b", "local/x", goal="next")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
