"""The benchmark problems (docs/BENCHMARKS.md) and the registry of systems by name."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from ..errors import ValidationError
from .base import ControlAffineSDE, _check_x, _identity_or, _real
from .rotor import Rotor4D, Rotor6D

__all__ = ["ScalarCubic", "ScalarPF", "ScalarKPI", "DuffingPF", "VanDerPol3PF", "Luo2dKPI", "DoubleWellDiscounted",
           "SYSTEMS", "get_system", "scalar_cubic_policy", "scalar_cubic_value"]


def scalar_cubic_policy(x: Tensor, a: float, r: float) -> Tensor:
    """Deterministic optimal law of x' = a x^3 + u, cost x^2 + r u^2: ``u* = -a x^3 - x sqrt(a^2 x^4 + 1/r)``.

    (Correction 1 in docs/THEORY.md: the paper prints ``+ x sqrt``.) Written without cancellation for a < 0, where
    ``a x^2 + sqrt(a^2 x^4 + c) = c / (sqrt(a^2 x^4 + c) - a x^2)``. x: any shape -> same shape.
    """
    c = 1.0 / r
    w = x * x
    s = torch.sqrt(a * a * w * w + c)
    inner = a * w + s if a >= 0 else c / (s - a * w)
    return -x * inner


def scalar_cubic_value(x: Tensor, a: float, r: float) -> Tensor:
    """Closed-form V* of x' = a x^3 + u, cost x^2 + r u^2 (sigma = 0), the integral of V' = -2 r u*.

    With w = x^2 and c = 1/r:
    ``V = r a w^2 / 2 + r [ (w/2) sqrt(a^2 w^2 + c) + c/(2|a|) asinh(|a| w / sqrt(c)) ]``
    (a = 0: ``V = sqrt(r) x^2``). x: any shape -> same shape.
    """
    c = 1.0 / r
    w = x * x
    s = torch.sqrt(a * a * w * w + c)
    # r a w^2/2 + r (w/2) s = (r w / 2) (a w + s); stable form of (a w + s) for a < 0
    head = 0.5 * r * w * ((a * w + s) if a >= 0 else c / (s - a * w))
    b = abs(a)
    if b == 0.0:
        tail = 0.5 * r * w * math.sqrt(c)
    else:
        tail = r * c / (2.0 * b) * torch.asinh(b * w / math.sqrt(c))
    return head + tail


# ----------------------------------------------------------------------------------------------------------------
# the benchmark problems (docs/BENCHMARKS.md)
# ----------------------------------------------------------------------------------------------------------------


class ScalarCubic(ControlAffineSDE):
    """``dx = (a x^3 + u) dt + sigma x dW``, cost ``x^2 + r u^2`` (n = m = p = 1).

    The analytic law/value are the deterministic (sigma = 0) optimum; :attr:`analytic_exact` says whether they are
    the optimum of the current system (the stochastic optimum differs, e.g. for scalar_pf at x = 2).
    """

    def __init__(
        self,
        a: float = 0.01,
        sigma: float = 0.5,
        r: float = 1.0,
        box: Sequence | Tensor = (-10.0, 10.0),
        name: str = "scalar_cubic",
    ) -> None:
        self.a = _real(a, "a")
        super().__init__(n=1, m=1, p=1, sigma=sigma, r=r, box=box, name=name, q_matrix=[[1.0]])

    def f(self, x: Tensor) -> Tensor:
        _check_x(x, 1)
        return self.a * x**3

    def g(self, x: Tensor) -> Tensor:
        _check_x(x, 1)
        return torch.ones(x.shape[0], 1, 1, dtype=x.dtype, device=x.device)

    def noise(self, x: Tensor) -> Tensor:
        _check_x(x, 1)
        return x.unsqueeze(-1)

    def q(self, x: Tensor) -> Tensor:
        _check_x(x, 1)
        return x[:, 0] ** 2

    @property
    def analytic_exact(self) -> bool:
        return self.sigma == 0.0

    def analytic_policy(self, x: Tensor) -> Tensor:
        """Deterministic optimal law ``u* = -a x^3 - x sqrt(a^2 x^4 + 1/r)``. x: ``(B, 1)`` -> ``(B, 1)``."""
        x = self._validated(x)
        return scalar_cubic_policy(x, self.a, self.r)

    def analytic_value(self, x: Tensor) -> Tensor:
        """Deterministic optimal value (closed form, see :func:`scalar_cubic_value`). x: ``(B, 1)`` -> ``(B,)``."""
        x = self._validated(x)
        return scalar_cubic_value(x[:, 0], self.a, self.r)


class ScalarPF(ScalarCubic):
    """Benchmark ``scalar_pf``: x' = 0.01 x^3 + u, noise 0.5 x dW, q = x^2, r = 1, D = [-10, 10]."""

    def __init__(
        self,
        a: float = 0.01,
        sigma: float = 0.5,
        r: float = 1.0,
        box: Sequence | Tensor = (-10.0, 10.0),
        name: str = "scalar_pf",
    ) -> None:
        super().__init__(a=a, sigma=sigma, r=r, box=box, name=name)


class ScalarKPI(ScalarCubic):
    """Benchmark ``scalar_kpi``: x' = 0.01 x^3 + u, noise 0.1 x dW, q = x^2, r = 0.1, D = [-5, 5]."""

    def __init__(
        self,
        a: float = 0.01,
        sigma: float = 0.1,
        r: float = 0.1,
        box: Sequence | Tensor = (-5.0, 5.0),
        name: str = "scalar_kpi",
    ) -> None:
        super().__init__(a=a, sigma=sigma, r=r, box=box, name=name)


class DuffingPF(ControlAffineSDE):
    """Benchmark ``duffing_pf``: x1' = x2, x2' = x1 - x1^3 - 0.5 x2 + u; noise 0.5 x1 dW on x2; q = |x|^2, r = 1,
    D = [-2, 2]^2. ``damping`` is the 0.5 in front of x2. No analytic optimum."""

    def __init__(
        self,
        sigma: float = 0.5,
        r: float = 1.0,
        damping: float = 0.5,
        box: Sequence | Tensor = ((-2.0, 2.0), (-2.0, 2.0)),
        Q: Sequence | None = None,
        name: str = "duffing_pf",
    ) -> None:
        self.damping = _real(damping, "damping")
        super().__init__(n=2, m=1, p=1, sigma=sigma, r=r, box=box, name=name, q_matrix=_identity_or(Q, 2))

    def f(self, x: Tensor) -> Tensor:
        _check_x(x, 2)
        x1, x2 = x[:, 0], x[:, 1]
        return torch.stack((x2, x1 - x1**3 - self.damping * x2), dim=-1)

    def g(self, x: Tensor) -> Tensor:
        _check_x(x, 2)
        gx = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype, device=x.device)
        gx[:, 1, 0] = 1.0
        return gx

    def noise(self, x: Tensor) -> Tensor:
        _check_x(x, 2)
        return torch.stack((torch.zeros_like(x[:, 0]), x[:, 0]), dim=-1).unsqueeze(-1)


class VanDerPol3PF(ControlAffineSDE):
    """Benchmark ``vdp3_pf`` (the paper's "3-D duffing"): x1' = x2, x2' = -x1 + x2 - x3 - x1^2 x2,
    x3' = x3 - x3^2 + 0.5 u; noise 0.5 x1 dW on x3; q = |x|^2, r = 1, D = [-1, 1]^3. No analytic optimum."""

    def __init__(
        self,
        sigma: float = 0.5,
        r: float = 1.0,
        input_gain: float = 0.5,
        box: Sequence | Tensor = ((-1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0)),
        Q: Sequence | None = None,
        name: str = "vdp3_pf",
    ) -> None:
        self.input_gain = _real(input_gain, "input_gain")
        super().__init__(n=3, m=1, p=1, sigma=sigma, r=r, box=box, name=name, q_matrix=_identity_or(Q, 3))

    def f(self, x: Tensor) -> Tensor:
        _check_x(x, 3)
        x1, x2, x3 = x[:, 0], x[:, 1], x[:, 2]
        return torch.stack((x2, -x1 + x2 - x3 - x1 * x1 * x2, x3 - x3 * x3), dim=-1)

    def g(self, x: Tensor) -> Tensor:
        _check_x(x, 3)
        gx = torch.zeros(x.shape[0], 3, 1, dtype=x.dtype, device=x.device)
        gx[:, 2, 0] = self.input_gain
        return gx

    def noise(self, x: Tensor) -> Tensor:
        _check_x(x, 3)
        z = torch.zeros_like(x[:, 0])
        return torch.stack((z, z, x[:, 0]), dim=-1).unsqueeze(-1)


class Luo2dKPI(ControlAffineSDE):
    """Benchmark ``luo2d_kpi``: x1' = -x1 + x2, x2' = -0.5 (x1 + x2) + 0.5 x1^2 x2 + x1 u; noise 0.1 x1 dW on x2;
    q = |x|^2, r = 1, D = [-2, 2]^2.

    With g = (0, x1) (Correction 2) the deterministic optimum is ``V* = 0.5 x1^2 + x2^2``, ``u* = -x1 x2``; it
    exists for r = 1 only (for r != 1 the quadratic ansatz fails) and is exact for sigma = 0.
    Note: g(0) = 0, so the linearisation at the origin has B = 0.
    """

    def __init__(
        self,
        sigma: float = 0.1,
        r: float = 1.0,
        box: Sequence | Tensor = ((-2.0, 2.0), (-2.0, 2.0)),
        name: str = "luo2d_kpi",
    ) -> None:
        super().__init__(n=2, m=1, p=1, sigma=sigma, r=r, box=box, name=name, q_matrix=torch.eye(2))

    def f(self, x: Tensor) -> Tensor:
        _check_x(x, 2)
        x1, x2 = x[:, 0], x[:, 1]
        return torch.stack((-x1 + x2, -0.5 * (x1 + x2) + 0.5 * x1 * x1 * x2), dim=-1)

    def g(self, x: Tensor) -> Tensor:
        _check_x(x, 2)
        return torch.stack((torch.zeros_like(x[:, 0]), x[:, 0]), dim=-1).unsqueeze(-1)

    def noise(self, x: Tensor) -> Tensor:
        _check_x(x, 2)
        return torch.stack((torch.zeros_like(x[:, 0]), x[:, 0]), dim=-1).unsqueeze(-1)

    @property
    def analytic_exact(self) -> bool:
        return self.sigma == 0.0 and self.r == 1.0

    def _require_r1(self) -> None:
        if self.r != 1.0:
            raise NotImplementedError(f"{self.name}: the closed form V* = 0.5 x1^2 + x2^2 holds for r = 1 only")

    def analytic_policy(self, x: Tensor) -> Tensor:
        """Deterministic optimal law ``u* = -x1 x2`` (r = 1). x: ``(B, 2)`` -> ``(B, 1)``."""
        self._require_r1()
        x = self._validated(x)
        return (-x[:, 0] * x[:, 1]).unsqueeze(-1)

    def analytic_value(self, x: Tensor) -> Tensor:
        """Deterministic optimal value ``0.5 x1^2 + x2^2`` (r = 1). x: ``(B, 2)`` -> ``(B,)``."""
        self._require_r1()
        x = self._validated(x)
        return 0.5 * x[:, 0] ** 2 + x[:, 1] ** 2


class DoubleWellDiscounted(ControlAffineSDE):
    """Benchmark ``double_well_discounted``: x1' = 4 x1 - 4 x1^3 + u, x2' = -2 x2 + u, diffusion
    ``[[0.7, x1], [0, 0.5]] dW`` (additive noise: it does not vanish at the origin), q = |x|^2, r = 1, discount
    gamma = 1, D = [-2, 2]^2. The undiscounted cost is infinite; judged against the discounted grid HJB, and
    "stabilised" means "did not diverge" (docs/BENCHMARKS.md, docs/JUDGING.md).
    """

    def __init__(
        self,
        sigma: float = 1.0,
        r: float = 1.0,
        discount: float = 1.0,
        box: Sequence | Tensor = ((-2.0, 2.0), (-2.0, 2.0)),
    ) -> None:
        super().__init__(n=2, m=1, p=2, sigma=sigma, r=r, box=box, name="double_well_discounted",
                         q_matrix=torch.eye(2, dtype=torch.float64), discount=discount)

    def f(self, x: Tensor) -> Tensor:
        _check_x(x, 2)
        return torch.stack([4.0 * x[:, 0] - 4.0 * x[:, 0] ** 3, -2.0 * x[:, 1]], dim=1)

    def g(self, x: Tensor) -> Tensor:
        _check_x(x, 2)
        return torch.ones(x.shape[0], 2, 1, dtype=x.dtype, device=x.device)

    def noise(self, x: Tensor) -> Tensor:
        _check_x(x, 2)
        out = torch.zeros(x.shape[0], 2, 2, dtype=x.dtype, device=x.device)
        out[:, 0, 0] = 0.7
        out[:, 0, 1] = x[:, 0]
        out[:, 1, 1] = 0.5
        return out


SYSTEMS: dict[str, type[ControlAffineSDE]] = {
    "scalar_pf": ScalarPF,
    "duffing_pf": DuffingPF,
    "vdp3_pf": VanDerPol3PF,
    "scalar_kpi": ScalarKPI,
    "luo2d_kpi": Luo2dKPI,
    "double_well_discounted": DoubleWellDiscounted,
    "rotor4d": Rotor4D,
    "rotor6d": Rotor6D,
}


def get_system(name: str, **overrides: Any) -> ControlAffineSDE:
    """One of the benchmark problems by name, with keyword overrides of its constructor (e.g. ``sigma=0``).

    Names: "scalar_pf", "duffing_pf", "vdp3_pf", "scalar_kpi", "luo2d_kpi", "double_well_discounted", "rotor4d",
    "rotor6d".
    """
    if name not in SYSTEMS:
        raise ValidationError(f"name must be one of {sorted(SYSTEMS)}, got {name!r}")
    cls = SYSTEMS[name]
    try:
        return cls(**overrides)
    except TypeError as e:
        raise ValidationError(f"overrides for {name!r}: {e}") from None

