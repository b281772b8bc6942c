"""MOCA: Bayesian online changepoint detection over run lengths, with ALPaCA as the predictive model.

Run length r_t = number of points of the current segment seen before step t, r in {0..R-1}; the last bin
absorbs (it means "R-1 or more", with statistics of the last R-1 points). Hypothesis r at step t carries the
ALPaCA statistics of the points t-r..t-1 only. With hazard lambda (iid Bernoulli changepoints):

    ll[t, r]   = log p(y_t | x_t, eta_{t-1}[r])                  run-length predictive, (B, T, R)
    loss_t     = -logsumexp_r(ll[t, r] + log b_t(r))              -log p(y_t | y_{1:t-1})
    post_t(r)  = softmax_r(ll[t, r] + log b_t(r))                 p(r_t = r | y_{1:t})
    b_{t+1}(0) = lambda,  b_{t+1}(r+1) = (1 - lambda) post_t(r),  b_{t+1}(R-1) += (1 - lambda) post_t(R-1)

sum_t loss_t = -log p(y_{1:T} | x_{1:T}) exactly when R >= T. This module holds the filter, the smoother
and `Moca` (the learnable parts); the run-length predictive ll, in its four forms, is
`run_length_predictive.run_length_log_predictive` (also importable from here).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from . import _native, alpaca
from ._validate import LOG_ZERO, check_prefix_mask, check_tensor
from .run_length_predictive import (  # noqa: F401  (re-exported: moca.run_length_log_predictive is the public name)
    DEFAULT_BLOCK_SIZE,
    PredictiveMethod,
    run_length_log_predictive,
    time_to_window,
    window_to_time,
)


@dataclass(frozen=True)
class FilterOutput:
    nll: Tensor  # -log p(y_t | y_{1:t-1}, x_{1:t}), 0 at padded steps, (B, T)
    log_belief: Tensor  # log b_t(r) = log p(r_t = r | y_{1:t-1}), before y_t, (B, T, R)
    log_posterior: Tensor  # log p(r_t = r | y_{1:t}), after y_t, (B, T, R)


def _hazard_logs(hazard_logit: Tensor | float, batch: int, like: Tensor) -> tuple[Tensor, Tensor]:
    """(log lambda, log(1 - lambda)) as (B, 1) from a scalar or per-sequence (B,) logit."""
    logit = torch.as_tensor(hazard_logit, dtype=like.dtype, device=like.device)
    if logit.ndim > 1 or (logit.ndim == 1 and logit.shape[0] != batch):
        raise ValueError(f"hazard_logit: expected a scalar or shape ({batch},), got {tuple(logit.shape)}")
    if not bool(torch.isfinite(logit).all()):
        raise ValueError("hazard_logit: contains NaN or inf")
    logit = logit.reshape(-1, 1).expand(batch, 1)
    return F.logsigmoid(logit), F.logsigmoid(-logit)


def _grow(log_posterior: Tensor, log_hazard: Tensor, log_stay: Tensor) -> Tensor:
    """Prior belief of the next step, (B, R): a changepoint with prob lambda, else r -> r + 1 (last bin absorbs)."""
    absorbed = torch.logaddexp(log_posterior[:, -2:-1], log_posterior[:, -1:])  # both go to R-1
    return torch.cat([log_hazard, log_stay + log_posterior[:, :-2], log_stay + absorbed], 1)


_EXP_FLOOR = 80.0


def _finite_logsumexp(x: Tensor) -> Tensor:
    """logsumexp over the last dim, keepdim, for finite x (log 0 is LOG_ZERO here, never -inf).

    torch.logsumexp also guards against infinite maxima, which costs a third of the filter's time per step;
    the shift is a constant, so it is detached (the gradient is softmax(x) either way). Terms more than
    _EXP_FLOOR below the maximum are clamped there: they weigh < e^-80 against the maximum's 1 (far below
    float64 resolution), and exp of huge negative or underflowing arguments runs ~10x slower on CPU."""
    shift = x.detach().amax(-1, keepdim=True)
    return shift + (x - shift).clamp(min=-_EXP_FLOOR).exp().sum(-1, keepdim=True).log()


def run_length_filter(log_predictive: Tensor, hazard_logit: Tensor | float, mask: Tensor | None = None) -> FilterOutput:
    """Filter the run-length belief through a sequence, from b_1 = delta(r = 0).

    log_predictive: ll (B, T, R) from `run_length_log_predictive`; hazard_logit: logit(lambda), scalar or (B,);
    mask: (B, T) bool with padding at the end. At a padded step the belief is carried unchanged and the
    loss is 0, so a padded batch gives each sequence exactly the result it gets alone.
    """
    check_tensor("log_predictive", log_predictive, shape=(None, None, None))
    if log_predictive.ndim != 3 or log_predictive.shape[-1] < 2:
        raise ValueError(f"log_predictive: expected (B, T, R) with R >= 2, got {tuple(log_predictive.shape)}")
    batch, steps, runs = log_predictive.shape
    mask = check_prefix_mask("mask", mask, (batch, steps))
    log_hazard, log_stay = _hazard_logs(hazard_logit, batch, log_predictive)
    if _native.serves(log_predictive, log_hazard, differentiable=True):
        return FilterOutput(
            *_native.run_length_filter(log_predictive, log_hazard, log_stay, mask, LOG_ZERO, _EXP_FLOOR)
        )
    log_belief = torch.full((batch, runs), LOG_ZERO, dtype=log_predictive.dtype, device=log_predictive.device)
    log_belief[:, 0] = 0.0
    log_evidences, beliefs, posteriors = [], [], []
    # unbind, not log_predictive[:, t]: the backward of T slices would write T zero-filled (B, T, R) gradients.
    for t, ll_t in enumerate(log_predictive.unbind(1)):
        joint = ll_t + log_belief  # log p(y_t, r_t | y_{1:t-1}), (B, R)
        log_evidence = _finite_logsumexp(joint)  # log p(y_t | y_{1:t-1}), (B, 1)
        log_posterior = joint - log_evidence
        beliefs.append(log_belief)
        posteriors.append(log_posterior)
        log_evidences.append(log_evidence)
        next_belief = _grow(log_posterior, log_hazard, log_stay)
        log_belief = next_belief if mask is None else torch.where(mask[:, t, None], next_belief, log_belief)
    nll = -torch.cat(log_evidences, 1)
    if mask is not None:
        nll = torch.where(mask, nll, torch.zeros((), dtype=nll.dtype))
    return FilterOutput(nll, torch.stack(beliefs, 1), torch.stack(posteriors, 1))


@dataclass(frozen=True)
class SmootherOutput:
    log_marginal: Tensor  # log p(r_t = r | y_{1:T}), (B, T, R)
    changepoint_prob: Tensor  # p(r_t = 0 | y_{1:T}): a new segment starts at t (1 at t = 0), (B, T)


def run_length_smoother(
    log_predictive: Tensor, filtered: FilterOutput, hazard_logit: Tensor | float, mask: Tensor | None = None
) -> SmootherOutput:
    """Backward pass over the same run-length HMM: p(r_t | whole sequence), and so p(changepoint at t | all).

    log beta_t(r) = log p(y_{t+1:T} | r_t = r, y_{1:t}), normalised each step (only ratios over r matter):
    beta_t(r) = lambda ll_{t+1}(0) beta_{t+1}(0) + (1 - lambda) ll_{t+1}(r') beta_{t+1}(r'), r' = min(r+1, R-1).
    Padded steps (mask False) contribute nothing.
    """
    check_tensor("log_predictive", log_predictive, shape=(None, None, None))
    batch, steps, runs = log_predictive.shape
    if filtered.log_posterior.shape != log_predictive.shape:
        raise ValueError(
            f"filtered: expected the filter output of this log_predictive {tuple(log_predictive.shape)}, "
            f"got log_posterior {tuple(filtered.log_posterior.shape)}"
        )
    mask = check_prefix_mask("mask", mask, (batch, steps))
    log_hazard, log_stay = _hazard_logs(hazard_logit, batch, log_predictive)
    if _native.serves(log_predictive, filtered.log_posterior, log_hazard):
        outputs = _native.run_length_smoother(
            log_predictive, filtered.log_posterior, log_hazard, log_stay, mask, _EXP_FLOOR
        )
        return SmootherOutput(*(x.to(log_predictive.dtype) for x in outputs))
    log_beta = torch.zeros(batch, runs, dtype=log_predictive.dtype, device=log_predictive.device)
    betas = [log_beta]
    for t in range(steps - 2, -1, -1):
        ahead = log_predictive[:, t + 1] + log_beta  # (B, R)
        restart = log_hazard + ahead[:, :1]  # (B, 1)
        grow = log_stay + torch.cat([ahead[:, 1:], ahead[:, -1:]], 1)  # r -> min(r + 1, R - 1)
        step_beta = torch.logaddexp(restart, grow)
        step_beta = step_beta - _finite_logsumexp(step_beta)
        if mask is not None:  # beyond the end the future is empty: beta = 1
            step_beta = torch.where(mask[:, t + 1, None], step_beta, torch.zeros((), dtype=step_beta.dtype))
        log_beta = step_beta
        betas.append(log_beta)
    log_beta_all = torch.stack(betas[::-1], 1)  # (B, T, R)
    joint = filtered.log_posterior + log_beta_all
    log_marginal = joint - torch.logsumexp(joint, -1, keepdim=True)
    changepoint_prob = log_marginal[..., 0].exp()
    if mask is not None:
        changepoint_prob = torch.where(mask, changepoint_prob, torch.zeros((), dtype=changepoint_prob.dtype))
    return SmootherOutput(log_marginal, changepoint_prob)


class Moca(nn.Module):
    """MOCA's learnable parts: a feature backbone x -> phi, the ALPaCA prior, and the hazard logit.

    `forward` returns the filter output for a batch of sequences; its `nll` summed is the meta-training loss.
    """

    def __init__(
        self,
        backbone: nn.Module,
        prior: alpaca.AlpacaPrior,
        max_run_length: int,
        *,
        hazard: float = 0.05,
        learn_hazard: bool = False,
        method: PredictiveMethod = "lattice",
    ):
        super().__init__()
        if not 0.0 < hazard < 1.0:
            raise ValueError(f"hazard: expected a probability in (0, 1), got {hazard}")
        if max_run_length < 2:
            raise ValueError(f"max_run_length: expected >= 2, got {max_run_length}")
        self.backbone, self.prior = backbone, prior
        self.max_run_length, self.method = max_run_length, method
        logit = torch.logit(torch.tensor(hazard))
        if learn_hazard:
            self.hazard_logit = nn.Parameter(logit)
        else:
            self.register_buffer("hazard_logit", logit)

    def log_predictive(self, x: Tensor, y: Tensor, mask: Tensor | None = None) -> Tensor:
        return run_length_log_predictive(
            self.prior(), self.backbone(x), y, self.max_run_length, method=self.method, mask=mask
        )

    def forward(self, x: Tensor, y: Tensor, mask: Tensor | None = None) -> FilterOutput:
        return run_length_filter(self.log_predictive(x, y, mask), self.hazard_logit, mask)

    @torch.no_grad()
    def changepoint_posterior(
        self, x: Tensor, y: Tensor, mask: Tensor | None = None
    ) -> tuple[FilterOutput, SmootherOutput]:
        """Filter and smooth without gradients (segmentation is offline)."""
        ll = self.log_predictive(x, y, mask)
        filtered = run_length_filter(ll, self.hazard_logit, mask)
        return filtered, run_length_smoother(ll, filtered, self.hazard_logit, mask)
