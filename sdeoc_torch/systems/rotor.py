"""Rotor systems: coupled pairs with several inputs whose optimum is known exactly in any even dimension.

Built by the converse-HJB construction (pick V* and u*, then the cost q that makes them optimal): with k pairs
``(a_p, b_p) = (x_{2p-1}, x_{2p})`` and the next pair ``p' = p + 1 (mod k)``,

    a_p' = -0.5 a_p + (1 + a_{p'}^2) b_p
    b_p' = -(1 + a_{p'}^2) a_p + 0.2 b_p + (1 + a_p^2) u_p,        noise sigma a_p dW_p on b_p,
    q(x) = sum_p (1 / (4 r)) (1 + a_p^2)^2 b_p^2 + (0.5 - sigma^2 / 2) a_p^2 - 0.2 b_p^2,

so that ``V*(x) = 0.5 |x|^2`` and ``u*_p = -(1 / (2 r)) (1 + a_p^2) b_p`` solve the undiscounted stationary HJB.
The rotation terms ``(1 + a_{p'}^2)`` cancel in ``grad V* . f`` and couple the pairs; the ``+0.2 b_p`` makes each
pair open-loop unstable. The cost is positive definite exactly when ``sigma < 1`` and ``r < 1.25``
(``q >= min(0.5 (1 - sigma^2), 1/(4r) - 0.2) |x|^2``), which also makes V* a global Lyapunov function of the
closed loop, so V* is the optimal value on all of R^n, not only a solution of the HJB; other parameters are refused.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .._validation import check_int
from ..errors import ValidationError
from .base import ControlAffineSDE, _check_x

__all__ = ["RotorSystem", "Rotor4D", "Rotor6D"]

_DAMPING = 0.5  # the -0.5 a_p in a_p'
_GROWTH = 0.2  # the +0.2 b_p in b_p' (open-loop unstable)


def _default_box(n: int) -> list[list[float]]:
    return [[-1.5, 1.5]] * n


class RotorSystem(ControlAffineSDE):
    """``k`` coupled rotor pairs (n = 2k, m = p = k) with the exact optimum ``V* = 0.5 |x|^2`` (module docstring).

    Args:
        k: number of pairs (>= 1); the state dimension is ``2 k``.
        sigma: noise intensity, ``0 <= sigma < 1``.
        r: control weight, ``0 < r < 1.25``.
        box: the domain D, default ``[-1.5, 1.5]^n``.
        name: default ``"rotor{2k}d"``.

    Raises:
        ValidationError: for ``sigma >= 1`` or ``r >= 1.25`` (the constructed q would not be positive definite,
            and V* would no longer be the optimal value).
    """

    def __init__(
        self,
        k: int,
        sigma: float = 0.5,
        r: float = 1.0,
        box: Sequence | Tensor | None = None,
        name: str | None = None,
    ) -> None:
        k = check_int(k, "k")
        n = 2 * k
        super().__init__(n=n, m=k, p=k, sigma=sigma, r=r, box=_default_box(n) if box is None else box,
                         name=f"rotor{n}d" if name is None else name)
        if self.sigma >= 1.0:
            raise ValidationError(
                f"sigma must be in [0, 1) for the rotor's exact optimum (q's a_p^2 weight is 0.5 - sigma^2/2), "
                f"got {self.sigma}"
            )
        if 1.0 / (4.0 * self.r) <= _GROWTH:
            raise ValidationError(
                f"r must be in (0, 1.25) for the rotor's exact optimum (q's b_p^2 weight at a_p = 0 is "
                f"1/(4r) - 0.2), got {self.r}"
            )
        self.k = k

    # -- pairs ---------------------------------------------------------------------------------------------------
    def _pairs(self, x: Tensor) -> tuple[Tensor, Tensor]:
        _check_x(x, self.n)
        return x[:, 0::2], x[:, 1::2]

    def _interleave(self, a: Tensor, b: Tensor) -> Tensor:
        return torch.stack((a, b), dim=-1).reshape(a.shape[0], self.n)

    def _on_b_rows(self, diag: Tensor) -> Tensor:
        """``(B, n, k)`` with ``diag[:, p]`` in row ``b_p`` = ``2p + 1``, column ``p``; zeros elsewhere."""
        out = torch.zeros(diag.shape[0], self.k, 2, self.k, dtype=diag.dtype, device=diag.device)
        out[:, :, 1, :] = torch.diag_embed(diag)
        return out.reshape(diag.shape[0], self.n, self.k)

    # -- model ---------------------------------------------------------------------------------------------------
    def f(self, x: Tensor) -> Tensor:
        a, b = self._pairs(x)
        rot = 1.0 + torch.roll(a, shifts=-1, dims=1) ** 2  # 1 + a_{p+1}^2
        return self._interleave(-_DAMPING * a + rot * b, -rot * a + _GROWTH * b)

    def g(self, x: Tensor) -> Tensor:
        a, _ = self._pairs(x)
        return self._on_b_rows(1.0 + a * a)

    def noise(self, x: Tensor) -> Tensor:
        a, _ = self._pairs(x)
        return self._on_b_rows(a)

    def q(self, x: Tensor) -> Tensor:
        a, b = self._pairs(x)
        a2, b2 = a * a, b * b
        terms = (1.0 + a2) ** 2 * b2 / (4.0 * self.r) + (_DAMPING - 0.5 * self.sigma**2) * a2 - _GROWTH * b2
        return terms.sum(1)

    # -- the exact optimum ---------------------------------------------------------------------------------------
    @property
    def analytic_exact(self) -> bool:
        return True

    def analytic_policy(self, x: Tensor) -> Tensor:
        """``u*_p = -(1/(2r)) (1 + a_p^2) b_p``. x: ``(B, n)`` -> ``(B, k)``."""
        x = self._validated(x)
        a, b = x[:, 0::2], x[:, 1::2]
        return -(1.0 + a * a) * b / (2.0 * self.r)

    def analytic_value(self, x: Tensor) -> Tensor:
        """``V*(x) = 0.5 |x|^2``. x: ``(B, n)`` -> ``(B,)``."""
        x = self._validated(x)
        return 0.5 * (x * x).sum(1)


class Rotor4D(RotorSystem):
    """Benchmark ``rotor4d``: two rotor pairs (n = 4, m = 2), sigma = 0.5, r = 1, D = [-1.5, 1.5]^4."""

    def __init__(self, sigma: float = 0.5, r: float = 1.0, box: Sequence | Tensor | None = None,
                 name: str = "rotor4d") -> None:
        super().__init__(k=2, sigma=sigma, r=r, box=box, name=name)


class Rotor6D(RotorSystem):
    """Benchmark ``rotor6d``: three rotor pairs (n = 6, m = 3), sigma = 0.5, r = 1, D = [-1.5, 1.5]^6."""

    def __init__(self, sigma: float = 0.5, r: float = 1.0, box: Sequence | Tensor | None = None,
                 name: str = "rotor6d") -> None:
        super().__init__(k=3, sigma=sigma, r=r, box=box, name=name)
