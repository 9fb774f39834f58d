"""Euclidean projection of rows onto the probability simplex (sort-based, vectorised, any device)."""

from __future__ import annotations

import torch

from .._validation import check_finite
from ..errors import ValidationError

__all__ = ["project_simplex"]


def project_simplex(V: torch.Tensor) -> torch.Tensor:
    """Project every row of ``V`` onto the simplex ``{p : p >= 0, sum(p) = 1}`` in the Euclidean norm.

    ``V``: ``(..., K)`` floating tensor -> ``(..., K)`` with non-negative rows that sum to one.

    The projection is ``p = max(v - theta, 0)`` where ``theta`` solves ``sum max(v - theta, 0) = 1``;
    ``theta`` is found exactly from the sorted row (Held-Wolfe-Crowder / Duchi et al. 2008), which
    costs one sort and one cumulative sum per row, all rows at once. A second pass recomputes
    ``theta`` on the support found, so the row sums are one to a few ulps even for rows with large
    entries. Idempotent: a row already on the simplex is returned unchanged (up to rounding).
    """
    if not isinstance(V, torch.Tensor) or not V.is_floating_point():
        raise ValidationError(f"V must be a floating torch.Tensor, got {type(V).__name__}")
    if V.dim() == 0 or V.shape[-1] == 0:
        raise ValidationError(f"V must have shape (..., K) with K >= 1, got {tuple(V.shape)}")
    check_finite(V.reshape(-1, V.shape[-1]), "V")
    K = V.shape[-1]
    u, _ = torch.sort(V, dim=-1, descending=True)
    css = torch.cumsum(u, dim=-1) - 1.0
    idx = torch.arange(1, K + 1, device=V.device, dtype=V.dtype)
    # The support size is the largest j with u_j > (sum_{i<=j} u_i - 1) / j; the test is monotone in j.
    cond = u * idx > css
    k = cond.sum(dim=-1, keepdim=True).clamp_min(1)  # (..., 1), >= 1 always holds in exact arithmetic
    theta = css.gather(-1, k - 1) / k.to(V.dtype)
    P = (V - theta).clamp_min(0.0)
    # Refinement: one Newton step on sum(max(v - theta, 0)) = 1 over the support found.
    supp = (P > 0).sum(dim=-1, keepdim=True).clamp_min(1).to(V.dtype)
    theta = theta + (P.sum(dim=-1, keepdim=True) - 1.0) / supp
    return (V - theta).clamp_min(0.0)


def _project_simplex_michelot(V: torch.Tensor) -> torch.Tensor:
    """Same projection as :func:`project_simplex` by Michelot's fixed point (no sort; no input checks).

    ``theta <- (sum_{v > theta} v - 1) / #{v > theta}`` from ``theta_0 = (sum v - 1) / K <= theta*`` increases
    monotonically and reaches ``theta*`` exactly (a support that stops changing gives a bitwise-repeated theta)
    in at most ``K`` steps; typically 3-6, so it is about 2x cheaper than the sort for the NSDMD iterations.
    Falls back to the sort if it has not settled after ``K + 1`` steps (cannot happen in exact arithmetic).
    """
    K = V.shape[-1]
    theta = (V.sum(dim=-1, keepdim=True) - 1.0) / K
    for _ in range(K + 1):
        m = V > theta
        cnt = m.sum(dim=-1, keepdim=True).clamp_min(1).to(V.dtype)
        tn = (torch.where(m, V, 0.0).sum(dim=-1, keepdim=True) - 1.0) / cnt
        if torch.equal(tn, theta):
            return (V - theta).clamp_min_(0.0)
        theta = tn
    return project_simplex(V)
