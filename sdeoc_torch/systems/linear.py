"""Linear SDEs with their exact (stochastic Riccati) optimum, and the Ornstein-Uhlenbeck process."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from .._validation import check_int, check_positive
from ..errors import ValidationError
from ..riccati import solve_stochastic_care
from .base import ControlAffineSDE, _as_matrix, _check_x

__all__ = ["LinearSDE", "OrnsteinUhlenbeck"]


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
    ``T * average_cost_rate`` (``sigma^2 tr(G'PG)``) and ``x'Px`` is the relative (differential) value; with a
    discount ``gamma > 0`` (``A -> A - (gamma/2) I`` in the Riccati equation) the value is finite,
    ``V*(x) = x'Px + sigma^2 tr(G'PG) / gamma``.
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
        discount: float = 0.0,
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
        super().__init__(n=n, m=B_.shape[1], p=p, sigma=sigma, r=r, box=box, name=name, q_matrix=Q_,
                         discount=discount)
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
            # discounting is damping by gamma / 2
            A = self.A - 0.5 * self.discount * torch.eye(self.n, dtype=torch.float64)
            self._K, self._P = solve_stochastic_care(A, self.B, self.q_matrix, self.r, C)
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
        """``V*(x) = x'Px`` (plus ``average_cost_rate / gamma`` with additive noise and a discount gamma > 0).
        x: ``(B, n)`` -> ``(B,)``."""
        x = self._validated(x)
        P = self._const("P", self._riccati()[0], x)
        offset = self.average_cost_rate / self.discount if self.discount > 0 else 0.0
        return torch.einsum("bi,ij,bj->b", x, P, x) + offset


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
        discount: float = 0.0,
    ) -> None:
        self.theta = check_positive(theta, "theta")
        n = check_int(n, "n")
        eye = torch.eye(n, dtype=torch.float64)
        super().__init__(
            A=-self.theta * eye, B=eye, Q=eye, r=r, sigma=sigma, noise="additive", noise_matrix=eye,
            box=[[-3.0, 3.0]] * n if box is None else box, name=name, discount=discount,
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


