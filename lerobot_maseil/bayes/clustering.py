"""k-means with k-means++ seeding, some centroids optionally held fixed (pure torch).

Used once before training by `MaseilConfig.skill_effects="clustered"`: the skills' effect models are the
clusters of what the training segments do to the objects, one of them held at "moves nothing".
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._validate import check_tensor


def kmeans(
    points: Tensor,
    k: int,
    *,
    fixed: Tensor | None = None,
    n_init: int = 10,
    n_iter: int = 100,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """Centroids (k, d) and labels (N,) of the best of `n_init` Lloyd runs from k-means++ seeds, best meaning
    the least sum_i |x_i - c_{label_i}|^2 over points (N, d). `fixed` (F, d), F <= k: the first F centroids,
    held where they are (their points still join them); the other k - F are seeded by k-means++ (each next
    seed drawn with probability proportional to its squared distance to the nearest centroid so far) and
    moved to their points' means. A centroid left without points is re-seeded at the point farthest from
    its own centroid, so that all k stay in use while N >= k."""
    check_tensor("points", points, min_ndim=2)
    if points.ndim != 2:
        raise ValueError(f"points: expected (N, d), got {tuple(points.shape)}")
    n, dim = points.shape
    fixed = points.new_zeros(0, dim) if fixed is None else fixed
    check_tensor("fixed", fixed, shape=(dim,))
    if fixed.ndim != 2 or fixed.shape[0] > k:
        raise ValueError(f"fixed: expected (F, {dim}) with F <= k = {k}, got {tuple(fixed.shape)}")
    if not isinstance(k, int) or k < 1 or n < k:
        raise ValueError(f"k: expected an integer in [1, N = {n}], got {k!r}")
    if n_init < 1 or n_iter < 1:
        raise ValueError(f"n_init, n_iter: expected >= 1, got {n_init}, {n_iter}")
    n_fixed = fixed.shape[0]
    best: tuple[float, Tensor, Tensor] | None = None
    for _ in range(n_init):
        centroids = _seed(points, k, fixed.to(points.dtype), generator)
        for _ in range(n_iter):
            distance = torch.cdist(points, centroids).square()  # (N, k)
            labels = distance.argmin(-1)  # (N,)
            one_hot = torch.nn.functional.one_hot(labels, k).to(points.dtype)  # (N, k)
            counts = one_hot.sum(0)  # (k,)
            means = (one_hot.T @ points) / counts.clamp(min=1)[:, None]  # (k, d)
            moved = torch.where(counts[:, None] > 0, means, centroids)
            moved[:n_fixed] = fixed
            for empty in torch.nonzero(counts[n_fixed:] == 0)[:, 0].tolist():  # rare: a lost centroid
                own = distance.gather(1, labels[:, None])[:, 0]  # each point's distance to its centroid, (N,)
                farthest = int(own.argmax())
                moved[n_fixed + empty] = points[farthest]
                distance[farthest] = 0.0  # not the next empty centroid's seed too
            if torch.equal(moved, centroids):
                break
            centroids = moved
        labels = torch.cdist(points, centroids).square().argmin(-1)
        inertia = float((points - centroids[labels]).square().sum())
        if best is None or inertia < best[0]:
            best = (inertia, centroids, labels)
    return best[1], best[2]


def _seed(points: Tensor, k: int, fixed: Tensor, generator: torch.Generator | None) -> Tensor:
    """k-means++: the fixed centroids, then each next one a point drawn by squared distance to the nearest
    centroid so far (the first free one uniformly when none is fixed), (k, d)."""
    chosen = [fixed[i] for i in range(fixed.shape[0])]
    while len(chosen) < k:
        if chosen:
            nearest = torch.cdist(points, torch.stack(chosen)).square().min(-1).values  # (N,)
            weights = nearest if bool(nearest.sum() > 0) else torch.ones_like(nearest)
        else:
            weights = torch.ones(points.shape[0], dtype=points.dtype, device=points.device)
        index = int(torch.multinomial(weights, 1, generator=generator))
        chosen.append(points[index])
    return torch.stack(chosen)
