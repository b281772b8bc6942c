"""Franka Kitchen (gymnasium-robotics FrankaKitchen-v1) as a LeRobot env: `--env.type=franka_kitchen`.

Why a wrapper: v1's own reward counts completions in any order and its observation is a 59-dim vector
with velocities. The project scores the D4RL-style *ordered* prefix (tasks.OrderedProgress) and trains on
the dataset layout of `lerobot_maseil.kitchen.dataset`, so this env emits exactly that layout:

    agent_pos          (9,)  robot joint positions            -> observation.state
                       (48,) with state_features="kinematic": plus end-effector features (kinematics.py)
    environment_state  (51,) object joint positions (21) + goal (30) -> observation.environment_state

(LeRobot's `preprocess_observation` maps `agent_pos` / `environment_state` to OBS_STATE / OBS_ENV_STATE.)
Each step's reward is the increase of the ordered score, so lerobot-eval's `avg_sum_reward` is the mean
kitchen score (0..len(task_order)) and `pc_success` the percentage of episodes that did the whole order.

Rendering: lerobot-eval writes videos of the first 10 episodes (videos/<task>/eval_episode_<i>.mp4, listed
in eval_info.json) unless --eval.recording=true, which records the rollouts as a LeRobotDataset under
<output_dir>/recordings instead and renders nothing: that is LeRobot 0.6's only switch that turns videos
off. The default render_mode="rgb_array" renders 160 x 160 frames offscreen (MUJOCO_GL=egl, OSMesa with
MUJOCO_GL=osmesa), without shadows: ~0.05 s a frame under a software GL, against ~3 ms for an env step, so
a 10-episode evaluation of 280 steps takes ~2.5 min with videos and ~15 s without (the protocol and the
tests pass --eval.recording=true). render_mode=None makes render() return None, and LeRobot's video
threads then fail (AttributeError) on the frames it still collects.
"""

from __future__ import annotations

import os

# Headless rendering only matters when render_mode is set; EGL is MuJoCo's headless backend.
os.environ.setdefault("MUJOCO_GL", "egl")

from dataclasses import dataclass, field  # noqa: E402
from fractions import Fraction  # noqa: E402
from functools import partial  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from lerobot.configs import FeatureType, PolicyFeature  # noqa: E402
from lerobot.envs.configs import EnvConfig  # noqa: E402
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE  # noqa: E402

from lerobot_maseil.kitchen.kinematics import (  # noqa: E402
    check_state_features,
    observation_state,
    state_dim,
)
from lerobot_maseil.kitchen.tasks import (  # noqa: E402
    GOAL_DIM,
    OBJECT_QPOS_DIM,
    ROBOT_QPOS_DIM,
    STATE_DIM,
    OrderedProgress,
    check_goal,
    goal_vector,
    resolve_task_order,
)

ENV_STATE_DIM = OBJECT_QPOS_DIM + GOAL_DIM  # 51
INIT_STATES = ("v1_default", "d4rl", "dataset")
# v1's 59-dim observation: robot qpos [0:9], robot qvel [9:18], object qpos [18:39], object qvel [39:59].
_V1_OBJECT_QPOS = slice(18, 39)

# Median over the 72 shared human demos (kitchen_demos/*.npz) of their first 30-dim state. The demos
# start near, but not at, v1's init_qpos (joint 6 differs by ~0.07 rad), so "d4rl" lets a policy trained
# on them start where they did without needing the data files at eval time.
D4RL_INIT_STATE = np.array(
    [
        1.372190e-01,
        -1.763928e00,
        1.854847e00,
        -2.484829e00,
        2.894551e-01,
        7.873650e-01,
        1.604289e00,
        4.035086e-02,
        3.934734e-02,
        -1.995981e-05,
        -6.412908e-05,
        1.982953e-05,
        -1.570212e-07,
        2.563069e-05,
        -7.495607e-06,
        2.633060e-05,
        1.136194e-05,
        3.923612e-05,
        2.096049e-06,
        -5.229450e-05,
        -1.940287e-03,
        -1.894294e-03,
        2.623567e-03,
        -2.691101e-01,
        3.499698e-01,
        1.619200e00,
        1.000974e00,
        -7.766434e-04,
        1.185984e-03,
        -1.138202e-04,
    ],
    dtype=np.float64,
)  # (30,)


def load_start_states(path: str | Path) -> np.ndarray:
    """First 30-dim state of every episode in `path`, as (N, 30).

    `path` is a D4RL-layout `.npz` (observations + episode_index, like the shared human demos), a directory
    of such files, or a local LeRobotDataset root written by `write_kitchen_dataset` (meta/info.json).
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"init_state_path: {path} does not exist")
    if (path / "meta" / "info.json").exists():
        import pyarrow.parquet as pq

        starts = []
        for file in sorted((path / "data").rglob("*.parquet")):
            table = pq.read_table(file, columns=["frame_index", OBS_STATE, OBS_ENV_STATE]).to_pandas()
            first = table[table["frame_index"] == 0]
            robot = np.stack(first[OBS_STATE].to_numpy())  # (n, 9)
            objects = np.stack(first[OBS_ENV_STATE].to_numpy())[:, :OBJECT_QPOS_DIM]  # (n, 21)
            starts.append(np.concatenate([robot, objects], axis=1))
    else:
        files = sorted(path.glob("*.npz")) if path.is_dir() else [path]
        starts = []
        for file in files:
            with np.load(file) as data:
                episode_index = data["episode_index"]
                first = np.flatnonzero(np.r_[True, episode_index[1:] != episode_index[:-1]])
                starts.append(data["observations"][first, :STATE_DIM])
    if not starts or sum(len(s) for s in starts) == 0:
        raise ValueError(f"init_state_path: no episodes found in {path}")
    return np.concatenate(starts, axis=0).astype(np.float64)


class FrameRate(float):
    """A frame rate that is a float to every reader (JSON, LeRobotDataset's fps) and also an exact fraction:
    PyAV, which writes lerobot-eval's videos, takes a rate's numerator and denominator, and v1's 12.5 Hz has
    neither as a plain float (its writer threads failed with AttributeError)."""

    @property
    def numerator(self) -> int:
        return Fraction(self).limit_denominator(1000).numerator

    @property
    def denominator(self) -> int:
        return Fraction(self).limit_denominator(1000).denominator


class FrankaKitchenOrderedEnv(gym.Env):
    """FrankaKitchen-v1 with the dataset observation layout and the ordered-prefix score as reward.

    info: `is_success` (the whole order done), `score` (ordered prefix so far), `completion_steps` (number
    of env steps taken when each subtask was credited; 0 = already done at the start state).
    Episodes never terminate; they truncate after `episode_length` steps, as in D4RL.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": FrameRate(12.5)}

    def __init__(
        self,
        task_order: tuple[str, ...] | list[str] | str,
        episode_length: int = 280,
        render_mode: str | None = None,
        robot_noise_ratio: float = 0.01,
        object_noise_ratio: float = 0.0005,
        init_state: str = "v1_default",
        start_states: np.ndarray | None = None,
        seed: int | None = None,
        render_width: int = 160,
        render_height: int = 160,
        render_shadows: bool = False,
        state_features: str = "joints",
        goal: str = "order",
    ):
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        self.task_order = resolve_task_order(task_order)
        if init_state not in INIT_STATES:
            raise ValueError(f"init_state: expected one of {INIT_STATES}, got {init_state!r}")
        if init_state == "dataset" and (start_states is None or len(start_states) == 0):
            raise ValueError("init_state='dataset' needs start_states (N, 30); got none")
        check_state_features(state_features)
        check_goal(goal)
        self.state_features = state_features
        self.goal = goal
        self.init_state = init_state
        self.start_states = None if start_states is None else np.asarray(start_states, dtype=np.float64)
        self.render_mode = render_mode
        self._max_episode_steps = episode_length  # read by lerobot-eval's rollout via env.call
        self._env = gym.make(
            "FrankaKitchen-v1",
            tasks_to_complete=list(self.task_order),
            terminate_on_tasks_completed=False,
            remove_task_when_completed=False,
            robot_noise_ratio=robot_noise_ratio,
            object_noise_ratio=object_noise_ratio,
            max_episode_steps=episode_length,
            render_mode=render_mode,
            width=render_width,
            height=render_height,
            disable_env_checker=True,
        )
        self._kitchen = self._env.unwrapped
        self._robot = self._kitchen.robot_env
        if render_mode is not None and not render_shadows:
            # Shadow maps are ~90 % of a frame under a software GL (llvmpipe: 0.55 -> 0.055 s per frame, at any
            # size); lights only change how frames look, never the physics.
            self._kitchen.model.light_castshadow[:] = 0
        self.metadata = {**self.metadata, "render_fps": FrameRate(1.0 / self._robot.dt)}
        self._goal = goal_vector(self.task_order)  # (30,)
        self._progress = OrderedProgress(self.task_order)
        self._t = 0
        self._pending_seed = seed  # used by the first reset that gets no seed of its own
        self.task = ", ".join(self.task_order)  # dataset task string; also what lerobot passes as "task"
        self.task_description = self.task
        self.observation_space = gym.spaces.Dict(
            {
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (state_dim(state_features),), np.float32),
                "environment_state": gym.spaces.Box(-np.inf, np.inf, (ENV_STATE_DIM,), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ROBOT_QPOS_DIM,), np.float32)

    @property
    def state(self) -> np.ndarray:
        """Noise-free 30-dim D4RL state (robot qpos 9 + object qpos 21); what the score is computed on."""
        return self._kitchen.data.qpos[:STATE_DIM].copy()

    def set_state(self, state: np.ndarray) -> dict[str, np.ndarray]:
        """Put the sim at a 30-dim state with zero velocity; returns the observation there.

        Also refreshes v1's last observed robot qpos, which its velocity controller integrates from.
        """
        return self._observation(self._put_state(state))

    def _put_state(self, state: np.ndarray) -> dict:
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (STATE_DIM,):
            raise ValueError(f"state: expected shape ({STATE_DIM},), got {state.shape}")
        qpos = self._kitchen.data.qpos.copy()
        qpos[:STATE_DIM] = state
        self._robot.set_state(qpos, np.zeros_like(self._kitchen.data.qvel))  # sets qpos/qvel + mj_forward
        return self._kitchen._get_obs(self._robot._get_obs())

    def _observation(self, v1_obs: dict) -> dict[str, np.ndarray]:
        obs = v1_obs["observation"]  # (59,), with v1's observation noise
        observed = np.concatenate([obs[:ROBOT_QPOS_DIM], obs[_V1_OBJECT_QPOS]])  # (30,): what the policy sees
        if self.goal == "order":
            goal = self._goal
        else:  # diagnostic: the goal of the first subtask the ordered progress has not credited yet
            goal = goal_vector([self.task_order[min(self._progress.score, len(self.task_order) - 1)]])
        return {
            # kinematic features from the observed (noisy) joints, as a real robot would compute them
            "agent_pos": observation_state(observed, self.state_features),
            "environment_state": np.concatenate([observed[ROBOT_QPOS_DIM:], goal]).astype(np.float32),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """v1 reset, then the configured start state; `options={"state": (30,)}` overrides it."""
        if seed is None:
            seed, self._pending_seed = self._pending_seed, None
        super().reset(seed=seed)
        v1_obs, _ = self._env.reset(seed=seed)
        if options and options.get("state") is not None:  # explicit start, e.g. a demo's first frame
            v1_obs = self._put_state(options["state"])
        elif self.init_state == "d4rl":
            v1_obs = self._put_state(D4RL_INIT_STATE)
        elif self.init_state == "dataset":
            v1_obs = self._put_state(self.start_states[self.np_random.integers(len(self.start_states))])
        self._progress.reset()
        self._progress.update(self.state)  # a start state can already satisfy subtasks; no reward for it
        self._t = 0
        return self._observation(v1_obs), self._info()

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ROBOT_QPOS_DIM,):
            raise ValueError(f"action: expected shape ({ROBOT_QPOS_DIM},), got {action.shape}")
        v1_obs, _, _, _, _ = self._env.step(action)
        before = self._progress.score
        self._progress.update(self.state)
        self._t += 1
        reward = float(self._progress.score - before)
        truncated = self._t >= self._max_episode_steps
        return self._observation(v1_obs), reward, False, truncated, self._info()

    def _info(self) -> dict:
        return {
            "is_success": self._progress.is_success,
            "score": self._progress.score,
            "completion_steps": list(self._progress.completion_steps),
        }

    def render(self):
        """RGB frame when render_mode='rgb_array' (needs a working EGL/OSMesa); None otherwise."""
        if self.render_mode is None:
            return None
        return self._env.render()

    def close(self):
        self._env.close()


@EnvConfig.register_subclass("franka_kitchen")
@dataclass
class FrankaKitchenEnvConfig(EnvConfig):
    """`--env.type=franka_kitchen`: ordered Franka Kitchen task, scored by the ordered-prefix score.

    task_order: a named order (`--env.task_order=MBLS`), comma-separated subtask names
    (`--env.task_order='microwave,light switch'`) or a list (`--env.task_order='[microwave, kettle]'`). robot/object_noise_ratio: v1's uniform observation
    noise (v1's reset itself is deterministic). init_state: "v1_default" (v1's init_qpos), "d4rl" (the human
    demos' median start pose), or "dataset" (a start state drawn per episode from `init_state_path`).
    """

    task: str | None = "FrankaKitchen-v1"
    task_order: list[str] | str = field(default_factory=lambda: ["MKSH"])
    fps: float = 12.5  # v1 control rate: frame_skip 40 x timestep 0.002 s = 0.08 s
    episode_length: int = 280
    # "rgb_array" renders offscreen (MUJOCO_GL=egl), so that lerobot-eval's videos of the first 10 episodes
    # exist and play. Under a software GL (llvmpipe) a 160 x 160 frame without shadows takes ~0.05 s against
    # ~3 ms for an env step: evaluations that need no videos pass --eval.recording=true (see module docs).
    render_mode: str | None = "rgb_array"
    render_width: int = 160
    render_height: int = 160
    render_shadows: bool = False  # shadow maps cost ~10x a frame under a software GL
    # observation.state: "joints" (robot qpos) or "kinematic" (plus end-effector features, kinematics.py); must
    # match the training dataset's. goal: "order", or the DIAGNOSTIC "current_subtask" (tasks.GOALS).
    state_features: str = "joints"
    goal: str = "order"
    robot_noise_ratio: float = 0.01
    object_noise_ratio: float = 0.0005
    init_state: str = "v1_default"
    init_state_path: str | None = None
    # Seed of env i's first unseeded reset is seed + i. lerobot-eval seeds every rollout itself (--seed),
    # which takes precedence; this matters for scripts that reset without a seed.
    seed: int | None = None
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ROBOT_QPOS_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(ROBOT_QPOS_DIM,)),
            "environment_state": PolicyFeature(type=FeatureType.ENV, shape=(ENV_STATE_DIM,)),
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            "environment_state": OBS_ENV_STATE,
        }
    )

    def __post_init__(self):
        order = [self.task_order] if isinstance(self.task_order, str) else list(self.task_order)
        try:
            resolved = resolve_task_order(order[0] if len(order) == 1 else order)
        except ValueError as err:
            raise ValueError(f"FrankaKitchenEnvConfig.task_order: {err}") from err
        self.task_order = list(resolved)
        if self.episode_length < 1:
            raise ValueError(f"FrankaKitchenEnvConfig.episode_length: must be >= 1, got {self.episode_length}")
        if self.render_mode not in (None, "rgb_array"):
            raise ValueError(
                f"FrankaKitchenEnvConfig.render_mode: expected None or 'rgb_array', got {self.render_mode!r}"
            )
        if self.init_state not in INIT_STATES:
            raise ValueError(
                f"FrankaKitchenEnvConfig.init_state: expected one of {INIT_STATES}, got {self.init_state!r}"
            )
        if (self.init_state == "dataset") != (self.init_state_path is not None):
            raise ValueError(
                "FrankaKitchenEnvConfig.init_state_path: give it exactly when init_state='dataset' "
                f"(init_state={self.init_state!r}, init_state_path={self.init_state_path!r})"
            )
        for name, check in (("state_features", check_state_features), ("goal", check_goal)):
            try:
                check(getattr(self, name))
            except ValueError as err:
                raise ValueError(f"FrankaKitchenEnvConfig.{err}") from err
        self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(state_dim(self.state_features),))
        for name in ("robot_noise_ratio", "object_noise_ratio"):
            if getattr(self, name) < 0:
                raise ValueError(f"FrankaKitchenEnvConfig.{name}: must be >= 0, got {getattr(self, name)}")

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task_order": tuple(self.task_order),
            "episode_length": self.episode_length,
            "render_mode": self.render_mode,
            "robot_noise_ratio": self.robot_noise_ratio,
            "object_noise_ratio": self.object_noise_ratio,
            "init_state": self.init_state,
            "render_width": self.render_width,
            "render_height": self.render_height,
            "render_shadows": self.render_shadows,
            "state_features": self.state_features,
            "goal": self.goal,
        }

    def make_env(self, index: int = 0) -> FrankaKitchenOrderedEnv:
        """One (unbatched) env from this config; `index` offsets the seed within a batch."""
        start_states = load_start_states(self.init_state_path) if self.init_state == "dataset" else None
        seed = None if self.seed is None else self.seed + index
        return FrankaKitchenOrderedEnv(**self.gym_kwargs, start_states=start_states, seed=seed)

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """{"franka_kitchen": {0: VectorEnv}}: our env is built directly, not looked up in gym's registry."""
        if n_envs < 1:
            raise ValueError(f"n_envs: must be >= 1, got {n_envs}")
        env_fns = [partial(self.make_env, i) for i in range(n_envs)]
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv(
                env_fns, context="forkserver", autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
            )
        else:
            vec = gym.vector.SyncVectorEnv(env_fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        return {self.type: {0: vec}}


def make_kitchen_env(task_order, **kwargs) -> FrankaKitchenOrderedEnv:
    """A single env for scripts and tests: `make_kitchen_env("MBLS", init_state="d4rl")`."""
    return FrankaKitchenEnvConfig(
        task_order=[task_order] if isinstance(task_order, str) else list(task_order), **kwargs
    ).make_env()
