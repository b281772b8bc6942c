"""Configuration of the goal-conditioned MLP behaviour cloning baseline (`--policy.type=goal_bc`)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

BC_LOSSES = ("mse", "gaussian")


@PreTrainedConfig.register_subclass("goal_bc")
@dataclass
class GoalBCConfig(PreTrainedConfig):
    """The paper's BC baseline: an MLP from (robot state, environment state incl. the goal) to the action.

    The kitchen datasets' `observation.environment_state` ends with the goal of the task order, so the MLP is
    goal-conditioned without any extra input. One frame in, one action out (no chunking, no history).

    Args:
        hidden_dims: Hidden widths of the MLP.
        loss: "mse" (squared error of the normalised action) or "gaussian" (negative log-likelihood of a
            diagonal Gaussian with a state-dependent log-std; the action executed is its mean).
        min_log_std, max_log_std: Range the Gaussian's log-std is squashed into (normalised action units).
        normalization_eps: Added to the observations' standard deviations before normalising, as MASEIL does
            (lerobot_maseil.normalization): goal entries that every training order shares have std 0, and a new order's
            goal would otherwise be normalised to ~1e7.
        optimizer_lr, optimizer_weight_decay, optimizer_grad_clip_norm: AdamW preset.
    """

    n_obs_steps: int = 1
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "STATE": NormalizationMode.MEAN_STD,
            "ENV": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )
    normalization_eps: float = 0.05

    hidden_dims: list[int] = field(default_factory=lambda: [256, 256, 256])
    loss: str = "mse"
    min_log_std: float = -5.0
    max_log_std: float = 1.0

    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 10.0

    def __post_init__(self):
        super().__post_init__()
        if self.n_obs_steps != 1:
            raise ValueError(f"n_obs_steps: goal_bc reads one frame, expected 1, got {self.n_obs_steps}")
        if not self.hidden_dims or any(not isinstance(d, int) or d < 1 for d in self.hidden_dims):
            raise ValueError(f"hidden_dims: expected a non-empty list of integers >= 1, got {self.hidden_dims!r}")
        if self.loss not in BC_LOSSES:
            raise ValueError(f"loss: expected one of {BC_LOSSES}, got {self.loss!r}")
        if not self.min_log_std < self.max_log_std:
            raise ValueError(
                f"min_log_std, max_log_std: expected min < max, got {self.min_log_std}, {self.max_log_std}"
            )
        if not self.normalization_eps > 0:
            raise ValueError(f"normalization_eps: expected > 0, got {self.normalization_eps}")
        if not self.optimizer_lr > 0:
            raise ValueError(f"optimizer_lr: expected > 0, got {self.optimizer_lr}")
        if self.optimizer_weight_decay < 0 or self.optimizer_grad_clip_norm < 0:
            raise ValueError("optimizer_weight_decay, optimizer_grad_clip_norm: expected >= 0")

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay, grad_clip_norm=self.optimizer_grad_clip_norm
        )

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        if self.robot_state_feature is None or self.env_state_feature is None:
            raise ValueError(f"input_features: goal_bc needs {OBS_STATE!r} and {OBS_ENV_STATE!r} (objects and goal)")
        if self.action_feature is None:
            raise ValueError(f"output_features: goal_bc needs {ACTION!r}")
        if self.image_features:
            raise ValueError(f"input_features: goal_bc uses state only, got images {list(self.image_features)}")

    @property
    def input_dim(self) -> int:
        return self.robot_state_feature.shape[0] + self.env_state_feature.shape[0]

    @property
    def action_dim(self) -> int:
        return self.action_feature.shape[0]

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None
