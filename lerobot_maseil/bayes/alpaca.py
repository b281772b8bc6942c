"""ALPaCA: Bayesian last-layer regression y^T = phi^T K + eps, eps ~ N(0, Sigma_eps), Sigma_eps diagonal.

Prior (matrix normal): vec K ~ N(vec K0, Sigma_eps (x) Lambda0^{-1}), so output k has weights
K[:, k] ~ N(K0[:, k], sigma_k^2 P0) with P0 = Lambda0^{-1}. Statistics after n points (maths.md):

    Lambda_n = Lambda0 + sum phi phi^T            Q_n = Q0 + sum phi y^T,   Q0 = Lambda0 K0
    K_n = Lambda_n^{-1} Q_n                       P_n = Lambda_n^{-1}

Posterior predictive (before y is seen): y | x ~ N(K_n^T phi, (1 + phi^T P_n phi) Sigma_eps).

Every function broadcasts over leading dimensions; a multi-head prior (one prior per skill) is a prior
whose tensors carry a leading head dimension, `(N, n_phi, n_y)` etc.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ._validate import check_mask, check_same_dtype, check_tensor

LOG_2PI = math.log(2 * math.pi)


@dataclass(frozen=True)
class Prior:
    """Matrix-normal prior on the last layer, with leading dims (...) for heads."""

    mean: Tensor  # K0, (..., n_phi, n_y)
    cov: Tensor  # P0 = Lambda0^{-1}, (..., n_phi, n_phi), positive definite
    noise_var: Tensor  # diag of Sigma_eps, (..., n_y)

    @property
    def cov_cholesky(self) -> Tensor:
        """C with P0 = C C^T, (..., n_phi, n_phi) lower triangular."""
        return torch.linalg.cholesky(self.cov)

    def double(self) -> Prior:
        """The same prior in float64 (where float32 rounding would break a Cholesky); differentiable."""
        return Prior(self.mean.double(), self.cov.double(), self.noise_var.double())

    def head(self, index: int | Tensor) -> Prior:
        """The prior of one head (or a batch of heads) of a multi-head prior; a covariance shared by the heads
        (cov (n_phi, n_phi) beside mean (N, n_phi, n_y)) is broadcast to the selected heads."""
        mean = self.mean[index]
        cov = self.cov[index] if self.cov.ndim == self.mean.ndim else self.cov.expand(*mean.shape[:-1], -1)
        return Prior(mean, cov, self.noise_var[index])


@dataclass(frozen=True)
class Stats:
    """ALPaCA statistics eta = {P, Q}: the covariance P = Lambda^{-1} and natural mean Q = Lambda K."""

    cov: Tensor  # P, (..., n_phi, n_phi)
    natural_mean: Tensor  # Q, (..., n_phi, n_y)

    @property
    def mean(self) -> Tensor:
        """Posterior mean K = P Q, (..., n_phi, n_y)."""
        return self.cov @ self.natural_mean


class AlpacaPrior(nn.Module):
    """Learnable prior theta = {K0, P0, Sigma_eps} (the backbone lives elsewhere).

    P0 = L L^T + diag(exp(d)) is positive definite by construction; Sigma_eps = floor + exp(log_var) keeps
    the noise away from zero so that a perfect fit cannot drive the likelihood to infinity.
    With `n_heads`, every tensor gets a leading head dimension (multi-head ALPaCA, one prior per skill);
    `mean_init_std` > 0 draws distinct K0 per head, which breaks the symmetry between skills. With
    `shared_cov` the heads share one P0 (they differ in K0 and Sigma_eps): scoring S segments under N heads
    then factorises one (S, n_phi, n_phi) matrix instead of (S, N, n_phi, n_phi), N times less work.
    """

    def __init__(
        self,
        n_phi: int,
        n_y: int,
        n_heads: int | None = None,
        *,
        prior_var: float = 1.0,
        noise_var: float = 0.1,
        noise_var_floor: float = 1e-4,
        mean_init_std: float = 0.0,
        shared_cov: bool = False,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        for name, value in (("n_phi", n_phi), ("n_y", n_y)):
            if value < 1:
                raise ValueError(f"{name}: expected >= 1, got {value}")
        if n_heads is not None and n_heads < 1:
            raise ValueError(f"n_heads: expected >= 1 or None, got {n_heads}")
        if prior_var <= 0 or noise_var <= noise_var_floor or noise_var_floor < 0:
            raise ValueError(
                f"need prior_var > 0 and noise_var > noise_var_floor >= 0, got {prior_var}, {noise_var}, {noise_var_floor}"
            )
        heads = () if n_heads is None else (n_heads,)
        self.n_phi, self.n_y, self.n_heads = n_phi, n_y, n_heads
        self.noise_var_floor = noise_var_floor
        mean = torch.randn(*heads, n_phi, n_y, generator=generator) * mean_init_std
        self.mean = nn.Parameter(mean)  # K0
        # A small non-zero factor: at L = 0 the gradient of L L^T vanishes and L would never move.
        cov_heads = () if shared_cov else heads
        eye = torch.eye(n_phi).expand(*cov_heads, n_phi, n_phi)
        self.cov_factor = nn.Parameter(0.1 * math.sqrt(prior_var) * eye.clone())  # L
        self.log_cov_diag = nn.Parameter(torch.full((*cov_heads, n_phi), math.log(0.99 * prior_var)))  # d
        self.log_noise_var = nn.Parameter(torch.full((*heads, n_y), math.log(noise_var - noise_var_floor)))

    def forward(self) -> Prior:
        factor = self.cov_factor
        cov = factor @ factor.transpose(-1, -2) + torch.diag_embed(self.log_cov_diag.exp())
        return Prior(self.mean, cov, self.noise_var_floor + self.log_noise_var.exp())


def _check_prior(prior: Prior) -> tuple[int, int]:
    n_phi, n_y = prior.mean.shape[-2:]
    check_tensor("prior.mean", prior.mean, min_ndim=2)
    check_tensor("prior.cov", prior.cov, shape=(n_phi, n_phi))
    check_tensor("prior.noise_var", prior.noise_var, shape=(n_y,))
    if bool((prior.noise_var <= 0).any()):
        raise ValueError("prior.noise_var: expected strictly positive variances")
    return n_phi, n_y


def _check_xy(phi: Tensor, y: Tensor | None, n_phi: int, n_y: int, min_ndim: int) -> None:
    check_tensor("phi", phi, shape=(n_phi,), min_ndim=min_ndim)
    if y is not None:
        check_tensor("y", y, shape=(n_y,), min_ndim=min_ndim)
        check_same_dtype(phi=phi, y=y)
        if phi.shape[:-1] != y.shape[:-1]:
            raise ValueError(f"phi and y: leading shapes differ, {tuple(phi.shape)} vs {tuple(y.shape)}")


def prior_stats(prior: Prior) -> Stats:
    """eta_0 = {P0, Q0} with Q0 = Lambda0 K0 (the paper's Q0 = Lambda0^{-1} W0 is wrong)."""
    _check_prior(prior)
    natural_mean = torch.cholesky_solve(prior.mean, prior.cov_cholesky)  # Lambda0 K0 = P0^{-1} K0
    return Stats(prior.cov, natural_mean)


def batch_posterior(prior: Prior, phi: Tensor, y: Tensor, mask: Tensor | None = None) -> Stats:
    """Posterior statistics after the points (phi_i, y_i) in one go: Lambda_n = Lambda0 + Phi^T Phi, Q_n = Q0 + Phi^T Y.

    phi: (..., L, n_phi), y: (..., L, n_y), mask: (..., L) bool (False = ignore the point).
    """
    n_phi, n_y = _check_prior(prior)
    _check_xy(phi, y, n_phi, n_y, min_ndim=2)
    mask = check_mask("mask", mask, phi.shape[:-1])
    if mask is not None:
        phi, y = phi * mask[..., None], y * mask[..., None]
    # One solve per call (no gradient path needs speed here), so it runs in float64: a long demo's Gram
    # matrix of large, nearly collinear float32 features loses its small directions to rounding and stops
    # being positive definite (a 200-step kitchen demo did).
    dtype = phi.dtype
    prior = prior.double()
    phi, y = phi.double(), y.double()
    eta0 = prior_stats(prior)
    natural_mean = eta0.natural_mean + phi.transpose(-1, -2) @ y  # Q_n
    # P_n = (Lambda0 + Phi^T Phi)^{-1} in whitened form, P0 = C C^T: P_n = C (I + C^T Phi^T Phi C)^{-1} C^T;
    # the matrix factorised is >= I, where the direct form inverts Lambda0 first.
    chol = prior.cov_cholesky  # C, (..., n_phi, n_phi)
    psi = phi @ chol  # whitened features, (..., L, n_phi)
    eye = torch.eye(n_phi, dtype=phi.dtype, device=phi.device)
    a_chol = torch.linalg.cholesky(eye + psi.transpose(-1, -2) @ psi)  # L_A, (..., n_phi, n_phi)
    root = torch.linalg.solve_triangular(a_chol, chol.transpose(-1, -2), upper=False)  # L_A^{-1} C^T
    return Stats((root.transpose(-1, -2) @ root).to(dtype), natural_mean.to(dtype))


def recursive_update(stats: Stats, phi: Tensor, y: Tensor) -> Stats:
    """One point, Sherman-Morrison: P <- P - (P phi)(P phi)^T / (1 + phi^T P phi), Q <- Q + phi y^T.

    phi: (..., n_phi), y: (..., n_y). (The paper's eq. 4 is transposed.)
    """
    n_phi, n_y = stats.natural_mean.shape[-2:]
    _check_xy(phi, y, n_phi, n_y, min_ndim=1)
    cov_phi = (stats.cov @ phi[..., None])[..., 0]  # P phi, (..., n_phi)
    scale = 1.0 + (phi * cov_phi).sum(-1)  # s = 1 + phi^T P phi, (...)
    cov = stats.cov - cov_phi[..., :, None] * cov_phi[..., None, :] / scale[..., None, None]
    natural_mean = stats.natural_mean + phi[..., :, None] * y[..., None, :]
    return Stats(cov, natural_mean)


def predictive(stats: Stats, noise_var: Tensor, phi: Tensor) -> tuple[Tensor, Tensor]:
    """Posterior predictive mean K^T phi and variance (1 + phi^T P phi) sigma^2, each (..., n_y)."""
    n_phi, n_y = stats.natural_mean.shape[-2:]
    _check_xy(phi, None, n_phi, n_y, min_ndim=1)
    cov_phi = (stats.cov @ phi[..., None])[..., 0]  # P phi, (..., n_phi)
    mean = (stats.natural_mean.transpose(-1, -2) @ cov_phi[..., None])[..., 0]  # Q^T P phi = K^T phi
    scale = 1.0 + (phi * cov_phi).sum(-1, keepdim=True)  # (..., 1)
    return mean, scale * noise_var


def gaussian_log_prob(y: Tensor, mean: Tensor, var: Tensor) -> Tensor:
    """log N(y; mean, diag(var)) summed over the last dimension."""
    return -0.5 * (LOG_2PI + var.log() + (y - mean).square() / var).sum(-1)


def log_predictive_prob(stats: Stats, noise_var: Tensor, phi: Tensor, y: Tensor) -> Tensor:
    """log p(y | x, eta) under the posterior predictive; `stats` must not yet include (x, y). Shape (...)."""
    n_phi, n_y = stats.natural_mean.shape[-2:]
    _check_xy(phi, y, n_phi, n_y, min_ndim=1)
    mean, var = predictive(stats, noise_var, phi)
    return gaussian_log_prob(y, mean, var)


@dataclass(frozen=True)
class SegmentStats:
    """Sufficient statistics of segments, shared by every head that scores them; float64 whatever the input
    (the Gram matrix of a long segment of large float32 features loses its small directions to rounding and
    can stop being positive semi-definite: a resumed kitchen training run stopped on it)."""

    gram: Tensor  # Phi^T Phi, (..., n_phi, n_phi)
    cross: Tensor  # Phi^T Y, (..., n_phi, n_y)
    y_sq: Tensor  # diag(Y^T Y), (..., n_y)
    count: Tensor  # number of points n, (...)


def segment_statistics(phi: Tensor, y: Tensor, mask: Tensor | None = None) -> SegmentStats:
    """Gram statistics of segments: phi (..., L, n_phi), y (..., L, n_y), mask (..., L) bool."""
    check_tensor("phi", phi, min_ndim=2)
    check_tensor("y", y, min_ndim=2)
    check_same_dtype(phi=phi, y=y)
    if phi.shape[:-1] != y.shape[:-1]:
        raise ValueError(f"phi and y: leading shapes differ, {tuple(phi.shape)} vs {tuple(y.shape)}")
    mask = check_mask("mask", mask, phi.shape[:-1])
    phi, y = phi.double(), y.double()
    if mask is None:
        count = torch.full(phi.shape[:-2], phi.shape[-2], dtype=phi.dtype, device=phi.device)
    else:
        phi, y = phi * mask[..., None], y * mask[..., None]
        count = mask.sum(-1).to(phi.dtype)
    phi_t = phi.transpose(-1, -2)
    return SegmentStats(phi_t @ phi, phi_t @ y, y.square().sum(-2), count)


def log_evidence(prior: Prior, seg: SegmentStats) -> Tensor:
    """Closed-form log p(Y | Phi) of whole segments (maths.md), broadcasting prior (...) against segments (...).

        log p = -(n n_y/2) log 2pi - (n/2) sum_k log sigma_k^2 - (n_y/2) (log|Lambda_n| - log|Lambda0|)
                - 1/2 sum_k [(Y^T Y)_kk + (Q0^T P0 Q0)_kk - (Q_n^T P_n Q_n)_kk] / sigma_k^2

    computed in the whitened basis psi = C^T phi (P0 = C C^T), where the bracket is the residual
    E = Y - Phi K0 seen through (I + Psi Psi^T)^{-1}: diag(E^T E) - |L_A^{-1} C^T Phi^T E|^2 with
    A = I + C^T Phi^T Phi C = L_A L_A^T (Woodbury). Same value, without the cancellation of the raw form.
    To score every head of a multi-head prior (N, ...) on segments (S, ...), pass segment stats
    unsqueezed to (S, 1, ...): the result is (S, N).
    """
    prior, seg, out_dtype = _checked_double(prior, seg)
    chol = prior.cov_cholesky  # C, (..., n_phi, n_phi)
    gram_k0 = seg.gram @ prior.mean  # Phi^T Phi K0, (..., n_phi, n_y)
    whitened_gram = chol.transpose(-1, -2) @ seg.gram @ chol  # C^T Phi^T Phi C, (..., n_phi, n_phi)
    whitened_cross = chol.transpose(-1, -2) @ (seg.cross - gram_k0)  # C^T Phi^T E, (..., n_phi, n_y)
    return _evidence(prior, seg, gram_k0, whitened_gram, whitened_cross).to(out_dtype)


def _checked_double(prior: Prior, seg: SegmentStats) -> tuple[Prior, SegmentStats, torch.dtype]:
    """The prior and segment statistics checked and in float64 (one small Cholesky per segment and head: cheap
    next to the E-step), with the prior's dtype, which the evidence is returned in; gradients flow through the
    casts."""
    n_phi, n_y = _check_prior(prior)
    check_tensor("seg.gram", seg.gram, shape=(n_phi, n_phi))
    check_tensor("seg.cross", seg.cross, shape=(n_phi, n_y))
    seg64 = SegmentStats(*(x.double() for x in (seg.gram, seg.cross, seg.y_sq, seg.count)))
    return prior.double(), seg64, prior.mean.dtype


def _evidence(
    prior: Prior, seg: SegmentStats, gram_k0: Tensor, whitened_gram: Tensor, whitened_cross: Tensor
) -> Tensor:
    """log p(Y | Phi) (`log_evidence`'s formula) from the segments' statistics and their products with the prior,
    float64, broadcast: gram_k0 = Phi^T Phi K0, whitened_gram = C^T Phi^T Phi C, whitened_cross = C^T Phi^T E."""
    n_phi, n_y = prior.mean.shape[-2:]
    k0 = prior.mean
    residual_sq = seg.y_sq - 2 * (k0 * seg.cross).sum(-2) + (k0 * gram_k0).sum(-2)  # diag(E^T E), (..., n_y)
    eye = torch.eye(n_phi, dtype=whitened_gram.dtype, device=whitened_gram.device)
    # log|Lambda_n| - log|Lambda0| = log|A|, and |L_A^{-1} C^T Phi^T E|^2 per action dimension, (..., n_y)
    log_det_ratio, explained = _PosteriorTerms.apply(eye + whitened_gram, whitened_cross)
    n = seg.count
    return -0.5 * (
        n * n_y * LOG_2PI
        + n * prior.noise_var.log().sum(-1)
        + n_y * log_det_ratio
        + ((residual_sq - explained) / prior.noise_var).sum(-1)
    )


class _PosteriorTerms(torch.autograd.Function):
    """(log|A| (...), diag(B^T A^{-1} B) (..., k)) of a positive-definite A (..., n, n) (its symmetric part) and
    B (..., n, k), broadcast, with their gradients in closed form: d log|A| / dA = A^{-1} and
    d b^T A^{-1} b = -A^{-1} b b^T A^{-1} dA + 2 A^{-1} b . db, from one Cholesky and its inverse per matrix.

    Why not autograd through cholesky and solve_triangular: their backward is two more n x n triangular solves
    per (segment, head) pair, each a LAPACK call on a 32 x 32 matrix, where this is one batched matrix product
    (measured, 40 segments x 7 heads, n = 32, k = 9, forward + backward: 8.4 -> 2.8 ms; the evidence's share of the
    kitchen config's training step)."""

    @staticmethod
    def forward(ctx, a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
        a_chol, info = torch.linalg.cholesky_ex(0.5 * (a + a.transpose(-1, -2)))  # L_A, (..., n, n)
        if bool((info != 0).any()):
            raise ValueError(
                "seg.gram: I + C^T Phi^T Phi C is not positive definite even in float64; rescale the features"
            )
        a_inv = torch.cholesky_inverse(a_chol)  # A^{-1}, (..., n, n)
        solved = a_inv @ b  # A^{-1} B, (..., n, k)
        ctx.save_for_backward(a_inv, solved)
        ctx.shapes = a.shape, b.shape
        return 2 * a_chol.diagonal(dim1=-2, dim2=-1).log().sum(-1), (b * solved).sum(-2)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_log_det: Tensor, grad_explained: Tensor) -> tuple[Tensor, Tensor]:
        a_inv, solved = ctx.saved_tensors
        a_shape, b_shape = ctx.shapes
        weighted = solved * grad_explained[..., None, :]  # A^{-1} B diag(g), (..., n, k)
        # each term summed over what it was broadcast along (A shared by the heads: (S, 1) against B's (S, N))
        grad_a = (grad_log_det[..., None, None] * a_inv).sum_to_size(a_shape)
        grad_a = grad_a - (weighted @ solved.transpose(-1, -2)).sum_to_size(a_shape)
        return grad_a, (2 * weighted).sum_to_size(b_shape)


def segment_log_evidence(prior: Prior, phi: Tensor, y: Tensor, mask: Tensor | None = None) -> Tensor:
    """log p(Y | Phi) of segments phi (..., L, n_phi), y (..., L, n_y): see `log_evidence`."""
    n_phi, n_y = _check_prior(prior)
    _check_xy(phi, y, n_phi, n_y, min_ndim=2)
    return log_evidence(prior, segment_statistics(phi, y, mask))


def score_heads_prior_predictive(prior: Prior, phi: Tensor, y: Tensor, mask: Tensor) -> Tensor:
    """sum_t log N(y_t; K0^T phi_t, (1 + phi_t^T P0 phi_t) Sigma_eps) of every segment under every head's prior
    alone, each step predicted with no step of its segment seen: (S, N) from a multi-head prior (N, ...) and
    segments phi (S, L, n_phi), y (S, L, n_y), mask (S, L) bool.

    The evidence of a segment, sum_t log p(y_t | y_<t), sees its own earlier steps: a broad P0 lets the
    conditioning fit each segment while K0 itself need not act. This term asks K0 to."""
    n_phi, n_y = _check_prior(prior)
    _check_xy(phi, y, n_phi, n_y, min_ndim=3)
    if prior.mean.ndim != 3:
        raise ValueError(f"prior.mean: expected a multi-head prior (N, n_phi, n_y), got {tuple(prior.mean.shape)}")
    mask = check_mask("mask", mask, phi.shape[:-1])
    mean = torch.einsum("slp,npy->snly", phi, prior.mean)  # K0^T phi, (S, N, L, n_y)
    if prior.cov.ndim == 3:
        quad = torch.einsum("slp,npq,slq->snl", phi, prior.cov, phi)  # phi^T P0 phi, (S, N, L)
    else:
        quad = ((phi @ prior.cov) * phi).sum(-1)[:, None]  # one P0 for every head, (S, 1, L)
    var = (1.0 + quad)[..., None] * prior.noise_var[None, :, None, :]  # (S, N, L, n_y)
    per_step = gaussian_log_prob(y[:, None], mean, var)  # (S, N, L)
    return (per_step * mask[:, None]).sum(-1)


def score_heads(prior: Prior, seg: SegmentStats) -> Tensor:
    """Log evidence of every segment (S,) under every head (N,) of a multi-head prior: (S, N).

    `log_evidence` on every (segment, head) pair, with the pairs' products formed as whole-batch matrix
    products: Phi^T Phi C over all pairs is one (S n_phi, n_phi) x (n_phi, N n_phi) product, and C^T times it
    one product per head, where broadcast matmuls would make S x N products of n_phi x n_phi matrices
    (measured, S = 30, N = 7, n_phi = 32, forward + backward: 30 -> 12 ms for C^T Phi^T Phi C). Each pair still
    costs one n_phi x n_phi Cholesky.
    """
    if prior.mean.ndim != 3:
        raise ValueError(f"prior.mean: expected a multi-head prior (N, n_phi, n_y), got {tuple(prior.mean.shape)}")
    if seg.gram.ndim != 3:
        raise ValueError(f"seg.gram: expected a batch of segments (S, n_phi, n_phi), got {tuple(seg.gram.shape)}")
    prior, seg, out_dtype = _checked_double(prior, seg)
    chol = prior.cov_cholesky  # C, (N, n_phi, n_phi), or (n_phi, n_phi) shared by the heads
    gram_k0 = torch.einsum("sij,njk->snik", seg.gram, prior.mean)  # Phi^T Phi K0, (S, N, n_phi, n_y)
    cross_error = seg.cross[:, None] - gram_k0  # Phi^T E, (S, N, n_phi, n_y)
    if chol.ndim == 3:
        gram_chol = torch.einsum("sij,njk->snik", seg.gram, chol)  # Phi^T Phi C, (S, N, n_phi, n_phi)
        whitened_gram = torch.einsum("nji,snjk->snik", chol, gram_chol)  # C^T Phi^T Phi C
        whitened_cross = torch.einsum("nji,snjk->snik", chol, cross_error)  # C^T Phi^T E, (S, N, n_phi, n_y)
    else:
        whitened_gram = (chol.transpose(-1, -2) @ seg.gram @ chol)[:, None]  # one per segment, (S, 1, ...)
        whitened_cross = torch.einsum("ji,snjk->snik", chol, cross_error)
    per_pair = SegmentStats(seg.gram[:, None], seg.cross[:, None], seg.y_sq[:, None], seg.count[:, None])
    return _evidence(prior, per_pair, gram_k0, whitened_gram, whitened_cross).to(out_dtype)
