"""A control-affine SDE fitted to a log: the drift, the input fields and the diffusion regressed on monomials.

For ``dx = (f(x) + g(x) u) dt + s(x) dW`` a logged step ``(x, u) -> y`` of length ``dt`` has

    E[y - x | x, u] = (f(x) + g(x) u) dt + O(dt^2),    Cov[y - x | x, u] = s(x) s(x)' dt + O(dt^2),

so least squares of ``(y - x) / dt`` on ``[phi(x), u_1 phi(x), ..., u_m phi(x)]`` (``phi``: the monomials of degree
``0..degree``) estimates ``f`` and the columns of ``g`` (the Kramers-Moyal regression of one successor per state),
and least squares of the residuals' products ``r r' / dt`` on ``phi`` estimates ``a = s s'``. The fitted
:class:`FittedSDE` is a :class:`~sdeoc_torch.systems.ControlAffineSDE` with the task's cost: every designed-data
recipe (its one-step data, the local LQR, the closed-loop checks and the basis selection) then runs on it unchanged,
and only the fitted fields stand for the plant. Where the log is thin the fields are the polynomials' extrapolation;
they are fitted on the transitions that start in ``scale`` times the task's box, where the law is wanted.

The origin: a task without a discount has a finite cost only if the origin is an equilibrium and the noise
vanishes there (:meth:`~sdeoc_torch.task.Task.noise_vanishes_at_origin`); then ``f`` and ``a`` are regressed on
the monomials without the constant, so that the fitted drift and noise vanish at 0 exactly (a fitted offset of
``f(0)`` would move the equilibrium to where the noise and the cost are not zero, and the cost of every law would
grow without bound). ``a(x)`` is projected on the positive semidefinite cone
state by state and the noise factor is its symmetric square root (``p = n``).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ._validation import check_int, check_positive
from .bases import GaussianRBF, Monomials
from .errors import ValidationError
from .systems.base import ControlAffineSDE
from .transitions import TransitionData

__all__ = ["SDE_FIT_ROWS_PER_UNKNOWN", "LACK_OF_FIT_SHARE", "LACK_OF_FIT_Z", "SDEFitOptions", "FittedSDE", "fit_rows",
           "fit_sde", "lack_of_fit"]

#: transitions needed in the fit box per regression unknown (the drift regression's features of ``f`` and of the m
#: input fields, per state coordinate): a fit from fewer is refused with the counts
SDE_FIT_ROWS_PER_UNKNOWN = 20

#: :func:`lack_of_fit`'s share of a field above which, when its significance ``z`` is also above
#: :data:`LACK_OF_FIT_Z`, the fitted fields are said to miss the log (a warning)
LACK_OF_FIT_SHARE = 0.05
LACK_OF_FIT_Z = 3.0
#: transitions per cell of :func:`lack_of_fit`'s grid, on average (its cells per dimension follow, at most 40)
_ROWS_PER_CELL = 400


@dataclass(frozen=True)
class SDEFitOptions:
    """How :func:`fit_sde` regresses the fields of a log.

    Attributes:
        degree: the monomials' highest degree (the drift, each input field and the diffusion alike).
        scale: the fit uses the transitions whose state lies in ``scale`` times the task's box (about its centre).
        reg: ridge term of the normal equations, relative to their mean diagonal.
        chunk_size: transitions per chunk of the normal equations (working memory).
        rbf_per_dim: 0 (default: monomials only) or the per-dimension size of a grid of Gaussian RBFs on the task's
            box (widths = spacing) added to the monomials, for fields far from polynomial; where the drift and noise
            must vanish at 0 the RBFs enter shifted, ``psi_k(x) - psi_k(0)``.
    """

    degree: int = 3
    scale: float = 1.0
    reg: float = 1e-10
    chunk_size: int = 262144
    rbf_per_dim: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "degree", check_int(self.degree, "sde.degree", minimum=1))
        object.__setattr__(self, "rbf_per_dim", check_int(self.rbf_per_dim, "sde.rbf_per_dim", minimum=0))
        if self.rbf_per_dim == 1:
            raise ValidationError("sde.rbf_per_dim must be 0 (monomials only) or at least 2")
        object.__setattr__(self, "scale", check_positive(self.scale, "sde.scale"))
        object.__setattr__(self, "reg", check_positive(self.reg, "sde.reg", allow_zero=True))
        object.__setattr__(self, "chunk_size", check_int(self.chunk_size, "sde.chunk_size"))


class _Features:
    """Monomials of degree ``lo..degree``, next to a Gaussian RBF grid on ``box`` (``rbf_per_dim`` per dimension,
    none for 0); ``shift`` subtracts the RBFs' values at 0 so that every feature of ``lo = 1`` vanishes there."""

    def __init__(self, n: int, lo: int, degree: int, box: Tensor, rbf_per_dim: int) -> None:
        self.mono = Monomials(n, (lo, degree))
        self.rbf: GaussianRBF | None = None
        if rbf_per_dim:
            axes = [torch.linspace(float(b[0]), float(b[1]), rbf_per_dim, dtype=torch.float64) for b in box]
            centers = torch.cartesian_prod(*axes).reshape(-1, n)
            spacing = torch.tensor([float(a[1] - a[0]) for a in axes], dtype=torch.float64)
            self.rbf = GaussianRBF(centers, spacing.expand(centers.shape[0], n).clone())
        self.shift = lo > 0
        self.K = self.mono.K + (0 if self.rbf is None else self.rbf.K)

    def __call__(self, x: Tensor) -> Tensor:
        if self.rbf is None:
            return self.mono(x)
        r = self.rbf(x)
        if self.shift:
            r = r - self.rbf(torch.zeros(1, x.shape[1], dtype=x.dtype, device=x.device))
        return torch.cat([self.mono(x), r], dim=1)


def _psd_sqrt(a: Tensor) -> Tensor:
    """The symmetric square root of each ``(n, n)`` matrix of ``a`` after its projection on the PSD cone."""
    ev, vec = torch.linalg.eigh(0.5 * (a + a.transpose(-1, -2)))
    return vec @ torch.diag_embed(ev.clamp_min(0.0).sqrt()) @ vec.transpose(-1, -2)


class FittedSDE(ControlAffineSDE):
    """``f(x) = Cf' phi(x)``, ``g_j(x) = Cg_j' phi(x)``, ``noise(x) = (Ca' phi_a(x))^(1/2)``, with the cost of
    ``task`` (its ``q``, ``r``, ``discount``, box and name). Made by :func:`fit_sde`.

    Args:
        task: a :class:`~sdeoc_torch.task.Task` (or any object with ``n``, ``m``, ``box``, ``q``, ``r``).
        degree: the monomials' degree of the fields.
        drift_coef: ``(K_0, n)`` coefficients of ``f``; input_coef: ``(m, K, n)`` of the ``g_j``.
        diffusion_coef: ``(K_0, n (n + 1) / 2)`` coefficients of the upper triangle of ``a``.
        noise_free_origin: whether ``f`` and ``a`` are fitted without the constant (both vanish at 0; ``K_0 =
            K - 1``).
        meta: JSON-able record of the fit. rbf_per_dim: as :class:`SDEFitOptions`.
    """

    def __init__(self, task: Any, degree: int, drift_coef: Tensor, input_coef: Tensor, diffusion_coef: Tensor,
                 noise_free_origin: bool, meta: dict[str, Any] | None = None, rbf_per_dim: int = 0) -> None:
        q_matrix = getattr(task, "q_matrix", None)
        super().__init__(n=int(task.n), m=int(task.m), p=int(task.n), sigma=1.0, r=float(task.r), box=task.box,
                         name=f"{getattr(task, 'name', 'task')} (fitted SDE)", q_matrix=q_matrix,
                         discount=float(getattr(task, "discount", 0.0)))
        self._task = task
        box = torch.as_tensor(task.box, dtype=torch.float64)
        self.phi = _Features(self.n, 0, degree, box, rbf_per_dim)
        self.phi0 = _Features(self.n, int(noise_free_origin), degree, box, rbf_per_dim)
        self.noise_free_origin = bool(noise_free_origin)
        self.drift_coef, self.input_coef = drift_coef.to(torch.float64), input_coef.to(torch.float64)
        self.diffusion_coef = diffusion_coef.to(torch.float64)
        self.meta = dict(meta or {})
        self._upper = torch.triu_indices(self.n, self.n)

    def q(self, x: Tensor) -> Tensor:
        return torch.as_tensor(self._task.q(x))

    def f(self, x: Tensor) -> Tensor:
        return (self.phi0(x.to(torch.float64)) @ self.drift_coef).to(x.dtype)

    def g(self, x: Tensor) -> Tensor:
        out = torch.einsum("bk,jkn->bnj", self.phi(x.to(torch.float64)), self.input_coef)
        return out.to(x.dtype)

    def noise(self, x: Tensor) -> Tensor:
        return _psd_sqrt(self._a(x)).to(x.dtype)

    def _a(self, x: Tensor) -> Tensor:
        """The fitted ``a(x)`` ``(B, n, n)`` before its projection on the PSD cone (smooth in x)."""
        vals = self.phi0(x.to(torch.float64)) @ self.diffusion_coef
        a = vals.new_zeros(x.shape[0], self.n, self.n)
        a[:, self._upper[0], self._upper[1]] = vals
        a[:, self._upper[1], self._upper[0]] = vals
        return a

    def noise_linearization(self) -> Tensor:
        """``C`` ``(k, n, n)`` with ``sum_k (C_k x)(C_k x)'`` the quadratic part of the fitted ``a(x)`` at 0 where the
        noise vanishes there (the factor ``a^(1/2)`` is not differentiable at 0); what the stochastic LQR reads of
        it, ``sum_k C_k' P C_k``, depends on ``a`` alone. A discounted fit: the base class's linearisation."""
        if not self.noise_free_origin:
            return super().noise_linearization()
        n = self.n
        x0 = torch.zeros(n, dtype=torch.float64)
        # a_ab(x) ~ sum_ij S[a, b, i, j] x_i x_j near 0: S = half the Hessian of each entry
        H = torch.autograd.functional.jacobian(
            lambda z: torch.autograd.functional.jacobian(lambda w: self._a(w[None])[0], z, create_graph=True), x0)
        S = 0.5 * H.detach()
        M = S.permute(0, 2, 1, 3).reshape(n * n, n * n)  # rows (a, i), columns (b, j)
        ev, vec = torch.linalg.eigh(0.5 * (M + M.T))
        keep = ev > 1e-12 * max(1.0, float(ev.abs().max()))
        if not bool(keep.any()):
            return torch.zeros(1, n, n, dtype=torch.float64)
        return (vec[:, keep] * ev[keep].sqrt()).T.reshape(-1, n, n)


def fit_rows(data: TransitionData, task: Any, scale: float) -> TransitionData:
    """The transitions whose state lies in ``scale`` times the task's box about its centre (the rows a fit uses,
    and where its fields are more than an extrapolation)."""
    mid, half = (t.to(data.x.device) for t in _fit_centre(task, scale))
    return data.subset(((data.x - mid).abs() <= half).all(dim=1))


def _fit_centre(task: Any, scale: float) -> tuple[Tensor, Tensor]:
    """The centre and the half-sides of ``scale`` times the task's box (the fit box of :func:`fit_rows`)."""
    box = torch.as_tensor(task.box, dtype=torch.float64)
    return box.mean(dim=1), 0.5 * scale * (box[:, 1] - box[:, 0])


def _chunks(data: TransitionData, size: int) -> Iterator[tuple[Tensor, Tensor, Tensor]]:
    for s in range(0, data.N, size):
        yield data.x[s:s + size], data.u[s:s + size], data.y[s:s + size]


def _solve(A: Tensor, B: Tensor, reg: float) -> Tensor:
    ridge = reg * float(A.diagonal().mean().clamp_min(1e-300))
    return torch.linalg.solve(A + ridge * torch.eye(A.shape[0], dtype=A.dtype), B)


def _drift_rows(phi0: _Features, phi: _Features, x: Tensor, u: Tensor) -> Tensor:
    """``[phi0(x), u_1 phi(x), ..., u_m phi(x)]``: the regressors of the drift ``f`` and the input fields."""
    p = phi(x)
    return torch.cat([phi0(x)] + [u[:, j:j + 1] * p for j in range(u.shape[1])], dim=1)


def fit_sde(data: TransitionData, task: Any, options: SDEFitOptions | None = None) -> FittedSDE:
    """The :class:`FittedSDE` of the transitions ``data`` (``x``, ``u``, ``y``, ``dt``) for ``task`` (module
    docstring). Raises ValidationError when fewer than :data:`SDE_FIT_ROWS_PER_UNKNOWN` transitions per unknown
    start in the fit box (the message gives both counts), or when ``u``'s columns differ from ``task.m``."""
    opts = SDEFitOptions() if options is None else options
    if not isinstance(data, TransitionData):
        raise ValidationError(f"data must be a TransitionData, got {type(data).__name__}")
    n, m = int(task.n), int(task.m)
    if data.n != n or data.m != m:
        raise ValidationError(f"the log has n = {data.n}, m = {data.m}; the task has n = {n}, m = {m}")
    rows = fit_rows(data, task, opts.scale)
    noise_free = bool(task.noise_vanishes_at_origin())
    box = torch.as_tensor(task.box, dtype=torch.float64)
    phi = _Features(n, 0, opts.degree, box, opts.rbf_per_dim)
    phi0 = _Features(n, int(noise_free), opts.degree, box, opts.rbf_per_dim)
    unknowns = phi0.K + m * phi.K
    need = SDE_FIT_ROWS_PER_UNKNOWN * unknowns
    if rows.N < need:
        raise ValidationError(f"fit_sde: {rows.N} transitions start in {opts.scale} x the task's box, {need} are "
                              f"needed for monomials of degree {opts.degree} (n = {n}, m = {m}): log more of the "
                              "box, or lower sde.degree")
    dt = float(rows.dt)
    A = torch.zeros(unknowns, unknowns, dtype=torch.float64)
    B = torch.zeros(unknowns, n, dtype=torch.float64)
    for x, u, y in _chunks(rows, opts.chunk_size):
        Z = _drift_rows(phi0, phi, x, u)
        A += Z.T @ Z
        B += Z.T @ ((y - x) / dt)
    coef = _solve(A, B, opts.reg)
    upper = torch.triu_indices(n, n)
    A2 = torch.zeros(phi0.K, phi0.K, dtype=torch.float64)
    B2 = torch.zeros(phi0.K, upper.shape[1], dtype=torch.float64)
    sq_res, sq_inc = 0.0, 0.0
    for x, u, y in _chunks(rows, opts.chunk_size):
        res = y - x - _drift_rows(phi0, phi, x, u) @ coef * dt
        p = phi0(x)
        A2 += p.T @ p
        B2 += p.T @ (res[:, upper[0]] * res[:, upper[1]] / dt)
        sq_res, sq_inc = sq_res + float(res.square().sum()), sq_inc + float((y - x).square().sum())
    meta = {"degree": opts.degree, "rbf_per_dim": opts.rbf_per_dim, "scale": opts.scale, "N_fit": rows.N,
            "N": data.N, "dt": dt,
            "noise_free_origin": noise_free, "drift_unknowns": unknowns * n,
            "residual_share": sq_res / max(sq_inc, 1e-300)}
    input_coef = coef[phi0.K:].reshape(m, phi.K, n)
    return FittedSDE(task, opts.degree, coef[:phi0.K], input_coef, _solve(A2, B2, opts.reg), noise_free, meta,
                     opts.rbf_per_dim)


def _rms(v: Tensor) -> float:
    """The root mean square of the rows' Euclidean norms (a floor keeps it positive)."""
    return float(v.square().sum(1).mean().sqrt().clamp_min(1e-300))


def _cells(x: Tensor, box: Tensor, per_dim: int) -> Tensor:
    """The index of each row's cell in a ``per_dim``-per-dimension grid of ``box`` (rows outside: the edge cells)."""
    idx = ((x - box[:, 0]) / (box[:, 1] - box[:, 0]) * per_dim).long().clamp(0, per_dim - 1)
    cell = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
    for d in range(x.shape[1]):
        cell = cell * per_dim + idx[:, d]
    return cell


def lack_of_fit(model: FittedSDE, data: TransitionData) -> dict[str, Any]:
    """How far the fitted drift misses the local one-step means of ``data`` (e.g. held-out transitions).

    The rows in the model's fit box are binned on a grid of it (about 400 rows per cell, at most 40 cells per
    dimension); per cell the mean of the residual ``r = (y - x) / dt - (f(x) + g(x) u)``, and of ``r u_j / rms(u_j)``
    (the input fields' misfit, which cancels out of the plain mean under inputs of either sign), and its standard
    error. With ``MS`` the row-weighted mean square over the cells, ``share = sqrt(max(0, MS(means) - MS(errors))) /
    rms(f + g u)``: the fields' bias as a share of the drift, about 0 up to noise when they hold the data (the
    expected mean square of a cell's mean is its bias squared plus its error squared), each weighting against the size
    of the field it tests (``f``; ``g_j u_j``). The excess's own noise is not small (about ``noise^2 sqrt(2 / cells)``),
    so ``z`` is the excess over its standard error: a bias is told from noise only where ``z`` is large. Returns
    ``share`` and ``z`` (of the weighting with the largest share), ``by``, ``z_by`` (each weighting's), ``noise``
    (``sqrt MS(errors)`` on the same scale), ``cells`` and ``rows``; ``share`` None when too few rows lie in the fit
    box."""
    scale = float(model.meta.get("scale", 1.0))
    rows = fit_rows(data, model._task, scale)
    n = model.n
    per_dim = min(40, int((rows.N / _ROWS_PER_CELL) ** (1.0 / n)))
    if per_dim < 2:
        return {"share": None, "rows": rows.N, "cells": 0}
    mid, half = _fit_centre(model._task, scale)
    cell = _cells(rows.x, torch.stack([mid - half, mid + half], dim=1), per_dim)
    C = per_dim ** n
    with torch.no_grad():  # the fields once: the residual and the weightings' scales both need them
        f, g = model.f(rows.x), model.g(rows.x)
        r = (rows.y - rows.x) / rows.dt - (f + torch.bmm(g, rows.u.unsqueeze(-1)).squeeze(-1))
    count = torch.bincount(cell, minlength=C).to(torch.float64)
    used = count >= 10
    # each weighting against the size of the field it tests: f for the plain mean, g_j u_j for the j-th input's
    weights = {"plain": (torch.ones_like(rows.u[:, :1]), _rms(f))}
    for j in range(model.m):
        uj = rows.u[:, j:j + 1]
        u_rms = float(uj.square().mean().sqrt().clamp_min(1e-300))
        weights[f"input{j}"] = (uj / u_rms, _rms(g[:, :, j]) * u_rms)
    by, z_by, noise = {}, {}, 0.0
    c = count[used, None]
    share_of = c / c.sum()
    for name, (w, size) in weights.items():
        s1 = torch.zeros(C, n, dtype=torch.float64).index_add_(0, cell, r * w)[used]
        s2 = torch.zeros(C, n, dtype=torch.float64).index_add_(0, cell, (r * w) ** 2)[used]
        mean, err2 = s1 / c, (s2 / c - (s1 / c) ** 2) / (c - 1.0)
        excess = float((share_of * (mean**2 - err2)).sum())
        # without bias each squared mean has the variance 2 err^4: the excess's standard error
        z_by[name] = excess / max(float((2.0 * (share_of**2 * err2**2).sum()).sqrt()), 1e-300)
        by[name] = math.sqrt(max(0.0, excess)) / size
        noise = max(noise, math.sqrt(float((share_of * err2).sum())) / size)
    worst = max(by, key=lambda k: by[k])
    return {"share": by[worst], "z": z_by[worst], "by": by, "z_by": z_by, "noise": noise,
            "cells": int(used.sum()), "rows": rows.N}
