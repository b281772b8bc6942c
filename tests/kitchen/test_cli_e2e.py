"""End to end through the real CLIs: convert -> lerobot-train (ACT) -> lerobot-eval --env.type=franka_kitchen."""

from __future__ import annotations

import json

import pytest

from tests.cli import BIN, convert_tiny_kitchen
from tests.cli import run_cli as run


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

    eval_dir = tmp_path / "eval"
    result = run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            "--env.type=franka_kitchen",
            "--env.task_order=MBLS",
            "--env.episode_length=15",
            "--env.init_state=d4rl",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            f"--output_dir={eval_dir}",
        ],
        tmp_path,
    )
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2, result.stderr[-2000:]
    # avg_sum_reward is the mean ordered score (0..4); a 2-step policy in 15 steps scores 0.
    assert 0.0 <= overall["avg_sum_reward"] <= 4.0 and 0.0 <= overall["pc_success"] <= 100.0
    assert len(info["per_task"][0]["metrics"]["sum_rewards"]) == 2
