"""adamw_fused: LeRobot's AdamW settings, torch's fused step, the same updates as the unfused AdamW."""

import torch
from lerobot.optim import AdamWConfig, OptimizerConfig

from lerobot_maseil.optimizers import FusedAdamWConfig


def _trained(config: AdamWConfig) -> list[torch.Tensor]:
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    optimizer = config.build(net.parameters())
    for step in range(5):
        x = torch.randn(16, 4, generator=torch.Generator().manual_seed(step))
        net(x).square().mean().backward()
        optimizer.step()
        optimizer.zero_grad()
    return [p.detach().clone() for p in net.parameters()]


def test_fused_adamw_steps_as_lerobots_adamw_with_the_same_settings():
    settings = {"lr": 1e-2, "weight_decay": 1e-3, "grad_clip_norm": 10.0}
    fused = FusedAdamWConfig(**settings)
    assert OptimizerConfig.get_choice_class("adamw_fused") is FusedAdamWConfig  # --optimizer.type=adamw_fused
    net = torch.nn.Linear(2, 2)
    assert fused.build(net.parameters()).defaults["fused"] is True  # CPU has the fused kernel
    for got, want in zip(_trained(fused), _trained(AdamWConfig(**settings)), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-7)
