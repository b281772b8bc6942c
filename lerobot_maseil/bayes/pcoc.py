"""PCOC: Bayesian prototypes for classification, one diagonal Gaussian per class j (maths.md).

Generative model: p ~ Dir(alpha0), z ~ Cat(p), mu_j ~ N(mu0_j, Lambda0_j^{-1}), phi | z = j ~ N(mu_j, Sigma_j),
all covariances diagonal. Natural parameters per class: precision Lambda_j and q_j = Lambda_j mu_j (the paper
writes Lambda^{-1} mu). A sample of class j updates

    Lambda_j <- Lambda_j + Sigma_j^{-1},   q_j <- q_j + Sigma_j^{-1} phi,   alpha_j <- alpha_j + 1

(the paper's eq. 10 has q_{t+1} on both sides; its eq. 11 adds a precision to a covariance). With latent labels
each sample adds with its responsibility w_j instead of 1 (soft update), still closed form. Predictive:

    log p(z = j, phi | eta) = log(alpha_j / sum alpha) + log N(phi; q_j / Lambda_j, 1 / Lambda_j + Sigma_j)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ._validate import check_tensor

LOG_2PI = math.log(2 * math.pi)


@dataclass(frozen=True)
class PcocStats:
    precision: Tensor  # Lambda_j (diagonal), (..., J, d)
    natural_mean: Tensor  # q_j = Lambda_j mu_j, (..., J, d)
    concentration: Tensor  # alpha_j, (..., J)

    @property
    def mean(self) -> Tensor:
        """Posterior mean of each class prototype, q_j / Lambda_j, (..., J, d)."""
        return self.natural_mean / self.precision


class PcocPrior(nn.Module):
    """Learnable theta = {mu0, Lambda0, Sigma, alpha0}; variances are exp(log) plus a floor, so positive."""

    def __init__(
        self,
        n_classes: int,
        dim: int,
        *,
        prior_var: float = 1.0,
        noise_var: float = 0.1,
        var_floor: float = 1e-4,
        concentration: float = 1.0,
        mean_init_std: float = 1.0,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        if n_classes < 1 or dim < 1:
            raise ValueError(f"n_classes, dim: expected >= 1, got {n_classes}, {dim}")
        if min(prior_var, noise_var, concentration) <= 0 or var_floor < 0:
            raise ValueError("prior_var, noise_var and concentration must be > 0, var_floor >= 0")
        self.var_floor = var_floor
        # Distinct prototypes at initialisation break the symmetry between classes.
        self.prior_mean = nn.Parameter(torch.randn(n_classes, dim, generator=generator) * mean_init_std)
        self.log_prior_var = nn.Parameter(torch.full((n_classes, dim), math.log(prior_var)))
        self.log_noise_var = nn.Parameter(torch.full((n_classes, dim), math.log(noise_var)))
        self.log_concentration = nn.Parameter(torch.full((n_classes,), math.log(concentration)))

    @property
    def noise_var(self) -> Tensor:
        """Sigma_j (diagonal), (J, d)."""
        return self.var_floor + self.log_noise_var.exp()

    def forward(self) -> PcocStats:
        """Prior statistics eta_0."""
        precision = 1.0 / (self.var_floor + self.log_prior_var.exp())
        return PcocStats(precision, precision * self.prior_mean, self.log_concentration.exp())


def _check(stats: PcocStats, noise_var: Tensor, phi: Tensor) -> tuple[int, int]:
    n_classes, dim = stats.precision.shape[-2:]
    check_tensor("stats.precision", stats.precision, min_ndim=2)
    check_tensor("stats.natural_mean", stats.natural_mean, shape=(n_classes, dim))
    check_tensor("stats.concentration", stats.concentration, shape=(n_classes,))
    check_tensor("noise_var", noise_var, shape=(n_classes, dim))
    check_tensor("phi", phi, shape=(dim,))
    if bool((noise_var <= 0).any()) or bool((stats.precision <= 0).any()):
        raise ValueError("noise_var and stats.precision must be strictly positive")
    return n_classes, dim


def soft_update(stats: PcocStats, noise_var: Tensor, phi: Tensor, weights: Tensor) -> PcocStats:
    """Responsibility-weighted update with a batch of samples phi (N, d), weights (N, J) >= 0.

    Lambda_j += (sum_i w_ij) / Sigma_j,  q_j += (sum_i w_ij phi_i) / Sigma_j,  alpha_j += sum_i w_ij.
    """
    n_classes, dim = _check(stats, noise_var, phi)
    if phi.ndim != 2:
        raise ValueError(f"phi: expected (N, {dim}), got {tuple(phi.shape)}")
    check_tensor("weights", weights, shape=(phi.shape[0], n_classes))
    if weights.ndim != 2:
        raise ValueError(f"weights: expected ({phi.shape[0]}, {n_classes}), got {tuple(weights.shape)}")
    if bool((weights < 0).any()):
        raise ValueError("weights: responsibilities must be >= 0")
    counts = weights.sum(0)  # (J,)
    weighted_sum = weights.transpose(0, 1) @ phi  # sum_i w_ij phi_i, (J, d)
    return PcocStats(
        stats.precision + counts[:, None] / noise_var,
        stats.natural_mean + weighted_sum / noise_var,
        stats.concentration + counts,
    )


def update(stats: PcocStats, noise_var: Tensor, phi: Tensor, labels: Tensor) -> PcocStats:
    """Hard update with labelled samples phi (N, d), labels (N,) int in [0, J)."""
    n_classes, dim = _check(stats, noise_var, phi)
    if phi.ndim != 2:
        raise ValueError(f"phi: expected (N, {dim}), got {tuple(phi.shape)}")
    if (
        not isinstance(labels, Tensor)
        or labels.dtype not in (torch.int32, torch.int64)
        or labels.shape != phi.shape[:1]
    ):
        raise ValueError(f"labels: expected an int tensor of shape ({phi.shape[0]},), got {labels!r:.80}")
    if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= n_classes):
        raise ValueError(
            f"labels: expected class ids in [0, {n_classes}), got range [{int(labels.min())}, {int(labels.max())}]"
        )
    counts = torch.zeros(n_classes, dtype=phi.dtype, device=phi.device).index_add_(
        0, labels, torch.ones_like(phi[:, 0])
    )
    sums = torch.zeros(n_classes, dim, dtype=phi.dtype, device=phi.device).index_add_(0, labels, phi)
    return PcocStats(
        stats.precision + counts[:, None] / noise_var,
        stats.natural_mean + sums / noise_var,
        stats.concentration + counts,
    )


def log_likelihood(stats: PcocStats, noise_var: Tensor, phi: Tensor) -> Tensor:
    """log p(phi | z = j, eta) = log N(phi; q_j / Lambda_j, 1 / Lambda_j + Sigma_j) for every class: phi (..., d)
    -> (..., J)."""
    _check(stats, noise_var, phi)
    var = 1.0 / stats.precision + noise_var  # predictive variance 1/Lambda_j + Sigma_j, (J, d)
    diff = phi[..., None, :] - stats.mean  # (..., J, d)
    return -0.5 * (LOG_2PI + var.log() + diff.square() / var).sum(-1)


def log_joint(stats: PcocStats, noise_var: Tensor, phi: Tensor) -> Tensor:
    """log p(z = j, phi | eta) for every class: phi (..., d) -> (..., J)."""
    log_prior = stats.concentration.log() - stats.concentration.sum(-1, keepdim=True).log()
    return log_prior + log_likelihood(stats, noise_var, phi)


def class_log_posterior(stats: PcocStats, noise_var: Tensor, phi: Tensor) -> Tensor:
    """log p(z = j | phi, eta): the softmax over classes of `log_joint`, (..., J)."""
    return torch.log_softmax(log_joint(stats, noise_var, phi), -1)
