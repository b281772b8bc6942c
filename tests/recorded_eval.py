"""What a `lerobot-eval --eval.recording=true` run must give, derived in the test from the checkpoint and the
env alone: each recorded action is the one the policy gives, in process, for the recorded observations; the
recorded actions replayed in a fresh env seeded as lerobot-eval seeds it give the recorded observations,
rewards and scores. So the scores eval_info.json reports are exactly those of this policy in this env."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

import lerobot_maseil.baselines  # noqa: F401  (registers goal_bc, whose checkpoints these helpers load too)
from lerobot_maseil.kitchen.env import D4RL_INIT_STATE, FrankaKitchenEnvConfig
from lerobot_maseil.kitchen.tasks import SUBTASK_GOALS, SUBTASK_STATE_INDICES
from lerobot_maseil.policy.checkpoint import load_checkpoint

EVAL_SEED = 1000  # lerobot-eval's default --seed: episode i of the run is seeded EVAL_SEED + i


def kettle_drop_start(path: Path) -> Path:
    """A start state (D4RL-layout .npz, for --env.init_state=dataset) with the kettle held 0.5 m above its goal
    on the top-left burner and let go: it falls onto the goal within a few steps whatever the arm does (it is
    out of the arm's reach in that time), so an order that starts with the kettle (KBLH) scores exactly 1 in
    a short episode. A known non-zero score for checking what lerobot-eval reports."""
    state = D4RL_INIT_STATE.copy()
    joints = list(SUBTASK_STATE_INDICES["kettle"])
    state[joints] = SUBTASK_GOALS["kettle"]
    state[joints[2]] += 0.5  # z
    np.savez(path, observations=state[None].astype(np.float32), episode_index=np.zeros(1, dtype=np.int64))
    return path


KETTLE_DROP_STEPS = 8  # the kettle is credited at step 4 (measured); 8 leaves margin


def recorded_episodes(eval_dir: Path) -> list[dict[str, np.ndarray]]:
    """The recorded rollouts of a one-task lerobot-eval run, one per env of the batch, in seed order."""
    envs = sorted((eval_dir / "recordings").glob("*/env_*"), key=lambda p: int(p.name.removeprefix("env_")))
    episodes = []
    for env_dir in envs:
        table = pq.read_table(sorted((env_dir / "data").rglob("*.parquet"))).to_pandas()
        episodes.append({k: np.stack(table[k].to_numpy()) for k in ("agent_pos", "environment_state", "action")})
        episodes[-1]["reward"] = table["next.reward"].to_numpy(dtype=np.float64)
    return episodes


def assert_the_policy_chose_the_recorded_actions(checkpoint: Path, episodes, atol: float = 1e-5, **overrides) -> None:
    """Teacher-forced: the checkpoint, loaded here (with lerobot-eval's --policy.* `overrides`), reset, fed
    each episode's recorded observations in order."""
    policy, preprocessor, postprocessor = load_checkpoint(checkpoint, policy_type=None, device="cpu", **overrides)
    with torch.no_grad():
        for i, episode in enumerate(episodes):
            policy.reset()
            for t, recorded in enumerate(episode["action"]):
                batch = preprocessor(
                    {
                        OBS_STATE: torch.as_tensor(episode["agent_pos"][t : t + 1]),
                        OBS_ENV_STATE: torch.as_tensor(episode["environment_state"][t : t + 1]),
                    }
                )
                action = postprocessor(policy.select_action(batch)).numpy()[0]
                np.testing.assert_allclose(action, recorded, atol=atol, err_msg=f"episode {i}, step {t}")


def replayed_scores(env: FrankaKitchenEnvConfig, episodes, seed: int = EVAL_SEED) -> list[float]:
    """The recorded actions stepped through fresh envs (seeds `seed` + i, lerobot-eval's --seed): the
    observations and rewards must be the recorded ones; returns each episode's score as the env counts it."""
    scores = []
    for i, episode in enumerate(episodes):
        single = env.make_env()
        obs, _ = single.reset(seed=seed + i)
        total = 0.0
        for t, action in enumerate(episode["action"]):
            np.testing.assert_allclose(obs["agent_pos"], episode["agent_pos"][t], atol=1e-6)
            np.testing.assert_allclose(obs["environment_state"], episode["environment_state"][t], atol=1e-6)
            obs, reward, _, _, info = single.step(action.astype(np.float64))
            assert reward == episode["reward"][t], f"episode {i}, step {t}"
            total += reward
        assert total == info["score"]
        scores.append(total)
        single.close()
    return scores


def _value(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text  # a plain string such as closed_loop


def assert_scores_are_the_recorded_rollouts(result: dict, env: FrankaKitchenEnvConfig) -> None:
    """A `run_kitchen_eval` stage result (its lerobot-eval arguments, scores) derived from its recording: the
    checkpoint with the run's --policy.* settings chose every action, and the actions replayed give the scores."""
    flags = dict(a.removeprefix("--").split("=", 1) for a in result["args"])
    overrides = {
        k.removeprefix("policy."): _value(v)
        for k, v in flags.items()
        if k.startswith("policy.") and k not in ("policy.path", "policy.device")
    }
    episodes = recorded_episodes(Path(flags["output_dir"]))
    assert len(episodes) == len(result["scores"])
    assert_the_policy_chose_the_recorded_actions(Path(flags["policy.path"]), episodes, **overrides)
    assert result["scores"] == replayed_scores(env, episodes, seed=int(flags["seed"]))
