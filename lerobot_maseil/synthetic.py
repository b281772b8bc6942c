"""Synthetic switching streams with known changepoints, and MOCA meta-training on them.

Used by the tests, `make demo-synthetic` and the benchmarks to check changepoint recovery where the truth is known:
- switching linear maps: y = W_k^T x + eps, a fresh W_k ~ N(0, I) per segment (the ALPaCA prior K0 = 0,
  P0 = I is then the true prior, with phi = x);
- switching sinusoids (as in the MOCA paper): y = A_k sin(x - p_k) + eps, which needs a learned backbone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .bayes import alpaca, moca, segmentation
from .networks import mlp


@dataclass(frozen=True)
class Stream:
    x: Tensor  # (B, T, n_x)
    y: Tensor  # (B, T, n_y)
    changepoints: Tensor  # bool (B, T): a new segment starts at t (t >= 1)
    segment_id: Tensor  # (B, T) index of the segment within its stream


def _segments(batch: int, steps: int, min_len: int, max_len: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    if not 1 <= min_len <= max_len:
        raise ValueError(f"segment lengths: expected 1 <= min_len <= max_len, got {min_len}, {max_len}")
    max_segments = steps // min_len + 1
    lengths = torch.randint(min_len, max_len + 1, (batch, max_segments), generator=generator)
    starts = torch.cumsum(lengths, 1) - lengths  # (B, S): start step of each segment
    t = torch.arange(steps)
    segment_id = (starts[:, None, :] <= t[None, :, None]).sum(-1) - 1  # (B, T)
    changepoints = torch.zeros(batch, steps, dtype=torch.bool)
    changepoints[:, 1:] = segment_id[:, 1:] != segment_id[:, :-1]
    return segment_id, changepoints


def switching_linear_stream(
    batch: int,
    steps: int,
    n_x: int = 4,
    n_y: int = 2,
    *,
    min_len: int = 20,
    max_len: int = 80,
    noise_std: float = 0.05,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
) -> Stream:
    g = torch.Generator().manual_seed(seed)
    segment_id, changepoints = _segments(batch, steps, min_len, max_len, g)
    maps = torch.randn(batch, steps // min_len + 1, n_x, n_y, generator=g, dtype=torch.float64)
    x = torch.randn(batch, steps, n_x, generator=g, dtype=torch.float64)
    w = maps[torch.arange(batch)[:, None], segment_id]  # (B, T, n_x, n_y)
    y = (x[..., None] * w).sum(-2) + noise_std * torch.randn(batch, steps, n_y, generator=g, dtype=torch.float64)
    return Stream(x.to(dtype), y.to(dtype), changepoints, segment_id)


def switching_sinusoid_stream(
    batch: int,
    steps: int,
    *,
    min_len: int = 20,
    max_len: int = 80,
    noise_std: float = 0.05,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
) -> Stream:
    g = torch.Generator().manual_seed(seed)
    segment_id, changepoints = _segments(batch, steps, min_len, max_len, g)
    n_seg = steps // min_len + 1
    amplitude = 0.1 + 4.9 * torch.rand(batch, n_seg, generator=g, dtype=torch.float64)
    phase = math.pi * torch.rand(batch, n_seg, generator=g, dtype=torch.float64)
    rows = torch.arange(batch)[:, None]
    x = -5 + 10 * torch.rand(batch, steps, 1, generator=g, dtype=torch.float64)
    y = amplitude[rows, segment_id][..., None] * torch.sin(x - phase[rows, segment_id][..., None])
    y = y + noise_std * torch.randn(batch, steps, 1, generator=g, dtype=torch.float64)
    return Stream(x.to(dtype), y.to(dtype), changepoints, segment_id)


def changepoint_f1(
    model: moca.Moca, stream: Stream, tolerance: int = 3, min_segment_length: int = 5, threshold: float = 0.5
) -> segmentation.BoundaryScore:
    """Boundary precision/recall/F1 of the smoothed rule on a stream, summed over its sequences."""
    _, smoothed = model.changepoint_posterior(stream.x, stream.y)
    found = segmentation.smoothed_changepoints(smoothed.changepoint_prob, threshold, min_segment_length)
    total = segmentation.BoundaryScore(0, 0, 0)
    for predicted, true in zip(
        segmentation.changepoint_steps(found), segmentation.changepoint_steps(stream.changepoints)
    ):
        total = total + segmentation.boundary_score(predicted, true, tolerance)
    return total


@dataclass
class MetaTrainResult:
    model: moca.Moca
    losses: list[float]  # mean per-step MOCA NLL per iteration


def meta_train_sinusoid(
    iterations: int = 300,
    *,
    batch: int = 16,
    steps: int = 100,
    n_phi: int = 32,
    hidden: tuple[int, ...] = (128, 128),
    max_run_length: int = 80,
    hazard: float = 0.02,
    lr: float = 3e-3,
    seed: int = 0,
    progress: bool = False,
) -> MetaTrainResult:
    """Meta-train an MLP backbone and the ALPaCA prior by minimising the MOCA NLL on fresh switching sinusoids."""
    torch.manual_seed(seed)
    model = moca.Moca(mlp(1, hidden, n_phi), alpaca.AlpacaPrior(n_phi, 1, noise_var=0.1), max_run_length, hazard=hazard)
    optimiser = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    iterator = range(iterations)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="meta-training MOCA on sinusoids")
    for i in iterator:
        stream = switching_sinusoid_stream(batch, steps, seed=seed * 100_003 + i + 1)
        loss = model(stream.x, stream.y).nll.mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    return MetaTrainResult(model, losses)
