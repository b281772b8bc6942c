"""Scripted PushT demonstrations (pusht/expert.py) as a local LeRobotDataset v3, in the layout of LeRobot's
`--env.type=pusht --env.obs_type=environment_state_agent_pos`, so that a policy trained on it evaluates there:

    observation.state              (2,)   float32  the pusher's position (pixels)
    observation.environment_state  (16,)  float32  the T's 8 keypoints (x, y), the env's `environment_state`
    action                         (2,)   float32  the pusher's target position (pixels)
    subtask_index / subtask_boundary               the expert's skill (0 approach, 1 push), diagnostics only

    lerobot-maseil-pusht-record --out outputs/pusht_demos --episodes 50   (lerobot_maseil.tools.pusht_record)

Rollouts start from the env's own random reset (seed = first seed + rollout index); only those whose final
coverage reaches `min_coverage` are written, so the demos are the expert at its best, as the kitchen's
recorder keeps successful episodes only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from tqdm import tqdm

from lerobot_maseil.ground_truth import SUBTASK_BOUNDARY, SUBTASK_INDEX
from lerobot_maseil.pusht.expert import ExpertSettings, expert_actions
from lerobot_maseil.recording import write_episodes

OUTPUT_KIND = "PushT expert dataset"
TASK = "Push the T-shaped block onto the T-shaped target."
FPS = 10  # the env's control rate (LeRobot's PushtEnv fps)
EPISODE_LENGTH = 300  # LeRobot's PushtEnv episode_length
OBS_TYPE = "environment_state_agent_pos"


def pusht_features() -> dict[str, dict]:
    keypoints = [f"keypoint{k}_{axis}" for k in range(8) for axis in "xy"]
    return {
        OBS_STATE: {"dtype": "float32", "shape": (2,), "names": ["agent_x", "agent_y"]},
        OBS_ENV_STATE: {"dtype": "float32", "shape": (16,), "names": keypoints},
        ACTION: {"dtype": "float32", "shape": (2,), "names": ["target_x", "target_y"]},
        SUBTASK_INDEX: {"dtype": "int64", "shape": (1,), "names": None},
        SUBTASK_BOUNDARY: {"dtype": "bool", "shape": (1,), "names": None},
    }


def make_pusht_env():
    import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
    import gymnasium as gym

    return gym.make("gym_pusht/PushT-v0", obs_type=OBS_TYPE, max_episode_steps=EPISODE_LENGTH)


def rollout(
    env, seed: int, settings: ExpertSettings = ExpertSettings(), max_steps: int = EPISODE_LENGTH
) -> tuple[dict, dict]:
    """One expert episode from the env's reset with `seed`: its frames, and what the env reported after each
    step (`coverage` (T,), `is_success` (T,)); both empty when the expert finds no push worth making."""
    obs, _ = env.reset(seed=seed)
    states, objects, actions, skills, coverage, success = [], [], [], [], [], []
    for action, skill, info in expert_actions(env.unwrapped, settings, max_steps):
        states.append(obs["agent_pos"])
        objects.append(obs["environment_state"])
        actions.append(action)
        skills.append(skill)
        obs = env.unwrapped.get_obs()
        coverage.append(float(info["coverage"]))
        success.append(bool(info["is_success"]))
    frames = {
        OBS_STATE: np.asarray(states, np.float32).reshape(-1, 2),
        OBS_ENV_STATE: np.asarray(objects, np.float32).reshape(-1, 16),
        ACTION: np.asarray(actions, np.float32).reshape(-1, 2),
        SUBTASK_INDEX: np.asarray(skills, np.int64),
    }
    return frames, {"coverage": np.asarray(coverage), "is_success": np.asarray(success, bool)}


def record(
    out: str | Path,
    episodes: int,
    *,
    seed: int = 0,
    min_coverage: float = 0.8,
    max_rollouts: int | None = None,
    overwrite: bool = False,
) -> dict:
    """Roll the expert until `episodes` rollouts reach `min_coverage` (at most `max_rollouts`, default 4 x
    episodes) and write them; returns a summary (rollouts tried, kept, their coverage)."""
    if episodes < 1 or not 0.0 <= min_coverage <= 1.0:
        raise ValueError(f"episodes, min_coverage: expected >= 1 and in [0, 1], got {episodes}, {min_coverage}")
    max_rollouts = 4 * episodes if max_rollouts is None else max_rollouts
    env = make_pusht_env()
    kept, coverages = [], []
    bar = tqdm(total=episodes, desc="expert rollouts kept", unit="ep")  # ~8 s a rollout
    for k in range(max_rollouts):
        if len(kept) == episodes:
            break
        frames, reported = rollout(env, seed + k)
        coverage = float(reported["coverage"][-1]) if len(reported["coverage"]) else 0.0
        coverages.append(coverage)
        if coverage >= min_coverage and len(frames[ACTION]) >= 2:
            kept.append(frames)
            bar.update(1)
        bar.set_postfix(tried=len(coverages))
    bar.close()
    env.close()
    if len(kept) < episodes:
        raise RuntimeError(
            f"the expert reached coverage {min_coverage} in {len(kept)} of {len(coverages)} rollouts, fewer than "
            f"the {episodes} asked for: lower --min-coverage or raise --max-rollouts"
        )
    write_episodes(out, OUTPUT_KIND, pusht_features(), kept, FPS, TASK, overwrite=overwrite)
    return {
        "out": str(out),
        "rollouts": len(coverages),
        "kept": len(kept),
        "mean_coverage_all": float(np.mean(coverages)),
        "success_rate_all": float(np.mean(np.asarray(coverages) > 0.95)),
        "mean_length_kept": float(np.mean([len(f[ACTION]) for f in kept])),
    }


if __name__ == "__main__":  # the old name of `lerobot-maseil-pusht-record`, kept for one release
    from lerobot_maseil.tools.pusht_record import cli

    cli()
