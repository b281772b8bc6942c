"""End to end through the real CLIs: convert -> lerobot-train maseil -> lerobot-maseil-adapt -> lerobot-eval."""

from __future__ import annotations

import json

import pytest

from tests.cli import BIN, TINY_POLICY, convert_tiny_kitchen
from tests.cli import run_cli as run

EVAL = [
    "--policy.device=cpu",
    "--env.type=franka_kitchen",
    "--env.task_order=MBLS",
    "--env.episode_length=15",
    "--env.init_state=d4rl",
    "--eval.n_episodes=2",
    "--eval.batch_size=2",
]


@pytest.mark.slow
def test_train_adapt_and_eval_a_maseil_checkpoint_in_kitchen(tmp_path, demos_path):
    data = convert_tiny_kitchen(tmp_path, demos_path)
    train_dir = tmp_path / "train"
    run(
        [
            str(BIN / "lerobot-train"),
            "--dataset.repo_id=local/kitchen",
            f"--dataset.root={data}",
            *TINY_POLICY,
            "--steps=2",
            "--batch_size=2",
            "--save_freq=2",
            "--num_workers=0",
            "--wandb.enable=false",
            f"--output_dir={train_dir}",
        ],
        tmp_path,
    )
    trained = train_dir / "checkpoints" / "000002" / "pretrained_model"

    adapted = tmp_path / "adapted"
    result = run(
        [
            str(BIN / "lerobot-maseil-adapt"),
            f"--policy.path={trained}",
            f"--dataset.root={data}",
            "--episodes=0,1",
            f"--output_dir={adapted}",
            "--policy.switching=closed_loop",
        ],
        tmp_path,
    )
    assert "adaptation wall time:" in result.stdout
    record = json.loads((adapted / "adaptation.json").read_text())
    assert len(record["plan_skills"]) >= 1 and record["switching"] == "closed_loop"

    eval_dir = tmp_path / "eval"
    result = run([str(BIN / "lerobot-eval"), f"--policy.path={adapted}", *EVAL, f"--output_dir={eval_dir}"], tmp_path)
    assert "Traceback" not in result.stderr + result.stdout
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2 and 0.0 <= overall["avg_sum_reward"] <= 4.0
    assert len(info["per_task"][0]["metrics"]["sum_rewards"]) == 2
    # The videos eval_info.json lists exist and play: 15 frames of 160 x 160 at 12.5 fps each.
    import av

    videos = info["overall"]["video_paths"]
    assert len(videos) == 2
    for video in videos:
        with av.open(str(tmp_path / video)) as container:
            stream = container.streams.video[0]
            assert (stream.width, stream.height, stream.average_rate) == (160, 160, 12.5)
            assert sum(1 for _ in container.decode(video=0)) == 15

    # The trained checkpoint has no plan: lerobot-eval stops with a message that says how to adapt it.
    short = [
        *EVAL[:3],
        "--env.episode_length=2",
        "--env.init_state=d4rl",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--eval.recording=true",
    ]  # no videos

    # A plan adapted on MBLS demos, evaluated on another order: refused, unless asked for.
    other = [*short, "--env.task_order=MKSH"]  # the last occurrence of a flag wins
    result = run(
        [str(BIN / "lerobot-eval"), f"--policy.path={adapted}", *other, f"--output_dir={tmp_path / 'e3'}"],
        tmp_path,
        ok=False,
    )
    assert result.returncode != 0 and "is not the task this plan was adapted to" in result.stderr
    assert not (tmp_path / "e3" / "eval_info.json").exists()
    result = run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={adapted}",
            *other,
            "--policy.allow_task_mismatch=true",
            f"--output_dir={tmp_path / 'e4'}",
        ],
        tmp_path,
    )
    assert "allow_task_mismatch" in result.stderr and (tmp_path / "e4" / "eval_info.json").exists()

    result = run(
        [str(BIN / "lerobot-eval"), f"--policy.path={trained}", *short, f"--output_dir={tmp_path / 'e2'}"],
        tmp_path,
        ok=False,
    )
    assert result.returncode != 0
    assert "MaseilPolicy has no skill plan" in result.stderr and "lerobot-maseil-adapt" in result.stderr
    assert not (tmp_path / "e2" / "eval_info.json").exists()
