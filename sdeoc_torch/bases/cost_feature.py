"""The running cost ``q`` as one dictionary function, for a value basis that would not hold it otherwise.

Koopman policy iteration needs ``q`` in the span of its value basis (the cost is fitted there). A cost that no
low-degree basis holds (a polynomial of high degree, or not a polynomial) is held exactly by adding ``q`` itself
as a feature. The derivatives come from autograd. The feature calls the system's ``q``, which no file holds: a
basis with this part has no :meth:`spec` that rebuilds it and cannot be saved as an artifact.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ..errors import ValidationError
from .base import Basis

__all__ = ["CostFeature"]


class CostFeature(Basis):
    """``psi(x) = q(x)`` ``(B, 1)`` for a system (or any object) with ``n`` and a differentiable ``q`` ``(B, n) ->
    (B,)``."""

    def __init__(self, system: Any) -> None:
        super().__init__()
        if not callable(getattr(system, "q", None)) or not isinstance(getattr(system, "n", None), int):
            raise ValidationError("CostFeature needs a system with n and a callable q(x)")
        self._system = system
        self._n = int(system.n)

    @property
    def n(self) -> int:
        return self._n

    @property
    def K(self) -> int:
        return 1

    @property
    def names(self) -> list[str]:
        return ["q"]

    def _features(self, x: Tensor) -> Tensor:
        return self._system.q(x).reshape(-1, 1)

    def _gradient(self, x: Tensor, create_graph: bool) -> tuple[Tensor, Tensor]:
        xg = x.detach().requires_grad_(True)
        with torch.enable_grad():
            (grad,) = torch.autograd.grad(self._system.q(xg).sum(), xg, create_graph=create_graph)
        return xg, grad

    def _jacobian(self, x: Tensor) -> Tensor:
        return self._gradient(x, False)[1].detach().unsqueeze(1)

    def _hessian(self, x: Tensor) -> Tensor:
        xg, grad = self._gradient(x, True)
        with torch.enable_grad():
            rows = [torch.autograd.grad(grad[:, i].sum(), xg, retain_graph=True, allow_unused=True)[0]
                    for i in range(self._n)]
        hess = torch.stack([torch.zeros_like(x) if r is None else r for r in rows], dim=1)
        return hess.detach().unsqueeze(1)

    def _spec_args(self) -> dict[str, Any]:
        return {"q_of": str(getattr(self._system, "name", type(self._system).__name__))}

    @classmethod
    def _from_spec_args(cls, args: dict[str, Any]) -> Basis:
        raise ValidationError(f"CostFeature({args.get('q_of')!r}) calls a system's q and cannot be rebuilt from a "
                              "spec; build it from the system")
