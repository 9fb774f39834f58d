"""Data-placed centres for Gaussian RBF bases: seeded k-means or farthest-point sampling on states drawn in a box,
and per-dimension widths from the centres' nearest-neighbour spacing.

A tensor grid needs ``q^n`` centres for ``q`` per dimension; placing ``K`` centres where the states are lets ``K``
be chosen freely in any dimension. Both placements are deterministic functions of ``(points, K, seed)``:

* ``"kmeans"``: Lloyd's iterations from a k-means++ start (Arthur & Vassilvitskii 2007); the centres are the
  means of their clusters, so they follow the density of the points (uniform points: a near-uniform cover, pulled
  in from the edges by about half a spacing).
* ``"farthest"``: greedy farthest-point sampling from a seeded random first point; the centres are points of the
  sample, spread to the edges (the sample's hull), and every point lies within the final covering radius of one.

:func:`spacing_widths` turns the centres into widths: the median nearest-neighbour distance ``h`` of the centres
measured in box-normalised coordinates, times each side of the box (a uniform grid of spacing ``h_d`` per dimension
gets ``h_d`` back when every dimension has the same count).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .._validation import as_box, as_states, check_int
from ..errors import ValidationError

__all__ = ["PLACEMENTS", "sample_in_box", "kmeans_centers", "farthest_point_centers", "place_centers",
           "spacing_widths"]

#: the placements :func:`place_centers` knows
PLACEMENTS = ("kmeans", "farthest")

# rows of points per block of the (points x centres) distance matrix: bounds the working memory
_BLOCK_ELEMENTS = 2**22


def sample_in_box(box: Tensor, num: int, seed: int) -> Tensor:
    """``(num, n)`` float64 points uniform in ``box`` ``(n, 2)``, from a generator seeded with ``seed``."""
    b = as_box(box, None, "box").to(torch.float64)
    gen = torch.Generator().manual_seed(check_int(seed, "seed", minimum=0))
    u = torch.rand(check_int(num, "num"), b.shape[0], generator=gen, dtype=torch.float64)
    return b[:, 0] + u * (b[:, 1] - b[:, 0])


def _nearest(points: Tensor, centers: Tensor) -> tuple[Tensor, Tensor]:
    """``(index (N,), squared distance (N,))`` of each point's nearest centre, in blocks of points."""
    rows = max(1, _BLOCK_ELEMENTS // max(1, centers.shape[0]))
    idx, d2 = [], []
    c2 = (centers * centers).sum(1)
    for r0 in range(0, points.shape[0], rows):
        p = points[r0:r0 + rows]
        dist = ((p * p).sum(1, keepdim=True) - 2.0 * p @ centers.T + c2).clamp_(min=0.0)
        best = dist.min(dim=1)
        idx.append(best.indices)
        d2.append(best.values)
    return torch.cat(idx), torch.cat(d2)


def _check_points(points: Tensor, K: int) -> tuple[Tensor, int]:
    x = as_states(points, None, "points").to(torch.float64)
    K = check_int(K, "num_centers")
    if x.shape[0] < K:
        raise ValidationError(f"need at least num_centers = {K} points to place centres, got {x.shape[0]}: draw "
                              "more states (n_samples) or ask for fewer centres")
    return x, K


def _kmeans_pp(x: Tensor, K: int, gen: torch.Generator) -> Tensor:
    """k-means++ seeding: each next centre drawn with probability proportional to its squared distance."""
    first = int(torch.randint(x.shape[0], (1,), generator=gen))
    centers = [x[first]]
    d2 = ((x - x[first]) ** 2).sum(1)
    for _ in range(1, K):
        total = float(d2.sum())
        if total <= 0.0:  # fewer distinct points than K: duplicates are refused by the caller's check below
            raise ValidationError(f"the points have fewer than num_centers = {K} distinct values")
        nxt = int(torch.multinomial(d2 / total, 1, generator=gen))
        centers.append(x[nxt])
        d2 = torch.minimum(d2, ((x - x[nxt]) ** 2).sum(1))
    return torch.stack(centers)


def kmeans_centers(points: Tensor, K: int, seed: int = 0, iterations: int = 50, tol: float = 1e-6) -> Tensor:
    """``(K, n)`` k-means centres of ``points`` ``(N, n)``: k-means++ start from ``seed``, then Lloyd's iterations
    until no centre moves more than ``tol`` times the points' spread (or ``iterations``). An empty cluster takes
    the point farthest from its centre (so K centres always come back)."""
    x, K = _check_points(points, K)
    gen = torch.Generator().manual_seed(check_int(seed, "seed", minimum=0))
    centers = _kmeans_pp(x, K, gen)
    spread = float((x.max(0).values - x.min(0).values).max())
    for _ in range(check_int(iterations, "iterations")):
        idx, d2 = _nearest(x, centers)
        sums = torch.zeros_like(centers).index_add_(0, idx, x)
        counts = torch.bincount(idx, minlength=K).to(torch.float64)
        new = torch.where(counts[:, None] > 0, sums / counts.clamp(min=1.0)[:, None], centers)
        for k in (counts == 0).nonzero().reshape(-1).tolist():
            far = int(d2.argmax())
            new[k] = x[far]
            d2[far] = 0.0
        moved = float((new - centers).norm(dim=1).max())
        centers = new
        if moved <= tol * spread:
            break
    return centers


def farthest_point_centers(points: Tensor, K: int, seed: int = 0) -> Tensor:
    """``(K, n)`` greedy farthest-point sample of ``points`` ``(N, n)`` from a first point drawn with ``seed``."""
    x, K = _check_points(points, K)
    gen = torch.Generator().manual_seed(check_int(seed, "seed", minimum=0))
    chosen = [int(torch.randint(x.shape[0], (1,), generator=gen))]
    d2 = ((x - x[chosen[0]]) ** 2).sum(1)
    for _ in range(1, K):
        nxt = int(d2.argmax())
        if float(d2[nxt]) <= 0.0:
            raise ValidationError(f"the points have fewer than num_centers = {K} distinct values")
        chosen.append(nxt)
        d2 = torch.minimum(d2, ((x - x[nxt]) ** 2).sum(1))
    return x[torch.tensor(chosen)].clone()


def place_centers(box: Tensor, K: int, placement: str = "kmeans", n_samples: int | None = None,
                  seed: int = 0) -> Tensor:
    """``(K, n)`` centres placed by ``placement`` (:data:`PLACEMENTS`) on ``n_samples`` (default ``50 K``) states
    uniform in ``box``, all drawn from ``seed``."""
    if placement not in PLACEMENTS:
        raise ValidationError(f"basis.placement must be one of {PLACEMENTS}, got {placement!r}")
    K = check_int(K, "num_centers")
    num = 50 * K if n_samples is None else check_int(n_samples, "n_samples")
    x = sample_in_box(box, num, seed)
    if placement == "kmeans":
        return kmeans_centers(x, K, seed=seed)
    return farthest_point_centers(x, K, seed=seed)


def spacing_widths(centers: Tensor, box: Tensor) -> Tensor:
    """``(1, n)`` per-dimension spacing: the median nearest-neighbour distance of ``centers`` ``(K, n)`` (K >= 2)
    in coordinates where ``box`` is the unit cube, times each side of ``box``."""
    c = as_states(centers, None, "centers").to(torch.float64)
    b = as_box(box, c.shape[1], "box").to(torch.float64)
    if c.shape[0] < 2:
        raise ValidationError("spacing_widths needs at least 2 centres")
    side = b[:, 1] - b[:, 0]
    z = (c - b[:, 0]) / side
    d2 = ((z[:, None, :] - z[None]) ** 2).sum(-1) if c.shape[0] <= 4096 else None
    if d2 is None:  # large K: one nearest-neighbour pass per centre block
        nn2 = torch.stack([((z - z[k]) ** 2).sum(1).kthvalue(2).values for k in range(c.shape[0])])
    else:
        d2.fill_diagonal_(float("inf"))
        nn2 = d2.min(dim=1).values
    h = float(nn2.sqrt().median())
    if h <= 0.0:
        raise ValidationError("two centres coincide: the nearest-neighbour spacing is 0")
    return (h * side).reshape(1, -1)
