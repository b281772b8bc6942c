import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lerobot_maseil import synthetic
from lerobot_maseil.bayes import alpaca, moca, segmentation

from .brute_force import segmentations
from .conftest import random_prior


@pytest.mark.parametrize("n_segments", [1, 2, 3, 4])
def test_k_segment_programme_finds_the_best_split_by_enumeration(n_segments):
    steps = 9
    prior = random_prior(3, 2, seed=21)
    g = torch.Generator().manual_seed(21)
    phi = torch.randn(2, steps, 3, generator=g, dtype=torch.float64)
    y = torch.randn(2, steps, 2, generator=g, dtype=torch.float64)
    ll = moca.run_length_log_predictive(prior, phi, y, steps)
    result = segmentation.k_segment_changepoints(ll, n_segments)
    for b in range(2):
        best_value, best_starts = -float("inf"), None
        for starts in segmentations(steps):
            if len(starts) != n_segments:
                continue
            ends = starts[1:] + (steps,)
            value = sum(float(alpaca.segment_log_evidence(prior, phi[b, s:e], y[b, s:e])) for s, e in zip(starts, ends))
            if value > best_value:
                best_value, best_starts = value, starts
        assert segmentation.changepoint_steps(result.changepoints[b : b + 1])[0] == list(best_starts[1:])
        assert abs(float(result.log_evidence[b]) - best_value) < 1e-9


def test_k_segment_respects_lengths_and_rejects_impossible_requests():
    ll = torch.zeros(2, 10, 4)
    mask = torch.arange(10)[None, :] < torch.tensor([[10], [7]])
    result = segmentation.k_segment_changepoints(ll, 3, mask=mask, min_segment_length=2)
    for steps, length in zip(segmentation.changepoint_steps(result.changepoints), (10, 7)):
        bounds = [0, *steps, length]
        assert len(steps) == 2 and all(b - a >= 2 for a, b in zip(bounds, bounds[1:]))
        assert all(b - a <= 4 for a, b in zip(bounds, bounds[1:]))
    with pytest.raises(ValueError, match="cannot be split"):
        segmentation.k_segment_changepoints(ll, 2)  # 10 steps, segments of at most R = 4
    with pytest.raises(ValueError, match="n_segments"):
        segmentation.k_segment_changepoints(ll, 0)


@settings(max_examples=50, deadline=None)
@given(
    probs=st.lists(st.floats(0, 1), min_size=2, max_size=60),
    min_len=st.integers(1, 8),
    threshold=st.floats(0, 0.99),
)
def test_smoothed_rule_keeps_changepoints_apart_and_above_threshold(probs, min_len, threshold):
    prob = torch.tensor([probs], dtype=torch.float64)
    found = segmentation.smoothed_changepoints(prob, threshold, min_len)
    steps = segmentation.changepoint_steps(found)[0]
    if steps:  # every segment next to a detected changepoint is at least min_len long
        bounds = [0, *steps, len(probs)]
        assert all(b - a >= min_len for a, b in zip(bounds, bounds[1:]))
    assert all(probs[t] > threshold for t in steps)
    assert steps == _smoothed_rule_by_hand(probs, threshold, min_len)  # and finds every one it should


def _smoothed_rule_by_hand(probs: list[float], threshold: float, min_len: int) -> list[int]:
    """The rule's definition, step by step: above the threshold, the largest within min_len - 1 steps on either
    side (the earlier step wins a tie, by the rule's 1e-12 t / T nudge), at least min_len from either end."""
    n = len(probs)
    ranked = [p - (1e-12 * t) / n for t, p in enumerate(probs)]
    found = []
    for t in range(min_len, n - min_len + 1):
        window = range(max(0, t - min_len + 1), min(n, t + min_len))
        if probs[t] > threshold and all(ranked[t] >= ranked[u] for u in window):
            found.append(t)
    return found


@settings(max_examples=60, deadline=None)
@given(
    data=st.data(),
    lengths=st.lists(st.integers(1, 40), min_size=1, max_size=4),
    max_length=st.integers(1, 12),
)
def test_split_long_segments_gives_the_fewest_near_equal_pieces_of_each_segment(data, lengths, max_length):
    steps = max(lengths) + 3
    changepoints = torch.zeros(len(lengths), steps, dtype=torch.bool)
    mask = torch.arange(steps)[None, :] < torch.tensor(lengths)[:, None]
    for b, n in enumerate(lengths):
        cuts = data.draw(st.lists(st.integers(1, max(1, n - 1)), max_size=4, unique=True)) if n > 1 else []
        changepoints[b, cuts] = True
    changepoints[:, -1] = True  # past every window's end: must be dropped
    refined = segmentation.split_long_segments(changepoints, max_length, mask)
    for b, n in enumerate(lengths):
        bounds = [0, *sorted(set(torch.nonzero(changepoints[b, :n])[:, 0].tolist()) - {0}), n]
        expected = []
        for start, end in zip(bounds, bounds[1:]):  # each segment on its own, in plain Python
            size = end - start
            pieces = -(-size // max_length)
            expected += [start + -(-i * size // pieces) for i in range(pieces)]
        assert segmentation.changepoint_steps(refined[b : b + 1])[0] == [t for t in expected if t > 0]
        new_bounds = [*expected, n]
        sizes = [e - s for s, e in zip(new_bounds, new_bounds[1:])]
        assert max(sizes) <= max_length
    with pytest.raises(ValueError, match="max_length"):
        segmentation.split_long_segments(changepoints, 0, mask)
    with pytest.raises(ValueError, match="changepoints"):
        segmentation.split_long_segments(changepoints.float(), 3, mask)


def test_map_drop_rule_places_the_changepoint_where_the_revealed_run_began():
    steps, runs = 30, 20
    # A filtered posterior whose MAP run length grows to 14, then falls to 2 at t = 16: the run began at 14.
    r_map = torch.tensor([min(t, 14) if t < 16 else t - 14 for t in range(steps)])
    log_post = torch.full((1, steps, runs), -50.0)
    log_post[0, torch.arange(steps), r_map] = 0.0
    found = segmentation.map_drop_changepoints(log_post, zeta=5)
    assert segmentation.changepoint_steps(found) == [[14]]
    with pytest.raises(ValueError, match="zeta"):
        segmentation.map_drop_changepoints(log_post, zeta=runs)


def test_boundary_score_matches_one_to_one_within_tolerance():
    score = segmentation.boundary_score([10, 12, 50, 90], [11, 48, 70], tolerance=3)
    assert (score.true_positives, score.false_positives, score.false_negatives) == (2, 2, 1)
    assert score.precision == 0.5 and score.recall == pytest.approx(2 / 3)
    assert segmentation.boundary_score([], [], 3).f1 == 1.0


def test_changepoints_of_switching_linear_maps_are_recovered_with_true_features():
    """Segments of 20-80 steps, noise 0.05, the true prior: F1 >= 0.95 within +-3 steps (smoothed rule)."""
    stream = synthetic.switching_linear_stream(8, 400, seed=1)
    prior = alpaca.AlpacaPrior(4, 2, prior_var=1.0, noise_var=0.05**2 + 1e-4)
    model = moca.Moca(torch.nn.Identity(), prior, max_run_length=100, hazard=1 / 50)
    score = synthetic.changepoint_f1(model, stream, tolerance=3)
    assert score.true_positives > 40
    assert score.f1 >= 0.95, score


@pytest.mark.slow
def test_meta_training_on_sinusoids_learns_a_backbone_that_finds_changepoints():
    result = synthetic.meta_train_sinusoid(iterations=40, batch=8, steps=100, seed=0)
    first, last = sum(result.losses[:5]) / 5, sum(result.losses[-5:]) / 5
    assert last < first - 1.0, (first, last)
    score = synthetic.changepoint_f1(result.model, synthetic.switching_sinusoid_stream(8, 200, seed=12345))
    assert score.f1 > 0.6, score


def _all_monotone_paths(rows: int, cols: int, i: int = 0, j: int = 0):
    """Every path from (0, 0) to (i_end, j_end) moving down, right or diagonally (exhaustive)."""
    if (i, j) == (rows - 1, cols - 1):
        yield [(i, j)]
        return
    for di, dj in ((1, 0), (0, 1), (1, 1)):
        if i + di < rows and j + dj < cols:
            for rest in _all_monotone_paths(rows, cols, i + di, j + dj):
                yield [(i, j), *rest]


@pytest.mark.parametrize("seed", range(4))
def test_dtw_cost_to_go_equals_exhaustive_path_enumeration(seed):
    from lerobot_maseil.bayes.segmentation import _dtw_cost_to_go

    g = torch.Generator().manual_seed(seed)
    cost = torch.rand(2, 4, 5, generator=g, dtype=torch.float64)
    acc = _dtw_cost_to_go(cost)
    for b in range(2):
        for i in range(4):
            for j in range(5):
                best = min(sum(float(cost[b, p, q]) for p, q in path) for path in _all_monotone_paths(i + 1, j + 1))
                assert float(acc[b, i, j]) == pytest.approx(best)


def test_alignment_to_reference_is_the_identity_on_itself_and_halves_a_slowed_copy():
    from lerobot_maseil.bayes.segmentation import align_to_reference

    g = torch.Generator().manual_seed(0)
    ref = torch.randn(20, 3, generator=g)
    slowed = ref.repeat_interleave(2, 0)  # (40, 3)
    sequences = torch.stack([torch.cat([ref, torch.zeros(20, 3)]), slowed])
    match = align_to_reference(ref, sequences, torch.tensor([20, 40]))
    assert match[0, :20].tolist() == list(range(20)) and bool((match[0, 20:] == -1).all())
    assert match[1].tolist() == torch.arange(20).repeat_interleave(2).tolist()
    with pytest.raises(ValueError, match="lengths"):
        align_to_reference(ref, sequences, torch.tensor([0, 40]))
    with pytest.raises(ValueError, match="sequences"):
        align_to_reference(ref, torch.zeros(2, 5, 4), torch.tensor([5, 5]))


# --- the effect rule: cut where the moving object dimension stops ----------------------------------------------
def _ramp(steps: int, start: int, n: int, size: float = 0.1) -> torch.Tensor:
    """A value that rises by `size` per step from step `start` for `n` steps: steps start..start+n-1 move it."""
    t = torch.arange(steps, dtype=torch.float32)
    return (t - start).clamp(0, n) * size


def _effect_reference(values, step_change, min_motion, max_pause, min_length, length):
    """The effect rule written out step by step for one sequence of `length` real steps."""
    moved = []  # the set of dimensions each step moves
    for t in range(length):
        change = (values[t + 1] - values[t]).abs() if t + 1 < length else torch.zeros(values.shape[-1])
        moved.append({d for d in range(values.shape[-1]) if float(change[d]) >= step_change})
    cuts, last_cut = [], 0
    motion, count, pause, last = set(), 0, 0, -1
    for t in range(length + 1):
        step = moved[t] if t < length else set()
        continues = bool(step & motion)
        if motion and not continues and (step or pause >= max_pause or t == length):
            at = last + 1
            if count >= min_motion and at - last_cut >= min_length and length - at >= min_length:
                cuts.append(at)
                last_cut = at
            motion, count = set(), 0
        if step and (continues or not motion):
            motion |= step
            count, pause, last = count + 1, 0, t
        else:
            pause += 1
    return cuts


def test_the_effect_rule_cuts_after_each_long_motion_and_not_after_a_nudge():
    steps = 60
    values = torch.stack([_ramp(steps, 5, 15), _ramp(steps, 25, 3), _ramp(steps, 30, 15)], -1)[None]
    cuts = segmentation.effect_changepoints(values, 0.05, 8, 5, 5)
    assert segmentation.changepoint_steps(cuts) == [[20, 45]]  # the 3-step nudge of dimension 1 cuts nothing
    assert segmentation.changepoint_steps(segmentation.effect_changepoints(values, 0.05, 8, 5, 16)) == [[20]]
    # a pause of 2 steps inside dimension 0's motion: one motion with max_pause 5, two (8 and 5 steps) with 1
    paused = values.clone()
    paused[0, :, 0] = _ramp(steps, 5, 8) + _ramp(steps, 15, 7)
    assert segmentation.changepoint_steps(segmentation.effect_changepoints(paused, 0.05, 8, 5, 5)) == [[22, 45]]
    assert segmentation.changepoint_steps(segmentation.effect_changepoints(paused, 0.05, 8, 1, 5)) == [[13, 45]]
    with pytest.raises(ValueError, match="min_motion"):
        segmentation.effect_changepoints(values, 0.05, 0, 5, 5)


def test_a_thing_whose_largest_coordinate_change_flips_is_one_motion():
    """A kettle moves its position and orientation together and which coordinate changes most flips from step
    to step: one motion of 15 steps (cut after it), not runs of one or two steps that each fall under
    min_motion. The next motion, of another thing's coordinate, still cuts after it."""
    steps = 60
    t = torch.arange(steps, dtype=torch.float32)
    flip = (t % 2).clamp(0, 1)
    x = _ramp(steps, 5, 15, 0.1) + 0.05 * flip * ((t >= 5) & (t < 20))  # odd steps: x changes most
    y = _ramp(steps, 5, 15, 0.12) - 0.05 * flip * ((t >= 5) & (t < 20))  # even steps: y does
    values = torch.stack([x, y, _ramp(steps, 30, 15)], -1)[None]
    assert segmentation.changepoint_steps(segmentation.effect_changepoints(values, 0.05, 8, 5, 5)) == [[20, 45]]


def test_a_dimension_that_jitters_all_the_time_does_not_outvote_the_one_that_moves():
    """noise_scale: each dimension's change is measured against noise_scale x its median |step change|; a
    dimension jittering by 0.15 every step (larger than the moving one's 0.1 per step) wins every step
    without it, and is recognised as noise with it."""
    steps = 60
    values = torch.stack([_ramp(steps, 5, 15), _ramp(steps, 30, 15), 0.15 * (torch.arange(steps) % 2)], -1)[None]
    assert segmentation.changepoint_steps(segmentation.effect_changepoints(values, 0.05, 8, 5, 5)) == [[]]
    assert segmentation.changepoint_steps(segmentation.effect_changepoints(values, 0.05, 8, 5, 5, None, 3.0)) == [
        [20, 45]
    ]


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_the_effect_rule_matches_its_step_by_step_form_with_padding(data):
    batch, steps, dims = data.draw(st.integers(1, 3)), data.draw(st.integers(2, 40)), data.draw(st.integers(1, 4))
    g = torch.Generator().manual_seed(data.draw(st.integers(0, 10_000)))
    moves = (torch.rand(batch, steps, dims, generator=g) < 0.3).float() * torch.rand(batch, steps, dims, generator=g)
    values = moves.cumsum(1)  # sparse motions of random sizes
    lengths = [data.draw(st.integers(1, steps)) for _ in range(batch)]
    mask = torch.arange(steps)[None] < torch.tensor(lengths)[:, None]
    values = torch.where(mask[..., None], values, torch.full_like(values, 7.0))  # padding must not matter
    change, motion, pause, length = 0.2, data.draw(st.integers(1, 4)), data.draw(st.integers(0, 3)), 3
    cuts = segmentation.effect_changepoints(values, change, motion, pause, length, mask)
    for b in range(batch):
        expected = _effect_reference(values[b], change, motion, pause, length, lengths[b])
        assert segmentation.changepoint_steps(cuts[b : b + 1]) == [expected]
