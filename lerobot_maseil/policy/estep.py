"""The E-step, written once: segmenter inputs -> run-length predictive -> filter -> rule -> changepoints.

Training (`Maseil.forward`, on windows, with the filter's NLL as the E-step loss), adaptation (`adapt`, on
the demos of a new task) and segmentation (`lerobot-maseil-segment`, on whole episodes) all call `e_step`.
The segmentation rules (maths.md, "Segmentation") are `MaseilConfig.segmentation_rule`:

    smoothed    peaks of the smoothed p(changepoint at t | y_{1:T}) above the threshold, min length apart
    filtered    the same peak rule on the online filtered p(r_t = 0 | y_{1:t})
    map_drop    the paper's rule: the MAP run length falls below zeta
    k_segments  the exact MAP split into K segments (a sequence too short for K gets as many as fit)
    effect      not the run-length model's: a cut where the thing that moves stops, its dimensions taken
                together (segmentation.effect_changepoints on the object part of the environment state), so that
                a segment is "reach and move one thing"; the filter still runs, for the E-step's loss

The rule never passes a gradient: the cut is a hard E-step decision.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from lerobot_maseil.bayes import moca, segmentation


@dataclass(frozen=True)
class EStep:
    """What the E-step knows about a batch of B sequences of T steps (padded steps masked out)."""

    ll: Tensor  # log p(a_t | s_t, run length r, the r steps before), (B, T, R); carries the segmenter's gradient
    filtered: moca.FilterOutput  # nll (B, T), log_belief / log_posterior (B, T, R)
    changepoints: Tensor  # True where a segment starts (never at t = 0), (B, T) bool, no gradient
    smoothed: moca.SmootherOutput | None  # p(r_t | y_{1:T}), p(changepoint at t | y_{1:T}); None unless computed


def e_step(model, state: Tensor, env_state: Tensor, action: Tensor, mask: Tensor, smooth: bool = False) -> EStep:
    """The E-step of `model` (a `Maseil`) on state (B, T, ds), env_state (B, T, de), action (B, T, da), mask
    (B, T); the smoothed posteriors are computed with `smooth` or for the smoothed rule (once, for both)."""
    segmenter = model.segmenter
    ll = segmenter.log_predictive(model.segmenter_inputs(state, env_state), action, mask)
    filtered = moca.run_length_filter(ll, segmenter.hazard_logit, mask)
    smoothed = None
    if smooth or model.config.segmentation_rule == "smoothed":
        smoothed = _smooth(ll, filtered, segmenter.hazard_logit, mask)
    objects = env_state[..., : model.config.n_object_dims]
    changepoints = cut(model.config, ll, filtered, mask, smoothed, objects=objects)
    return EStep(ll, filtered, changepoints, smoothed)


@torch.no_grad()
def cut(
    config,
    ll: Tensor,
    filtered: moca.FilterOutput,
    mask: Tensor,
    smoothed: moca.SmootherOutput | None = None,
    hazard_logit: Tensor | None = None,
    objects: Tensor | None = None,
) -> Tensor:
    """Changepoints (B, T) bool by `config.segmentation_rule` from the run-length predictive ll (B, T, R) and
    its filter; the smoothed rule takes `smoothed`, or computes it from `hazard_logit`; the effect rule reads
    `objects` (B, T, n_object_dims), the normalised object state."""
    rule = config.segmentation_rule
    if rule == "effect":
        return effect_cut(config, objects, mask)
    if rule == "map_drop":
        return segmentation.map_drop_changepoints(filtered.log_posterior.detach(), config.map_drop_zeta, mask)
    if rule == "k_segments":
        return _k_segments(config, ll.detach(), mask)
    if rule == "filtered":  # p(r_t = 0 | y_{1:t}): online, decided min_segment_length - 1 steps later
        online = filtered.log_posterior.detach()[..., 0].exp()
        return segmentation.smoothed_changepoints(online, config.changepoint_threshold, config.min_segment_length, mask)
    if smoothed is None:
        if hazard_logit is None:
            raise ValueError("cut: the smoothed rule needs the smoother's output or the hazard logit")
        smoothed = _smooth(ll, filtered, hazard_logit, mask)
    return segmentation.smoothed_changepoints(
        smoothed.changepoint_prob, config.changepoint_threshold, config.min_segment_length, mask
    )


@torch.no_grad()
def effect_cut(config, objects: Tensor | None, mask: Tensor) -> Tensor:
    """The effect rule's changepoints (B, T) bool from the normalised object state objects (B, T, n_object_dims),
    with `config`'s thresholds; it needs no learnt parameter."""
    if objects is None or objects.shape[-1] == 0:
        raise ValueError("segmentation_rule='effect' needs object state (n_object_dims > 0)")
    return segmentation.effect_changepoints(
        objects.detach(),
        config.effect_step_change,
        config.effect_min_motion,
        config.effect_max_pause,
        config.min_segment_length,
        mask,
        config.effect_noise_scale,
    )


@torch.no_grad()
def _smooth(ll: Tensor, filtered: moca.FilterOutput, hazard_logit: Tensor, mask: Tensor) -> moca.SmootherOutput:
    """The smoother on detached inputs: the cut passes no gradient (and so the compiled kernel serves)."""
    detached = moca.FilterOutput(*(x.detach() for x in (filtered.nll, filtered.log_belief, filtered.log_posterior)))
    return moca.run_length_smoother(ll.detach(), detached, hazard_logit.detach(), mask)


def _k_segments(config, ll: Tensor, mask: Tensor) -> Tensor:
    """k_segments rule; a sequence too short for K segments of min_segment_length gets as many as fit."""
    lengths = mask.sum(-1)
    k = torch.clamp(lengths // config.min_segment_length, min=1, max=config.k_segments)
    changepoints = torch.zeros_like(mask)
    for value in torch.unique(k).tolist():  # at most k_segments groups, not a loop over samples
        rows = torch.nonzero(k == value)[:, 0]
        result = segmentation.k_segment_changepoints(ll[rows], int(value), mask[rows], config.min_segment_length)
        changepoints[rows] = result.changepoints
    return changepoints
