"""A dictionary made of several bases side by side: ``Psi = [Psi_1; Psi_2; ...]``.

KPI's value dictionary for a system that is not polynomial: low-degree monomials (so that a quadratic cost
``x'Qx`` is held exactly) next to Gaussian RBFs on the box (which carry what no low-degree polynomial does).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from ..errors import ValidationError
from .base import Basis, basis_from_spec

__all__ = ["StackedBasis"]


class StackedBasis(Basis):
    """The features of ``parts`` (bases on the same ``R^n``) one after another, in the given order.

    ``K`` is the sum of the parts' ``K``; the Jacobian and Hessian are the parts' stacked along the feature axis.
    The stack exposes no ``centers`` or ``widths`` (the rules measured in a basis's widths, the design margin and
    the centre spacing, see a stack as a basis without them).

    Args:
        parts: one or more :class:`Basis` on the same dimension.
    """

    def __init__(self, parts: Sequence[Basis]) -> None:
        super().__init__()
        parts = list(parts)
        if not parts or not all(isinstance(p, Basis) for p in parts):
            raise ValidationError("StackedBasis needs one or more sdeoc_torch Basis parts")
        dims = {p.n for p in parts}
        if len(dims) != 1:
            raise ValidationError(f"StackedBasis parts must share one dimension n, got {sorted(dims)}")
        self._n = dims.pop()
        self.parts = nn.ModuleList(parts)

    @property
    def n(self) -> int:
        return self._n

    @property
    def K(self) -> int:
        return sum(int(p.K) for p in self._bases())

    @property
    def names(self) -> list[str]:
        return [name for p in self._bases() for name in p.names]

    def _bases(self) -> list[Basis]:
        return [p for p in self.parts if isinstance(p, Basis)]

    def _features(self, x: Tensor) -> Tensor:
        return torch.cat([p(x) for p in self._bases()], dim=1)

    def _jacobian(self, x: Tensor) -> Tensor:
        return torch.cat([p.jacobian(x) for p in self._bases()], dim=1)

    def _hessian(self, x: Tensor) -> Tensor:
        return torch.cat([p.hessian(x) for p in self._bases()], dim=1)

    def artifact_config(self) -> dict[str, Any]:
        """The constructor arguments for :mod:`sdeoc_torch.artifacts` (the parts as a list of modules)."""
        return {"parts": self._bases()}

    def _spec_args(self) -> dict[str, Any]:
        return {"parts": [p.spec() for p in self._bases()]}

    @classmethod
    def _from_spec_args(cls, args: dict[str, Any]) -> Basis:
        parts = args.get("parts")
        if not isinstance(parts, list) or set(args) != {"parts"}:
            raise ValidationError("StackedBasis spec['args'] must be {'parts': [spec, ...]}")
        return cls([basis_from_spec(p) for p in parts])

    def extra_repr(self) -> str:
        return f"n={self.n}, K={self.K}, parts={len(self.parts)}"
