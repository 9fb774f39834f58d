"""The variants of the P-F density program as registries, name -> builder, chosen by the names in
:class:`~sdeoc_torch.options.ProgramOptions`:

* :data:`GENERATOR_CONSTRAINTS` ("equality", "inequality"): ``-(M0 v + sum_j Mg_j w_j) = h`` or ``>= h``, and the
  residual of a returned point;
* :data:`CONTROL_COSTS` ("perspective", "kappa", "none"): the control term of the objective;
* :data:`CONTROL_COST_BACKENDS` ("quad_over_lin", "soc"): two compilations of the same perspective cost;
* :data:`POSITIVITY` ("coefficients", "collocation"): where ``rho >= 0`` is imposed;
* :data:`INPUT_BOUNDS` ("coefficients", "collocation"): where ``|u_j| <= M_j`` is imposed.

:func:`check_variants` is the one contract check: every name a program uses has a builder here. A builder takes
the :class:`ProgramParts` and returns a :class:`Term` (cost, constraints, auxiliary variables) or constraints.

The perspective cost ``sum_c omega_c ||a_c||^2 / b_c`` is built either from ``cvxpy.quad_over_lin`` atoms (one
per point) or as the identical vectorised second-order-cone epigraph ``||(2 a_c, t_c - b_c)|| <= t_c + b_c``;
cvxpy compiles the former much more slowly on large grids (measured: benchmarks/PF_CONTROL.md), so "auto" uses
quad_over_lin up to :data:`AUTO_QUAD_OVER_LIN_POINTS` points and the SOC form above.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import cvxpy as cp
import numpy as np
import torch
from torch import Tensor

from ..bases import GaussianRBF
from ..errors import ValidationError
from ..options import ProgramOptions

__all__ = [
    "AUTO_QUAD_OVER_LIN_POINTS",
    "CONTROL_COSTS",
    "CONTROL_COST_BACKENDS",
    "GENERATOR_CONSTRAINTS",
    "INPUT_BOUNDS",
    "POSITIVITY",
    "GeneratorConstraint",
    "ProgramParts",
    "Term",
    "check_variants",
    "control_cost",
    "forbidden_constraints",
    "input_bound_constraints",
    "variant",
]

#: "auto" compiles the perspective cost with quad_over_lin atoms up to this many collocation points
AUTO_QUAD_OVER_LIN_POINTS = 256


@dataclass(frozen=True)
class ProgramParts:
    """The cvxpy pieces every variant is written in.

    Attributes:
        v: ``(K',)`` density coefficients; ws: one ``(K',)`` variable per input channel; r: the control weight.
        psi: ``(C_S, K')`` collocation matrix on the points outside ``B_delta``; omega: their weights.
        rho, rho_bar: ``Psi(x_c)'v`` and ``[Psi(x_c)'w_j]`` on all collocation points.
        basis: the kept basis. program: the options.
    """

    v: cp.Variable
    ws: list[cp.Variable]
    r: cp.Parameter
    psi: np.ndarray
    omega: np.ndarray
    rho: Any
    rho_bar: list[Any]
    basis: GaussianRBF
    program: ProgramOptions


@dataclass
class Term:
    """A term of the objective with the constraints and auxiliary variables it needs."""

    cost: Any
    constraints: list[Any] = field(default_factory=list)
    variables: dict[str, cp.Variable] = field(default_factory=dict)


@dataclass(frozen=True)
class GeneratorConstraint:
    """The generator constraint: ``build(g, h)`` with ``g = -(M0 v + Mg W)``; ``residual(g, h)`` the worst
    violation of a returned point (unscaled)."""

    build: Callable[[Any, Any], Any]
    residual: Callable[[Tensor, Tensor], float]


GENERATOR_CONSTRAINTS: dict[str, GeneratorConstraint] = {
    "equality": GeneratorConstraint(lambda g, h: g == h, lambda g, h: float((g - h).abs().max())),
    "inequality": GeneratorConstraint(lambda g, h: g >= h, lambda g, h: float((h - g).clamp(min=0).max())),
}

#: positivity mode -> whether v itself is declared >= 0 (else ``rho >= 0`` holds on the collocation points only)
POSITIVITY: dict[str, bool] = {"coefficients": True, "collocation": False}


def variant(table: Mapping[str, Any], name: str, what: str) -> Any:
    """``table[name]``, or a ValidationError naming the registered variants."""
    if name not in table:
        raise ValidationError(f"program.{what} must be one of {tuple(table)}, got {name!r}")
    return table[name]


# ---------------------------------------------------------------------------------------------- perspective
def _perspective_quad_over_lin(a: list[Any], b: Any, sw: np.ndarray, r: cp.Parameter) -> Term:
    m = len(a)
    terms = []
    for c in range(b.shape[0]):
        num = cp.hstack([sw[c] * a[j][c] for j in range(m)]) if m > 1 else sw[c] * a[0][c]
        terms.append(cp.quad_over_lin(num, b[c]))
    return Term(r * cp.sum(cp.hstack(terms)))


def _perspective_soc(a: list[Any], b: Any, sw: np.ndarray, r: cp.Parameter) -> Term:
    t = cp.Variable(b.shape[0], name="t")
    # omega_c |a_c|^2 / b_c <= t_c  <=>  |(2 sqrt(omega_c) a_c, t_c - b_c)| <= t_c + b_c
    stacked = cp.vstack([2 * cp.multiply(sw, a[j]) for j in range(len(a))] + [t - b])
    return Term(r * cp.sum(t), [cp.SOC(t + b, stacked, axis=0)], {"t": t})


#: backend -> builder of ``r sum_c omega_c |a_c|^2 / b_c`` from ``a = [Psi w_j]``, ``b = Psi v``, ``sqrt(omega)``
CONTROL_COST_BACKENDS: dict[str, Callable[[list[Any], Any, np.ndarray, cp.Parameter], Term]] = {
    "quad_over_lin": _perspective_quad_over_lin,
    "soc": _perspective_soc,
}


# ---------------------------------------------------------------------------------------------- control costs
def _perspective_cost(p: ProgramParts) -> Term:
    """``r sum_c omega_c |Psi(x_c)'W|^2 / Psi(x_c)'v`` on the collocation points outside ``B_delta``: the faithful
    discretisation of ``r int |rho_bar|^2 / rho``."""
    a = [p.psi @ w for w in p.ws]
    b = p.psi @ p.v
    backend = p.program.perspective_backend
    if backend == "auto":
        backend = "quad_over_lin" if p.psi.shape[0] <= AUTO_QUAD_OVER_LIN_POINTS else "soc"
    return variant(CONTROL_COST_BACKENDS, backend, "perspective_backend")(a, b, np.sqrt(p.omega), p.r)


def _kappa_cost(p: ProgramParts) -> Term:
    """The paper's kappa relaxation with kappa tied to its lower limit: ``r sum_j w_j'D w_j / (s 1'v)``
    (``D = int_S Psi Psi'``, ``s = max_k sup psi_k``); a lower bound of the perspective cost for v >= 0."""
    Dm = p.basis.gram().detach().cpu().to(torch.float64)
    Kk = Dm.shape[0]
    L = torch.linalg.cholesky(0.5 * (Dm + Dm.T) + 1e-12 * float(Dm.diagonal().max()) * torch.eye(Kk))
    Lt = L.T.numpy()
    s = float(p.basis.sup_norm().max())
    stacked = cp.hstack([Lt @ w for w in p.ws])
    return Term(p.r * cp.quad_over_lin(stacked, s * cp.sum(p.v)))


def _effort_cost(p: ProgramParts) -> Term:
    """Feasibility: ``effort * |W|_1`` only keeps the objective bounded (least control coefficients)."""
    return Term(p.program.effort * sum(cp.norm1(w) for w in p.ws))


#: control_cost -> builder of the control term
CONTROL_COSTS: dict[str, Callable[[ProgramParts], Term]] = {
    "perspective": _perspective_cost,
    "kappa": _kappa_cost,
    "none": _effort_cost,
}


def control_cost(p: ProgramParts) -> Term:
    """The control term of ``p.program.control_cost``."""
    return variant(CONTROL_COSTS, p.program.control_cost, "control_cost")(p)


# ---------------------------------------------------------------------------------------------- constraints
def _bound_on_coefficients(p: ProgramParts, j: int, M: float) -> list[Any]:
    # |w_jk| <= M v_k makes u_j a convex combination of ratios in [-M, M]: the bound holds everywhere
    return [p.ws[j] <= M * p.v, p.ws[j] >= -M * p.v]


def _bound_on_points(p: ProgramParts, j: int, M: float) -> list[Any]:
    return [p.rho_bar[j] <= M * p.rho, p.rho_bar[j] >= -M * p.rho]


#: input_bound_mode -> the constraints of ``|u_j| <= M_j`` for channel j
INPUT_BOUNDS: dict[str, Callable[[ProgramParts, int, float], list[Any]]] = {
    "coefficients": _bound_on_coefficients,
    "collocation": _bound_on_points,
}


def input_bound_constraints(p: ProgramParts, bound: Tensor | None) -> list[Any]:
    """``|u_j| <= bound_j`` for every channel (none without a bound)."""
    if bound is None:
        return []
    build = variant(INPUT_BOUNDS, p.program.input_bound_mode, "input_bound_mode")
    out: list[Any] = []
    for j in range(len(p.ws)):
        out += build(p, j, float(bound[j]))
    return out


def forbidden_constraints(p: ProgramParts, c_forbidden: Tensor, mask: Tensor, psi_all: np.ndarray,
                          tol: float) -> list[Any]:
    """``int_F rho <= tol``, and ``rho(x_c) <= tol`` on the collocation points in F when v may be negative."""
    c_forb = c_forbidden.numpy().copy()
    c_forb[c_forb < 1e-14 * max(c_forb.max(), 1e-300)] = 0.0  # below rounding: keep the constraint sparse
    out = [c_forb @ p.v <= tol]
    fm = mask.numpy()
    if not POSITIVITY[p.program.positivity] and fm.any():
        out.append(psi_all[fm] @ p.v <= tol)
    return out


def check_variants(program: ProgramOptions) -> None:
    """Every variant ``program`` names has a builder here (ValidationError otherwise)."""
    if not isinstance(program, ProgramOptions):
        raise ValidationError(f"program must be a ProgramOptions, got {type(program).__name__}")
    variant(GENERATOR_CONSTRAINTS, program.constraint, "constraint")
    variant(CONTROL_COSTS, program.control_cost, "control_cost")
    if program.perspective_backend != "auto":
        variant(CONTROL_COST_BACKENDS, program.perspective_backend, "perspective_backend")
    variant(POSITIVITY, program.positivity, "positivity")
    variant(INPUT_BOUNDS, program.input_bound_mode, "input_bound_mode")
