"""The core's input checks."""

import math

import torch
from hypothesis import given
from hypothesis import strategies as st

from lerobot_maseil.bayes._validate import all_finite

ENTRIES = st.one_of(
    st.floats(-1e3, 1e3),
    st.sampled_from([math.nan, math.inf, -math.inf, 3e38, -3e38, 1.7e308, -1.7e308]),  # and sums that overflow
)


@given(values=st.lists(ENTRIES, min_size=0, max_size=30), dtype=st.sampled_from([torch.float32, torch.float64]))
def test_all_finite_agrees_with_the_elementwise_test(values, dtype):
    x = torch.tensor(values, dtype=torch.float64).to(dtype)  # 1.7e308 is inf in float32: also a case
    assert all_finite(x) == bool(torch.isfinite(x).all())
