"""Handing a basis-expansion law over to a fallback law where the estimation data do not reach.

A P-F law ``u = Psi'W / Psi'v`` rests on generators estimated from data: over basis functions that saw few data
states their columns are mostly noise, and past the outermost functions the law is a ratio of Gaussian tails,
which can take any value. A log from a plant (a stabilising base policy above all) covers its box unevenly, and
closed-loop paths that start near the edge of the task's box pass through such regions.
:class:`CoveredController` keeps the law where the data carry it and blends to a fallback law (the local LQR)
elsewhere::

    u(x) = c(x) u_inner(x) + (1 - c(x)) u_fallback(x)
    c(x) = sum_k psi_k(x) a_k / max(sum_k psi_k(x), s0),      a_k = min(1, n_k / (share * median_j n_j))

with ``n_k = sum_i psi_k(x_i)^2`` over the data states (the data mass function k sees) and ``s0`` the median over
the data states of the partition sum ``sum_k psi_k(x_i)``: ``c = 1`` where well-covered functions carry the
point, ``c -> 0`` past the outermost functions (the partition sum falls below its typical value) and over
functions with little data.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor, nn

from .._validation import check_positive
from ..errors import ValidationError
from ..options import COVERAGE_SHARE
from ..unchecked import CheckedModule
from .checked import basis_features

__all__ = ["COVERAGE_SHARE", "BoxWeight", "CoverageWeight", "CoveredController"]


class CoverageWeight(CheckedModule):
    """``c(x) = Psi(x)'a / max(sum_k psi_k(x), floor)`` clamped to [0, 1]; x ``(B, n)`` -> ``(B,)``.

    Args:
        basis: the basis ``(B, n) -> (B, K)``, values >= 0 (Gaussian bumps).
        coverage: ``(K,)`` the per-function trust ``a_k`` in [0, 1].
        floor: ``s0 > 0``, the partition sum below which a point counts as outside the basis.
    """

    coverage: Tensor

    def __init__(self, basis: nn.Module, coverage: Tensor, floor: float) -> None:
        super().__init__()
        a = torch.as_tensor(coverage, dtype=torch.float64).detach().reshape(-1)
        if not bool(((a >= 0) & (a <= 1)).all()):
            raise ValidationError("coverage must lie in [0, 1]")
        self.basis = basis
        self.register_buffer("coverage", a.clone())
        self.floor = check_positive(floor, "floor")

    @classmethod
    def from_states(cls, basis: nn.Module, chunks: Iterable[Tensor], share: float = COVERAGE_SHARE
                    ) -> CoverageWeight:
        """The weight of the docstring's rule from data states, given as ``(B, n)`` chunks (e.g. a log's ``x``)."""
        share = check_positive(share, "share")
        mass: Tensor | None = None
        sums: list[Tensor] = []
        with torch.no_grad():
            for x in chunks:
                P = basis(x).to(torch.float64)
                if bool((P < 0).any()):
                    raise ValidationError("a coverage weight needs a basis with values >= 0 (bumps)")
                mass = P.square().sum(0) if mass is None else mass + P.square().sum(0)
                sums.append(P.sum(1).cpu())
        if mass is None or not bool((mass > 0).any()):
            raise ValidationError("no data state reaches any basis function: the coverage weight is undefined")
        a = (mass / (share * mass.median().clamp_min(1e-300))).clamp(max=1.0)
        floor = float(torch.cat(sums).median())
        return cls(basis, a.cpu(), floor)

    def forward(self, x: Tensor) -> Tensor:
        P = basis_features(self.basis, x, self.checks_inputs)
        a = self.coverage.to(dtype=P.dtype, device=P.device)
        return ((P @ a) / P.sum(1).clamp_min(self.floor)).clamp(0.0, 1.0)


class BoxWeight(CheckedModule):
    """``c(x) = exp(-1/2 sum_d (e_d(x) / s_d)^2)``, ``e_d`` how far ``x_d`` lies outside ``[lo_d, hi_d]``;
    x ``(B, n)`` -> ``(B,)``: exactly 1 on the box, falling past it as a Gaussian of widths ``s``.

    With the box of a basis's centres and its widths (:meth:`of_basis`) this is the hand-over past the outermost
    bumps at the cost of a box test: there a grid's partition sum falls the same way, and the law, a ratio of
    Gaussian tails, can take any value. Designed data cover the basis box, so inside it every bump is trusted.

    Args:
        box: ``(n, 2)`` lower and upper bounds. widths: ``(n,)`` the fall-off scale per dimension (> 0).
    """

    box: Tensor
    widths: Tensor

    def __init__(self, box: Tensor, widths: Tensor) -> None:
        super().__init__()
        b = torch.as_tensor(box, dtype=torch.float64).detach()
        w = torch.as_tensor(widths, dtype=torch.float64).detach().reshape(-1)
        if b.dim() != 2 or b.shape[1] != 2 or w.shape[0] != b.shape[0]:
            raise ValidationError(f"box must be (n, 2) and widths (n,), got {tuple(b.shape)} and {tuple(w.shape)}")
        if not bool(torch.isfinite(b).all() & (b[:, 0] <= b[:, 1]).all()) or not bool((w > 0).all()):
            raise ValidationError("box must be finite with lower <= upper bounds, and widths > 0")
        self.register_buffer("box", b.clone())
        self.register_buffer("widths", w.clone())

    @classmethod
    def of_basis(cls, basis: nn.Module) -> BoxWeight | None:
        """The weight on the bounding box of ``basis.centers`` with its largest width per dimension; None for a basis
        without ``(K, n)`` centers and widths."""
        centers, widths = getattr(basis, "centers", None), getattr(basis, "widths", None)
        if not isinstance(centers, Tensor) or not isinstance(widths, Tensor) or centers.dim() != 2:
            return None
        c = centers.detach().to(torch.float64)
        w = widths.detach().to(torch.float64).reshape(c.shape[0], -1).expand(c.shape[0], c.shape[1])
        return cls(torch.stack([c.amin(0), c.amax(0)], 1), w.amax(0))

    def forward(self, x: Tensor) -> Tensor:
        if self.checks_inputs and (x.dim() != 2 or x.shape[1] != self.box.shape[0]):
            raise ValidationError(f"x must have shape (B, {self.box.shape[0]}), got {tuple(x.shape)}")
        box = self.box.to(dtype=x.dtype, device=x.device)
        excess = torch.clamp(box[:, 0] - x, min=0.0) + torch.clamp(x - box[:, 1], min=0.0)
        z = excess / self.widths.to(dtype=x.dtype, device=x.device)
        return torch.exp(-0.5 * z.square().sum(1))


class CoveredController(CheckedModule):
    """``u = c u_inner + (1 - c) u_fallback`` with ``c`` a :class:`CoverageWeight`; x ``(B, n)`` -> ``(B, m)``.

    Where ``c`` is exactly 1 (or 0) only the inner (fallback) law is used, so a non-finite value of the unused one
    cannot leak in.
    """

    def __init__(self, inner: nn.Module, fallback: nn.Module, weight: nn.Module) -> None:
        super().__init__()
        for name, obj in (("inner", inner), ("fallback", fallback), ("weight", weight)):
            if not isinstance(obj, nn.Module):
                raise ValidationError(f"{name} must be an nn.Module, got {type(obj).__name__}")
        self.inner = inner
        self.fallback = fallback
        self.weight = weight

    def forward(self, x: Tensor) -> Tensor:
        c = self.weight(x).unsqueeze(-1)
        ui, uf = self.inner(x), self.fallback(x)
        mixed = c * ui + (1.0 - c) * uf
        mixed = torch.where(c >= 1.0, ui, mixed)
        return torch.where(c <= 0.0, uf, mixed)
