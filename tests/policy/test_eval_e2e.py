"""End to end through the real CLIs: convert -> lerobot-train maseil -> lerobot-maseil-adapt -> lerobot-eval."""

from __future__ import annotations

import json

import pytest
import torch
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.kitchen.env import FrankaKitchenEnvConfig
from lerobot_maseil.policy.adapt_checkpoint import read_episodes
from lerobot_maseil.policy.adaptation import adapt
from lerobot_maseil.policy.checkpoint import load_checkpoint
from tests.cli import BIN, TINY_POLICY, convert_tiny_kitchen
from tests.cli import run_cli as run
from tests.recorded_eval import (
    KETTLE_DROP_STEPS,
    assert_the_policy_chose_the_recorded_actions,
    kettle_drop_start,
    recorded_episodes,
    replayed_scores,
)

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
    # No --policy.n_object_dims: read off the kitchen dataset's entry names (21 objects, then goal.*).
    assert json.loads((trained / "config.json").read_text())["n_object_dims"] == 21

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
    # The plan is the one the trained checkpoint gives, in process, for the same two demos.
    policy, preprocessor, _ = load_checkpoint(trained, switching="closed_loop")
    demos = [preprocessor(dict(d)) for d in read_episodes(data, [0, 1])]
    with torch.no_grad():
        plan = adapt(policy, [{k: d[k] for k in (OBS_STATE, OBS_ENV_STATE)} for d in demos], [d[ACTION] for d in demos])
    assert record["plan_skills"] == plan.skills.tolist() and record["plan_r_max"] == plan.r_max.tolist()
    assert record["switching"] == "closed_loop"

    eval_dir = tmp_path / "eval"
    result = run([str(BIN / "lerobot-eval"), f"--policy.path={adapted}", *EVAL, f"--output_dir={eval_dir}"], tmp_path)
    assert "Traceback" not in result.stderr + result.stdout
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info["overall"]
    # The same run recorded instead of filmed: every action is the adapted policy's, and the recorded actions
    # replayed in fresh envs give the scores both runs report.
    recorded_dir = tmp_path / "eval_recorded"
    run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={adapted}",
            *EVAL,
            "--eval.recording=true",
            f"--output_dir={recorded_dir}",
        ],
        tmp_path,
    )
    episodes = recorded_episodes(recorded_dir)
    assert [len(e["action"]) for e in episodes] == [15, 15]
    assert_the_policy_chose_the_recorded_actions(adapted, episodes)
    scores = replayed_scores(
        FrankaKitchenEnvConfig(task_order=["MBLS"], episode_length=15, init_state="d4rl"), episodes
    )
    recorded_info = json.loads((recorded_dir / "eval_info.json").read_text())
    assert (
        info["per_task"][0]["metrics"]["sum_rewards"]
        == scores
        == recorded_info["per_task"][0]["metrics"]["sum_rewards"]
    )
    assert overall["n_episodes"] == 2 and overall["avg_sum_reward"] == sum(scores) / 2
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

    # A plan adapted on MBLS demos, evaluated on another order: refused, unless asked for. The other order
    # starts with the kettle, dropped onto its goal: whatever the plan does, each episode scores exactly 1.
    start = kettle_drop_start(tmp_path / "kettle_drop.npz")
    kettle = ["--env.task_order=KBLH", "--env.init_state=dataset", f"--env.init_state_path={start}"]
    other = [*short, *kettle, f"--env.episode_length={KETTLE_DROP_STEPS}", "--eval.n_episodes=2", "--eval.batch_size=2"]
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
    assert "allow_task_mismatch" in result.stderr
    mismatch = json.loads((tmp_path / "e4" / "eval_info.json").read_text())
    episodes = recorded_episodes(tmp_path / "e4")
    assert_the_policy_chose_the_recorded_actions(adapted, episodes, allow_task_mismatch=True)
    env = FrankaKitchenEnvConfig(
        task_order=["KBLH"], episode_length=KETTLE_DROP_STEPS, init_state="dataset", init_state_path=str(start)
    )
    assert mismatch["per_task"][0]["metrics"]["sum_rewards"] == replayed_scores(env, episodes) == [1.0, 1.0]
    assert mismatch["overall"]["avg_sum_reward"] == 1.0

    result = run(
        [str(BIN / "lerobot-eval"), f"--policy.path={trained}", *short, f"--output_dir={tmp_path / 'e2'}"],
        tmp_path,
        ok=False,
    )
    assert result.returncode != 0
    assert "MaseilPolicy has no skill plan" in result.stderr and "lerobot-maseil-adapt" in result.stderr
    assert not (tmp_path / "e2" / "eval_info.json").exists()
