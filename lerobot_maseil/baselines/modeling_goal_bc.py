"""Goal-conditioned MLP behaviour cloning (the paper's BC baseline) as a LeRobot policy."""

from __future__ import annotations

import math

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from torch import Tensor

from lerobot_maseil.baselines.configuration_goal_bc import GoalBCConfig
from lerobot_maseil.networks import mlp

LOG_2PI = math.log(2 * math.pi)


class GoalBCPolicy(PreTrainedPolicy):
    """a = MLP(state, environment state incl. goal); trained by MSE or a diagonal-Gaussian NLL."""

    config_class = GoalBCConfig
    name = "goal_bc"

    def __init__(self, config: GoalBCConfig, **kwargs):
        if not isinstance(config, GoalBCConfig):
            kind = getattr(config, "type", type(config).__name__)
            raise ValueError(f"config: this is a checkpoint of policy type {kind!r}, not 'goal_bc' (GoalBCPolicy)")
        super().__init__(config)
        config.validate_features()
        self.config = config
        outputs = config.action_dim * (2 if config.loss == "gaussian" else 1)
        self.net = mlp(config.input_dim, config.hidden_dims, outputs)

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self):
        pass  # no episode state

    def predictive(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor | None]:
        """Mean (B, da) and, for the Gaussian loss, log-std (B, da) of the normalised action."""
        for key in (OBS_STATE, OBS_ENV_STATE):
            if key not in batch:
                raise KeyError(f"batch: goal_bc needs {key!r}, got keys {sorted(batch)}")
        x = torch.cat([batch[OBS_STATE], batch[OBS_ENV_STATE]], -1)
        out = self.net(x)
        if self.config.loss == "mse":
            return out, None
        mean, raw = out.chunk(2, -1)
        lo, hi = self.config.min_log_std, self.config.max_log_std
        return mean, lo + (hi - lo) * torch.sigmoid(raw)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        action = batch[ACTION]
        if action.ndim != 2:
            raise ValueError(f"{ACTION}: expected one frame per sample (B, action_dim), got {tuple(action.shape)}")
        mean, log_std = self.predictive(batch)
        mse = (mean - action).pow(2).mean()
        if log_std is None:
            return mse, {"mse": mse.item()}
        nll = (0.5 * ((action - mean) / log_std.exp()).pow(2) + log_std + 0.5 * LOG_2PI).sum(-1).mean()
        return nll, {"mse": mse.item(), "nll": nll.item()}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        self.eval()
        return self.predictive(batch)[0][:, None]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        self.eval()
        return self.predictive(batch)[0]
