"""End to end through the real CLIs: convert kitchen demos -> lerobot-train --policy.type=maseil -> resume -> reload."""

from __future__ import annotations

import json

import pytest

from tests.cli import BIN, TINY_POLICY, convert_tiny_kitchen
from tests.cli import run_cli as run


@pytest.mark.slow
def test_lerobot_train_maseil_checkpoint_resume_and_reload(tmp_path, demos_path):
    data = convert_tiny_kitchen(tmp_path, demos_path)

    train_dir = tmp_path / "train"
    result = run(
        [
            str(BIN / "lerobot-train"),
            "--dataset.repo_id=local/kitchen",
            f"--dataset.root={data}",
            *TINY_POLICY,
            "--steps=3",
            "--batch_size=2",
            "--save_freq=3",
            "--log_freq=1",
            "--num_workers=0",
            "--wandb.enable=false",
            f"--output_dir={train_dir}",
        ],
        tmp_path,
    )
    log = result.stdout + result.stderr
    assert "e_nll:" in log and "skill_usage_entropy:" in log and "step:3 " in log
    checkpoint = train_dir / "checkpoints" / "000003" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "maseil" and config["chunk_size"] == 32 and config["n_skills"] == 3
    assert (checkpoint / "model.safetensors").exists()

    result = run(
        [str(BIN / "lerobot-train"), f"--config_path={checkpoint / 'train_config.json'}", "--resume=true", "--steps=5"],
        tmp_path,
    )
    log = result.stdout + result.stderr
    assert "step:4 " in log and "step:5 " in log and "step:1 " not in log
    assert (train_dir / "checkpoints" / "000005" / "pretrained_model" / "model.safetensors").exists()

    # Reload in-process, as lerobot-eval would (the plugin is imported by LeRobot's discovery).
    import lerobot_maseil.plugin  # noqa: F401
    from lerobot_maseil.policy import MaseilPolicy

    policy = MaseilPolicy.from_pretrained(train_dir / "checkpoints" / "000005" / "pretrained_model")
    assert policy.config.type == "maseil" and policy.config.max_run_length == 16
    assert policy.model.primitive_prior.mean.shape == (3, 8, 9)

    # The resumed run's processors normalise exactly as the first run's: observations with the config's eps
    # added to their std, the action once with the dataset's own std (a split into two normaliser steps
    # once normalised the action twice after --resume, which re-configures steps by registry name).
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.constants import ACTION, OBS_STATE

    stats = LeRobotDatasetMetadata("local/kitchen", root=data).stats
    for step in ("000003", "000005"):
        pre, post = make_pre_post_processors(
            policy.config, pretrained_path=str(train_dir / "checkpoints" / step / "pretrained_model")
        )
        x = {OBS_STATE: torch.ones(9), "observation.environment_state": torch.zeros(51), ACTION: torch.ones(9)}
        out = pre(x)
        mean, std = (torch.as_tensor(stats[ACTION][k]).float() for k in ("mean", "std"))
        torch.testing.assert_close(out[ACTION][0], (1 - mean) / (std + 1e-8))
        mean, std = (torch.as_tensor(stats[OBS_STATE][k]).float() for k in ("mean", "std"))
        torch.testing.assert_close(out[OBS_STATE][0], (1 - mean) / (std + policy.config.normalization_eps + 1e-8))
        torch.testing.assert_close(post(out[ACTION]), torch.ones(1, 9))


@pytest.mark.slow
def test_lerobot_train_maseil_with_two_cpu_processes(tmp_path, demos_path, monkeypatch):
    """Data-parallel training on CPU: lerobot-train's Accelerator under torchrun, 2 processes, gloo.

    (`accelerate launch --cpu --num_processes 2` starts a single process: its CPU launcher needs mpirun.)
    """
    data = convert_tiny_kitchen(tmp_path, demos_path)
    train_dir = tmp_path / "train"
    monkeypatch.setenv("ACCELERATE_USE_CPU", "true")  # inherited by run(): no CUDA probing in the workers
    result = run(
        [
            str(BIN / "torchrun"),
            "--standalone",
            "--nproc_per_node=2",
            str(BIN / "lerobot-train"),
            "--dataset.repo_id=local/kitchen",
            f"--dataset.root={data}",
            *TINY_POLICY,
            "--steps=3",
            "--batch_size=2",
            "--save_freq=3",
            "--log_freq=1",
            "--num_workers=0",
            "--wandb.enable=false",
            f"--output_dir={train_dir}",
        ],
        tmp_path,
    )
    log = result.stdout + result.stderr
    assert "Effective batch size: 2 x 2 = 4" in log, log[-3000:]
    assert "step:3 smpl:12 " in log  # samples counted over both processes
    assert (train_dir / "checkpoints" / "000003" / "pretrained_model" / "model.safetensors").exists()
