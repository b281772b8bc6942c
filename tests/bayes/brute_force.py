"""Brute-force oracles: enumerate every segmentation of a short sequence (2^(T-1) of them)."""

from __future__ import annotations

import itertools
import math

import torch

from lerobot_maseil.bayes import alpaca


def segmentations(steps: int):
    """Every set of segment starts of a sequence of `steps` steps, as a tuple of starts beginning with 0."""
    for bits in itertools.product((0, 1), repeat=steps - 1):
        yield (0,) + tuple(t for t in range(1, steps) if bits[t - 1])


def segmentation_log_joints(prior: alpaca.Prior, phi, y, hazard: float):
    """[(starts, log p(y, segmentation))] under iid Bernoulli(hazard) changepoints and exact segment evidence."""
    steps = phi.shape[0]
    out = []
    for starts in segmentations(steps):
        ends = starts[1:] + (steps,)
        log_p = sum(alpaca.segment_log_evidence(prior, phi[s:e], y[s:e]) for s, e in zip(starts, ends))
        n_cp = len(starts) - 1
        log_p = log_p + n_cp * math.log(hazard) + (steps - 1 - n_cp) * math.log1p(-hazard)
        out.append((starts, log_p))
    return out


def log_evidence_and_marginals(prior, phi, y, hazard):
    """(log p(y_{1:T}), p(changepoint at t | y) for t = 0..T-1) by enumeration."""
    joints = segmentation_log_joints(prior, phi, y, hazard)
    log_ps = torch.stack([lp for _, lp in joints])
    total = torch.logsumexp(log_ps, 0)
    weights = (log_ps - total).exp()
    marginals = torch.zeros(phi.shape[0], dtype=phi.dtype)
    for (starts, _), w in zip(joints, weights):
        marginals[list(starts)] += w
    return total, marginals
