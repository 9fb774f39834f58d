"""Tensor-product composite Gauss-Legendre rule on a box, the independent truth for closed-form integrals."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = ["box_rule", "uniform_points"]


def _panel_rule(lo: float, hi: float, panels: int, order: int) -> tuple[Tensor, Tensor]:
    """Nodes and weights ``(panels * order,)`` of ``order``-point Gauss-Legendre on ``panels`` equal panels."""
    t, w = np.polynomial.legendre.leggauss(order)
    edges = np.linspace(lo, hi, panels + 1)
    half = 0.5 * np.diff(edges)[:, None]
    mid = 0.5 * (edges[:-1] + edges[1:])[:, None]
    nodes = (mid + half * t[None]).reshape(-1)
    weights = (half * w[None]).reshape(-1)
    return torch.as_tensor(nodes, dtype=torch.float64), torch.as_tensor(weights, dtype=torch.float64)


def box_rule(box: Sequence | Tensor, panels: int, order: int) -> tuple[Tensor, Tensor]:
    """Points ``(P, n)`` and weights ``(P,)`` of the product rule over ``box`` ``(n, 2)``, float64.

    ``P = (panels * order)^n``: keep ``panels * order`` modest for n = 3. Composite panels (rather than one high
    order) keep the rule accurate for bumps much narrower than the box.
    """
    b = torch.as_tensor(box, dtype=torch.float64).reshape(-1, 2)
    rules = [_panel_rule(float(lo), float(hi), panels, order) for lo, hi in b.tolist()]
    pts = torch.cartesian_prod(*[r[0] for r in rules]).reshape(-1, b.shape[0])
    wts = torch.cartesian_prod(*[r[1] for r in rules]).reshape(-1, b.shape[0]).prod(dim=1)
    return pts, wts


def uniform_points(box: Sequence | Tensor, num: int, seed: int) -> Tensor:
    """``(num, n)`` float64 points uniform in ``box`` ``(n, 2)`` from a generator seeded with ``seed``."""
    b = torch.as_tensor(box, dtype=torch.float64).reshape(-1, 2)
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand(num, b.shape[0], generator=gen, dtype=torch.float64)
    return b[:, 0] + (b[:, 1] - b[:, 0]) * u
