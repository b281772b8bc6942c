"""The goal-conditioned MLP BC baseline: config checks, its two losses against direct formulas, LeRobot's
factory, and a save / reload round trip."""

from __future__ import annotations

import math

import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

import lerobot_maseil.plugin  # noqa: F401
from lerobot_maseil.baselines import GoalBCConfig, GoalBCPolicy

FEATURES = dict(
    input_features={
        OBS_STATE: PolicyFeature(FeatureType.STATE, (9,)),
        OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (51,)),
    },
    output_features={ACTION: PolicyFeature(FeatureType.ACTION, (9,))},
)


def make_policy(**overrides) -> GoalBCPolicy:
    torch.manual_seed(0)
    return GoalBCPolicy(GoalBCConfig(**FEATURES, device="cpu", hidden_dims=[16, 16], **overrides))


def batch(n: int = 5) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return {
        OBS_STATE: torch.randn(n, 9, generator=g),
        OBS_ENV_STATE: torch.randn(n, 51, generator=g),
        ACTION: torch.randn(n, 9, generator=g),
    }


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("loss", "l1"),
        ("hidden_dims", []),
        ("hidden_dims", [0]),
        ("normalization_eps", 0.0),
        ("optimizer_lr", 0.0),
        ("n_obs_steps", 2),
        ("min_log_std", 2.0),
    ],
)
def test_invalid_values_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        GoalBCConfig(**FEATURES, **{field: value})


def test_lerobot_finds_config_policy_and_processors_with_the_observation_std_floor():
    assert PreTrainedConfig.get_choice_class("goal_bc") is GoalBCConfig
    assert get_policy_class("goal_bc") is GoalBCPolicy
    cfg = GoalBCConfig(**FEATURES, device="cpu")
    stats = {
        OBS_STATE: {"mean": torch.zeros(9), "std": torch.ones(9)},
        OBS_ENV_STATE: {"mean": torch.full((51,), 0.75), "std": torch.zeros(51)},  # a goal every order shares
        ACTION: {"mean": torch.ones(9), "std": torch.full((9,), 2.0)},
    }
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    out = pre({OBS_STATE: torch.zeros(9), OBS_ENV_STATE: torch.zeros(51), ACTION: torch.full((9,), 3.0)})
    torch.testing.assert_close(out[OBS_ENV_STATE], torch.full((1, 51), -0.75 / cfg.normalization_eps))
    torch.testing.assert_close(post(out[ACTION]), torch.full((1, 9), 3.0))


def test_mse_loss_is_the_mean_squared_error_of_the_mlp_and_select_action_is_its_output():
    policy = make_policy()
    b = batch()
    loss, info = policy.forward(b)
    x = torch.cat([b[OBS_STATE], b[OBS_ENV_STATE]], -1)
    torch.testing.assert_close(loss, (policy.net(x) - b[ACTION]).pow(2).mean())
    assert info == {"mse": pytest.approx(loss.item())}
    torch.testing.assert_close(policy.select_action(b), policy.net(x))
    assert policy.predict_action_chunk(b).shape == (5, 1, 9)
    loss.backward()
    assert all(p.grad is not None for p in policy.parameters())


def test_gaussian_loss_is_the_diagonal_gaussian_nll_with_a_bounded_log_std():
    policy = make_policy(loss="gaussian", min_log_std=-3.0, max_log_std=0.5)
    b = batch()
    loss, info = policy.forward(b)
    mean, log_std = policy.predictive(b)
    assert bool(((log_std >= -3.0) & (log_std <= 0.5)).all())
    dist = torch.distributions.Normal(mean, log_std.exp())
    torch.testing.assert_close(loss, -dist.log_prob(b[ACTION]).sum(-1).mean())
    assert set(info) == {"mse", "nll"} and info["nll"] == pytest.approx(loss.item())
    torch.testing.assert_close(policy.select_action(b), mean)  # executes the mean
    assert not math.isnan(loss.item())


def test_bad_batches_name_the_problem():
    policy = make_policy()
    b = batch()
    with pytest.raises(ValueError, match="one frame per sample"):
        policy.forward({**b, ACTION: b[ACTION][:, None]})
    with pytest.raises(KeyError, match=OBS_ENV_STATE):
        policy.select_action({OBS_STATE: b[OBS_STATE]})
    with pytest.raises(ValueError, match="not 'goal_bc'"):
        from lerobot_maseil.policy import MaseilConfig

        GoalBCPolicy(MaseilConfig(**FEATURES, device="cpu"))


def test_save_and_reload_gives_the_same_actions(tmp_path):
    policy = make_policy(loss="gaussian")
    policy.save_pretrained(tmp_path)
    again = GoalBCPolicy.from_pretrained(tmp_path)
    b = batch()
    torch.testing.assert_close(again.select_action(b), policy.select_action(b))
    assert again.config.loss == "gaussian" and again.config.hidden_dims == [16, 16]
