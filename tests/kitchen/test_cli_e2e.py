"""End to end through the real CLIs: convert -> lerobot-train (ACT) -> lerobot-eval --env.type=franka_kitchen."""

from __future__ import annotations

import json

import pytest

from lerobot_maseil.kitchen.env import FrankaKitchenEnvConfig
from tests.cli import BIN, convert_tiny_kitchen
from tests.cli import run_cli as run
from tests.recorded_eval import (
    KETTLE_DROP_STEPS,
    assert_the_policy_chose_the_recorded_actions,
    kettle_drop_start,
    recorded_episodes,
    replayed_scores,
)


@pytest.mark.slow
def test_convert_train_act_and_eval_in_kitchen(tmp_path, demos_path):
    data = convert_tiny_kitchen(tmp_path, demos_path)
    assert (data / "meta" / "info.json").exists()

    train_dir = tmp_path / "train"
    run(
        [
            str(BIN / "lerobot-train"),
            "--dataset.repo_id=local/kitchen",
            f"--dataset.root={data}",
            "--policy.type=act",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--policy.dim_model=32",
            "--policy.n_heads=2",
            "--policy.dim_feedforward=64",
            "--policy.n_encoder_layers=1",
            "--policy.n_decoder_layers=1",
            "--policy.n_vae_encoder_layers=1",
            "--policy.chunk_size=8",
            "--policy.n_action_steps=8",
            "--steps=2",
            "--batch_size=2",
            "--save_freq=2",
            "--num_workers=0",
            "--wandb.enable=false",
            f"--output_dir={train_dir}",
        ],
        tmp_path,
    )
    checkpoint = train_dir / "checkpoints" / "000002" / "pretrained_model"
    assert (checkpoint / "model.safetensors").exists()

    # Evaluated on an order that starts with the kettle, dropped onto its goal: each episode scores exactly 1
    # whatever ACT does; the recording shows ACT chose every action and that the env scored them so.
    start = kettle_drop_start(tmp_path / "kettle_drop.npz")
    eval_dir = tmp_path / "eval"
    result = run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            "--env.type=franka_kitchen",
            "--env.task_order=KBLH",
            "--env.init_state=dataset",
            f"--env.init_state_path={start}",
            f"--env.episode_length={KETTLE_DROP_STEPS}",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--eval.recording=true",
            f"--output_dir={eval_dir}",
        ],
        tmp_path,
    )
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2, result.stderr[-2000:]
    episodes = recorded_episodes(eval_dir)
    assert_the_policy_chose_the_recorded_actions(checkpoint, episodes)
    env = FrankaKitchenEnvConfig(
        task_order=["KBLH"], episode_length=KETTLE_DROP_STEPS, init_state="dataset", init_state_path=str(start)
    )
    assert info["per_task"][0]["metrics"]["sum_rewards"] == replayed_scores(env, episodes) == [1.0, 1.0]
    assert overall["avg_sum_reward"] == 1.0 and overall["pc_success"] == 0.0  # 1 of 4 subtasks
