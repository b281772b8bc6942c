"""Diagnostic measures against labels: the normalised mutual information of skill ids with subtasks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lerobot_maseil.ground_truth import normalized_mutual_information


def brute_force_nmi(a, b) -> float:
    """2 I / (H_a + H_b) by counting every pair of values, the textbook sums."""
    n = len(a)
    values_a, values_b = sorted(set(a)), sorted(set(b))
    p_a = {x: sum(v == x for v in a) / n for x in values_a}
    p_b = {y: sum(v == y for v in b) / n for y in values_b}
    information = 0.0
    for x in values_a:
        for y in values_b:
            p = sum(u == x and v == y for u, v in zip(a, b, strict=True)) / n
            if p > 0:
                information += p * math.log(p / (p_a[x] * p_b[y]))
    h_a = -sum(p * math.log(p) for p in p_a.values())
    h_b = -sum(p * math.log(p) for p in p_b.values())
    return 1.0 if h_a + h_b == 0 else 2 * information / (h_a + h_b)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 4), st.integers(-2, 3)), min_size=1, max_size=40))
def test_nmi_is_the_textbook_sum(pairs):
    a, b = [p[0] for p in pairs], [p[1] for p in pairs]
    got = normalized_mutual_information(np.array(a), np.array(b))
    assert got == pytest.approx(brute_force_nmi(a, b), abs=1e-12)
    assert got == pytest.approx(normalized_mutual_information(np.array(b), np.array(a)), abs=1e-12)  # symmetric


def test_nmi_is_one_for_the_same_partition_and_zero_for_independent_ones():
    subtasks = np.array([0, 0, 0, 3, 3, 5, 5, 5])
    assert normalized_mutual_information(subtasks, 7 - subtasks) == pytest.approx(1.0)  # ids renamed
    assert normalized_mutual_information(np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])) == pytest.approx(0.0)
    assert normalized_mutual_information(np.zeros(5), np.ones(5)) == 1.0  # both constant: one partition
    assert normalized_mutual_information(np.zeros(4), np.array([0, 1, 2, 3])) == 0.0  # one skill for all
    # A skill that splits a subtask into two stable parts keeps most, not all, of the information.
    split = normalized_mutual_information(np.array([0, 0, 1, 1, 2, 2, 2, 2]), np.array([0, 0, 0, 0, 1, 1, 1, 1]))
    assert 0.5 < split < 1.0


def test_nmi_names_bad_input():
    with pytest.raises(ValueError, match="same frames"):
        normalized_mutual_information(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="non-empty"):
        normalized_mutual_information(np.zeros(0), np.zeros(0))
