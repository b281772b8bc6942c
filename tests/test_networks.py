"""The bucketed LSTM read-out against one padded call, and its grouping against brute force."""

import itertools

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lerobot_maseil.networks import last_outputs, length_groups


def _cost(groups, lengths, overhead):
    return sum(max(lengths[i] for i in g) * (overhead + len(g)) for g in groups)


@settings(max_examples=60, deadline=None)
@given(lengths=st.lists(st.integers(1, 40), min_size=1, max_size=7), overhead=st.sampled_from([0, 1, 6, 50]))
def test_length_groups_partition_the_sequences_at_the_least_cost(lengths, overhead):
    groups = length_groups(lengths, overhead)
    assert sorted(i for g in groups for i in g) == list(range(len(lengths)))
    # Brute force: every partition into runs of the sorted order (the grouping only ever pads to a longer one).
    order = sorted(range(len(lengths)), key=lambda i: lengths[i])
    best = min(
        _cost([order[a:b] for a, b in zip((0, *cuts), (*cuts, len(order)))], lengths, overhead)
        for k in range(len(order))
        for cuts in itertools.combinations(range(1, len(order)), k)
    )
    assert _cost(groups, lengths, overhead) == best


def test_last_outputs_equal_one_padded_call_with_the_same_gradients():
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(5, 8, 2, batch_first=True).double()
    lengths = torch.tensor([3, 17, 4, 40, 9, 9, 1, 22])
    values = torch.randn(len(lengths), 40, 5, dtype=torch.float64)
    values = values * (torch.arange(40)[None, :, None] < lengths[:, None, None])  # zero past each end
    values.requires_grad_(True)

    got = last_outputs(lstm, values, lengths)
    (got_grad_values, *got_grad_weights) = torch.autograd.grad(got.square().sum(), [values, *lstm.parameters()])
    outputs, _ = lstm(values)
    want = outputs[torch.arange(len(lengths)), lengths - 1]
    (want_grad_values, *want_grad_weights) = torch.autograd.grad(want.square().sum(), [values, *lstm.parameters()])

    assert len(length_groups(lengths.tolist())) > 1  # the test exercises several groups
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(got_grad_values, want_grad_values, rtol=1e-12, atol=1e-12)
    for g, w in zip(got_grad_weights, want_grad_weights):
        torch.testing.assert_close(g, w, rtol=1e-12, atol=1e-12)
