"""The base class of control-affine SDEs and the checks its subclasses share."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from .._validation import as_box, as_states, check_int, check_positive
from ..errors import ValidationError
from ..riccati import solve_stochastic_care

__all__ = ["ControlAffineSDE", "discount_of", "noise_vanishes_at_origin"]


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
        discount: the cost's discount rate ``gamma >= 0``: ``J = E int e^{-gamma t} (q + r |u|^2) dt``. Every method,
            the grid-HJB reference and the Monte Carlo judge read it. With noise that does not vanish at the origin
            (additive noise, the usual case on a plant) the undiscounted cost is infinite and ``gamma > 0`` is
            needed.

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
        discount: float = 0.0,
    ) -> None:
        self.n = check_int(n, "n")
        self.m = check_int(m, "m")
        self.p = check_int(p, "p")
        self.sigma = check_positive(sigma, "sigma", allow_zero=True)
        self.r = check_positive(r, "r")
        self.box = as_box(box, self.n, "box")
        self.name = str(name)
        self.q_matrix = None if q_matrix is None else _check_psd(_as_matrix(q_matrix, "Q", (self.n, self.n)), "Q")
        self.discount = check_positive(discount, "discount", allow_zero=True)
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

    def noise_vanishes_at_origin(self) -> bool:
        """Whether the diffusion is zero at the origin (the origin is then a stochastic equilibrium a law can hold;
        otherwise the noise is additive there and "stabilised" can only mean "did not diverge")."""
        if self.sigma == 0:
            return True
        return bool((self.noise(torch.zeros(1, self.n, dtype=torch.float64)) == 0).all())

    def stochastic_lqr(self, Q: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """LQR of the linearisation with its multiplicative noise: ``(K (m, n), P (n, n))``, ``u = -K x``.

        Uses ``A, B`` from :meth:`linearization`, ``C`` from :meth:`noise_linearization` and Q = ``q_matrix``
        (or ``Q``; else the Hessian of q at 0 / 2). Additive noise (noise(0) != 0) does not change the gain. A
        discount ``gamma`` enters as ``A - (gamma / 2) I`` (the discounted cost of ``x`` is the undiscounted cost of
        ``e^{-gamma t / 2} x``).
        """
        A, B = self.linearization()
        A = A - 0.5 * self.discount * torch.eye(self.n, dtype=A.dtype)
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


def discount_of(system: Any) -> float:
    """The cost's discount rate of ``system`` (0 for None or for a duck-typed system without the attribute)."""
    return float(getattr(system, "discount", 0.0))


def noise_vanishes_at_origin(system: Any) -> bool:
    """:meth:`ControlAffineSDE.noise_vanishes_at_origin`, True for a duck-typed system without the method."""
    method = getattr(system, "noise_vanishes_at_origin", None)
    return True if method is None else bool(method())
