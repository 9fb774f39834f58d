"""Control-affine SDEs: the base class, the five benchmark problems, linear and Ornstein-Uhlenbeck systems.

Every system is

    dx = (f(x) + g(x) u) dt + sigma * noise(x) dW,      running cost  q(x) + r |u|^2,

with state ``x`` in R^n, input ``u`` in R^m and a p-dimensional Wiener process ``W``; ``box`` is the domain D
(``(n, 2)`` rows ``[low, high]``). The benchmark problems follow the table in docs/BENCHMARKS.md exactly (which
corrects the paper; e.g. luo2d uses g = (0, x1)).

Shapes: batches of states are ``(B, n)``, inputs ``(B, m)``. ``f(x)`` is ``(B, n)``, ``g(x)`` is ``(B, n, m)``,
``noise(x)`` is ``(B, n, p)`` and ``q(x)`` is ``(B,)``. Evaluation follows the dtype and device of ``x``.

User-defined systems subclass :class:`ControlAffineSDE`, call ``super().__init__(n=..., m=..., p=..., sigma=...,
r=..., box=...)`` and implement ``f``, ``g``, ``noise`` and (unless ``q_matrix`` is given) ``q``. The hooks ``f``,
``g``, ``noise`` and ``q`` are the raw model and do not check for NaN (they run in hot loops); the composite methods
``drift``, ``diffusion``, ``running_cost``, ``analytic_policy`` and ``analytic_value`` validate their inputs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from ._validation import as_box, as_states, check_int, check_positive
from .errors import ValidationError
from .riccati import solve_stochastic_care

__all__ = [
    "ControlAffineSDE",
    "ScalarCubic",
    "ScalarPF",
    "ScalarKPI",
    "DuffingPF",
    "VanDerPol3PF",
    "Luo2dKPI",
    "LinearSDE",
    "OrnsteinUhlenbeck",
    "SYSTEMS",
    "get_system",
    "solve_stochastic_care",
    "scalar_cubic_policy",
    "scalar_cubic_value",
]


# ----------------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------------


def _as_matrix(value: Any, name: str, shape: tuple[int | None, int | None] | None = None) -> Tensor:
    """A finite float64 2-D tensor from a float, nested list or tensor (a scalar becomes ``(1, 1)``)."""
    try:
        t = torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError) as e:
        raise ValidationError(f"{name} must be numeric (a matrix), got {value!r}: {e}") from None
    if t.dim() == 0:
        t = t.reshape(1, 1)
    elif t.dim() == 1:
        # A 1-D sequence is read as a column (the natural reading for B with one input)
        t = t.reshape(-1, 1)
    if t.dim() != 2 or t.numel() == 0:
        raise ValidationError(f"{name} must be a non-empty 2-D matrix, got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValidationError(f"{name} must be finite, got {t.tolist()}")
    if shape is not None:
        for axis, want in enumerate(shape):
            if want is not None and t.shape[axis] != want:
                raise ValidationError(f"{name} must have shape {shape} (None = any), got {tuple(t.shape)}")
    return t.clone()


def _real(value: Any, name: str) -> float:
    """A finite real number (any sign)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValidationError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValidationError(f"{name} must be finite, got {value!r}")
    return v


def _check_psd(Q: Tensor, name: str) -> Tensor:
    """Symmetric positive semidefinite check (tolerance relative to the largest entry)."""
    if Q.shape[0] != Q.shape[1]:
        raise ValidationError(f"{name} must be square, got shape {tuple(Q.shape)}")
    scale = max(1.0, float(Q.abs().max()))
    if not torch.allclose(Q, Q.T, atol=1e-12 * scale, rtol=0.0):
        raise ValidationError(f"{name} must be symmetric, got {Q.tolist()}")
    if float(torch.linalg.eigvalsh(Q).min()) < -1e-10 * scale:
        raise ValidationError(f"{name} must be positive semidefinite (q(x) = x'Qx >= 0), got {Q.tolist()}")
    return 0.5 * (Q + Q.T)


def _check_x(x: Tensor, n: int, name: str = "x") -> None:
    """Cheap shape/dtype check for the raw hooks (no NaN scan: that would sync a GPU on every step)."""
    if not isinstance(x, Tensor) or not x.is_floating_point() or x.dim() != 2 or x.shape[1] != n:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValidationError(f"{name} must be a floating tensor of shape (B, {n}), got {shape}")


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
# base class
# ----------------------------------------------------------------------------------------------------------------


class ControlAffineSDE:
    """Base class: ``dx = (f(x) + g(x) u) dt + sigma * noise(x) dW``, running cost ``q(x) + r |u|^2`` on the box D.

    Attributes:
        n, m, p: state, input and noise (Wiener) dimensions.
        sigma: noise intensity (>= 0); the diffusion matrix is ``sigma * noise(x)``.
        r: control weight (> 0).
        box: ``(n, 2)`` float64 domain D, rows ``[low, high]``.
        name: identifier (for the benchmark problems, their name in docs/BENCHMARKS.md).
        q_matrix: ``(n, n)`` float64 Q when ``q(x) = x'Qx`` (enables closed-form integrals of q against a basis);
            None otherwise.

    Subclasses implement ``f``, ``g``, ``noise`` and, when ``q_matrix`` is None, ``q``.
    """

    def __init__(
        self,
        n: int,
        m: int,
        p: int,
        sigma: float,
        r: float,
        box: Sequence | Tensor,
        name: str = "custom",
        q_matrix: Sequence | Tensor | None = None,
    ) -> None:
        self.n = check_int(n, "n")
        self.m = check_int(m, "m")
        self.p = check_int(p, "p")
        self.sigma = check_positive(sigma, "sigma", allow_zero=True)
        self.r = check_positive(r, "r")
        self.box = as_box(box, self.n, "box")
        self.name = str(name)
        self.q_matrix = None if q_matrix is None else _check_psd(_as_matrix(q_matrix, "Q", (self.n, self.n)), "Q")
        self._consts: dict[tuple[str, torch.device, torch.dtype], Tensor] = {}

    # -- raw model hooks (override) ------------------------------------------------------------------------------
    def f(self, x: Tensor) -> Tensor:
        """Drift without input. x: ``(B, n)`` -> ``(B, n)``."""
        raise NotImplementedError(f"{type(self).__name__} must implement f(x)")

    def g(self, x: Tensor) -> Tensor:
        """Input matrix. x: ``(B, n)`` -> ``(B, n, m)``."""
        raise NotImplementedError(f"{type(self).__name__} must implement g(x)")

    def noise(self, x: Tensor) -> Tensor:
        """Noise shape (the diffusion is ``sigma * noise(x)``). x: ``(B, n)`` -> ``(B, n, p)``."""
        raise NotImplementedError(f"{type(self).__name__} must implement noise(x)")

    def q(self, x: Tensor) -> Tensor:
        """State cost, q(0) = 0. x: ``(B, n)`` -> ``(B,)``. Default ``x'Qx`` from ``q_matrix``."""
        if self.q_matrix is None:
            raise NotImplementedError(f"{type(self).__name__} must implement q(x) or pass q_matrix")
        _check_x(x, self.n)
        Q = self._const("q_matrix", self.q_matrix, x)
        return torch.einsum("bi,ij,bj->b", x, Q, x)

    # -- composites (validated) ------------------------------------------------------------------------------------
    def drift(self, x: Tensor, u: Tensor) -> Tensor:
        """``f(x) + g(x) u``. x: ``(B, n)``, u: ``(B, m)`` -> ``(B, n)``."""
        x = as_states(x, self.n, "x")
        u = self._check_u(u, x.shape[0])
        return self.f(x) + torch.bmm(self.g(x), u.to(x.dtype).unsqueeze(-1)).squeeze(-1)

    def diffusion(self, x: Tensor) -> Tensor:
        """``sigma * noise(x)``. x: ``(B, n)`` -> ``(B, n, p)``."""
        x = as_states(x, self.n, "x")
        return self.sigma * self.noise(x)

    def running_cost(self, x: Tensor, u: Tensor) -> Tensor:
        """``q(x) + r |u|^2``. x: ``(B, n)``, u: ``(B, m)`` -> ``(B,)``."""
        x = as_states(x, self.n, "x")
        u = self._check_u(u, x.shape[0])
        return self.q(x) + self.r * (u.to(x.dtype) ** 2).sum(-1)

    def linearization(self) -> tuple[Tensor, Tensor]:
        """``(A (n, n), B (n, m))`` float64 at the origin: ``A = df/dx(0)`` by autograd, ``B = g(0)``."""
        x0 = torch.zeros(self.n, dtype=torch.float64)
        A = torch.autograd.functional.jacobian(lambda z: self.f(z.unsqueeze(0)).squeeze(0), x0)
        B = self.g(x0.unsqueeze(0)).squeeze(0)
        return A.detach().clone(), B.detach().clone()

    def noise_linearization(self) -> Tensor:
        """``C (p, n, n)``: ``sigma * d noise[:, k] / dx`` at 0, so that ``sigma noise(x) dW ~ sum_k C_k x dW_k``."""
        x0 = torch.zeros(self.n, dtype=torch.float64)
        J = torch.autograd.functional.jacobian(lambda z: self.noise(z.unsqueeze(0)).squeeze(0), x0)  # (n, p, n)
        return (self.sigma * J.permute(1, 0, 2)).detach().clone()

    def stochastic_lqr(self, Q: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """LQR of the linearisation with its multiplicative noise: ``(K (m, n), P (n, n))``, ``u = -K x``.

        Uses ``A, B`` from :meth:`linearization`, ``C`` from :meth:`noise_linearization` and Q = ``q_matrix``
        (or ``Q``; else the Hessian of q at 0 / 2). Additive noise (noise(0) != 0) does not change the gain.
        """
        A, B = self.linearization()
        if Q is None:
            if self.q_matrix is not None:
                Q = self.q_matrix
            else:
                x0 = torch.zeros(self.n, dtype=torch.float64)
                Q = 0.5 * torch.autograd.functional.hessian(lambda z: self.q(z.unsqueeze(0)).squeeze(0), x0)
        return solve_stochastic_care(A, B, Q, self.r, self.noise_linearization())

    @property
    def analytic_exact(self) -> bool:
        """Whether :meth:`analytic_policy` / :meth:`analytic_value` are optimal for the current sigma and r."""
        return False

    def analytic_policy(self, x: Tensor) -> Tensor:
        """Closed-form optimal law. x: ``(B, n)`` -> ``(B, m)``. Raises NotImplementedError when none exists."""
        raise NotImplementedError(f"{self.name}: no analytic optimal policy")

    def analytic_value(self, x: Tensor) -> Tensor:
        """Closed-form optimal value. x: ``(B, n)`` -> ``(B,)``. Raises NotImplementedError when none exists."""
        raise NotImplementedError(f"{self.name}: no analytic optimal value")

    # -- misc ----------------------------------------------------------------------------------------------------
    def sample_box(self, num: int, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64,
                   device: torch.device | str | None = None) -> Tensor:
        """``num`` states uniform in D: ``(num, n)``."""
        num = check_int(num, "num")
        u = torch.rand(num, self.n, generator=generator, dtype=dtype, device=device)
        b = self.box.to(device=u.device, dtype=dtype)
        return b[:, 0] + (b[:, 1] - b[:, 0]) * u

    def _const(self, key: str, value: Tensor, like: Tensor) -> Tensor:
        k = (key, like.device, like.dtype)
        t = self._consts.get(k)
        if t is None:
            t = value.to(device=like.device, dtype=like.dtype)
            self._consts[k] = t
        return t

    def _check_u(self, u: Tensor, B: int) -> Tensor:
        if not isinstance(u, Tensor) or not u.is_floating_point():
            raise ValidationError(f"u must be a floating tensor of shape ({B}, {self.m}), got {type(u).__name__}")
        if u.dim() == 1 and self.m == 1 and u.shape[0] == B:
            u = u.unsqueeze(-1)
        if tuple(u.shape) != (B, self.m):
            raise ValidationError(f"u must have shape ({B}, {self.m}), got {tuple(u.shape)}")
        if not bool(torch.isfinite(u).all()):
            raise ValidationError("u contains NaN or inf")
        return u

    def _validated(self, x: Tensor) -> Tensor:
        return as_states(x, self.n, "x")

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(name={self.name!r}, n={self.n}, m={self.m}, p={self.p}, sigma={self.sigma}, "
            f"r={self.r}, box={self.box.tolist()})"
        )


def _identity_or(Q: Any, n: int) -> Tensor:
    return torch.eye(n, dtype=torch.float64) if Q is None else _as_matrix(Q, "Q", (n, n))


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


# ----------------------------------------------------------------------------------------------------------------
# linear systems
# ----------------------------------------------------------------------------------------------------------------


class LinearSDE(ControlAffineSDE):
    """``dx = (A x + B u) dt + sigma * noise(x) dW``, cost ``x'Qx + r |u|^2``.

    noise = "multiplicative": ``noise(x) = C x`` as one Wiener process (p = 1), C = ``noise_matrix`` ``(n, n)``
    (default I, i.e. ``sigma x dW``). noise = "additive": ``noise(x) = G`` constant, G = ``noise_matrix`` ``(n, p)``
    (default I).

    The analytic optimum comes from the stochastic Riccati equation (:func:`solve_stochastic_care`), exact for both
    noise kinds: ``u* = -(1/r) B'P x``, ``V*(x) = x'Px``. With additive noise the infinite-horizon cost grows like
    ``T * average_cost_rate`` (``sigma^2 tr(G'PG)``) and ``x'Px`` is the relative (differential) value.
    """

    def __init__(
        self,
        A: Sequence | float | Tensor = -1.0,
        B: Sequence | float | Tensor = 1.0,
        Q: Sequence | float | Tensor | None = None,
        r: float = 1.0,
        sigma: float = 0.0,
        noise: str = "multiplicative",
        noise_matrix: Sequence | float | Tensor | None = None,
        box: Sequence | Tensor | None = None,
        name: str = "linear",
    ) -> None:
        A_ = _as_matrix(A, "A")
        n = A_.shape[0]
        if A_.shape != (n, n):
            raise ValidationError(f"A must be square, got shape {tuple(A_.shape)}")
        B_ = _as_matrix(B, "B", (n, None))
        if noise not in ("multiplicative", "additive"):
            raise ValidationError(f"noise must be 'multiplicative' or 'additive', got {noise!r}")
        if noise_matrix is None:
            N_ = torch.eye(n, dtype=torch.float64)
        else:
            N_ = _as_matrix(noise_matrix, "noise_matrix", (n, n) if noise == "multiplicative" else (n, None))
        Q_ = torch.eye(n, dtype=torch.float64) if Q is None else _as_matrix(Q, "Q", (n, n))
        if box is None:
            box = [[-1.0, 1.0]] * n
        self.A, self.B = A_, B_
        self.noise_kind = noise
        self.noise_matrix = N_
        p = 1 if noise == "multiplicative" else N_.shape[1]
        super().__init__(n=n, m=B_.shape[1], p=p, sigma=sigma, r=r, box=box, name=name, q_matrix=Q_)
        self._P: Tensor | None = None
        self._K: Tensor | None = None

    def f(self, x: Tensor) -> Tensor:
        _check_x(x, self.n)
        return x @ self._const("A", self.A, x).T

    def g(self, x: Tensor) -> Tensor:
        _check_x(x, self.n)
        return self._const("B", self.B, x).unsqueeze(0).expand(x.shape[0], self.n, self.m)

    def noise(self, x: Tensor) -> Tensor:
        _check_x(x, self.n)
        N = self._const("noise_matrix", self.noise_matrix, x)
        if self.noise_kind == "multiplicative":
            return (x @ N.T).unsqueeze(-1)
        return N.unsqueeze(0).expand(x.shape[0], self.n, self.p)

    def _riccati(self) -> tuple[Tensor, Tensor]:
        if self._P is None or self._K is None:  # both are set together below
            assert self.q_matrix is not None  # __init__ always passes Q
            C = (self.sigma * self.noise_matrix).unsqueeze(0) if self.noise_kind == "multiplicative" else None
            self._K, self._P = solve_stochastic_care(self.A, self.B, self.q_matrix, self.r, C)
        return self._P, self._K

    @property
    def riccati_P(self) -> Tensor:  # noqa: N802 -- P is the Riccati matrix's name throughout
        """``(n, n)`` stochastic Riccati solution (V* = x'Px)."""
        return self._riccati()[0].clone()

    @property
    def lqr_gain(self) -> Tensor:
        """``(m, n)`` optimal gain K (u* = -K x)."""
        return self._riccati()[1].clone()

    @property
    def average_cost_rate(self) -> float:
        """Long-run cost per unit time: ``sigma^2 tr(G'PG)`` for additive noise, 0 for multiplicative."""
        if self.noise_kind == "multiplicative":
            return 0.0
        P = self._riccati()[0]
        G = self.sigma * self.noise_matrix
        return float(torch.trace(G.T @ P @ G))

    @property
    def analytic_exact(self) -> bool:
        return True

    def analytic_policy(self, x: Tensor) -> Tensor:
        """``u* = -K x``. x: ``(B, n)`` -> ``(B, m)``."""
        x = self._validated(x)
        return -x @ self._const("K", self._riccati()[1], x).T

    def analytic_value(self, x: Tensor) -> Tensor:
        """``V*(x) = x'Px``. x: ``(B, n)`` -> ``(B,)``."""
        x = self._validated(x)
        P = self._const("P", self._riccati()[0], x)
        return torch.einsum("bi,ij,bj->b", x, P, x)


class OrnsteinUhlenbeck(LinearSDE):
    """``dx = (-theta x + u) dt + sigma dW`` in each of n coordinates (independent), cost ``|x|^2 + r |u|^2``.

    :meth:`transition_moments` gives the exact one-step law (a Gaussian) for a constant input.
    """

    def __init__(
        self,
        theta: float = 1.0,
        sigma: float = 1.0,
        n: int = 1,
        r: float = 1.0,
        box: Sequence | Tensor | None = None,
        name: str = "ornstein_uhlenbeck",
    ) -> None:
        self.theta = check_positive(theta, "theta")
        n = check_int(n, "n")
        eye = torch.eye(n, dtype=torch.float64)
        super().__init__(
            A=-self.theta * eye, B=eye, Q=eye, r=r, sigma=sigma, noise="additive", noise_matrix=eye,
            box=[[-3.0, 3.0]] * n if box is None else box, name=name,
        )

    def transition_moments(self, x: Tensor, dt: float, u: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Exact mean ``(B, n)`` and per-coordinate variance ``(n,)`` of x(t + dt) given x(t) = x, constant u.

        mean = e^{-theta dt} x + (1 - e^{-theta dt}) / theta * u, var = sigma^2 (1 - e^{-2 theta dt}) / (2 theta).
        """
        x = self._validated(x)
        dt = check_positive(dt, "dt")
        e = math.exp(-self.theta * dt)
        mean = e * x
        if u is not None:
            mean = mean + (1.0 - e) / self.theta * self._check_u(u, x.shape[0]).to(x.dtype)
        var = self.sigma**2 * (1.0 - e * e) / (2.0 * self.theta)
        return mean, torch.full((self.n,), var, dtype=x.dtype, device=x.device)


SYSTEMS: dict[str, type[ControlAffineSDE]] = {
    "scalar_pf": ScalarPF,
    "duffing_pf": DuffingPF,
    "vdp3_pf": VanDerPol3PF,
    "scalar_kpi": ScalarKPI,
    "luo2d_kpi": Luo2dKPI,
}


def get_system(name: str, **overrides: Any) -> ControlAffineSDE:
    """One of the benchmark problems by name, with keyword overrides of its constructor (e.g. ``sigma=0``).

    Names: "scalar_pf", "duffing_pf", "vdp3_pf", "scalar_kpi", "luo2d_kpi".
    """
    if name not in SYSTEMS:
        raise ValidationError(f"name must be one of {sorted(SYSTEMS)}, got {name!r}")
    cls = SYSTEMS[name]
    try:
        return cls(**overrides)
    except TypeError as e:
        raise ValidationError(f"overrides for {name!r}: {e}") from None
