"""Hub ids, offline: checkpoints placed as snapshots in a temporary Hugging Face cache and loaded through the
real huggingface_hub code path (hf_hub_download with HF_HUB_OFFLINE=1), sockets blocked in-process."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from huggingface_hub import constants
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.policy import MaseilPolicy, SkillPlan, adapt
from lerobot_maseil.policy.adapt_checkpoint import adapt_checkpoint
from tests.policy.test_adapt import DE, DS, kitchen_like, make_demo, make_policy  # noqa: F401  (fixture)

BIN = Path(sys.executable).parent
REVISION = "0123456789abcdef0123456789abcdef01234567"


def place_in_cache(checkpoint: Path, cache: Path, repo_id: str, skip: tuple[str, ...] = ()) -> Path:
    """Copy a checkpoint directory as the `main` snapshot of model `repo_id` in the HF cache layout."""
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    snapshot = repo / "snapshots" / REVISION
    shutil.copytree(checkpoint, snapshot, ignore=lambda _, names: [n for n in names if n in skip])
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    (repo / "refs" / "main").write_text(REVISION)
    return snapshot


@pytest.fixture
def offline_cache(tmp_path, monkeypatch):
    """An empty HF cache, offline mode on, and any socket connection an error (nothing may reach the network)."""
    cache = tmp_path / "hf_home" / "hub"
    cache.mkdir(parents=True)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf_home"))
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(cache))  # read at import: set the live values too
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)

    def no_network(*args, **kwargs):
        raise AssertionError(f"network access attempted: {args}")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    return cache


@pytest.fixture
def adapted_policy(tmp_path) -> tuple[MaseilPolicy, Path]:
    policy = make_policy(switching="closed_loop")
    obs, action = make_demo(1, 24)
    adapt(policy, obs, action)
    policy.save_pretrained(tmp_path / "adapted")
    return policy, tmp_path / "adapted"


def test_from_pretrained_loads_an_adapted_policy_from_the_offline_cache(offline_cache, adapted_policy):
    policy, checkpoint = adapted_policy
    place_in_cache(checkpoint, offline_cache, "someone/maseil-kitchen")
    loaded = MaseilPolicy.from_pretrained("someone/maseil-kitchen")
    assert loaded.config.switching == "closed_loop"
    for name in SkillPlan.__dataclass_fields__:
        torch.testing.assert_close(getattr(loaded.plan, name), getattr(policy.plan, name), rtol=0, atol=0)
    batch = {OBS_STATE: torch.randn(3, DS), OBS_ENV_STATE: torch.randn(3, DE)}
    torch.testing.assert_close(loaded.select_action(batch), policy.select_action(batch))


def test_hub_errors_name_the_repo_and_the_missing_file(offline_cache, adapted_policy, tmp_path):
    _, checkpoint = adapted_policy
    with pytest.raises(FileNotFoundError, match=r"'someone/absent'.*missing config.json, model.safetensors"):
        MaseilPolicy.from_pretrained("someone/absent")
    place_in_cache(checkpoint, offline_cache, "someone/no-weights", skip=("model.safetensors",))
    with pytest.raises(FileNotFoundError, match=r"'someone/no-weights'.*missing model.safetensors"):
        MaseilPolicy.from_pretrained("someone/no-weights")
    from lerobot.policies.act.configuration_act import ACTConfig

    act = tmp_path / "act"
    act.mkdir()
    ACTConfig(
        input_features={OBS_STATE: PolicyFeature(FeatureType.STATE, (9,))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (9,))},
    )._save_pretrained(act)
    place_in_cache(act, offline_cache, "someone/act-policy")
    with pytest.raises(ValueError, match="policy type 'act', not 'maseil'"):
        MaseilPolicy.from_pretrained("someone/act-policy")
    with pytest.raises(ValueError, match="policy type 'act', not 'maseil'"):
        adapt_checkpoint("someone/act-policy", tmp_path, [0], tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="--policy.path=someone/absent: no config.json"):
        adapt_checkpoint("someone/absent", tmp_path, [0], tmp_path / "out")


@pytest.mark.slow
def test_adapt_command_takes_a_hub_id_offline(tmp_path, kitchen_like):  # noqa: F811
    root, checkpoint, _, _ = kitchen_like
    cache = tmp_path / "hf_home" / "hub"
    place_in_cache(checkpoint, cache, "someone/maseil-skills")
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_HOME": str(tmp_path / "hf_home"),
        "HF_HUB_CACHE": str(cache),
        "OMP_NUM_THREADS": "1",
        "WANDB_MODE": "disabled",
    }
    out = tmp_path / "adapted"
    args = [
        str(BIN / "lerobot-maseil-adapt"),
        "--policy.path=someone/maseil-skills",
        f"--dataset.root={root}",
        "--episodes=0,1",
        f"--output_dir={out}",
    ]
    result = subprocess.run(args, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-4000:]
    assert "adaptation wall time:" in result.stdout
    record = json.loads((out / "adaptation.json").read_text())
    assert record["policy_path"] == "someone/maseil-skills" and record["episode_lengths"] == [12, 40]
    assert MaseilPolicy.from_pretrained(out).plan.skills.tolist() == record["plan_skills"]


def test_every_way_a_user_loads_an_adapted_checkpoint_acts_with_its_training_stats(
    tmp_path,
    offline_cache,
    kitchen_like,  # noqa: F811  (the fixture imported above)
    monkeypatch,
):
    """LeRobot #4647: a config read with PreTrainedConfig.from_pretrained has pretrained_path None, so
    make_pre_post_processors(config, pretrained_path=config.pretrained_path) builds new processors with
    empty stats and make_policy a policy without the checkpoint's weights: both must refuse to act blind.
    Every other way (a local path, a hub id from the cache, lerobot-eval's --policy.path) must normalise with
    the training stats and run the plan."""
    from lerobot.configs import PreTrainedConfig, parser
    from lerobot.configs.eval import EvalPipelineConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_maseil.kitchen.env import FrankaKitchenEnvConfig
    from lerobot_maseil.policy.checkpoint import load_checkpoint

    root, checkpoint, stats, _ = kitchen_like
    adapted = tmp_path / "adapted"
    adapt_checkpoint(checkpoint, root, [1, 0], adapted)
    place_in_cache(adapted, offline_cache, "someone/adapted")
    x = {OBS_STATE: torch.ones(1, DS), OBS_ENV_STATE: torch.full((1, DE), 0.5)}
    eps = MaseilPolicy.from_pretrained(adapted).config.normalization_eps
    expected = {
        k: (x[k] - torch.as_tensor(stats[k]["mean"]).float()) / (torch.as_tensor(stats[k]["std"]).float() + eps + 1e-8)
        for k in x
    }
    reference = MaseilPolicy.from_pretrained(adapted).select_action(expected)

    def acts_with_training_stats(policy, preprocessor):
        batch = preprocessor(dict(x))
        for k in x:
            torch.testing.assert_close(batch[k], expected[k])
        policy.reset()
        torch.testing.assert_close(policy.select_action(batch), reference)

    policy, pre, _ = load_checkpoint(adapted)
    acts_with_training_stats(policy, pre)
    policy, pre, _ = load_checkpoint("someone/adapted")
    acts_with_training_stats(policy, pre)
    config = MaseilPolicy.from_pretrained("someone/adapted").config
    acts_with_training_stats(
        MaseilPolicy.from_pretrained("someone/adapted"),
        make_pre_post_processors(config, pretrained_path="someone/adapted")[0],
    )

    # lerobot-eval --policy.path=...: its own parser, make_policy and make_pre_post_processors calls
    monkeypatch.setattr(
        sys,
        "argv",
        [
            "lerobot-eval",
            f"--policy.path={adapted}",
            "--policy.device=cpu",
            "--env.type=franka_kitchen",
            "--env.task_order=MBLS",
        ],
    )

    def parsed(cfg):
        return cfg

    parsed.__annotations__ = {"cfg": EvalPipelineConfig}  # a class, not the string this module's annotations make
    eval_config = parser.wrap()(parsed)()
    assert str(eval_config.policy.pretrained_path) == str(adapted)
    policy = make_policy(cfg=eval_config.policy, env_cfg=eval_config.env)
    pre, _ = make_pre_post_processors(eval_config.policy, pretrained_path=eval_config.policy.pretrained_path)
    acts_with_training_stats(policy, pre)

    # The programmatic path of #4647, where LeRobot leaves pretrained_path None: refused, saying why.
    config = PreTrainedConfig.from_pretrained(adapted)
    if config.pretrained_path is None:
        with pytest.raises(ValueError, match="no dataset_stats.*#4647"):
            make_pre_post_processors(config, pretrained_path=config.pretrained_path)
        blind = make_policy(cfg=config, env_cfg=FrankaKitchenEnvConfig(task_order="MBLS"))
        with pytest.raises(RuntimeError, match="built without loading that checkpoint's weights.*#4647"):
            blind.select_action(expected)
    else:  # LeRobot fixed #4647: the same path then loads the checkpoint
        acts_with_training_stats(
            make_policy(cfg=config, env_cfg=FrankaKitchenEnvConfig(task_order="MBLS")),
            make_pre_post_processors(config, pretrained_path=config.pretrained_path)[0],
        )
