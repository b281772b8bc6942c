"""k-means (bayes/clustering.py): the optimum of tiny problems by enumeration, Lloyd's fixed point, fixed centroids."""

from __future__ import annotations

import itertools

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lerobot_maseil.bayes import clustering


def inertia(points, centroids, labels):
    return float((points - centroids[labels]).square().sum())


def best_partition(points, k, fixed):
    """The least within-cluster sum of squares over every assignment of the points to k clusters, the first
    len(fixed) clusters centred at `fixed`, the others at their points' means (empty ones allowed)."""
    best = float("inf")
    for labels in itertools.product(range(k), repeat=points.shape[0]):
        labels = torch.tensor(labels)
        centroids = torch.zeros(k, points.shape[1], dtype=points.dtype)
        centroids[: fixed.shape[0]] = fixed
        for j in range(fixed.shape[0], k):
            if bool((labels == j).any()):
                centroids[j] = points[labels == j].mean(0)
        best = min(best, inertia(points, centroids, labels))
    return best


@pytest.mark.parametrize("n_fixed", [0, 1])
def test_kmeans_finds_the_optimum_of_tiny_clustered_problems(n_fixed):
    """Seven points in two dimensions around three centres (one at the origin), three clusters, 3^7 assignments
    enumerated, for ten random draws. (On points with no cluster structure Lloyd has many fixed points and
    k-means++ restarts need not reach the best; the skills' effects are clustered, one kind per object.)"""
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]], dtype=torch.float64)
    for _ in range(10):
        points = centres[torch.tensor([0, 0, 1, 1, 1, 2, 2])] + 0.7 * torch.randn(
            7, 2, generator=g, dtype=torch.float64
        )
        fixed = torch.zeros(n_fixed, 2, dtype=torch.float64)
        centroids, labels = clustering.kmeans(points, 3, fixed=fixed, n_init=20, generator=g)
        assert inertia(points, centroids, labels) == pytest.approx(best_partition(points, 3, fixed), rel=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(4, 30),
    dim=st.integers(1, 5),
    k=st.integers(1, 4),
    n_fixed=st.integers(0, 2),
    seed=st.integers(0, 2**16),
)
def test_kmeans_returns_lloyds_fixed_point_with_the_fixed_centroids_in_place(n, dim, k, n_fixed, seed):
    n_fixed = min(n_fixed, k)
    g = torch.Generator().manual_seed(seed)
    points = torch.randn(n, dim, generator=g, dtype=torch.float64)
    fixed = torch.randn(n_fixed, dim, generator=g, dtype=torch.float64)
    centroids, labels = clustering.kmeans(points, k, fixed=fixed, generator=g)
    assert centroids.shape == (k, dim) and labels.shape == (n,)
    assert torch.equal(centroids[:n_fixed], fixed)
    # Every point is at its nearest centroid, and every free centroid is the mean of its points.
    nearest = torch.cdist(points, centroids).square()
    torch.testing.assert_close(nearest.gather(1, labels[:, None])[:, 0], nearest.min(-1).values)
    for j in range(n_fixed, k):
        if bool((labels == j).any()):
            torch.testing.assert_close(centroids[j], points[labels == j].mean(0))


def test_kmeans_separates_groups_and_keeps_the_zero_group_at_zero():
    """Effects of three kinds (one object, another, nothing moved) with noise: the fixed zero centroid takes the
    still segments, the two free ones the two objects."""
    g = torch.Generator().manual_seed(3)
    centres = torch.tensor([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [0.0, -2.0, 0.5]])
    group = torch.arange(3).repeat_interleave(20)
    points = centres[group] + 0.05 * torch.randn(60, 3, generator=g)
    centroids, labels = clustering.kmeans(points, 3, fixed=torch.zeros(1, 3), generator=g)
    assert torch.equal(centroids[0], torch.zeros(3))
    assert torch.equal(labels[group == 0], torch.zeros(20, dtype=torch.long))
    assert len(set(labels[group == 1].tolist())) == 1 and len(set(labels[group == 2].tolist())) == 1
    torch.testing.assert_close(centroids[labels[group == 1][0]], points[group == 1].mean(0))


def test_kmeans_is_reproducible_with_a_generator():
    points = torch.randn(50, 4, generator=torch.Generator().manual_seed(1))
    first = clustering.kmeans(points, 5, generator=torch.Generator().manual_seed(7))
    again = clustering.kmeans(points, 5, generator=torch.Generator().manual_seed(7))
    assert all(torch.equal(a, b) for a, b in zip(first, again))


@pytest.mark.parametrize(
    "points, k, fixed, match",
    [
        (torch.randn(3, 2), 4, None, "k: expected an integer in"),
        (torch.randn(5, 2), 2, torch.zeros(3, 2), "fixed: expected"),
        (torch.randn(5, 2), 2, torch.zeros(1, 3), "fixed: expected shape"),
        (torch.randn(5), 2, None, "points: expected at least 2 dimensions"),
        (torch.full((5, 2), float("nan")), 2, None, "points"),
    ],
)
def test_kmeans_refuses_bad_input_by_name(points, k, fixed, match):
    with pytest.raises(ValueError, match=match):
        clustering.kmeans(points, k, fixed=fixed)
