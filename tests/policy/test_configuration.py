"""MaseilConfig: validation errors name their field; registration and processor discovery through LeRobot."""

from __future__ import annotations

import json
from pathlib import Path

import draccus
import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.optim import AdamWConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

import lerobot_maseil.plugin  # noqa: F401  (what LeRobot's plugin discovery imports)
from lerobot_maseil.policy import MaseilConfig, MaseilPolicy

FEATURES = {
    "input_features": {
        OBS_STATE: PolicyFeature(FeatureType.STATE, (9,)),
        OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (51,)),
    },
    "output_features": {ACTION: PolicyFeature(FeatureType.ACTION, (9,))},
    "n_object_dims": 21,  # the kitchen's layout: 21 object entries, then the goal
}


def test_defaults_follow_the_paper_and_windows_are_chunk_size_long():
    cfg = MaseilConfig(**FEATURES)
    cfg.validate_features()
    # chunk_size is no kitchen constant: the kitchen config asks for 250 itself (configs/).
    assert (cfg.n_skills, cfg.n_phi, cfg.max_run_length, cfg.chunk_size) == (7, 32, 100, 100)
    assert cfg.segmenter_hidden_dims == [128, 128, 64] and cfg.lstm_hidden_dim == 128 and cfg.lstm_n_layers == 2
    assert cfg.hazard == pytest.approx(1 / 60) and cfg.segmenter_features == "robot+objects"
    assert cfg.action_delta_indices == list(range(100)) == cfg.observation_delta_indices
    assert cfg.reward_delta_indices is None
    assert cfg.segmenter_input_dim == 9 + 21 and cfg.primitive_input_dim == 60 and cfg.hierarchy_input_dim == 9 + 21 + 9
    assert MaseilConfig(**FEATURES, segmenter_features="robot").segmenter_input_dim == 9
    assert MaseilConfig(**FEATURES, segmenter_features="all").segmenter_input_dim == 60
    opt = cfg.get_optimizer_preset()
    assert isinstance(opt, AdamWConfig) and opt.lr == 1e-3 and opt.grad_clip_norm == 10.0
    assert cfg.get_scheduler_preset() is None
    assert not hasattr(cfg, "delta")  # the E-step feedback term has zero gradient: deliberately absent


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("n_skills", 0),
        ("chunk_size", 0),
        ("n_phi", 0),
        ("segmenter_features", "goal"),
        ("segmentation_rule", "magic"),
        ("hazard", 0.0),
        ("hazard", 1.0),
        ("max_run_length", 1),
        ("changepoint_threshold", 1.0),
        ("map_drop_zeta", 100),
        ("min_segment_length", 0),
        ("segmenter_hidden_dims", [16, 0]),
        ("head_init_std", 0.0),
        ("alpaca_noise_var", 0.0),
        ("n_obs_steps", 2),
        ("n_object_dims", -1),
        ("normalization_eps", 0.0),
    ],
)
def test_invalid_values_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        MaseilConfig(**{**FEATURES, field: value})


def test_k_segments_must_cover_the_window():
    with pytest.raises(ValueError, match="k_segments"):
        MaseilConfig(**FEATURES, segmentation_rule="k_segments", k_segments=2, max_run_length=100, chunk_size=250)
    MaseilConfig(**FEATURES, segmentation_rule="k_segments", k_segments=3, max_run_length=100, chunk_size=250)


@pytest.mark.parametrize(("missing", "field"), [(OBS_STATE, "input_features"), (ACTION, "output_features")])
def test_validate_features_names_what_is_missing(missing, field):
    inputs = {k: v for k, v in FEATURES["input_features"].items() if k != missing}
    outputs = {k: v for k, v in FEATURES["output_features"].items() if k != missing}
    with pytest.raises(ValueError, match=field):
        MaseilConfig(input_features=inputs, output_features=outputs).validate_features()
    with pytest.raises(ValueError, match="n_object_dims"):
        MaseilConfig(**{**FEATURES, "n_object_dims": 52}).validate_features()


def test_a_state_only_dataset_needs_no_environment_state():
    robot_only = {OBS_STATE: FEATURES["input_features"][OBS_STATE]}
    cfg = MaseilConfig(input_features=robot_only, output_features=FEATURES["output_features"])
    cfg.validate_features()
    assert cfg.n_object_dims == 0 and cfg.env_state_dim == 0
    assert cfg.segmenter_input_dim == cfg.primitive_input_dim == 9 and cfg.hierarchy_input_dim == 18
    for bad, problem in (({"n_object_dims": 3}, "the dataset has none"), ({"segmentation_rule": "effect"}, "effect")):
        with pytest.raises(ValueError, match=problem):
            MaseilConfig(
                input_features=robot_only, output_features=FEATURES["output_features"], **bad
            ).validate_features()
    with pytest.raises(ValueError, match="env_progress"):
        MaseilConfig(**{**FEATURES, "n_object_dims": 51, "switching": "env_progress"}).validate_features()


def _dataset_features(env_names):
    return {
        OBS_STATE: {"dtype": "float32", "shape": (9,), "names": [f"q{i}" for i in range(9)]},
        OBS_ENV_STATE: {"dtype": "float32", "shape": (len(env_names),), "names": env_names},
    }


@pytest.mark.parametrize(
    ("env_names", "objects"),
    [
        ([f"object{i}" for i in range(4)] + [f"goal.object{i}" for i in range(4)], 4),  # the kitchen's layout
        ([f"object{i}" for i in range(6)], 6),  # no goal: every entry is object state
        (None, 6),  # no names: the same
    ],
)
def test_the_object_part_of_the_environment_state_is_read_off_the_datasets_names(env_names, objects):
    inputs = {
        OBS_STATE: FEATURES["input_features"][OBS_STATE],
        OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (len(env_names) if env_names else 6,)),
    }
    cfg = MaseilConfig(input_features=inputs, output_features=FEATURES["output_features"])
    features = _dataset_features(env_names or [f"e{i}" for i in range(6)])
    if env_names is None:
        features[OBS_ENV_STATE]["names"] = None
    cfg.set_dataset_feature_metadata(features)
    cfg.validate_features()
    assert cfg.n_object_dims == objects
    given = MaseilConfig(input_features=inputs, output_features=FEATURES["output_features"], n_object_dims=2)
    given.set_dataset_feature_metadata(features)
    assert given.n_object_dims == 2  # a value given in the config is kept


def test_image_features_are_dropped_with_a_note():
    inputs = {**FEATURES["input_features"], "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 8, 8))}
    cfg = MaseilConfig(**{**FEATURES, "input_features": inputs})
    with pytest.raises(ValueError, match="images"):
        cfg.validate_features()
    with pytest.warns(UserWarning, match="observation.images.top"):
        cfg.set_dataset_feature_metadata(_dataset_features([f"e{i}" for i in range(51)]))
    cfg.validate_features()
    assert set(cfg.input_features) == {OBS_STATE, OBS_ENV_STATE}


def test_lerobot_finds_config_policy_and_processors():
    assert PreTrainedConfig.get_choice_class("maseil") is MaseilConfig
    assert get_policy_class("maseil") is MaseilPolicy
    cfg = MaseilConfig(**FEATURES, device="cpu")
    stats = {
        OBS_STATE: {"mean": torch.full((9,), 2.0), "std": torch.full((9,), 4.0)},
        OBS_ENV_STATE: {"mean": torch.zeros(51), "std": torch.ones(51)},
        ACTION: {"mean": torch.ones(9), "std": torch.full((9,), 2.0)},
    }
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    out = pre({OBS_STATE: torch.full((9,), 6.0), OBS_ENV_STATE: torch.zeros(51), ACTION: torch.full((9,), 3.0)})
    assert out[OBS_STATE].shape == (1, 9)  # batch dim added
    eps = cfg.normalization_eps
    torch.testing.assert_close(out[OBS_STATE], torch.full((1, 9), 4 / (4 + eps)))  # (6 - 2) / (4 + eps)
    torch.testing.assert_close(out[ACTION], torch.ones(1, 9))  # (3 - 1) / 2: LeRobot's eps on the action
    torch.testing.assert_close(post(torch.zeros(1, 9)), torch.ones(1, 9))  # unnormalised to the mean
    torch.testing.assert_close(post(out[ACTION]), torch.full((1, 9), 3.0))  # the action round-trips exactly


def test_a_dimension_constant_in_training_stays_bounded_when_it_moves():
    """A goal entry every training order shares has std 0; a new order's goal must not normalise to ~1e8."""
    cfg = MaseilConfig(**FEATURES, device="cpu")
    stats = {
        OBS_STATE: {"mean": torch.zeros(9), "std": torch.ones(9)},
        OBS_ENV_STATE: {"mean": torch.full((51,), 0.75), "std": torch.zeros(51)},
        ACTION: {"mean": torch.zeros(9), "std": torch.ones(9)},
    }
    pre, _ = make_pre_post_processors(cfg, dataset_stats=stats)
    out = pre({OBS_STATE: torch.zeros(9), OBS_ENV_STATE: torch.zeros(51), ACTION: torch.zeros(9)})
    torch.testing.assert_close(out[OBS_ENV_STATE], torch.full((1, 51), -0.75 / cfg.normalization_eps))


@pytest.mark.parametrize("path", sorted((Path(__file__).parents[2] / "configs").glob("train_maseil_*.json")))
def test_every_shipped_training_config_names_real_fields_that_validate(path):
    """A ready-to-run config with a misspelt or invalid policy field would fail at lerobot-train's first line."""
    policy = json.loads(path.read_text())["policy"]
    assert policy.pop("type") == "maseil"
    cfg = draccus.decode(MaseilConfig, policy)  # unknown fields and __post_init__'s checks raise here
    cfg.input_features, cfg.output_features = FEATURES["input_features"], FEATURES["output_features"]
    cfg.validate_features()
    for name, value in policy.items():
        assert getattr(cfg, name) == value, name
