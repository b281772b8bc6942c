"""`--optimizer.type=adamw_fused`: LeRobot's AdamW, stepped by torch's fused kernel where the parameters' device
has one (CPU and CUDA). The same update rule; on CPU torch's default is a Python loop over the parameter
tensors, 3.2 ms a step for MASEIL's 38 tensors against 0.5 ms fused (measured, 2 threads)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from lerobot.optim import AdamWConfig, OptimizerConfig

FUSED_DEVICES = ("cpu", "cuda")


@OptimizerConfig.register_subclass("adamw_fused")
@dataclass
class FusedAdamWConfig(AdamWConfig):
    def build(self, params) -> torch.optim.Optimizer:
        kwargs = asdict(self)
        kwargs.pop("grad_clip_norm")
        params = list(params)
        tensors = [p for group in params for p in (group["params"] if isinstance(group, dict) else [group])]
        fused = bool(tensors) and all(p.device.type in FUSED_DEVICES and p.is_floating_point() for p in tensors)
        return torch.optim.AdamW(params, **kwargs, fused=fused or None)
