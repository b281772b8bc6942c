"""Franka Kitchen subtasks: names, where each object sits in the state, its goal, and the D4RL completion rule.

The single source of truth for every kitchen module (env wrapper, dataset converter, scripted expert,
evaluation). Indices are into the 30-dim D4RL state = robot joint positions (9) + object joint
positions (21), which is also the layout of MuJoCo's `qpos` in gymnasium-robotics FrankaKitchen-v1
(robot qpos at v1 observation[0:9], object qpos at v1 observation[18:39]).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# The 7 subtasks in a fixed order: a subtask's index in this tuple is its id in every dataset column.
SUBTASKS: tuple[str, ...] = (
    "microwave",
    "kettle",
    "bottom burner",
    "top burner",
    "light switch",
    "slide cabinet",
    "hinge cabinet",
)

# Object joints of each subtask, as indices into the 30-dim D4RL state (robot 0:9, objects 9:30).
SUBTASK_STATE_INDICES: dict[str, tuple[int, ...]] = {
    "bottom burner": (11, 12),
    "top burner": (15, 16),
    "light switch": (17, 18),
    "slide cabinet": (19,),
    "hinge cabinet": (20, 21),
    "microwave": (22,),
    "kettle": (23, 24, 25, 26, 27, 28, 29),
}

# Goal joint values of each subtask (D4RL / gymnasium-robotics OBS_ELEMENT_GOALS).
SUBTASK_GOALS: dict[str, tuple[float, ...]] = {
    "bottom burner": (-0.88, -0.01),
    "top burner": (-0.92, -0.01),
    "light switch": (-0.69, -0.05),
    "slide cabinet": (0.37,),
    "hinge cabinet": (0.0, 1.45),
    "microwave": (-0.75,),
    "kettle": (-0.23, 0.75, 1.62, 0.99, 0.0, 0.0, -0.06),
}

# D4RL completion rule: a subtask is done when its joints are within this L2 distance of the goal.
COMPLETION_THRESHOLD = 0.3

ROBOT_QPOS_DIM = 9
OBJECT_QPOS_DIM = 21
STATE_DIM = ROBOT_QPOS_DIM + OBJECT_QPOS_DIM  # 30
GOAL_DIM = STATE_DIM  # the goal uses the state's layout, zeros outside the task's objects

# The four task orders of the shared human demos, and the paper's three evaluation orders.
NAMED_TASK_ORDERS: dict[str, tuple[str, ...]] = {
    "MBLS": ("microwave", "bottom burner", "light switch", "slide cabinet"),
    "MKSH": ("microwave", "kettle", "slide cabinet", "hinge cabinet"),
    "MKTL": ("microwave", "kettle", "top burner", "light switch"),
    "KBLH": ("kettle", "bottom burner", "light switch", "hinge cabinet"),
}
PAPER_EVAL_ORDERS: tuple[str, ...] = ("MBLS", "MKSH", "MKTL")


def validate_task_order(task_order: Sequence[str]) -> tuple[str, ...]:
    """Return `task_order` as a tuple, raising ValueError for an empty order, unknown names or repeats."""
    order = tuple(task_order)
    if not order:
        raise ValueError("task_order: expected at least one subtask, got an empty list")
    unknown = [name for name in order if name not in SUBTASK_GOALS]
    if unknown:
        raise ValueError(f"task_order: unknown subtask(s) {unknown}; known subtasks are {list(SUBTASKS)}")
    if len(set(order)) != len(order):
        raise ValueError(f"task_order: each subtask may appear once, got {list(order)}")
    return order


def resolve_task_order(name_or_order: str | Sequence[str]) -> tuple[str, ...]:
    """A named order ('MBLS') or a comma-separated / explicit list of subtask names, validated."""
    if isinstance(name_or_order, str):
        if name_or_order in NAMED_TASK_ORDERS:
            return NAMED_TASK_ORDERS[name_or_order]
        return validate_task_order([part.strip() for part in name_or_order.split(",") if part.strip()])
    return validate_task_order(name_or_order)


def parse_task_orders(spec: str) -> list[tuple[str, ...]]:
    """'MBLS,MKSH' (named orders) or 'microwave,kettle;light switch,slide cabinet' (explicit, ';'-separated)."""
    tokens = [t.strip() for t in spec.split(",") if t.strip()]
    if tokens and all(t in NAMED_TASK_ORDERS for t in tokens):
        return [NAMED_TASK_ORDERS[t] for t in tokens]
    orders = [resolve_task_order(part) for part in spec.split(";") if part.strip()]
    if not orders:
        raise ValueError(f"--task-orders: no task order in {spec!r}")
    return orders


def goal_vector(task_order: Sequence[str]) -> np.ndarray:
    """The 30-dim goal of a task order: each subtask's goal values at its object indices, zeros elsewhere."""
    goal = np.zeros(GOAL_DIM, dtype=np.float32)
    for name in validate_task_order(task_order):
        goal[list(SUBTASK_STATE_INDICES[name])] = SUBTASK_GOALS[name]
    return goal


# What the goal part of observation.environment_state holds. "order": the task order's goal (what every method
# sees). "current_subtask": DIAGNOSTIC ground truth, the goal of the one subtask being worked on (the labels
# in a dataset, the env's ordered progress in a rollout): a policy given it is told the true subtask and is
# switched the moment the env credits it, the "skill library alone" row of the ladder, never the method.
GOALS = ("order", "current_subtask")


def check_goal(goal: str) -> None:
    if goal not in GOALS:
        raise ValueError(f"goal: expected one of {GOALS}, got {goal!r}")


def subtask_distance(state: np.ndarray, name: str) -> np.ndarray:
    """L2 distance of the subtask's object joints to their goal; `state` is (..., 30), result (...)."""
    state = np.asarray(state)
    if state.shape[-1] != STATE_DIM:
        raise ValueError(f"state: expected last dimension {STATE_DIM} (robot 9 + objects 21), got {state.shape}")
    joints = state[..., list(SUBTASK_STATE_INDICES[name])]
    return np.linalg.norm(joints - np.asarray(SUBTASK_GOALS[name]), axis=-1)


def subtask_completed(state: np.ndarray, name: str) -> np.ndarray:
    """D4RL rule: True where the subtask's object joints are within COMPLETION_THRESHOLD of the goal."""
    return subtask_distance(state, name) < COMPLETION_THRESHOLD


class OrderedProgress:
    """Online ordered-prefix score of a task order (the kitchen score, max len(order)).

    Subtask i is credited at the first step after subtask i-1 was credited where it is complete. A subtask
    that is already complete when its predecessor is credited (done out of order and left done) is not
    credited until it is undone and done again: out-of-order completion scores less.
    """

    def __init__(self, task_order: Sequence[str]):
        self.task_order = validate_task_order(task_order)
        self.reset()

    def reset(self) -> None:
        self.score = 0
        self.completion_steps: list[int] = []
        self._step = 0
        self._armed = True  # the next subtask was incomplete at (or after) its predecessor's credit

    def update(self, state: np.ndarray) -> int:
        """Advance with the 30-dim state after one env step; returns the score so far."""
        while self.score < len(self.task_order):
            done = bool(subtask_completed(state, self.task_order[self.score]))
            if not done:
                self._armed = True
                break
            if not self._armed:
                break
            self.score += 1
            self.completion_steps.append(self._step)
            # The subtask after it must be seen incomplete from here on before it can count.
            self._armed = False
        self._step += 1
        return self.score

    @property
    def is_success(self) -> bool:
        return self.score == len(self.task_order)


def ordered_score(states: np.ndarray, task_order: Sequence[str]) -> tuple[int, list[int]]:
    """Score of a whole (T, 30) state trajectory: (ordered-prefix score, step at which each was credited)."""
    states = np.asarray(states)
    if states.ndim != 2 or states.shape[1] != STATE_DIM:
        raise ValueError(f"states: expected shape (T, {STATE_DIM}), got {states.shape}")
    progress = OrderedProgress(task_order)
    for state in states:
        progress.update(state)
    return progress.score, list(progress.completion_steps)


@dataclass(frozen=True)
class KitchenEpisode:
    """One demonstration in the D4RL layout, whatever its source (human teleop or the scripted expert).

    states[t] is the 30-dim state (robot qpos 9 + object qpos 21) observed before actions[t] was applied.
    The goal is not stored: it follows from `task_order` (`goal_vector`).
    """

    states: np.ndarray  # (T, 30) float32
    actions: np.ndarray  # (T, 9) float32, joint-velocity commands in [-1, 1]
    task_order: tuple[str, ...]
    source: str  # "human", "scripted", or "dataset" (read back by dataset.read_kitchen_episodes)

    def __post_init__(self):
        if self.states.ndim != 2 or self.states.shape[1] != STATE_DIM:
            raise ValueError(f"states: expected shape (T, {STATE_DIM}), got {self.states.shape}")
        if self.actions.shape != (self.states.shape[0], ROBOT_QPOS_DIM):
            raise ValueError(
                f"actions: expected shape ({self.states.shape[0]}, {ROBOT_QPOS_DIM}), got {self.actions.shape}"
            )
        if self.states.shape[0] < 2:
            raise ValueError(f"episode too short: {self.states.shape[0]} steps, need at least 2")
        if not (np.isfinite(self.states).all() and np.isfinite(self.actions).all()):
            raise ValueError("states/actions: contain NaN or inf")
        object.__setattr__(self, "task_order", validate_task_order(self.task_order))


def subtask_labels(states: np.ndarray, task_order: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth per-frame skill labels of a (T, 30) trajectory, from `ordered_score`'s credit steps.

    Returns (subtask_index (T,) int64, subtask_boundary (T,) bool). subtask_index[t] is the SUBTASKS id of
    the subtask the robot is working on at frame t: the first not-yet-credited subtask of the order, where
    a subtask credited at frame c counts as done from frame c on (states[c] already shows it complete, so
    actions[c] already serve the next one). Frames after the last credit keep the last subtask of the order
    (after full success the robot is holding the final state; after a failure it is still attempting the
    next subtask, which is then the uncredited one). subtask_boundary[c] is True at each credit frame c.
    """
    order = validate_task_order(task_order)
    states = np.asarray(states)
    _, completion_steps = ordered_score(states, order)
    steps = np.asarray(completion_steps, dtype=np.int64)
    n_done = np.searchsorted(steps, np.arange(states.shape[0]), side="right")  # credits at frames <= t
    order_ids = np.asarray([SUBTASKS.index(name) for name in order], dtype=np.int64)
    subtask_index = order_ids[np.minimum(n_done, len(order) - 1)]
    boundary = np.zeros(states.shape[0], dtype=bool)
    boundary[steps] = True
    return subtask_index, boundary
