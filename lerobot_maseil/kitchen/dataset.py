"""Kitchen demonstrations as local LeRobotDataset v3: one schema for human and scripted data.

Per frame (no images or videos, so ACT / diffusion train on it unchanged):

    observation.state              (9,)  float32  robot joint positions
    observation.environment_state  (51,) float32  object joint positions (21) + goal (30, from task_order)
    action                         (9,)  float32  joint-velocity command in [-1, 1]
    subtask_index                  ()    int64    SUBTASKS id being executed (tasks.subtask_labels)
    subtask_boundary               ()    bool     True at the frame a subtask is credited complete
    task / task_index                             the order as "microwave, kettle, ..." (one task per order)

This is also the observation layout of `FrankaKitchenOrderedEnv`, so a policy trained here evaluates there.
Frame rate is v1's control rate, 12.5 Hz (frame_skip 40 x 0.002 s). Language annotations (LeRobot 0.6's
`language_persistent` "subtask" rows) are not written: LeRobot fills those columns with its annotation
pipeline after recording and drops them at record time.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from tqdm import tqdm

from lerobot_maseil.dataset_checks import check_finite
from lerobot_maseil.ground_truth import SUBTASK_BOUNDARY, SUBTASK_INDEX
from lerobot_maseil.io_utils import claim_output_dir, replaced_directory
from lerobot_maseil.kitchen.kinematics import check_state_features, observation_state, state_feature_names
from lerobot_maseil.kitchen.tasks import (
    OBJECT_QPOS_DIM,
    ROBOT_QPOS_DIM,
    STATE_DIM,
    SUBTASKS,
    KitchenEpisode,
    check_goal,
    goal_vector,
    resolve_task_order,
    subtask_labels,
)
from lerobot_maseil.recording import without_the_empty_image_pass

KITCHEN_FPS = 12.5  # v1: frame_skip 40 x timestep 0.002 s = 0.08 s per step
DEMOS_ENV_VAR = "MASEIL_KITCHEN_DEMOS"
OUTPUT_KIND = "kitchen dataset"  # the marker write_kitchen_dataset leaves in (and asks of) its root

ROBOT_JOINT_NAMES = [f"panda0_joint{i}" for i in range(1, 8)] + ["r_gripper_finger_joint", "l_gripper_finger_joint"]
OBJECT_JOINT_NAMES = [
    "knob_Joint_1",
    "bottom_right_burner",
    "knob_Joint_2",
    "bottom_left_burner",
    "knob_Joint_3",
    "top_right_burner",
    "knob_Joint_4",
    "top_left_burner",
    "light_switch",
    "light_joint",
    "slide_cabinet",
    "left_hinge_cabinet",
    "right_hinge_cabinet",
    "microwave",
    "kettle_x",
    "kettle_y",
    "kettle_z",
    "kettle_qw",
    "kettle_qx",
    "kettle_qy",
    "kettle_qz",
]
assert len(OBJECT_JOINT_NAMES) == OBJECT_QPOS_DIM


def kitchen_features(state_features: str = "joints") -> dict[str, dict]:
    """The dataset's features; `state_features="kinematic"` adds the end-effector features to
    observation.state (kinematics.py)."""
    state_names = state_feature_names(state_features, ROBOT_JOINT_NAMES)
    return {
        OBS_STATE: {"dtype": "float32", "shape": (len(state_names),), "names": state_names},
        OBS_ENV_STATE: {
            "dtype": "float32",
            "shape": (OBJECT_QPOS_DIM + STATE_DIM,),
            "names": OBJECT_JOINT_NAMES + [f"goal.{n}" for n in ROBOT_JOINT_NAMES + OBJECT_JOINT_NAMES],
        },
        ACTION: {"dtype": "float32", "shape": (ROBOT_QPOS_DIM,), "names": ROBOT_JOINT_NAMES},
        SUBTASK_INDEX: {"dtype": "int64", "shape": (1,), "names": None},
        SUBTASK_BOUNDARY: {"dtype": "bool", "shape": (1,), "names": None},
    }


KITCHEN_FEATURES: dict[str, dict] = kitchen_features()


def task_string(task_order: Sequence[str]) -> str:
    """The dataset task (and env `task`) of an order: its subtask names joined by ', '."""
    return ", ".join(resolve_task_order(task_order))


def default_demos_path() -> Path:
    """$MASEIL_KITCHEN_DEMOS, else ../shared/data/kitchen_demos next to the repository (CI's layout)."""
    if os.environ.get(DEMOS_ENV_VAR):
        return Path(os.environ[DEMOS_ENV_VAR])
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "kitchen_demos"


def load_human_demos(path: str | Path | None = None, orders: Sequence[str] | None = None) -> list[KitchenEpisode]:
    """The shared human demos (D4RL 60-dim npz files) as KitchenEpisodes, grouped by file.

    The goal half of the stored observations is dropped: it is rebuilt from `task_order` when writing,
    because the KBLH file stores D4RL kitchen-mixed's goal, which does not match its demos.
    `orders`: keep only these task orders (named, e.g. "MBLS", or comma-separated names).
    """
    path = Path(path) if path is not None else default_demos_path()
    files = sorted(path.glob("*.npz")) if path.is_dir() else []
    if not files:
        raise FileNotFoundError(
            f"no kitchen demo .npz files at {path}; set {DEMOS_ENV_VAR} or pass path= "
            "(the shared demos live in shared/data/kitchen_demos next to the repository)"
        )
    wanted = None if orders is None else {resolve_task_order(o) for o in orders}
    episodes = []
    for file in files:
        try:
            order, states, actions = _read_demo_file(file)
        except (zipfile.BadZipFile, EOFError) as e:
            raise ValueError(f"demo file {file}: not a readable .npz archive, truncated or corrupt ({e})") from e
        except (OSError, ValueError, KeyError) as e:
            raise ValueError(f"demo file {file}: {e}") from e
        if wanted is not None and order not in wanted:
            continue
        episodes += [KitchenEpisode(s, a, order, "human") for s, a in zip(states, actions, strict=True)]
    if wanted is not None and not episodes:
        raise ValueError(f"orders: none of {sorted(wanted)} found in {path}")
    return episodes


DEMO_ARRAYS = ("observations", "actions", "episode_index", "task_order")


def _read_demo_file(file: Path) -> tuple[tuple[str, ...], list[np.ndarray], list[np.ndarray]]:
    """(task order, per-episode states (T, 30), per-episode actions (T, 9)) of one D4RL-layout npz, with
    errors that say which array or episode is wrong (the caller adds the file)."""
    with np.load(file) as data:
        missing = [k for k in DEMO_ARRAYS if k not in data.files]
        if missing:
            raise ValueError(f"missing arrays {missing} (a kitchen demo file holds {list(DEMO_ARRAYS)})")
        try:
            arrays = {k: data[k] for k in DEMO_ARRAYS}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise ValueError(
                f"cannot read its arrays, the file is truncated or corrupt ({type(e).__name__}: {e})"
            ) from e
    order = resolve_task_order([str(name) for name in arrays["task_order"]])
    observations, actions, episode_index = arrays["observations"], arrays["actions"], arrays["episode_index"]
    if observations.ndim != 2 or observations.shape[1] < STATE_DIM:
        raise ValueError(f"observations: expected (N, >= {STATE_DIM}), got {observations.shape}")
    if actions.ndim != 2 or actions.shape[1] != ROBOT_QPOS_DIM:
        raise ValueError(f"actions: expected (N, {ROBOT_QPOS_DIM}), got {actions.shape}")
    if not len(observations) == len(actions) == len(episode_index):
        raise ValueError(
            f"observations, actions and episode_index have {len(observations)}, {len(actions)} and "
            f"{len(episode_index)} rows; they must have one per frame"
        )
    cuts = np.flatnonzero(episode_index[1:] != episode_index[:-1]) + 1
    starts = np.r_[0, cuts]
    frame_index = np.arange(len(episode_index)) - np.repeat(starts, np.diff(np.r_[starts, len(episode_index)]))
    state = observations[:, :STATE_DIM].astype(np.float32)
    check_finite({"observations": state, "actions": actions}, episode_index, frame_index, "")
    return order, np.split(state, cuts), np.split(actions.astype(np.float32), cuts)


def episode_frames(
    episode: KitchenEpisode, state_features: str = "joints", goal: str = "order"
) -> dict[str, np.ndarray]:
    """Column arrays of one episode in the dataset schema, (T, ...) each.

    goal: "order" (the order's goal, what every method sees) or "current_subtask" (DIAGNOSTIC, ground truth:
    each frame's goal is that of the subtask being worked on, from the labels; for ladder rows that are told
    the true subtask, never for the method)."""
    check_goal(goal)
    T = episode.states.shape[0]
    subtask_index, boundary = subtask_labels(episode.states, episode.task_order)
    if goal == "order":
        goal_frames = np.broadcast_to(goal_vector(episode.task_order), (T, STATE_DIM))
    else:
        goal_frames = np.stack([goal_vector([SUBTASKS[i]]) for i in subtask_index])
    return {
        OBS_STATE: observation_state(episode.states, state_features),  # (T, 9) or (T, 9 + 39)
        OBS_ENV_STATE: np.concatenate([episode.states[:, ROBOT_QPOS_DIM:], goal_frames], axis=1).astype(np.float32),
        ACTION: episode.actions.astype(np.float32),  # (T, 9)
        SUBTASK_INDEX: subtask_index,  # (T,)
        SUBTASK_BOUNDARY: boundary,  # (T,)
    }


def write_kitchen_dataset(
    episodes: Sequence[KitchenEpisode],
    root: str | Path,
    repo_id: str,
    *,
    overwrite: bool = False,
    fps: float = KITCHEN_FPS,
    progress: bool = True,
    inputs: dict[str, str | Path | None] | None = None,
    flag: str = "root",
    state_features: str = "joints",
    goal: str = "order",
) -> Path:
    """Write `episodes` (human or scripted, any mix of orders) as a local LeRobotDataset v3 at `root`.

    Written into a temporary sibling directory and renamed into place at the end, so `root` is either
    absent or complete. Refuses an existing `root` unless `overwrite=True`, and even then one that is not a
    kitchen dataset written here, or that overlaps one of `inputs` ({flag: path}, e.g. the source demos; `flag`
    names `root` in the messages), see `io_utils.claim_output_dir`. Nothing is pushed to the hub.
    Read it back with `LeRobotDataset(repo_id, root=root)`. Returns `root`. `state_features` and `goal`: see
    `kitchen_features` and `episode_frames` ("current_subtask" is a ground-truth diagnostic).
    """
    root = Path(root)
    if not episodes:
        raise ValueError("episodes: expected at least one KitchenEpisode, got none")
    bad = [i for i, ep in enumerate(episodes) if not isinstance(ep, KitchenEpisode)]
    if bad:
        raise ValueError(f"episodes: items {bad[:5]} are not KitchenEpisode")
    check_state_features(state_features)
    check_goal(goal)
    claim_output_dir(root, OUTPUT_KIND, overwrite=overwrite, inputs=inputs, flag=flag)
    with replaced_directory(root, OUTPUT_KIND) as tmp, without_the_empty_image_pass():
        dataset = LeRobotDataset.create(
            repo_id=repo_id,
            fps=fps,
            features=kitchen_features(state_features),
            root=tmp,
            robot_type="franka_kitchen",
            use_videos=False,
        )
        for index, episode in enumerate(
            tqdm(episodes, desc=f"writing {root.name}", unit="episode", disable=not progress)
        ):
            frames = episode_frames(episode, state_features, goal)
            T = len(episode.actions)
            dataset.save_episode(
                episode_data={
                    "size": T,
                    "task": [task_string(episode.task_order)] * T,
                    "episode_index": index,
                    "index": None,  # both filled in by save_episode
                    "task_index": None,
                    "frame_index": np.arange(T),
                    "timestamp": (np.arange(T) / fps).astype(np.float32),
                    **frames,
                }
            )
        dataset.finalize()
    return root


def read_kitchen_episodes(root: str | Path) -> list[KitchenEpisode]:
    """The episodes of a kitchen dataset written by `write_kitchen_dataset` (any `state_features` / `goal`),
    back as KitchenEpisodes: the 30-dim state is the stored robot joints + object joints, which is all that
    was written from, so `write_kitchen_dataset(read_kitchen_episodes(a), b, ...)` rewrites the same
    episodes in another layout without recording them again."""
    import pyarrow.parquet as pq

    from lerobot_maseil.dataset_checks import EPISODE_INDEX, FRAME_INDEX, read_columns

    root = Path(root)
    columns = read_columns(root, [OBS_STATE, OBS_ENV_STATE, ACTION, "task_index"])
    tasks = pq.read_table(root / "meta" / "tasks.parquet").to_pandas()
    task_of = dict(zip(tasks["task_index"], tasks.index, strict=True))
    states = np.concatenate(
        [columns[OBS_STATE][:, :ROBOT_QPOS_DIM], columns[OBS_ENV_STATE][:, :OBJECT_QPOS_DIM]], axis=1
    ).astype(np.float32)
    episodes = []
    for index in dict.fromkeys(columns[EPISODE_INDEX].tolist()):
        rows = np.flatnonzero(columns[EPISODE_INDEX] == index)
        rows = rows[np.argsort(columns[FRAME_INDEX][rows])]
        order = resolve_task_order(task_of[int(columns["task_index"][rows[0]])])
        episodes.append(KitchenEpisode(states[rows], columns[ACTION][rows], order, "dataset"))
    return episodes


def select_orders(episodes: Sequence[KitchenEpisode], orders: Sequence[str]) -> list[KitchenEpisode]:
    """Episodes whose task order is one of `orders` (named or comma-separated), in their given order."""
    wanted = {resolve_task_order(o) for o in orders}
    return [ep for ep in episodes if ep.task_order in wanted]


def holdout_split(
    episodes: Sequence[KitchenEpisode], k: int, seed: int = 0
) -> tuple[list[KitchenEpisode], list[KitchenEpisode]]:
    """(train, held_out): k episodes per task order held out for few-shot evaluation.

    Deterministic in `seed`; both lists keep the input's episode order. An order with no more than k
    episodes is an error, since it would leave nothing to train on.
    """
    if k < 0:
        raise ValueError(f"k: must be >= 0, got {k}")
    rng = np.random.default_rng(seed)
    held: set[int] = set()
    for order in dict.fromkeys(ep.task_order for ep in episodes):
        members = [i for i, ep in enumerate(episodes) if ep.task_order == order]
        if len(members) <= k:
            raise ValueError(f"k: order {list(order)} has {len(members)} episodes, cannot hold out {k}")
        held.update(np.asarray(members)[rng.permutation(len(members))[:k]].tolist())
    train = [ep for i, ep in enumerate(episodes) if i not in held]
    return train, [ep for i, ep in enumerate(episodes) if i in held]
