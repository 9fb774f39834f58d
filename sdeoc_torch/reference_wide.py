"""A reference solver for any diffusion: the grid HJB with a monotone wide-stencil (semi-Lagrangian) diffusion.

Kushner's scheme (:mod:`sdeoc_torch.reference`) is monotone only for a diagonally dominant diffusion
(``a_dd / h_d^2 >= sum_e |a_de| / (h_d h_e)``); a strong cross term (double_well_discounted's ``a_12 = 0.5 x1``
against ``a_22 = 0.25``) has no such grid. This module keeps the same continuous-time Markov chain, the same
upwind drift and the same exact policy improvement, and replaces only the diffusion part by the wide stencil of
Camilli-Falcone / Debrabant-Jakobsen. With ``s_k`` the columns of ``sigma * noise(x)`` (``a = sum_k s_k s_k'``)
and a stencil length ``rho``,

    1/2 tr(a hess V)(x) ~ sum_k |s_k|^2 / (2 rho^2) [ I V(x + rho e_k) + I V(x - rho e_k) - 2 V(x) ],
    e_k = s_k / |s_k|,

where ``I V`` is the multilinear interpolant of the node values (the feet ``x +- rho e_k`` clamped to the grid
box, like the reflecting boundary of the Kushner chain). The interpolation weights are non-negative, so each foot
is a set of jump rates ``|s_k|^2 w_c / (2 rho^2) >= 0`` to the ``2^n`` corners of its cell: the chain is monotone
for *every* diffusion and grid, ``lambda I - L^u`` is an M-matrix, and the discrete HJB converges to the viscosity
solution (Barles-Souganidis). The stencil is exact for quadratic ``V`` up to the interpolation error
``O(h^2 / rho^2)`` and has the truncation error ``O(rho^2 |d^4 V|)``: ``rho ~ sqrt(h)`` balances the two, so the
diffusion part is first order in ``h`` like the upwind drift. The default is ``rho = sqrt(h)`` in state units
(``h`` the largest spacing; the choice "time step = h" of Debrabant and Jakobsen, made for states of order 1):
pass ``stencil`` for a problem on another scale. A wider stencil smooths the value over ``rho``, which is what
errs near a sharp feature of V (an unstable equilibrium between two wells); the benchmark reports how the
reference moves with ``rho`` as well as with ``h``.

The control enters the drift only, and the drift is upwinded on the axis neighbours as in the Kushner chain: the
minimisation over u in policy iteration is the same exact piecewise-quadratic one (no control grid), and the
solution is an :class:`~sdeoc_torch.reference.HJBSolution` (``scheme`` ``"wide_stencil"``) that the judge uses
like the Kushner reference. Grids of 1 to 3 dimensions (each foot has ``2^n`` corners).

:func:`solve_reference` picks the scheme: Kushner's where it is monotone on the grid asked for, this one where
the diffusion's cross terms refuse it (``scheme="auto"``, what :mod:`sdeoc_torch.evaluation` uses), or the one
named.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from torch import Tensor

from ._validation import check_int, check_positive
from .errors import DivergenceError, ValidationError
from .reference import (
    CrossDiffusionError,
    HJBSolution,
    _Chain,
    _checked_setup,
    _solve_chain,
    solve_hjb_grid,
)

__all__ = ["WideHJBSolution", "solve_hjb_wide", "solve_reference", "default_stencil", "SCHEMES", "MAX_WIDE_DIM"]

#: the schemes :func:`solve_reference` knows
SCHEMES = ("auto", "kushner", "wide")

#: the largest state dimension of the wide-stencil solver (each foot has ``2^n`` corners)
MAX_WIDE_DIM = 3


@dataclass
class WideHJBSolution(HJBSolution):
    """An :class:`~sdeoc_torch.reference.HJBSolution` of the wide-stencil scheme; ``stencil`` is its ``rho``
    (also in :meth:`summary`)."""

    stencil: float = 0.0
    scheme: ClassVar[str] = "wide_stencil"

    def summary(self) -> dict[str, Any]:
        """JSON-friendly description of the solve (no arrays), with the stencil length."""
        return {**super().summary(), "stencil": self.stencil}


def _corners(y: np.ndarray, axes: Sequence[np.ndarray], shape: tuple[int, ...]
             ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Multilinear interpolation at the points ``y`` ``(N, n)`` (clamped to the grid box): per cell corner, the
    flat node index ``(N,)`` and the weight ``(N,)`` (non-negative, summing to 1 over the corners)."""
    n = y.shape[1]
    lo = np.array([ax[0] for ax in axes])
    h = np.array([ax[1] - ax[0] for ax in axes])
    sizes = np.asarray(shape)
    s = np.clip((y - lo) / h, 0.0, sizes - 1.0)
    i0 = np.minimum(np.floor(s).astype(np.int64), np.maximum(sizes - 2, 0))
    w = s - i0
    out = []
    for corner in itertools.product((0, 1), repeat=n):
        c = np.asarray(corner)
        idx = np.minimum(i0 + c, sizes - 1)
        weight = np.prod(np.where(c.astype(bool), w, 1.0 - w), axis=1)
        out.append((np.ravel_multi_index(tuple(idx.T), shape), weight))
    return out


def default_stencil(axes: Sequence[np.ndarray]) -> float:
    """The default stencil length ``rho = sqrt(h)`` (state units), ``h`` the largest spacing of the grid whose node
    coordinates per dimension are ``axes``."""
    return math.sqrt(max(float(ax[1] - ax[0]) for ax in axes))


class _WideChain(_Chain):
    """The Markov chain of :class:`~sdeoc_torch.reference._Chain` with the wide-stencil diffusion rates."""

    def __init__(self, system: Any, nums: Sequence[int], box: Tensor, max_nodes: int,
                 stencil: float | None) -> None:
        self.stencil_arg = stencil
        self.stencil = 0.0
        self._ilu: Any = None  # the preconditioner of the last policy evaluation, reused while it does
        self._last: np.ndarray | None = None  # the last value, GMRES's starting point
        super().__init__(system, nums, box, max_nodes)

    def _diffusion_rates(self, S: np.ndarray, flat: Callable[[Sequence[int]], np.ndarray]
                         ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Rates ``|s_k|^2 w_c / (2 rho^2)`` to the corners ``c`` of the feet ``x +- rho s_k / |s_k|``."""
        rho = default_stencil(self.axes) if self.stencil_arg is None else self.stencil_arg
        self.stencil = rho
        targets: list[np.ndarray] = []
        rates: list[np.ndarray] = []
        for k in range(S.shape[2]):
            s = S[:, :, k]
            norm2 = np.sum(s * s, axis=1)
            if not np.any(norm2 > 0):
                continue
            unit = s / np.sqrt(np.where(norm2 > 0, norm2, 1.0))[:, None]
            for sign in (1.0, -1.0):
                for idx, weight in _corners(self.X + sign * rho * unit, self.axes, self.shape):
                    targets.append(idx)
                    rates.append(norm2 * weight / (2.0 * rho * rho))
        return targets, rates

    def evaluate(self, U: np.ndarray, lam: float) -> np.ndarray:
        """Solve ``(lam I - L^u) V = q + r|u|^2`` (``V(0) = 0`` when the origin is absorbing) by GMRES with an
        incomplete-LU preconditioner kept from the last policy while it still converges: the wide stencil fills a
        direct factorisation far more than Kushner's nearest-neighbour one."""
        off, out = self.generator(U, absorbing=self.absorbing)
        diag = lam + out
        rhs = self.Qc + self.r * np.sum(U**2, axis=1)
        if self.absorbing:
            diag[self.origin] = 1.0
            rhs[self.origin] = 0.0
        M = (sp.diags(diag) - off).tocsr()
        V, info = self._gmres(M, rhs)
        if info != 0:  # the preconditioner of an older policy no longer does: refactor for this one
            self._ilu = None
            V, info = self._gmres(M, rhs)
        if info != 0 or not np.isfinite(V).all() or V.min() < -1e-8 * max(1.0, float(np.abs(V).max())):
            raise DivergenceError(
                f"policy evaluation at discount {lam:g} did not converge or gave a negative value: the policy does "
                "not reach the origin from every node, or the problem needs a larger discount"
            )
        self._last = V
        return V

    def _gmres(self, M: sp.csr_matrix, rhs: np.ndarray) -> tuple[np.ndarray, int]:
        if self._ilu is None:
            try:
                self._ilu = spla.spilu(M.tocsc(), drop_tol=1e-3, fill_factor=10)
            except RuntimeError:  # an exactly singular factor: leave it to GMRES to fail
                return np.full(self.N, np.nan), 1
        pre = spla.LinearOperator(M.shape, self._ilu.solve)
        x0 = self._last if self._last is not None and self._last.shape == rhs.shape else None
        V, info = spla.gmres(M, rhs, x0=x0, M=pre, rtol=1e-12, atol=0.0, restart=60, maxiter=5)
        return np.asarray(V, dtype=np.float64), int(info)


def solve_hjb_wide(
    system: Any,
    num: int | Sequence[int] = 201,
    box: Tensor | Sequence | None = None,
    margin: float = 1.0,
    u_bounds: tuple[Any, Any] | None = None,
    discount: float | None = None,
    continuation: Sequence[float] = (1.0, 0.1, 0.01, 0.001),
    max_iter: int = 200,
    tol: float = 1e-9,
    initial_policy: Callable[[Tensor], Tensor] | None = None,
    max_nodes: int = 2_000_000,
    stencil: float | None = None,
) -> WideHJBSolution:
    """Solve the stationary HJB equation of ``system`` by policy iteration on a grid with the monotone
    wide-stencil diffusion (module docstring): any diffusion, 1 to 3 dimensions.

    Args:
        system, num, box, margin, u_bounds, discount, continuation, max_iter, tol, initial_policy, max_nodes: as
            :func:`~sdeoc_torch.reference.solve_hjb_grid` (the same grid, reflecting box, origin rule, upwind
            drift and policy iteration).
        stencil: the stencil length ``rho > 0`` (state units); default ``sqrt(h)`` (:func:`default_stencil`).

    Returns:
        :class:`WideHJBSolution` (an :class:`~sdeoc_torch.reference.HJBSolution`).

    Raises:
        ValidationError: bad arguments, the origin outside the box, or ``system.n`` above :data:`MAX_WIDE_DIM`.
        DivergenceError: as :func:`~sdeoc_torch.reference.solve_hjb_grid`.
    """
    t_start = time.perf_counter()
    n = check_int(getattr(system, "n", 0), "system.n")
    if n > MAX_WIDE_DIM:
        raise ValidationError(f"system.n = {n}: the wide-stencil reference solves 1 to {MAX_WIDE_DIM} dimensions")
    rho = None if stencil is None else check_positive(stencil, "stencil")
    nums, b, stages, bounds = _checked_setup(system, num, box, margin, u_bounds, discount, continuation)
    chain = _WideChain(system, nums, b, check_int(max_nodes, "max_nodes"), rho)
    sol = _solve_chain(system, chain, stages, (check_int(max_iter, "max_iter"), check_positive(tol, "tol")),
                       bounds, initial_policy, t_start)
    return WideHJBSolution(**{f.name: getattr(sol, f.name) for f in fields(sol) if f.init and f.name[0] != "_"},
                           stencil=chain.stencil)


def solve_reference(system: Any, num: int | Sequence[int] | None = None, scheme: str = "auto") -> HJBSolution:
    """The grid reference of ``system`` with the other settings at their defaults.

    Args:
        system: a control-affine SDE.
        num: nodes per dimension; default 4001 in 1-D and 201 per dimension otherwise.
        scheme: ``"kushner"`` (:func:`~sdeoc_torch.reference.solve_hjb_grid`), ``"wide"``
            (:func:`solve_hjb_wide`) or ``"auto"``: Kushner's, unless the diffusion's cross terms are too strong
            for it on this grid (:class:`~sdeoc_torch.reference.CrossDiffusionError`); then the wide stencil.

    Raises:
        ValidationError: an unknown ``scheme``; with ``"kushner"``, a diffusion it cannot represent (the message
            names ``"wide"``).
    """
    if scheme not in SCHEMES:
        raise ValidationError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    if num is None:
        num = 4001 if int(system.n) == 1 else 201
    if scheme == "wide":
        return solve_hjb_wide(system, num=num)
    try:
        return solve_hjb_grid(system, num=num)
    except CrossDiffusionError as err:
        if scheme == "kushner":
            raise CrossDiffusionError(f"{err}; scheme='wide' (or 'auto') solves it") from None
    return solve_hjb_wide(system, num=num)
