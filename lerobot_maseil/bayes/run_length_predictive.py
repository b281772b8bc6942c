"""MOCA's run-length predictive ll[t, r] = log p(y_t | x_t, the r points before t) under ALPaCA (moca.py has
the filter that consumes it). Four implementations with the same result (benchmarks/bench_moca.py times them
side by side):

- "recursive": the filter's own form, Sherman-Morrison updates of every hypothesis, shifted each step.
- "banded": all (t, r) at once. In the whitened basis psi = C^T phi (P0 = C C^T), the points of the segment
  that starts at d have prior covariance sigma_k^2 (I + Psi Psi^T), and the Cholesky factor L of that
  R x R matrix holds the chain rule of the whole segment: the predictive variance of its i-th point given the
  i before it is sigma_k^2 L_ii^2 and L^{-1} (Y - Phi K0) are its standardised innovations. One batched
  Cholesky per segment start gives every run length, with no prefix-sum cancellation.
- "lattice" (default, fastest): all run lengths of every step by a recursion over the run length, with no
  per-hypothesis matrix at all. In the same whitened basis, point t is the vector y_t of a Gaussian space with
  <y_a, y_b> = psi_a . psi_b + [a = b] (times sigma_k^2 per output). Let f(a, b) be the error of predicting
  y_b from the points a..b-1 and g(a, b) that of predicting y_a from a+1..b, with squared norms F, G. Both
  intervals grow by one point from those of run length b - a - 1 (the classical lattice recursion):

      Delta(a, b) = <f(a+1, b), g(a, b-1)> = f_psi(a+1, b) . psi_a   (f(a+1, b) is orthogonal to a+1..b-1)
      f(a, b) = f(a+1, b) - Delta / G(a, b-1) g(a, b-1)        F(a, b) = F(a+1, b) - Delta^2 / G(a, b-1)
      g(a, b) = g(a, b-1) - Delta / F(a+1, b) f(a+1, b)        G(a, b) = G(a, b-1) - Delta^2 / F(a+1, b)

  from f(b, b) = g(b, b) = y_b, F = G = 1 + |psi_b|^2. Each error is carried as its feature part (n_phi) and
  its residual part (n_y, the same combination of the whitened residuals): then ll[b, b - a] is the Gaussian
  log-density of f's residual part with variance F(a, b) sigma_k^2. R - 1 levels of elementwise work on
  (B, T, n_phi + n_y): O(B T R (n_phi + n_y)) against O(B T R n_phi^2) for the covariance forms.
- "blocked": C steps at a time. The C new points are the same for every hypothesis, so
  the block's joint predictive under hypothesis d is N(Phi K_d, sigma_k^2 (I + Phi P_d Phi^T)); a C x C
  Cholesky of it gives the block's chain rule, and the same factor gives the rank-C (Woodbury) update
  P_d <- P_d - V^T V, K_d <- K_d + V^T u with V = L^{-1} Phi P_d, u = L^{-1} (Y - Phi K_d). The heavy
  work is GEMMs over all hypotheses at once, and P is read and written once per block, not once per step.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from . import _native, alpaca
from ._validate import all_finite, check_prefix_mask, check_tensor

PredictiveMethod = Literal["lattice", "blocked", "banded", "recursive"]
DEFAULT_BLOCK_SIZE = 16


def _check_sequence(prior: alpaca.Prior, phi: Tensor, y: Tensor, max_run_length: int) -> None:
    n_phi, n_y = prior.mean.shape[-2:]
    if prior.mean.ndim != 2:
        raise ValueError(f"prior: expected a single-head prior (n_phi, n_y), got mean {tuple(prior.mean.shape)}")
    check_tensor("phi", phi, shape=(None, None, n_phi))
    check_tensor("y", y, shape=(None, None, n_y))
    if phi.ndim != 3 or y.ndim != 3 or phi.shape[:2] != y.shape[:2]:
        raise ValueError(f"phi, y: expected (B, T, n_phi) and (B, T, n_y), got {tuple(phi.shape)} and {tuple(y.shape)}")
    if phi.shape[0] == 0:
        raise ValueError("phi: expected at least one sequence (B >= 1), got an empty batch")
    if phi.dtype != y.dtype or phi.dtype != prior.mean.dtype:
        raise ValueError(f"dtype mismatch: phi {phi.dtype}, y {y.dtype}, prior {prior.mean.dtype}")
    if max_run_length < 2:
        raise ValueError(f"max_run_length: expected >= 2, got {max_run_length}")


def window_to_time(ll_window: Tensor) -> Tensor:
    """Re-index (B, D, R) [segment start d, offset i] to (B, T, R) [step t = d + i, run length i]; r > t -> 0."""
    _, steps, runs = ll_window.shape
    t = torch.arange(steps, device=ll_window.device)[:, None]
    r = torch.arange(runs, device=ll_window.device)[None, :]
    start = (t - r).clamp(min=0).expand(ll_window.shape[0], steps, runs)
    return torch.where(r <= t, ll_window.gather(1, start), torch.zeros((), dtype=ll_window.dtype))


def time_to_window(ll_time: Tensor) -> Tensor:
    """Inverse of window_to_time: (B, T, R) [t, r] to (B, T, R) [d, i] with t = d + i; past the end -> 0."""
    _, steps, runs = ll_time.shape
    d = torch.arange(steps, device=ll_time.device)[:, None]
    i = torch.arange(runs, device=ll_time.device)[None, :]
    t = d + i
    step = t.clamp(max=steps - 1).expand(ll_time.shape[0], steps, runs)
    picked = ll_time.gather(1, step)
    return torch.where(t < steps, picked, torch.zeros((), dtype=ll_time.dtype))


def _segment_chain_rule(prior: alpaca.Prior, phi: Tensor, y: Tensor, max_run_length: int) -> Tensor | None:
    """Banded form, window index: out[b, d, i] = log p(y_{d+i} | x_{d+i}, points d..d+i-1), (B, T, R)."""
    batch, steps, _ = phi.shape
    runs = max_run_length
    psi = phi @ prior.cov_cholesky  # rows psi_t^T = phi_t^T C, (B, T, n_phi)
    residual = y - phi @ prior.mean  # e_t = y_t - K0^T phi_t, (B, T, n_y)
    # Zero padding past the end: a zero point is uninformative and never enters earlier rows of a window.
    psi = F.pad(psi, (0, 0, 0, runs - 1))  # (B, T + R - 1, n_phi)
    residual = F.pad(residual, (0, 0, 0, runs - 1))
    gram = psi @ psi.transpose(-1, -2)  # psi_i . psi_j, (B, T', T'), T' = T + R - 1
    index = torch.arange(steps, device=phi.device)[:, None] + torch.arange(runs, device=phi.device)[None, :]
    window_gram = gram[:, index[:, :, None], index[:, None, :]]  # (B, T, R, R): segment from d, points d..d+R-1
    eye = torch.eye(runs, dtype=phi.dtype, device=phi.device)
    chol, info = torch.linalg.cholesky_ex(window_gram + eye)  # L, (B, T, R, R)
    if bool(info.any()):
        return None  # not positive definite in this precision: the caller retries in float64
    window_residual = residual[:, index]  # (B, T, R, n_y)
    innovation = torch.linalg.solve_triangular(chol, window_residual, upper=False)  # standardised, (B, T, R, n_y)
    log_scale = chol.diagonal(dim1=-2, dim2=-1).log()  # log L_ii = 0.5 log s, (B, T, R)
    noise_var = prior.noise_var
    return -0.5 * (alpaca.LOG_2PI + noise_var.log() + innovation.square() / noise_var).sum(-1) - y.shape[-1] * log_scale


def _recursive_log_predictive(prior: alpaca.Prior, phi: Tensor, y: Tensor, max_run_length: int) -> Tensor:
    """Recursive form, time index: out[b, t, r] = log p(y_t | x_t, eta_{t-1}[r]), (B, T, R)."""
    batch, steps, _ = phi.shape
    eta0 = alpaca.prior_stats(prior)
    shape = (batch, max_run_length)
    # eta[r] for every hypothesis; at t = 0 only r = 0 is reachable, the others hold the prior too.
    stats = alpaca.Stats(eta0.cov.expand(*shape, -1, -1), eta0.natural_mean.expand(*shape, -1, -1))
    prior_cov, prior_natural = eta0.cov.expand(batch, 1, -1, -1), eta0.natural_mean.expand(batch, 1, -1, -1)
    out = []
    for t in range(steps):
        phi_t = phi[:, t, None, :].expand(*shape, -1)  # (B, R, n_phi)
        y_t = y[:, t, None, :].expand(*shape, -1)
        out.append(alpaca.log_predictive_prob(stats, prior.noise_var, phi_t, y_t))  # (B, R)
        grown = alpaca.recursive_update(stats, phi_t, y_t)
        # Shift: r + 1 <- update(r); r = 0 restarts from the prior; the oldest statistics drop out.
        stats = alpaca.Stats(
            torch.cat([prior_cov, grown.cov[:, :-1]], 1), torch.cat([prior_natural, grown.natural_mean[:, :-1]], 1)
        )
    ll = torch.stack(out, 1)
    runs = torch.arange(max_run_length, device=phi.device)
    reachable = runs[None, :] <= torch.arange(steps, device=phi.device)[:, None]
    return torch.where(reachable, ll, torch.zeros((), dtype=ll.dtype))


def _blocked_log_predictive(
    prior: alpaca.Prior, phi: Tensor, y: Tensor, max_run_length: int, block: int
) -> Tensor | None:
    """Blocked form, time index: out[b, t, r] = log p(y_t | x_t, the r points before t), (B, T, R)."""
    batch, steps, n_phi = phi.shape
    n_y = y.shape[-1]
    runs = max_run_length
    n_blocks = -(-steps // block)
    pad = n_blocks * block - steps
    phi, y = F.pad(phi, (0, 0, 0, pad)), F.pad(y, (0, 0, 0, pad))  # zero points are uninformative
    device, dtype = phi.device, phi.dtype
    # Hypotheses touched by a block starting at t0: segment starts d = t0-R+1 .. t0+C-1, oldest first. The
    # first R-1 carry statistics from earlier blocks; the last C start inside the block (at the prior) and
    # see only the block's points from their start on.
    n_hyp = runs - 1 + block
    step_in_block = torch.arange(block, device=device)
    start_in_block = torch.arange(n_hyp, device=device) - (runs - 1)  # d - t0
    visible = (step_in_block[None, :] >= start_in_block[:, None]).to(dtype)  # (H, C)
    # Where each (step j, run length r) of the block reads from: hypothesis index j - r + R - 1.
    gather_hyp = step_in_block[:, None] - torch.arange(runs, device=device)[None, :] + runs - 1  # (C, R)
    gather_step = step_in_block[:, None].expand(block, runs)
    carried = runs - 1
    # Layouts chosen so that every product over hypotheses is a reshape + one GEMM, never a permute copy:
    # P_d is symmetric, so P_d Phi^T = (Phi P_d)^T; the mean is stored transposed, K_d^T.
    cov = prior.cov.expand(batch, carried, n_phi, n_phi).contiguous()  # P_d, (B, R-1, n_phi, n_phi)
    mean_t = prior.mean.transpose(-1, -2).expand(batch, carried, n_y, n_phi).contiguous()  # K_d^T, (B, R-1, n_y, n_phi)
    eye = torch.eye(block, dtype=dtype, device=device)
    log_norm = -0.5 * (alpaca.LOG_2PI + prior.noise_var.log()).sum()
    visible_new = visible[carried:, None, :]  # (C, 1, C): new hypothesis d sees block steps >= d
    out = []
    for k in range(n_blocks):
        phi_blk_t = phi[:, k * block : (k + 1) * block].transpose(1, 2)  # Phi^T, (B, n_phi, C), shared by all
        y_blk_t = y[:, k * block : (k + 1) * block].transpose(1, 2)  # Y^T, (B, n_y, C)
        # Carried hypotheses see the whole block; the C new ones share the prior, so P0 Phi^T is computed once.
        cov_phi = torch.cat(
            [
                (cov.view(batch, carried * n_phi, n_phi) @ phi_blk_t).view(batch, carried, n_phi, block),
                visible_new * (prior.cov @ phi_blk_t)[:, None],
            ],
            1,
        )  # P_d Phi_d^T, (B, H, n_phi, C)
        predicted_t = torch.cat(
            [
                (mean_t.view(batch, carried * n_y, n_phi) @ phi_blk_t).view(batch, carried, n_y, block),
                (prior.mean.transpose(-1, -2) @ phi_blk_t)[:, None].expand(-1, block, -1, -1),
            ],
            1,
        )  # (Phi K_d)^T, (B, H, n_y, C)
        phi_vis = visible[None, :, :, None] * phi_blk_t.transpose(1, 2)[:, None]  # Phi_d, (B, H, C, n_phi)
        block_cov = eye + phi_vis @ cov_phi  # I + Phi_d P_d Phi_d^T, (B, H, C, C)
        chol, info = torch.linalg.cholesky_ex(block_cov)  # L, (B, H, C, C)
        if bool(info.any()):
            return None  # not positive definite in this precision: the caller retries in float64
        chol_inv = torch.linalg.solve_triangular(chol, eye, upper=False)  # L^{-1}
        residual_t = visible[None, :, None, :] * (y_blk_t[:, None] - predicted_t)  # E_d^T, (B, H, n_y, C)
        innovation_t = residual_t @ chol_inv.transpose(-1, -2)  # u^T = (L^{-1} E)^T, (B, H, n_y, C)
        diag = chol.diagonal(dim1=-2, dim2=-1)  # L_jj = sqrt(predictive scale s_j), (B, H, C)
        ll_blk = log_norm - 0.5 * (innovation_t.square() / prior.noise_var[:, None]).sum(-2) - n_y * diag.log()
        out.append(ll_blk[:, gather_hyp, gather_step])  # (B, C, R)
        # Rank-C update of the hypotheses that live on into the next block (the last R-1 of H).
        gain_t = (cov_phi @ chol_inv.transpose(-1, -2))[
            :, n_hyp - carried :
        ]  # V^T = P Phi^T L^{-T}, (B, R-1, n_phi, C)
        kept_old = max(carried - block, 0)
        start_cov = torch.cat([cov[:, carried - kept_old :], prior.cov.expand(batch, carried - kept_old, -1, -1)], 1)
        start_mean_t = torch.cat(
            [mean_t[:, carried - kept_old :], prior.mean.transpose(-1, -2).expand(batch, carried - kept_old, -1, -1)], 1
        )
        cov = start_cov - gain_t @ gain_t.transpose(-1, -2)  # P <- P - V^T V
        mean_t = start_mean_t + innovation_t[:, n_hyp - carried :] @ gain_t.transpose(-1, -2)  # K^T <- K^T + u^T V
    ll = torch.cat(out, 1)[:, :steps]
    reachable = torch.arange(runs, device=device)[None, :] <= torch.arange(steps, device=device)[:, None]
    return torch.where(reachable, ll, torch.zeros((), dtype=dtype))


# float32 keeps ~7 digits (in this form and in the compiled float32 kernel alike); the lattice reaches a
# conditional variance >= 1 by downdating from the prior one, F0 = 1 + |psi|^2, and so loses ~log10(F0) of
# them (measured: max error ~2e-5 F0 nats per entry at B=8, T=250, R=100; trained kitchen segmenters have
# F0 ~ 40). Past this F0 it works in float64.
_LATTICE_FLOAT32_MAX_PRIOR_VAR = 1e3


def _lattice_log_predictive(
    prior: alpaca.Prior, phi: Tensor, y: Tensor, max_run_length: int, _block: int
) -> Tensor | None:
    """Lattice form, time index: out[b, t, r] = log p(y_t | x_t, the r points before t), (B, T, R)."""
    steps, n_y = phi.shape[1], y.shape[-1]
    psi = phi @ prior.cov_cholesky  # whitened features, (B, T, n_phi)
    residual = (y - phi @ prior.mean) * prior.noise_var.rsqrt()  # whitened prior residuals, (B, T, n_y)
    levels = min(max_run_length, steps)
    log_norm = -0.5 * (alpaca.LOG_2PI + prior.noise_var.log()).sum()
    reachable = torch.arange(levels, device=phi.device)[:, None, None] <= torch.arange(steps, device=phi.device)
    prior_var = 1 + psi.detach().square().sum(-1)  # F(b, b) = G(b, b), (B, T); its gradient is _Lattice's job
    if phi.dtype == torch.float32 and bool(prior_var.max() > _LATTICE_FLOAT32_MAX_PRIOR_VAR):
        return None
    if _native.serves(psi, residual, differentiable=True):
        ll = _native.lattice_log_predictive(psi, residual, levels, max_run_length)  # in psi's precision
        if ll is None:
            return None
        defined = F.pad(reachable.permute(1, 2, 0), (0, max_run_length - levels)).to(ll.dtype)  # (1, T, R)
        return ll + log_norm * defined
    if torch.is_grad_enabled() and (psi.requires_grad or residual.requires_grad):
        sq_innovation, variance = _Lattice.apply(psi, residual, prior_var, levels)  # (L, B, T) each, L = min(R, T)
    else:
        sq_innovation, variance, _ = _lattice_levels(psi, residual, prior_var, levels, keep_states=False)
    if bool(variance.detach().min() < 0.5):
        return None  # F >= 1 exactly: precision ran out (float32), retry in float64
    ll = torch.addcdiv(torch.add(log_norm, variance.log(), alpha=-0.5 * n_y), sq_innovation, variance, value=-0.5)
    ll = torch.where(reachable, ll, torch.zeros((), dtype=ll.dtype)).permute(1, 2, 0).contiguous()  # (B, T, L)
    return ll if levels == max_run_length else F.pad(ll, (0, max_run_length - levels))


class _Lattice(torch.autograd.Function):
    """(psi, whitened residuals) -> (|residual part of f(b - r, b)|^2, F(b - r, b)), each (L, B, T) at [r, :, b].

    Level r holds the intervals of r + 1 points, indexed by their last point b = r..T-1 (a = b - r). The
    backward is the adjoint of the same recursion, run from the top level down: autograd would do the same
    sums with about twice the passes over the (B, T, n_phi + n_y) states, and zero-filled slice gradients.
    """

    @staticmethod
    def forward(ctx, psi: Tensor, residual: Tensor, prior_var: Tensor, levels: int) -> tuple[Tensor, Tensor]:
        sq_innovation, variance, states = _lattice_levels(psi, residual, prior_var, levels, keep_states=True)
        ctx.save_for_backward(psi)
        ctx.states = states  # intermediates, kept as attributes (save_for_backward is for inputs and outputs)
        return sq_innovation, variance

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_sq: Tensor, grad_var: Tensor) -> tuple[Tensor, Tensor, None, None]:
        (psi,), states = ctx.saved_tensors, ctx.states
        batch, steps, n_phi = psi.shape
        grad_psi = torch.zeros_like(psi)
        # Adjoints of level r's states f(b - r, b), g(b - r, b), held at their last point b: buffers [:, r:].
        # f_inner = fwd_{r-1} at the same b, g_inner = bwd_{r-1} at b - 1, so the bwd adjoint moves down one
        # step per level (two buffers take turns) and the fwd adjoint stays in place.
        grad_fwd_all = psi.new_zeros(batch, steps, states[0][0].shape[-1])
        grad_bwd_all, grad_bwd_next = torch.zeros_like(grad_fwd_all), torch.zeros_like(grad_fwd_all)
        scratch = torch.empty_like(grad_fwd_all)
        grad_var_fwd = grad_var_bwd = psi.new_zeros(batch, steps - len(states) + 1)
        for r in range(len(states) - 1, 0, -1):
            grad_fwd, grad_bwd, products = grad_fwd_all[:, r:], grad_bwd_all[:, r:], scratch[:, r:]
            fwd = states[r][0]
            grad_fwd[..., n_phi:].addcmul_(fwd[..., n_phi:], grad_sq[r, :, r:, None], value=2)  # readout |.|^2
            grad_var_fwd = grad_var_fwd + grad_var[r, :, r:]
            inner = _lattice_inner(states[r - 1], psi, r, scratch[..., :n_phi])
            f_inner, g_inner, var_f_inner, var_g_inner, delta, gain_f, gain_g = inner
            # fwd = f - gain_f g, bwd = g - gain_g f, var_fwd = vf - gain_f delta, var_bwd = vg - gain_g delta
            grad_gain_f = -torch.mul(grad_fwd, g_inner, out=products).sum(-1) - grad_var_fwd * delta
            grad_gain_g = -torch.mul(grad_bwd, f_inner, out=products).sum(-1) - grad_var_bwd * delta
            torch.addcmul(grad_bwd, gain_f[..., None], grad_fwd, value=-1, out=grad_bwd_next[:, r - 1 : steps - 1])
            grad_bwd_next[:, steps - 1] = 0
            grad_fwd.addcmul_(gain_g[..., None], grad_bwd, value=-1)  # now the adjoint of f_inner
            # gain_f = delta / vg, gain_g = delta / vf
            grad_delta = (
                grad_gain_f / var_g_inner + grad_gain_g / var_f_inner - grad_var_fwd * gain_f - grad_var_bwd * gain_g
            )
            grad_var_fwd = F.pad(grad_var_fwd - grad_gain_g * gain_g / var_f_inner, (1, 0))
            grad_var_bwd = F.pad(grad_var_bwd - grad_gain_f * gain_f / var_g_inner, (0, 1))
            # delta = f_inner[:n_phi] . psi_a
            grad_fwd[..., :n_phi].addcmul_(grad_delta[..., None], psi[:, : steps - r])
            grad_psi[:, : steps - r].addcmul_(grad_delta[..., None], f_inner[..., :n_phi])
            grad_bwd_all, grad_bwd_next = grad_bwd_next, grad_bwd_all
        # Level 0: fwd = bwd = [psi, residual], var_fwd = var_bwd = 1 + |psi|^2, readout |residual|^2.
        grad_state = grad_fwd_all + grad_bwd_all
        grad_psi += grad_state[..., :n_phi] + 2 * psi * (grad_var_fwd + grad_var_bwd + grad_var[0])[..., None]
        residual = states[0][0][..., n_phi:]
        grad_residual = grad_state[..., n_phi:] + 2 * residual * grad_sq[0, ..., None]
        return grad_psi, grad_residual, None, None  # prior_var = 1 + |psi|^2: its share is in grad_psi


def _lattice_levels(
    psi: Tensor, residual: Tensor, prior_var: Tensor, levels: int, *, keep_states: bool
) -> tuple[Tensor, Tensor, list[tuple[Tensor, Tensor, Tensor, Tensor]] | None]:
    """The lattice's forward recursion: (sq_innovation, variance) (L, B, T) and, if kept, every level's states.

    Level-major outputs: level r's values are then one contiguous row [r, :, r:] per sequence, where a
    (B, T, L) layout would scatter them L apart (a cache line each).

    Without autograd only two levels are alive at a time, so the states ping-pong between two sets of
    buffers: on CPU a fresh (B, T, D) tensor per level costs page faults that ~12 % of the time goes to.
    """
    batch, steps, n_phi = psi.shape
    sq_innovation = psi.new_zeros(levels, batch, steps)  # [r, :, b] = |residual part of f(b - r, b)|^2, 0 if r > b
    variance = psi.new_ones(levels, batch, steps)  # [r, :, b] = F(b - r, b), predictive var / sigma_k^2, 1 if r > b
    fwd = torch.cat([psi, residual], -1)  # f(b, b) = y_b: (feature part, residual part), (B, T, D)
    var_fwd = prior_var  # F(b, b) = G(b, b) = 1 + |psi_b|^2, (B, T)
    below = (fwd, fwd if keep_states else fwd.clone(), var_fwd, var_fwd if keep_states else var_fwd.clone())
    sq_innovation[0], variance[0] = residual.square().sum(-1), var_fwd
    states, spare, scratch = [below], None, torch.empty_like(psi)
    for r in range(1, levels):
        f_inner, g_inner, var_f_inner, var_g_inner, delta, gain_f, gain_g = _lattice_inner(below, psi, r, scratch)
        if keep_states or spare is None:
            out = (
                torch.empty_like(f_inner),
                torch.empty_like(g_inner),
                torch.empty_like(delta),
                torch.empty_like(delta),
            )
        else:
            out = tuple(x[:, : steps - r] for x in spare)  # level r - 2's buffers, no longer read
        fwd, bwd, var_fwd, var_bwd = out
        torch.addcmul(f_inner, gain_f[..., None], g_inner, value=-1, out=fwd)  # f(a, b)
        torch.addcmul(g_inner, gain_g[..., None], f_inner, value=-1, out=bwd)  # g(a, b)
        torch.addcmul(var_f_inner, gain_f, delta, value=-1, out=var_fwd)  # F(a, b)
        torch.addcmul(var_g_inner, gain_g, delta, value=-1, out=var_bwd)  # G(a, b)
        torch.linalg.vector_norm(fwd[..., n_phi:], dim=-1, out=sq_innovation[r, :, r:]).square_()
        variance[r, :, r:] = var_fwd
        if keep_states:
            states.append(out)
        else:
            spare = below
        below = out
    return sq_innovation, variance, states if keep_states else None


def _lattice_inner(
    below: tuple[Tensor, Tensor, Tensor, Tensor], psi: Tensor, r: int, scratch: Tensor
) -> tuple[Tensor, ...]:
    """Level r's inputs from level r - 1: f(a+1, b), g(a, b-1), their variances, Delta and the two gains.

    scratch: (B, T, n_phi), for the products of Delta (a buffer, not a fresh tensor per level)."""
    fwd, bwd, var_fwd, var_bwd = below
    steps, n_phi = psi.shape[1], psi.shape[-1]
    f_inner, g_inner = fwd[:, 1 : steps - r + 1], bwd[:, : steps - r]  # (B, T - r, D)
    var_f_inner, var_g_inner = var_fwd[:, 1 : steps - r + 1], var_bwd[:, : steps - r]  # (B, T - r)
    delta = torch.mul(f_inner[..., :n_phi], psi[:, : steps - r], out=scratch[:, : steps - r]).sum(
        -1
    )  # <f(a+1, b), y_a>
    return f_inner, g_inner, var_f_inner, var_g_inner, delta, delta / var_g_inner, delta / var_f_inner


def _banded_log_predictive(
    prior: alpaca.Prior, phi: Tensor, y: Tensor, max_run_length: int, _block: int
) -> Tensor | None:
    window = _segment_chain_rule(prior, phi, y, max_run_length)
    return None if window is None else window_to_time(window)


# Each form returns ll (B, T, R), or None where a factorisation fails in the input's precision.
_FORMS = {
    "lattice": _lattice_log_predictive,
    "blocked": _blocked_log_predictive,
    "banded": _banded_log_predictive,
    "recursive": lambda prior, phi, y, runs, _block: _recursive_log_predictive(prior, phi, y, runs),
}


def run_length_log_predictive(
    prior: alpaca.Prior,
    phi: Tensor,
    y: Tensor,
    max_run_length: int,
    *,
    method: PredictiveMethod = "lattice",
    mask: Tensor | None = None,
    block_size: int = DEFAULT_BLOCK_SIZE,
) -> Tensor:
    """ll[b, t, r] = log p(y_t | x_t, the r points before t), for every step and run length: (B, T, R).

    phi: (B, T, n_phi), y: (B, T, n_y), mask: (B, T) bool, padding at the end. Entries with r > t are 0
    (unreachable). Padded steps are zeroed before use, so whatever they hold never reaches a real step.
    float32 inputs whose statistics are too ill-conditioned for float32 (huge features under a broad prior)
    are recomputed in float64 and returned in float32.
    """
    alpaca._check_prior(prior)
    _check_sequence(prior, phi, y, max_run_length)
    mask = check_prefix_mask("mask", mask, phi.shape[:2])
    if mask is not None:
        phi, y = phi * mask[..., None], y * mask[..., None]
    if method not in _FORMS:
        raise ValueError(f"method: expected one of {sorted(_FORMS)}, got {method!r}")
    if block_size < 1:
        raise ValueError(f"block_size: expected >= 1, got {block_size}")
    form = _FORMS[method]
    ll = form(prior, phi, y, max_run_length, block_size)
    if ll is not None and all_finite(ll):
        return ll
    if phi.dtype != torch.float64:
        # Covariance-form statistics cannot hold the spread of scales that huge features under a broad prior
        # produce in float32 (a downdate loses positive-definiteness): redo the batch in float64.
        prior64 = prior.double()
        ll = form(prior64, phi.double(), y.double(), max_run_length, block_size)
        if ll is not None and all_finite(ll):
            return ll.to(phi.dtype)
    raise ValueError("phi: the run-length predictive is numerically singular even in float64; rescale the features")
