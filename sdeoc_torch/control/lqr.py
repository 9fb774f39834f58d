"""Local linear control from data: DMD fit of ``(A, B)``, (stochastic) LQR, local Lyapunov matrix.

The paper (Section "Data-driven design of local stabilizing control") fits ``x_{k+1} = A x_k + B u_k`` by least
squares to one-step data taken with zero and step inputs near the origin, and designs a discrete LQR (MATLAB
``lqrd``). The Riccati solution ``P`` is the local Lyapunov matrix used by the local density
``rho_L = max((x'Px)^-3 - gamma, 0)`` (see :mod:`sdeoc_torch.control.blending`).

What we add, because the benchmark systems have *multiplicative* noise (``0.5 x dW``) that the deterministic LQR
ignores: the noise enters the Riccati equation of the linearisation,

    A'P + P A + Pi(P) + Q - P B R^{-1} B' P = 0,       Pi(P) = sum_k C_k' P C_k,

and ``Pi`` is identifiable from the same one-step data: the conditional covariance of a one-step successor is
``Cov(y | x) = dt * S(x)`` with ``S(x) = sum_k C_k x x' C_k'``, and ``x' Pi(P) x = tr(P S(x))``. We regress the
sample covariance over the R realisations of each state on the quadratic monomials of x and read ``Pi`` off the
coefficients (:func:`fit_linear_dmd`). Scalar check (scalar_pf: a = 0, b = 1, s = 0.5, q = r = 1):
``P = (s^2 + sqrt(s^4 + 4)) / 2 = 1.1328`` instead of 1 (why it matters: benchmarks/PF_CONTROL.md).

Conventions: discrete-time model ``(A_d, B_d)`` at step ``dt``; continuous-time generator ``A_c = (A_d - I)/dt``,
``B_c = B_d/dt``. Gains are ``u = -K x``. ``vec`` is row-major (``vec(M X N) = (M kron N') vec(X)``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .._validation import as_states, check_int, check_positive
from ..data import InputSpec, OneStepSampler
from ..errors import SolverError, ValidationError
from ..riccati import dlqr, lqr, noise_operator_from_matrices, weight_matrices
from ..systems import ControlAffineSDE
from ..unchecked import CheckedModule

__all__ = [
    "LocalLinearModel",
    "LocalLQR",
    "LinearFeedback",
    "fit_linear_dmd",
    "fit_local_linear_model",
    "noise_operator_from_matrices",
    "dlqr",
    "lqr",
    "design_local_lqr",
    "state_cost_matrix",
]


# ----------------------------------------------------------------------------------------------------------------
# DMD fit
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class LocalLinearModel:
    """A discrete-time linear model ``y = A x + B u (+ noise)`` fitted near the origin.

    Attributes:
        A: ``(n, n)`` float64 discrete-time state matrix (``x_{k+1} = A x_k + B u_k``).
        B: ``(n, m)`` float64 discrete-time input matrix.
        dt: the sampling step of the data.
        noise_operator: ``(n*n, n*n)`` float64 ``Pi`` with ``vec(Pi(P)) = Pi @ vec(P)`` (row-major vec), the
            multiplicative-noise term of the continuous-time Riccati equation; None when not estimated.
        additive_noise: ``(n, n)`` constant part of ``Cov(y|x)/dt`` (does not change the LQR gain); None if not fitted.
        residual: relative least-squares residual ``|Ybar - [A B][X; U]|_F / |Ybar - X|_F`` of the mean successors.
        n_samples: number of (state, input) rows used.
    """

    A: Tensor
    B: Tensor
    dt: float
    noise_operator: Tensor | None = None
    additive_noise: Tensor | None = None
    residual: float = float("nan")
    n_samples: int = 0

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        return int(self.B.shape[1])

    def continuous(self) -> tuple[Tensor, Tensor]:
        """``(A_c, B_c) = ((A - I)/dt, B/dt)``: the generator of the fitted one-step map (Euler inverse)."""
        eye = torch.eye(self.n, dtype=self.A.dtype)
        return (self.A - eye) / self.dt, self.B / self.dt


def fit_linear_dmd(
    x: Tensor,
    y: Tensor,
    u: Tensor,
    dt: float,
    estimate_noise: bool = True,
    noise_from: str = "realisations",
) -> LocalLinearModel:
    """Least-squares fit of ``y = A x + B u`` (the paper's eq. (dmdalgo)) plus the multiplicative-noise operator.

    Args:
        x: ``(N, n)`` states.
        y: ``(N, R, n)`` one-step successors (R realisations per state; ``(N, n)`` is read as R = 1).
        u: ``(N, m)`` or ``(N, R, m)`` inputs (constant over the realisations of a state).
        dt: sampling step (> 0).
        estimate_noise: fit ``Pi`` from the within-state sample covariance (needs R >= 2).
        noise_from: "realisations" (the within-state covariance) or "residuals" (``e e' / dt`` of the residuals
            ``e = y - A x - B u`` of the fit, for logged data with one successor per state; the fitted mean's own
            error adds ``O(dt)``).

    The mean of the R successors is regressed on ``[x, u]`` (no intercept: the origin is an equilibrium). The noise
    operator: ``S_i = Cov_l(y_i^l) / dt`` (unbiased, R - 1) is regressed entrywise on ``{x_c x_d : c <= d}`` and a
    constant; ``T[a, b, c, d]`` (``S_ab(x) = sum_cd T_abcd x_c x_d``, symmetric in c, d) gives
    ``Pi(P)_cd = sum_ab T_abcd P_ab``. Using the within-state covariance makes the noise estimate independent of
    how well the linear model fits the drift.

    Returns: :class:`LocalLinearModel` (float64).
    """
    dt = check_positive(dt, "dt")
    x, y, u = _dmd_data(x, y, u)
    N, n = x.shape
    m = u.shape[1]
    Z = torch.cat([x, u], dim=1)  # (N, n + m)
    if N < n + m:
        raise ValidationError(f"need at least n + m = {n + m} samples, got N = {N}")
    ybar = y.mean(dim=1)
    sol = torch.linalg.lstsq(Z, ybar).solution  # (n + m, n): ybar ~ Z sol
    A = sol[:n].T.contiguous()
    B = sol[n:].T.contiguous()
    denom = float(torch.linalg.norm(ybar - x))
    residual = float(torch.linalg.norm(ybar - Z @ sol)) / max(denom, 1e-300)
    Pi = add = None
    if noise_from not in ("realisations", "residuals"):
        raise ValidationError(f"noise_from must be 'realisations' or 'residuals', got {noise_from!r}")
    if estimate_noise and noise_from == "residuals":
        e = y - (Z @ sol).unsqueeze(1)
        Pi, add = _noise_regression(x, torch.einsum("nla,nlb->nab", e, e) / (y.shape[1] * dt))
    elif estimate_noise:
        Pi, add = _noise_operator(x, y, ybar, dt)
    return LocalLinearModel(A=A, B=B, dt=dt, noise_operator=Pi, additive_noise=add, residual=residual, n_samples=N)


def _dmd_data(x: Tensor, y: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The checked float64 data of :func:`fit_linear_dmd`: ``x (N, n)``, ``y (N, R, n)`` and ``u (N, m)``
    (one input per state); ValidationError on a wrong shape, a non-floating or non-finite tensor, or inputs that
    vary over the realisations of a state."""
    x = as_states(x, None, "x").to(torch.float64)
    N, n = x.shape
    if not isinstance(y, Tensor) or not y.is_floating_point():
        raise ValidationError("y must be a floating tensor of shape (N, R, n)")
    y = y.to(torch.float64)
    if y.dim() == 2:
        y = y.unsqueeze(1)
    if y.dim() != 3 or y.shape[0] != N or y.shape[2] != n:
        raise ValidationError(f"y must have shape ({N}, R, {n}), got {tuple(y.shape)}")
    if not isinstance(u, Tensor) or not u.is_floating_point():
        raise ValidationError("u must be a floating tensor of shape (N, m) or (N, R, m)")
    u = u.to(torch.float64)
    if u.dim() == 3:
        if u.shape[:2] != y.shape[:2]:
            raise ValidationError(f"u must have shape ({N}, {y.shape[1]}, m), got {tuple(u.shape)}")
        if not torch.allclose(u, u[:, :1].expand_as(u)):
            raise ValidationError("u must be constant over the realisations of each state (zero or step inputs)")
        u = u[:, 0]
    if u.dim() != 2 or u.shape[0] != N:
        raise ValidationError(f"u must have shape ({N}, m), got {tuple(u.shape)}")
    for t, name in ((y, "y"), (u, "u")):
        if not bool(torch.isfinite(t).all()):
            raise ValidationError(f"{name} contains NaN or inf")
    return x, y, u


def _noise_operator(x: Tensor, y: Tensor, ybar: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """``(Pi (n*n, n*n), additive (n, n))`` from the within-state covariance of the successors ``y (N, R, n)``
    around their means ``ybar (N, n)`` (the regression described in :func:`fit_linear_dmd`); needs R >= 2."""
    R = y.shape[1]
    if R < 2:
        raise ValidationError("estimate_noise needs at least 2 realisations per state (y of shape (N, R>=2, n))")
    e = y - ybar.unsqueeze(1)
    return _noise_regression(x, torch.einsum("nla,nlb->nab", e, e) / ((R - 1) * dt))


def _noise_regression(x: Tensor, S: Tensor) -> tuple[Tensor, Tensor]:
    """``(Pi, additive)`` from per-state estimates ``S`` ``(N, n, n)`` of ``Cov(y | x) / dt`` (regressed on the
    quadratic monomials of ``x`` and a constant, as :func:`fit_linear_dmd` describes)."""
    N, n = x.shape
    iu = torch.triu_indices(n, n)
    feats = torch.cat([(x[:, iu[0]] * x[:, iu[1]]), torch.ones(N, 1, dtype=x.dtype)], dim=1)  # (N, nq + 1)
    coef = torch.linalg.lstsq(feats, S.reshape(N, n * n)).solution  # (nq + 1, n*n)
    T = torch.zeros(n, n, n, n, dtype=torch.float64)
    for k in range(iu.shape[1]):
        c, d = int(iu[0, k]), int(iu[1, k])
        vals = coef[k].reshape(n, n)
        if c == d:
            T[:, :, c, c] = vals
        else:  # x_c x_d appears twice in sum_cd T_abcd x_c x_d
            T[:, :, c, d] = 0.5 * vals
            T[:, :, d, c] = 0.5 * vals
    T = 0.5 * (T + T.permute(1, 0, 2, 3))  # S is symmetric in (a, b)
    # Pi[(c, d), (a, b)] = T[a, b, c, d]
    Pi = T.permute(2, 3, 0, 1).reshape(n * n, n * n).contiguous()
    add = coef[-1].reshape(n, n)
    return Pi, 0.5 * (add + add.T)


def fit_local_linear_model(
    system: ControlAffineSDE,
    dt: float,
    radius: float | Sequence[float],
    n_states: int = 400,
    n_realizations: int = 200,
    step_amplitude: float = 1.0,
    seed: int = 0,
    common_noise: bool = False,
    estimate_noise: bool = True,
) -> LocalLinearModel:
    """Generate zero- and step-input one-step data in the box ``[-radius, radius]^n`` and fit :func:`fit_linear_dmd`.

    Args:
        system: a :class:`~sdeoc_torch.systems.ControlAffineSDE` (used only as a data source).
        dt: data step.
        radius: half-width of the sampling box around the origin (scalar or per dimension); keep it small enough
            that the dynamics are near-linear there, large enough that the noise term ``~ |x|`` is measurable.
        n_states, n_realizations: N initial states (per input mode) and R realisations each.
        step_amplitude: the step input ``u = a e_j`` used for channel j.
        seed: data seed. common_noise: replay the same noise for every input mode (False = a real plant).
    """
    n, m = int(system.n), int(system.m)
    rad = [float(radius)] * n if not isinstance(radius, Sequence) else [float(v) for v in radius]
    if len(rad) != n:
        raise ValidationError(f"radius must be a scalar or have n = {n} entries, got {radius!r}")
    for v in rad:
        check_positive(v, "radius")
    amp = check_positive(step_amplitude, "step_amplitude")
    n_states = check_int(n_states, "n_states")
    R = check_int(n_realizations, "n_realizations", minimum=2 if estimate_noise else 1)
    box = [[-v, v] for v in rad]
    sampler = OneStepSampler(system, dt, n_states, R, seed=seed, box=box)
    xs, ys, us = [], [], []
    modes: list[InputSpec] = ["zero", *[("step", j, amp) for j in range(m)]]
    for mode in modes:
        for ch in sampler.chunks(inputs=mode, common_noise=common_noise):
            xs.append(ch.x)
            ys.append(ch.y)
            us.append(ch.u[:, 0])
    # chunks may split realisations of one state; regroup to full (N, R, n) per mode
    x_all = torch.cat(xs)
    y_all = torch.cat(ys)
    u_all = torch.cat(us)
    if y_all.shape[1] != R:
        raise SolverError("fit_local_linear_model: realisations were split across chunks; raise max_chunk_elements")
    return fit_linear_dmd(x_all, y_all, u_all, dt, estimate_noise=estimate_noise)


# ----------------------------------------------------------------------------------------------------------------
# controller
# ----------------------------------------------------------------------------------------------------------------


class LinearFeedback(CheckedModule):
    """``u = -K x`` as an nn.Module. K: ``(m, n)`` buffer; P: optional ``(n, n)`` value/Lyapunov matrix kept
    with it (buffer, None when not given). x: ``(B, n)`` -> ``(B, m)`` (x's dtype/device); :meth:`unchecked`
    skips the shape check."""

    K: Tensor

    def __init__(self, K: Tensor, P: Tensor | None = None) -> None:
        super().__init__()
        K_ = torch.as_tensor(K, dtype=torch.float64)
        if K_.dim() == 1:
            K_ = K_.reshape(1, -1)
        if K_.dim() != 2 or K_.numel() == 0 or not bool(torch.isfinite(K_).all()):
            raise ValidationError(f"K must be a finite (m, n) matrix, got shape {tuple(K_.shape)}")
        self.register_buffer("K", K_.clone())
        self.register_buffer("P", None if P is None else torch.as_tensor(P, dtype=torch.float64).clone())

    def forward(self, x: Tensor) -> Tensor:
        if self.checks_inputs and (x.dim() != 2 or x.shape[1] != self.K.shape[1]):
            raise ValidationError(f"x must have shape (B, {self.K.shape[1]}), got {tuple(x.shape)}")
        return -x @ self.K.to(dtype=x.dtype, device=x.device).T


@dataclass
class LocalLQR:
    """Result of :func:`design_local_lqr`: gain ``K (m, n)``, Lyapunov/value matrix ``P (n, n)``, the model and
    the method; :attr:`controller` is the :class:`LinearFeedback` ``u = -K x``."""

    K: Tensor
    P: Tensor
    model: LocalLinearModel | None
    method: str

    @property
    def controller(self) -> LinearFeedback:
        return LinearFeedback(self.K)


def design_local_lqr(
    model: LocalLinearModel,
    Q: Tensor | np.ndarray | float,
    r: float | Tensor | np.ndarray,
    method: str = "stochastic",
    discount: float = 0.0,
) -> LocalLQR:
    """Local LQR from a fitted model.

    method:
        ``"stochastic"``: continuous-time generalised Riccati with the estimated noise operator (needs
        ``model.noise_operator``); ``"continuous"``: the ordinary CARE of ``(A_c, B_c)``; ``"discrete"``: the paper's
        route, ``dlqr(A_d, B_d, Q dt, r dt)`` (``lqrd``-style), whose P approximates the continuous value matrix.
    discount: the cost's discount ``gamma``: the continuous designs use ``A_c - (gamma / 2) I``, the discrete one
        ``e^{-gamma dt / 2} (A_d, B_d)`` (a discounted cost of ``x`` is the undiscounted cost of
        ``e^{-gamma t / 2} x``).
    """
    gamma = check_positive(discount, "discount", allow_zero=True)
    if not isinstance(model, LocalLinearModel):
        raise ValidationError(f"model must be a LocalLinearModel, got {type(model).__name__}")
    if method not in ("stochastic", "continuous", "discrete"):
        raise ValidationError(f"method must be 'stochastic', 'continuous' or 'discrete', got {method!r}")
    if method == "discrete":
        Q_, R_ = weight_matrices(Q, r, model.n, model.m)
        shrink = math.exp(-0.5 * gamma * model.dt)
        K, P = dlqr(shrink * model.A, shrink * model.B, Q_ * model.dt, R_ * model.dt)
        return LocalLQR(K=K, P=P, model=model, method=method)
    Ac, Bc = model.continuous()
    Ac = Ac - 0.5 * gamma * torch.eye(model.n, dtype=Ac.dtype)
    Pi = None
    if method == "stochastic":
        if model.noise_operator is None:
            raise ValidationError("method 'stochastic' needs model.noise_operator (fit with estimate_noise=True)")
        Pi = model.noise_operator
    K, P = lqr(Ac, Bc, Q, r, noise_operator=Pi)
    return LocalLQR(K=K, P=P, model=model, method=method)


def state_cost_matrix(system: ControlAffineSDE) -> Tensor:
    """``(n, n)`` float64 ``Q`` of the local quadratic cost ``q(x) ~ x'Qx`` near the origin: ``system.q_matrix``
    when q is quadratic, else half the Hessian of ``system.q`` at 0 (autograd, symmetrised). The local LQR of a
    non-quadratic cost must use this, not the identity: its gain is the linearisation's optimum only then."""
    if system.q_matrix is not None:
        return torch.as_tensor(system.q_matrix, dtype=torch.float64)
    x0 = torch.zeros(system.n, dtype=torch.float64)
    H = torch.autograd.functional.hessian(lambda z: system.q(z.unsqueeze(0)).squeeze(0), x0)
    Q = 0.25 * (H + H.T)
    if not bool(torch.isfinite(Q).all()):
        raise ValidationError(f"{system.name}: the Hessian of q at the origin is not finite; give the system a "
                              "q_matrix (the local quadratic cost)")
    return Q.detach()
