"""The centre spacing of a basis: the length that relative rules (``B_delta``, the input amplitude) are measured in;
and the box its centres span."""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["centre_spacing", "centres_box"]


def centres_box(basis: Any) -> torch.Tensor | None:
    """``(n, 2)`` float64 bounding box of the basis's centres; None for a basis without ``(K, n)`` ``centers``."""
    centers = getattr(basis, "centers", None)
    if not isinstance(centers, torch.Tensor) or centers.dim() != 2:
        return None
    c = centers.detach().to(torch.float64)
    return torch.stack([c.amin(0), c.amax(0)], 1)


def centre_spacing(basis: Any, chunk: int = 1024) -> float | None:
    """Median over the centres of the distance to the nearest other centre (a regular grid: its smallest spacing);
    None for a basis without ``centers`` (e.g. monomials) or with a single centre."""
    centers = getattr(basis, "centers", None)
    if not isinstance(centers, torch.Tensor) or centers.dim() != 2 or centers.shape[0] < 2:
        return None
    c = centers.detach().to(torch.float64)
    nearest = []
    for i in range(0, c.shape[0], chunk):  # K x K distances in row blocks: memory O(chunk K)
        d = torch.cdist(c[i:i + chunk], c)
        d[torch.arange(d.shape[0]), torch.arange(i, i + d.shape[0])] = float("inf")
        nearest.append(d.min(dim=1).values)
    return float(torch.cat(nearest).median())
