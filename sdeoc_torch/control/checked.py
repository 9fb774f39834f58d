"""Basis evaluation for the controllers' fast path (:mod:`sdeoc_torch.unchecked`)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..bases import Basis, Monomials
from ..bases.stacked import StackedBasis

__all__ = ["basis_features"]


def basis_features(basis: nn.Module, x: Tensor, check: bool) -> Tensor:
    """``basis(x)``; without the input checks when ``check`` is False and ``basis`` is a library :class:`Basis`
    (its ``_features`` is its forward on validated input; any other module is called as is)."""
    if check or not isinstance(basis, Basis):
        return basis(x)
    if isinstance(basis, Monomials):
        return _monomial_features(basis, x)
    if isinstance(basis, StackedBasis):  # its parts' forwards would check x again
        return torch.cat([basis_features(p, x, False) for p in basis._bases()], dim=1)
    return basis._features(x)


def _monomial_features(basis: Monomials, x: Tensor) -> Tensor:
    """``prod_d x_d^(e_kd)``: the products of ``Monomials._features`` in the same order (so the same values), without
    its derivative-order loop, whose ``int(alpha.max())`` is a host read that torch.compile and torch.export cannot
    trace."""
    e = basis.exponents.to(x.device)
    pw = basis._powers(x)  # (B, n, max degree + 1)
    out = torch.ones(x.shape[0], basis.K, dtype=x.dtype, device=x.device)
    for d in range(basis.n):
        out = out * pw[:, d, :][:, e[:, d]]
    return out
