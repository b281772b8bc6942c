"""Small network builders shared by the policy and the synthetic experiments."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


def mlp(in_dim: int, hidden_dims: Sequence[int], out_dim: int) -> nn.Sequential:
    """Linear-ReLU layers of the given widths, then a linear output layer (the backbones phi(x))."""
    layers: list[nn.Module] = []
    for width in hidden_dims:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


# What one more time step of an LSTM call costs on CPU, in rows of batch: a call's fwd + bwd time grows as
# steps x (STEP_OVERHEAD_ROWS + rows) (measured, 2 layers of 128, 2 threads: 10 ms + 1.7 ms per row per
# 100 steps; 6 is the fixed part in rows).
STEP_OVERHEAD_ROWS = 6


def length_groups(lengths: Sequence[int], step_overhead_rows: float = STEP_OVERHEAD_ROWS) -> list[list[int]]:
    """Indices of sequences grouped by length so that running each group padded to its own longest costs least:
    the groups are runs of the sorted lengths chosen by dynamic programming over the cost
    sum_g max_len(g) x (step_overhead_rows + rows(g)), an exact split of O(S^2) work for S sequences."""
    order = sorted(range(len(lengths)), key=lambda i: lengths[i])
    sorted_lengths = [lengths[i] for i in order]
    n = len(order)
    best = [0.0] + [float("inf")] * n  # best[k]: least cost of the k shortest sequences
    split = [0] * (n + 1)
    for end in range(1, n + 1):
        longest = sorted_lengths[end - 1]  # a group ending at `end` is padded to its last (longest) length
        for start in range(end):
            cost = best[start] + longest * (step_overhead_rows + end - start)
            if cost < best[end]:
                best[end], split[end] = cost, start
    groups, end = [], n
    while end > 0:
        groups.append(order[split[end] : end])
        end = split[end]
    return groups[::-1]


def last_outputs(lstm: nn.LSTM, values: Tensor, lengths: Tensor) -> Tensor:
    """Output of a batch_first LSTM at each sequence's last real step: values (S, L, D) zero-padded past
    lengths (S,) -> (S, hidden). The LSTM is causal, so the output at step length - 1 never sees the padding;
    it runs on groups of similar length (`length_groups`), each cut to its own longest, instead of the whole
    batch padded to the longest one (the same outputs, a third to a half of the steps on kitchen segments)."""
    groups = length_groups(lengths.tolist())
    lasts = []
    for group in groups:
        rows = torch.tensor(group, device=values.device)
        group_lengths = lengths[rows]
        out, _ = lstm(values[rows, : int(group_lengths.max())])  # (G, L_g, hidden)
        lasts.append(out[torch.arange(len(group), device=out.device), group_lengths - 1])
    order = torch.tensor([i for group in groups for i in group], device=values.device)
    return torch.cat(lasts)[torch.argsort(order)]  # back to the input's order, (S, hidden)
