"""From run-length beliefs to segment boundaries, and how to score boundaries against ground truth.

A changepoint at t means a new segment starts at step t (t >= 1; step 0 always starts one). Three rules:

- `map_drop_changepoints`: the paper's rule. When the MAP filtered run length falls below zeta after
  having been at least zeta, the current run started r* steps ago: a changepoint at t - r*.
- `smoothed_changepoints`: peaks of the smoothed p(changepoint at t | whole demo) above a threshold, at
  least `min_segment_length` apart (and from either end).
- `k_segment_changepoints`: the exact MAP segmentation into exactly K segments (dynamic programme over
  the closed-form segment evidences), for when the number of skills in a demo is known.

`split_long_segments` refines any of them into pieces of bounded length (test-time execution, not segmentation).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from ._validate import check_prefix_mask, check_tensor
from .run_length_predictive import time_to_window


def _lengths(mask: Tensor | None, batch: int, steps: int, device) -> Tensor:
    if mask is None:
        return torch.full((batch,), steps, dtype=torch.long, device=device)
    return mask.sum(-1)


def map_drop_changepoints(log_posterior: Tensor, zeta: int = 5, mask: Tensor | None = None) -> Tensor:
    """The paper's rule on the filtered posterior log p(r_t | y_{1:t}) (B, T, R): bool changepoints (B, T)."""
    check_tensor("log_posterior", log_posterior, shape=(None, None, None))
    batch, steps, runs = log_posterior.shape
    if not 1 <= zeta < runs:
        raise ValueError(f"zeta: expected 1 <= zeta < R = {runs}, got {zeta}")
    mask = check_prefix_mask("mask", mask, (batch, steps))
    r_map = log_posterior.argmax(-1)  # (B, T)
    drop = (r_map[:, 1:] < zeta) & (r_map[:, :-1] >= zeta)  # at steps 1..T-1
    if mask is not None:
        drop = drop & mask[:, 1:]
    t = torch.arange(1, steps, device=log_posterior.device)
    start = (t - r_map[:, 1:]).clamp(min=1)  # the run that the drop reveals began here
    hits = torch.zeros(batch, steps, dtype=torch.long, device=log_posterior.device)
    return hits.scatter_add_(1, start, drop.long()) > 0


def smoothed_changepoints(
    changepoint_prob: Tensor, threshold: float = 0.5, min_segment_length: int = 1, mask: Tensor | None = None
) -> Tensor:
    """Peaks of p(changepoint at t | all) (B, T) above `threshold`, >= `min_segment_length` apart: bool (B, T).

    A step is kept when it is the largest within min_segment_length - 1 steps on either side (earlier step
    wins a tie), so kept changepoints are at least min_segment_length apart; none lies closer than that to
    either end of the sequence.
    """
    check_tensor("changepoint_prob", changepoint_prob, shape=(None, None))
    if changepoint_prob.ndim != 2:
        raise ValueError(f"changepoint_prob: expected (B, T), got {tuple(changepoint_prob.shape)}")
    if not 0.0 <= threshold < 1.0:
        raise ValueError(f"threshold: expected a probability in [0, 1), got {threshold}")
    if min_segment_length < 1:
        raise ValueError(f"min_segment_length: expected >= 1, got {min_segment_length}")
    batch, steps = changepoint_prob.shape
    mask = check_prefix_mask("mask", mask, (batch, steps))
    prob = changepoint_prob.double()
    # Tie-break towards the earlier step without moving any value across the threshold.
    ranked = prob - 1e-12 * torch.arange(steps, device=prob.device, dtype=prob.dtype) / steps
    radius = min_segment_length - 1
    local_max = F.max_pool1d(ranked[:, None], 2 * radius + 1, stride=1, padding=radius)[:, 0] if radius else ranked
    t = torch.arange(steps, device=prob.device)
    lengths = _lengths(mask, batch, steps, prob.device)
    inside = (t[None, :] >= min_segment_length) & (t[None, :] <= lengths[:, None] - min_segment_length)
    return (ranked >= local_max) & (prob > threshold) & inside


@dataclass(frozen=True)
class KSegmentResult:
    changepoints: Tensor  # bool (B, T)
    log_evidence: Tensor  # log p(y | best K-segmentation), (B,)


def k_segment_changepoints(
    log_predictive: Tensor, n_segments: int, mask: Tensor | None = None, min_segment_length: int = 1
) -> KSegmentResult:
    """Exact MAP split of each sequence into exactly `n_segments` segments of length <= R.

    With a fixed number of segments the hazard prior is the same for every split, so the MAP split
    maximises the sum of segment log evidences, log p(segment) = sum_i ll[d + i, i] (chain rule along the
    segment), computed from ll (B, T, R) of `run_length_log_predictive`. Dynamic programme over
    (segments used, steps covered), vectorised over batch and candidate lengths.
    """
    check_tensor("log_predictive", log_predictive, shape=(None, None, None))
    batch, steps, runs = log_predictive.shape
    if n_segments < 1:
        raise ValueError(f"n_segments: expected >= 1, got {n_segments}")
    if not 1 <= min_segment_length <= runs:
        raise ValueError(f"min_segment_length: expected 1..R={runs}, got {min_segment_length}")
    mask = check_prefix_mask("mask", mask, (batch, steps))
    lengths = _lengths(mask, batch, steps, log_predictive.device)
    too_short = lengths < n_segments * min_segment_length
    too_long = lengths > n_segments * runs
    if bool(too_short.any()) or bool(too_long.any()):
        bad = int(torch.nonzero(too_short | too_long)[0, 0])
        raise ValueError(
            f"sequence {bad} of length {int(lengths[bad])} cannot be split into {n_segments} segments of "
            f"length {min_segment_length}..{runs} (R); raise max_run_length or change n_segments"
        )
    device, dtype = log_predictive.device, log_predictive.dtype
    # segment_ll[b, d, l-1] = log evidence of the segment of length l starting at d.
    segment_ll = time_to_window(log_predictive).cumsum(-1)  # (B, T, R)
    end = torch.arange(steps + 1, device=device)[:, None]  # steps covered e, (T+1, 1)
    length = torch.arange(1, runs + 1, device=device)[None, :]  # candidate last-segment length l, (1, R)
    start = end - length  # (T+1, R)
    valid = (start >= 0) & (length >= min_segment_length)
    start_c = start.clamp(min=0)
    seg_score = segment_ll[:, start_c, (length - 1).expand_as(start_c)]  # (B, T+1, R)
    neg_inf = torch.tensor(float("-inf"), dtype=dtype, device=device)
    best = torch.full((batch, steps + 1), float("-inf"), dtype=dtype, device=device)
    best[:, 0] = 0.0  # zero segments cover zero steps
    choices = []
    for _ in range(n_segments):
        candidate = torch.where(valid, best[:, start_c] + seg_score, neg_inf)  # (B, T+1, R)
        best, choice = candidate.max(-1)
        choices.append(choice + 1)  # length of the last segment, (B, T+1)
    rows = torch.arange(batch, device=device)
    changepoints = torch.zeros(batch, steps, dtype=torch.bool, device=device)
    e = lengths.clone()
    log_evidence = best[rows, e]
    for k in range(n_segments - 1, 0, -1):
        e = e - choices[k][rows, e]
        changepoints[rows, e] = True
    return KSegmentResult(changepoints, log_evidence)


@dataclass(frozen=True)
class BoundaryScore:
    true_positives: int
    false_positives: int
    false_negatives: int

    @property
    def precision(self) -> float:
        found = self.true_positives + self.false_positives
        return self.true_positives / found if found else 1.0

    @property
    def recall(self) -> float:
        real = self.true_positives + self.false_negatives
        return self.true_positives / real if real else 1.0

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r else 0.0

    def __add__(self, other: BoundaryScore) -> BoundaryScore:
        return BoundaryScore(
            self.true_positives + other.true_positives,
            self.false_positives + other.false_positives,
            self.false_negatives + other.false_negatives,
        )


def boundary_score(predicted: Sequence[int], true: Sequence[int], tolerance: int) -> BoundaryScore:
    """Match predicted to true boundaries one to one within +-tolerance steps, closest pairs first."""
    if tolerance < 0:
        raise ValueError(f"tolerance: expected >= 0, got {tolerance}")
    pairs = sorted(
        (abs(p - t), i, j) for i, p in enumerate(predicted) for j, t in enumerate(true) if abs(p - t) <= tolerance
    )
    used_pred, used_true = set(), set()
    for _, i, j in pairs:
        if i not in used_pred and j not in used_true:
            used_pred.add(i)
            used_true.add(j)
    tp = len(used_pred)
    return BoundaryScore(tp, len(predicted) - tp, len(true) - tp)


def segment_positions(changepoints: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """(offset of each step within its segment, length of that segment), each (B, T) long, for changepoints
    (B, T) bool and a prefix mask (B, T) of real steps; the values at padded steps mean nothing."""
    batch, steps = changepoints.shape
    t = torch.arange(steps, device=changepoints.device).expand(batch, steps)
    starts = (changepoints | (t == 0)) & mask  # (B, T)
    segment = (starts.long().cumsum(-1) - 1).clamp(min=0)  # segment index of each step within its window, (B, T)
    position = t - torch.cummax(torch.where(starts, t, torch.zeros_like(t)), -1).values  # (B, T)
    length = torch.zeros_like(segment).scatter_add_(1, segment, mask.long()).gather(1, segment)  # (B, T)
    return position, length


def split_long_segments(changepoints: Tensor, max_length: int, mask: Tensor | None = None) -> Tensor:
    """Cut every segment longer than max_length into the fewest near-equal pieces of at most max_length steps.

    changepoints: bool (B, T) as every rule here returns them; mask: (B, T) prefix of real steps. Returns the
    refined bool (B, T): the given changepoints plus, inside a segment of L > max_length steps split into
    n = ceil(L / max_length) pieces, one at each offset p where floor(p n / L) steps up.
    """
    if changepoints.dtype != torch.bool or changepoints.ndim != 2:
        raise ValueError(
            f"changepoints: expected a bool (B, T) tensor, got {changepoints.dtype} {tuple(changepoints.shape)}"
        )
    if not isinstance(max_length, int) or max_length < 1:
        raise ValueError(f"max_length: expected an integer >= 1, got {max_length!r}")
    mask = check_prefix_mask("mask", mask, changepoints.shape)
    if mask is None:
        mask = torch.ones_like(changepoints)
    position, length = segment_positions(changepoints, mask)
    length = length.clamp(min=1)
    pieces = (length + max_length - 1) // max_length  # (B, T)
    new_piece = (position > 0) & (position * pieces // length > (position - 1) * pieces // length) & mask
    return (changepoints & mask) | new_piece


def effect_changepoints(
    values: Tensor,
    step_change: float,
    min_motion: int,
    max_pause: int,
    min_length: int,
    mask: Tensor | None = None,
    noise_scale: float = 0.0,
) -> Tensor:
    """Changepoints (B, T) bool where a motion of `values` (B, T, D) ends: a segment is "reach, then move one
    thing", cut the step after that thing stops.

    Each dimension's step change is measured against its threshold s_d = max(step_change, noise_scale x the
    median |step change| of d over the sequence's real steps): a dimension that jitters all the time (the
    median is its noise, since any one object moves in a small part of a demo) needs a larger change to count
    as moving. A step moves the dimensions whose change / s_d is at least 1. A motion is a run of steps, pauses
    of at most `max_pause` steps included, each moving at least one dimension that the motion has moved
    already (the first step's dimensions start it; every step adds its own): so one thing with several
    coordinates (a kettle's position and orientation, whose largest coordinate change flips from step to
    step) is one motion. It ends when a step moves only dimensions new to it or the pause grows longer. A
    motion of at least `min_motion` moving steps cuts the sequence the step after its last moving step
    (shorter ones, such as a door nudged in passing, do not), unless the cut is within `min_length` steps of
    the previous one or of the sequence's end. One scan over time, vectorised over the batch.
    """
    if values.ndim != 3:
        raise ValueError(f"values: expected (B, T, D), got {tuple(values.shape)}")
    for name, value in (("min_motion", min_motion), ("max_pause", max_pause), ("min_length", min_length)):
        if not isinstance(value, int) or value < (0 if name == "max_pause" else 1):
            raise ValueError(f"{name}: expected an integer >= {0 if name == 'max_pause' else 1}, got {value!r}")
    batch, steps, dims = values.shape
    mask = check_prefix_mask("mask", mask, (batch, steps))
    if mask is None:
        mask = torch.ones(batch, steps, dtype=torch.bool, device=values.device)
    moving = torch.zeros(batch, steps + 1, dims, dtype=torch.bool, device=values.device)  # (B, T + 1, D)
    if steps > 1:
        change = (values[:, 1:] - values[:, :-1]).abs()  # (B, T - 1, D)
        real = mask[:, 1:]  # the next step is real too
        noise = torch.where(real[..., None], change, torch.nan).nanmedian(1).values.nan_to_num(0.0)  # (B, D)
        threshold = (noise_scale * noise).clamp(min=step_change)  # (B, D)
        moving[:, : steps - 1] = (change >= threshold[:, None]) & real[..., None]
    lengths = mask.sum(-1)  # (B,)
    cuts = torch.zeros_like(mask)
    none = torch.full((batch,), -1, dtype=torch.long, device=values.device)
    motion = torch.zeros(batch, dims, dtype=torch.bool, device=values.device)  # dimensions it has moved, (B, D)
    count, pause, last, last_cut = torch.zeros_like(none), torch.zeros_like(none), none.clone(), torch.zeros_like(none)
    for t in range(steps + 1):  # t = steps moves nothing: the motions still running at the end end there
        step = moving[:, t]  # (B, D)
        moves, active = step.any(-1), motion.any(-1)  # (B,) each
        continues = (step & motion).any(-1)
        ends = active & ~continues & (moves | (pause >= max_pause) | (t == steps))
        at = last + 1  # the step after the motion's last moving step, (B,)
        cut = ends & (count >= min_motion) & (at - last_cut >= min_length) & (lengths - at >= min_length)
        rows = torch.nonzero(cut)[:, 0]
        cuts[rows, at[rows]] = True
        last_cut = torch.where(cut, at, last_cut)
        motion, count = motion & ~ends[:, None], torch.where(ends, 0, count)
        starts = moves & ~motion.any(-1)
        counted = starts | continues
        motion = motion | (step & counted[:, None])
        count = torch.where(counted, count + 1, count)
        pause = torch.where(counted, 0, pause + 1)
        last = torch.where(counted, torch.full_like(last, t), last)
    return cuts & mask


def changepoint_steps(changepoints: Tensor) -> list[list[int]]:
    """Bool (B, T) -> the changepoint steps of each sequence."""
    return [torch.nonzero(row)[:, 0].tolist() for row in changepoints]


def _dtw_cost_to_go(cost: Tensor) -> Tensor:
    """D[b, i, j] = cost of the cheapest monotone path from (0, 0) to (i, j) through cost (B, I, J), each
    step moving down, right or diagonally. Rows are done one at a time, each row at once: with
    a_j = C[i, j] + min(D[i-1, j-1], D[i-1, j]), D[i, j] = min_k<=j (a_k + C[i, k+1..j]), a cumulative min."""
    batch, rows, cols = cost.shape
    inf = torch.full((batch, 1), float("inf"), dtype=cost.dtype, device=cost.device)
    acc = [torch.cumsum(cost[:, 0], -1)]  # row 0: only moves to the right
    for i in range(1, rows):
        prev = acc[-1]
        a = cost[:, i] + torch.minimum(torch.cat([inf, prev[:, :-1]], -1), prev)  # (B, J)
        run = torch.cumsum(cost[:, i], -1)
        acc.append(run + torch.cummin(a - run, -1).values)
    return torch.stack(acc, 1)  # (B, I, J)


def align_to_reference(reference: Tensor, sequences: Tensor, lengths: Tensor) -> Tensor:
    """Dynamic time warping of each sequence onto one reference: for every step j of sequence b, the step
    of the reference that the optimal alignment (Euclidean cost, ends matched to ends) puts it against.

    reference: (T0, D); sequences: (B, T, D), the first lengths[b] steps real. Returns (B, T) long (-1 past
    each sequence's end). Where the optimal path holds j against several reference steps, the first of them
    (the argmin over i of the cost of the best path through (i, j): forward plus backward minus the cell).
    """
    check_tensor("reference", reference, shape=(None, None))
    check_tensor("sequences", sequences, shape=(None, None, reference.shape[-1]))
    if reference.ndim != 2 or sequences.ndim != 3:
        raise ValueError(
            f"reference, sequences: expected (T0, D) and (B, T, D), got {tuple(reference.shape)}, "
            f"{tuple(sequences.shape)}"
        )
    batch, steps, _ = sequences.shape
    lengths = torch.as_tensor(lengths, device=sequences.device).long()
    if lengths.shape != (batch,) or bool((lengths < 1).any()) or bool((lengths > steps).any()):
        raise ValueError(f"lengths: expected ({batch},) values in 1..{steps}, got {lengths.tolist()}")
    ref = reference.double()
    seq = sequences.double()
    cost = torch.cdist(ref.expand(batch, *ref.shape), seq)  # (B, T0, T)
    forward = _dtw_cost_to_go(cost)
    # Backward pass: the same recursion on both sequences reversed (each sequence by its own length).
    j = torch.arange(steps, device=seq.device)
    flip = (lengths[:, None] - 1 - j[None, :]).clamp(min=0)  # (B, T): reversed index, real steps first
    cost_rev = cost.flip(1).gather(2, flip[:, None, :].expand(-1, ref.shape[0], -1))
    backward_rev = _dtw_cost_to_go(cost_rev)
    # Un-reverse: column j of sequence b sits at reversed column lengths[b] - 1 - j.
    backward = backward_rev.flip(1).gather(2, flip[:, None, :].expand(-1, ref.shape[0], -1))
    through = forward + backward - cost  # cheapest full path through (i, j), (B, T0, T)
    match = through.argmin(1)  # (B, T)
    return torch.where(j[None, :] < lengths[:, None], match, torch.full_like(match, -1))
