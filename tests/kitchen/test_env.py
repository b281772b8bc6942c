"""FrankaKitchenOrderedEnv / --env.type=franka_kitchen: layout, ordered scoring, start states, config."""

from __future__ import annotations

import draccus
import numpy as np
import pytest
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import env_to_policy_features, preprocess_observation
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

import lerobot_maseil  # noqa: F401  registers the env type, as LeRobot's plugin discovery does
from lerobot_maseil.kitchen.env import (
    D4RL_INIT_STATE,
    FrankaKitchenEnvConfig,
    FrankaKitchenOrderedEnv,
    load_start_states,
    make_kitchen_env,
)
from lerobot_maseil.kitchen.tasks import (
    NAMED_TASK_ORDERS,
    SUBTASK_GOALS,
    SUBTASK_STATE_INDICES,
    goal_vector,
    subtask_completed,
)

ZERO = np.zeros(9)


@pytest.fixture(scope="module")
def quiet_env():
    """MBLS env without observation noise, so set states are observed exactly."""
    env = make_kitchen_env("MBLS", robot_noise_ratio=0.0, object_noise_ratio=0.0, episode_length=50)
    yield env
    env.close()


def with_done(state: np.ndarray, *names: str) -> np.ndarray:
    """`state` with the objects of `names` moved to their goals."""
    state = state.copy()
    for name in names:
        state[list(SUBTASK_STATE_INDICES[name])] = SUBTASK_GOALS[name]
    return state


def test_registered_and_features_match_dataset_keys():
    assert EnvConfig.get_choice_class("franka_kitchen") is FrankaKitchenEnvConfig
    features = env_to_policy_features(FrankaKitchenEnvConfig())
    assert {k: tuple(f.shape) for k, f in features.items()} == {ACTION: (9,), OBS_STATE: (9,), OBS_ENV_STATE: (51,)}


def test_observation_layout_and_truncation(quiet_env):
    obs, info = quiet_env.reset(seed=0)
    assert set(obs) == {"agent_pos", "environment_state"}
    assert obs["agent_pos"].shape == (9,) and obs["environment_state"].shape == (51,)
    assert obs["agent_pos"].dtype == np.float32
    np.testing.assert_allclose(obs["agent_pos"], quiet_env.state[:9], atol=1e-6)
    np.testing.assert_allclose(obs["environment_state"][:21], quiet_env.state[9:], atol=1e-6)
    np.testing.assert_array_equal(obs["environment_state"][21:], goal_vector(NAMED_TASK_ORDERS["MBLS"]))
    assert info == {"is_success": False, "score": 0, "completion_steps": []}
    # What lerobot-eval feeds a policy: the dataset keys.
    batch = preprocess_observation({k: v[None] for k, v in obs.items()})
    assert set(batch) == {OBS_STATE, OBS_ENV_STATE}
    truncated = [quiet_env.step(ZERO)[3] for _ in range(50)]
    assert truncated == [False] * 49 + [True]


def test_ordered_state_sequence_scores_every_subtask(quiet_env):
    quiet_env.reset(seed=0)
    state, order = quiet_env.state, NAMED_TASK_ORDERS["MBLS"]
    rewards, scores = [], []
    for k in range(1, len(order) + 1):
        quiet_env.set_state(with_done(state, *order[:k]))
        _, reward, terminated, _, info = quiet_env.step(ZERO)
        assert all(subtask_completed(quiet_env.state, name) for name in order[:k])
        rewards.append(reward)
        scores.append(info["score"])
        assert not terminated
    assert scores == [1, 2, 3, 4] and rewards == [1.0, 1.0, 1.0, 1.0]
    assert info["is_success"] and info["completion_steps"] == [1, 2, 3, 4]  # env steps taken when credited


def test_out_of_order_completion_scores_less(quiet_env):
    quiet_env.reset(seed=0)
    state = quiet_env.state
    # MBLS, but the bottom burner is turned on before the microwave is opened, and left on.
    total = 0.0
    for done in [
        ("bottom burner",),
        ("bottom burner", "microwave"),
        ("bottom burner", "microwave", "light switch"),
        ("bottom burner", "microwave", "light switch", "slide cabinet"),
    ]:
        quiet_env.set_state(with_done(state, *done))
        _, reward, _, _, info = quiet_env.step(ZERO)
        total += reward
    assert info["score"] == 1 and total == 1.0 and not info["is_success"]


def test_start_state_already_done_is_not_rewarded(quiet_env):
    obs, info = quiet_env.reset(seed=0, options={"state": with_done(D4RL_INIT_STATE, "microwave")})
    assert info["score"] == 1
    _, reward, _, _, info = quiet_env.step(ZERO)
    assert reward == 0.0 and info["score"] == 1


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"task_order": ["microwave", "oven"]}, "task_order"),
        ({"task_order": ["XYZW"]}, "task_order"),
        ({"task_order": ["microwave", "microwave"]}, "task_order"),
        ({"init_state": "random"}, "init_state"),
        ({"init_state": "dataset"}, "init_state_path"),
        ({"episode_length": 0}, "episode_length"),
        ({"robot_noise_ratio": -1.0}, "robot_noise_ratio"),
        ({"render_mode": "human"}, "render_mode"),
        ({"state_features": "pixels"}, "state_features"),
        ({"goal": "next"}, "goal"),
    ],
)
def test_config_rejects_bad_values_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=f"FrankaKitchenEnvConfig.{field}"):
        FrankaKitchenEnvConfig(**kwargs)


def test_config_accepts_named_comma_and_list_orders():
    assert FrankaKitchenEnvConfig(task_order=["KBLH"]).task_order == list(NAMED_TASK_ORDERS["KBLH"])
    assert FrankaKitchenEnvConfig(task_order=["kettle, microwave"]).task_order == ["kettle", "microwave"]
    assert FrankaKitchenEnvConfig(task_order=["kettle", "light switch"]).task_order == ["kettle", "light switch"]
    with pytest.raises(ValueError, match="unknown subtask"):
        FrankaKitchenOrderedEnv(["kettle", "toaster"])


@pytest.mark.parametrize(
    "arg, order",
    [
        ("MBLS", list(NAMED_TASK_ORDERS["MBLS"])),
        ("[MKSH]", list(NAMED_TASK_ORDERS["MKSH"])),
        ("microwave,light switch", ["microwave", "light switch"]),
        ("[kettle, hinge cabinet]", ["kettle", "hinge cabinet"]),
    ],
)
def test_task_order_parses_from_the_command_line(arg, order):
    assert draccus.parse(FrankaKitchenEnvConfig, args=[f"--task_order={arg}"]).task_order == order


def test_d4rl_start_pose_is_the_demo_start(demos_path):
    env = make_kitchen_env("MKSH", init_state="d4rl", robot_noise_ratio=0.0, object_noise_ratio=0.0)
    obs, _ = env.reset(seed=1)
    np.testing.assert_allclose(env.state, D4RL_INIT_STATE, atol=1e-9)
    np.testing.assert_allclose(obs["agent_pos"], D4RL_INIT_STATE[:9], atol=1e-6)
    starts = load_start_states(demos_path)  # (72, 30)
    assert starts.shape == (72, 30)
    np.testing.assert_allclose(np.median(starts, axis=0), D4RL_INIT_STATE, atol=1e-5)
    default = make_kitchen_env("MKSH")
    default.reset(seed=1)
    assert np.abs(default.state[:9] - D4RL_INIT_STATE[:9]).max() > 0.05  # v1's own pose is elsewhere


def test_dataset_start_states_are_sampled_from_demo_first_frames(demos_path, tiny_dataset):
    starts = load_start_states(demos_path)
    env = FrankaKitchenEnvConfig(
        task_order=["MBLS"], init_state="dataset", init_state_path=str(demos_path), robot_noise_ratio=0.0
    ).make_env()
    picked = set()
    for seed in range(6):
        env.reset(seed=seed)
        match = np.flatnonzero(np.abs(starts - env.state).max(axis=1) < 1e-6)
        assert len(match) >= 1, "start state is not a demo's first frame"
        picked.add(int(match[0]))
    assert len(picked) > 1  # sampled per episode, not one fixed pose
    # A LeRobotDataset root works too: its first frames are the demos' first frames.
    root, episodes = tiny_dataset
    np.testing.assert_allclose(load_start_states(root), np.stack([ep.states[0] for ep in episodes]), atol=1e-6)


def test_batched_envs_seeded_and_scored():
    cfg = FrankaKitchenEnvConfig(task_order=["MKTL"], episode_length=3)
    vec = cfg.create_envs(n_envs=2)["franka_kitchen"][0]
    obs, info = vec.reset(seed=[0, 1])
    assert obs["agent_pos"].shape == (2, 9) and obs["environment_state"].shape == (2, 51)
    assert vec.call("_max_episode_steps") == (3, 3)
    assert vec.call("task") == ("microwave, kettle, top burner, light switch",) * 2
    for _ in range(3):
        obs, reward, terminated, truncated, info = vec.step(np.zeros((2, 9)))
    assert reward.shape == (2,) and truncated.all() and not terminated.any()
    assert info["is_success"].shape == (2,)
    np.testing.assert_array_equal(reward, [0.0, 0.0])  # zero velocity from the start state completes nothing
    np.testing.assert_array_equal(info["score"], [0, 0])
    # Seeded: the same seeds give the same noisy observations, env i of the batch is a single env with seed i,
    # and the two seeds differ (v1's observation noise).
    first = vec.reset(seed=[0, 1])[0]["agent_pos"]
    np.testing.assert_array_equal(vec.reset(seed=[0, 1])[0]["agent_pos"], first)
    single = cfg.make_env()
    np.testing.assert_array_equal(single.reset(seed=1)[0]["agent_pos"], first[1])
    assert not np.array_equal(first[0], first[1])
    single.close()
    vec.close()


@pytest.mark.slow
def test_rgb_array_rendering_headless():
    """Headless rendering works where the tests run (EGL); a render error fails the test."""
    env = make_kitchen_env("MBLS", render_mode="rgb_array", render_width=64, render_height=48)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0
    env.step(np.ones(9))
    assert np.abs(env.render().astype(int) - frame).sum() > 0  # the arm moved
    assert make_kitchen_env("MBLS", render_mode=None).render() is None
    fps = env.metadata["render_fps"]  # a float, and an exact fraction for PyAV's video writer
    assert fps == 12.5 and (fps.numerator, fps.denominator) == (25, 2)
