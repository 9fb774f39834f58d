"""The P-F convex optimal control program in the density variables (the paper's Theorem 1, Section V.C).

Finite-dimensional program (single input shown; one ``w_j`` per input channel in general)::

    minimise    d'v + r * sum_c omega_c |Psi(x_c)'W|^2 / Psi(x_c)'v              (perspective, default)
    subject to  -(M0 v + sum_j Mg_j w_j) = h        (or >= h: the relaxation)
                v >= 0                               (or Psi(x_c)'v >= 0 on the collocation points)
                -M_j Psi'v <= Psi'w_j <= M_j Psi'v   (optional input bound |u_j| <= M_j, linear)
                int_F Psi'v <= eps                   (optional state constraint, forbidden set F)

With a discounted cost (the system's ``discount`` gamma > 0) the occupation density is ``int e^{-gamma t} p_t dt``
and the constraint reads ``-(M0 v + sum_j Mg_j w_j) + gamma v = h``: a finite cost even where the noise does not
vanish at the origin.

with ``rho = Psi'v`` the occupation density, ``rho_bar_j = Psi'w_j = u_j rho``, ``d = int q Psi``, the source
``h0 = Psi'h`` (coefficients ``h``, :attr:`DensityOCP.source`; ``m`` is the number of inputs), and the controller
``u(x) = Psi(x)'W / Psi(x)'v`` (:class:`DensityController`). The options are a
:class:`~sdeoc_torch.options.ProgramOptions` (the program) and a :class:`~sdeoc_torch.options.SolverOptions` (how it
is solved); the variants are the registries of :mod:`sdeoc_torch.control.program_terms`, the data are built by
:mod:`sdeoc_torch.control.density_data`.

Corrections to the paper:

* paper correction 4 (docs/THEORY.md#correction-4): the control generator is ``Mg = M1 - M0`` (per unit step), not
  ``M1``.
* paper correction 5 (docs/THEORY.md#correction-5): the printed kappa relaxation ``w'Dw / kappa`` with
  ``s 1'v <= kappa`` (kappa free above) is unbounded: kappa -> inf removes the control cost. Repaired
  (``control_cost="kappa"``) by tying kappa to its lower limit, ``kappa = s 1'v`` (``s = max_k sup psi_k``), giving
  ``sum_j w_j' D w_j / (s 1'v)`` with ``D = int_S Psi Psi'``: a jointly convex ``quad_over_lin``, bounded below.
  Since ``rho <= s 1'v`` pointwise for v >= 0, it is a *lower* bound of the true control cost ``int rho_bar^2 / rho``
  (it under-penalises control where rho is small); the perspective cost (default) is the faithful discretisation.
* paper correction 6 (docs/THEORY.md#correction-6): the input bound is linear, ``-M rho <= rho_bar <= M rho`` (not
  ``rho_bar^2 <= M rho``).
* paper correction 7 (docs/THEORY.md#correction-7): an exactly mass-conserving generator makes the equality with
  ``1'h > 0`` infeasible; the basis functions centred in ``B_delta`` are removed (the reduced matrices leak mass
  into the origin only).

Choices (stated): positivity ``v >= 0`` by default (then ``rho >= 0`` everywhere, so the controller's denominator
never changes sign between collocation points); ``h0 = Psi'1`` on the kept centres, as in the benchmark problems
(docs/BENCHMARKS.md); the perspective cost is summed over a uniform collocation grid outside ``B_delta``
(cell-volume weights); the input bound is imposed on the coefficients by default (``|w_jk| <= M_j v_k`` implies
``|u_j| <= M_j`` *everywhere*, since u is then a convex combination of the ratios ``w_jk / v_k``) or on the
collocation points.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cvxpy as cp
import numpy as np
import torch
from torch import Tensor, nn

from .._validation import as_states, check_positive
from ..bases import centre_spacing
from ..diagnostics import config_key
from ..errors import InfeasibleProblemError, SolverError, SolverInaccurateWarning, ValidationError
from ..options import ProgramOptions, SolverOptions
from ..progress import note as progress_note
from ..systems import discount_of
from ..unchecked import CheckedModule
from .checked import basis_features
from .density_data import (
    ForbiddenSpec,
    SourceSpec,
    collocation_grid,
    collocation_matrix,
    forbidden_set,
    input_bound_per_channel,
    removal_mask,
    source_coefficients,
    source_outside,
    state_cost_coefficients,
    unpack_generators,
)
from .grid_rbf import grid_contract, module_grid, register_grid
from .program_terms import (
    GENERATOR_CONSTRAINTS,
    POSITIVITY,
    ProgramParts,
    check_variants,
    control_cost,
    forbidden_constraints,
    input_bound_constraints,
)

__all__ = [
    "STABILIZATION_PROGRAM",
    "DensityController",
    "DensityOCP",
    "DensityOCPSolution",
    "stabilization_program",
]

#: what a failed or inaccurate solve can change (the options' config keys)
_SOLVER_HINT = (f"another solver ({config_key('solver.name')}, {config_key('solver.fallbacks')}: e.g. CLARABEL, "
                f"SCS), its tolerances ({config_key('solver.options')}), or {config_key('program.constraint')}: "
                "inequality")

#: the default program of :func:`stabilization_program` (derive others with ``dataclasses.replace``)
STABILIZATION_PROGRAM = ProgramOptions(constraint="inequality", control_cost="none", effort=1.0)


class DensityController(CheckedModule):
    """``u(x) = Psi(x)'W / Psi(x)'v`` with the density ``rho(x) = Psi(x)'v``.

    Args:
        basis: the (reduced) basis ``(B, n) -> (B, K)``.
        v: ``(K,)`` density coefficients. W: ``(K, m)`` coefficients of ``rho_bar``.
        min_density: where ``rho(x) <= min_density`` (far outside the basis, where every bump underflows) the
            controller returns 0 instead of 0/0.

    forward: x ``(B, n)`` -> ``(B, m)``; :meth:`density`: ``(B,)``; :meth:`rho_bar`: ``(B, m)``. The input is
    checked (as the basis checks it); :meth:`unchecked` skips that. A Gaussian RBF basis on a tensor grid (possibly
    with centres removed, as the program removes those near the origin) is evaluated as products of 1-D factors
    (:mod:`sdeoc_torch.control.grid_rbf`: ``n_1 + ... + n_n`` exponentials per state instead of ``K``); its centres
    and widths are then taken as fixed (change them in place and build a new controller).
    """

    v: Tensor
    W: Tensor

    def __init__(self, basis: nn.Module, v: Tensor, W: Tensor, min_density: float = 1e-300) -> None:
        super().__init__()
        K = int(getattr(basis, "K", -1))
        v_ = torch.as_tensor(v, dtype=torch.float64).reshape(-1)
        W_ = torch.as_tensor(W, dtype=torch.float64)
        if W_.dim() == 1:
            W_ = W_.reshape(-1, 1)
        if v_.shape != (K,) or W_.dim() != 2 or W_.shape[0] != K:
            raise ValidationError(f"v must be ({K},) and W ({K}, m) for a basis of K = {K}, got "
                                  f"{tuple(v_.shape)} and {tuple(W_.shape)}")
        if not (bool(torch.isfinite(v_).all()) and bool(torch.isfinite(W_).all())):
            raise ValidationError("v and W must be finite")
        self.basis = basis
        self.register_buffer("v", v_.clone())
        self.register_buffer("W", W_.clone())
        self.min_density = check_positive(min_density, "min_density")
        self._grid_sizes = register_grid(self, basis)

    def _times(self, x: Tensor, C: Tensor) -> Tensor:
        """``Psi(x)' C``, ``(B, n) -> (B, M)`` in x's dtype, for ``C`` ``(K, M)``."""
        if self._grid_sizes is None:
            psi = basis_features(self.basis, x, self.checks_inputs)
            return psi @ C.to(dtype=psi.dtype, device=psi.device)
        if self.checks_inputs:
            x = as_states(x, len(self._grid_sizes), "x")  # the checks basis(x) makes
        # the ignore: nn.Module.__getattr__ types the attribute Tensor | Module; register_grid found a GaussianRBF
        return grid_contract(self.basis, module_grid(self, self._grid_sizes), x, C)  # type: ignore[arg-type]

    def density(self, x: Tensor) -> Tensor:
        """``rho(x) = Psi(x)'v``: ``(B, n) -> (B,)``."""
        return self._times(x, self.v.unsqueeze(1))[:, 0]

    def rho_bar(self, x: Tensor) -> Tensor:
        """``rho_bar(x) = Psi(x)'W``: ``(B, n) -> (B, m)``."""
        return self._times(x, self.W)

    def control_and_density(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(u(x), rho(x))`` from one basis evaluation: ``(B, n) -> ((B, m), (B,))`` (blending needs both)."""
        both = self._times(x, torch.cat([self.v.unsqueeze(1), self.W], dim=1))
        rho, rb = both[:, 0], both[:, 1:]
        ok = rho > self.min_density
        # scalar branches instead of ones_like/zeros_like: the same values, two allocations fewer per call
        u = torch.where(ok.unsqueeze(-1), rb / torch.where(ok, rho, 1.0).unsqueeze(-1), 0.0).to(x.dtype)
        return u, rho.to(x.dtype)

    def forward(self, x: Tensor) -> Tensor:
        return self.control_and_density(x)[0]


@dataclass
class DensityOCPSolution:
    """Outcome of :meth:`DensityOCP.solve`.

    Attributes:
        v: ``(K',)`` density coefficients on the kept basis; W: ``(K', m)``.
        controller: :class:`DensityController` on the kept basis.
        objective: optimal value; state_cost ``d'v``; :attr:`control_cost` the rest (the discretised control term).
        status: cvxpy status; solver: the solver that produced it; attempts: ``[(solver, status or error), ...]``.
        residual: the worst violation of the generator constraint (``|-(M0 v + Mg W) - h|_inf`` for the equality)
            relative to ``|h|_inf + |M0 v|_inf + |Mg W|_inf``, or of any other constraint relative to its size.
        min_density: minimum of ``rho`` on the collocation points.
        solve_time: wall seconds.
    """

    v: Tensor
    W: Tensor
    controller: DensityController
    objective: float
    state_cost: float
    status: str
    solver: str
    attempts: list[tuple[str, str]]
    residual: float
    min_density: float
    solve_time: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def control_cost(self) -> float:
        """``objective - state_cost``: the (discretised) control term."""
        return self.objective - self.state_cost


def _options(value: Any, cls: type, name: str) -> Any:
    if value is None:
        return cls()
    if not isinstance(value, cls):
        raise ValidationError(f"{name} must be a {cls.__name__} (sdeoc_torch.options), got {type(value).__name__}")
    return value


class DensityOCP:
    """The P-F convex program built from generators, a basis and the problem data.

    Args:
        generators: :class:`~sdeoc_torch.operators.TransferGenerators`, :class:`GalerkinGenerators`, any object
            with ``M0 (K, K)`` and ``Mg (m, K, K)`` (``kind`` "pf", or "koopman": converted with
            ``Lambda^{-1} L' Lambda``), or a pair ``(M0, Mg)``. Alternatively pass ``M0=``, ``Mg=``.
        basis: the full basis (a :class:`~sdeoc_torch.bases.GaussianRBF`, K functions) the generators live on.
        system: optional; supplies ``r``, ``m`` and ``q`` (``q_matrix`` for the closed-form ``d = int q Psi``, else
            quadrature of ``system.q`` on the collocation grid).
        program: the :class:`~sdeoc_torch.options.ProgramOptions` (``B_delta``, constraint form, control cost,
            positivity, input bound, collocation, effort, ``h0_scale``); default ``ProgramOptions()``.
            ``program.collocation`` may also be an explicit ``(C, n)`` tensor of points (equal weights on their
            hull). The benchmark problems (docs/BENCHMARKS.md) use ``delta = 0.5``.
        solver: the :class:`~sdeoc_torch.options.SolverOptions` (primary solver, fallbacks, per-solver options,
            accepted residual, ``drop_tol`` of the collocation matrix); every named solver must be installed.
        M0, Mg: the raw generator matrices instead of ``generators``.
        r: control weight (> 0); default ``system.r``.
        state_cost: ``(K,)`` ``d = int q Psi`` on the full basis, or ``(K',)`` on the kept one (overrides the
            system's q).
        h0: initial density, overriding ``program.h0_scale`` (giving both is refused): a float ``a`` = ``a * 1``;
            a ``(K,)`` tensor on the full basis (entries of removed bumps dropped) or ``(K',)`` on the kept one; or
            a callable ``(B, n) -> (B,)`` sampled at the kept centres (``h_k = h0(c_k)``). Default
            ``program.h0_scale * Psi'1`` on the kept centres.
        forbidden: the forbidden set F = R^c: a box ``(n, 2)``, a stack of disjoint boxes ``(k, n, 2)``, or a
            callable ``(B, n) -> (B,)`` bool (integrated by collocation quadrature). Must not contain the origin.
            The source is switched off on bumps with more than 1e-3 of their mass in F. Use it with
            ``constraint="inequality"``: with the coefficient-wise equality the bumps near F lose their freedom
            and the solves come back inaccurate (measured: benchmarks/PF_CONTROL.md).
        forbidden_tol: ``int_F rho <= forbidden_tol`` (0 = the paper's equality).

    Attributes (beyond the arguments): ``m`` inputs; ``M0_full``, ``Mg_full`` (P-F, full basis); ``removed``,
    ``keep``, ``kept_index``, ``basis_kept``, ``K_kept``, ``M0``, ``Mg`` (kept bumps); ``delta_center``;
    ``input_bound`` (``(m,)`` or None); ``collocation_all``, ``collocation_box``, ``omega``, ``in_S``, ``Psi_all``;
    ``d``; ``source`` (``(K',)``); ``forbidden_mask``, ``c_forbidden`` (None without F).
    """

    def __init__(
        self,
        generators: Any = None,
        basis: nn.Module | None = None,
        system: Any = None,
        program: ProgramOptions | None = None,
        solver: SolverOptions | None = None,
        *,
        M0: Tensor | None = None,
        Mg: Tensor | None = None,
        r: float | None = None,
        state_cost: Tensor | None = None,
        h0: SourceSpec = None,
        forbidden: ForbiddenSpec = None,
        forbidden_tol: float = 0.0,
    ) -> None:
        # delta left to the rule is fixed here, once: B_delta, the collocation set and the blend all read it
        self.program: ProgramOptions = _options(program, ProgramOptions, "program").with_basis_spacing(
            centre_spacing(basis))
        self.solver_options: SolverOptions = _options(solver, SolverOptions, "solver")
        check_variants(self.program)
        self._set_generators(generators, M0, Mg, basis, system, r)
        self.forbidden_tol = check_positive(forbidden_tol, "forbidden_tol", allow_zero=True)
        installed = set(cp.installed_solvers())
        for s in (self.solver_options.name, *self.solver_options.fallbacks):
            if s not in installed:
                raise ValidationError(f"solver {s!r} is not installed (installed: {sorted(installed)})")
        self.input_bound = input_bound_per_channel(self.program.input_bound, self.m)
        self._remove_b_delta()
        self._collocate()
        self.d = state_cost_coefficients(state_cost, system, self.basis_kept, self.kept_index, int(self.basis.K),
                                         self.collocation_all, self.omega, self.Psi_all)
        self.source = source_coefficients(h0, self.program.h0_scale, self.basis_kept, self.kept_index,
                                          int(self.basis.K))
        self._forbid(forbidden)
        self._problem: cp.Problem | None = None
        self.variables: dict[str, cp.Variable] = {}
        self.parameters: dict[str, cp.Parameter] = {}
        self.expressions: dict[str, Any] = {}

    # ------------------------------------------------------------------ data
    def _set_generators(self, generators: Any, M0: Any, Mg: Any, basis: Any, system: Any,
                        r: float | None) -> None:
        """The basis, the generators in the P-F convention, the input count ``m`` and the control weight."""
        if basis is None or not all(hasattr(basis, a) for a in ("K", "n", "centers", "widths")):
            raise ValidationError("basis must be a GaussianRBF-like basis with K, n, centers, widths")
        self.basis = basis
        n = int(basis.n)
        self.n = n
        self.M0_full, self.Mg_full = unpack_generators(generators, M0, Mg, basis)
        m = int(self.Mg_full.shape[0])
        if system is not None:
            if int(getattr(system, "n", n)) != n:
                raise ValidationError(f"system has n = {system.n} but the basis is on R^{n}")
            if int(getattr(system, "m", m)) != m:
                raise ValidationError(f"system has m = {system.m} inputs but Mg has {m} channels")
        self.m = m
        self.system = system
        # a discounted cost e^{-gamma t}: the occupation density solves gamma rho - L_u* rho = h0
        self.discount = discount_of(system)
        if r is None:
            if system is None:
                raise ValidationError("r is required when no system is given")
            r = system.r
        self.r = check_positive(r, "r")

    def _remove_b_delta(self) -> None:
        """Drop the bumps centred in ``B_delta`` (paper correction 7, docs/THEORY.md#correction-7)."""
        self.delta_center, removed = removal_mask(self.basis, float(self.program.delta or 0.0),
                                                    self.program.delta_center)
        self.removed = removed
        self.keep = ~removed
        self.kept_index = self.keep.nonzero().reshape(-1)
        self.basis_kept = (self.basis.remove(removed) if bool(removed.any())
                           else self.basis.select(self.kept_index))
        self.K_kept = int(self.kept_index.numel())
        ki = self.kept_index
        self.M0 = self.M0_full[ki][:, ki].contiguous()
        self.Mg = self.Mg_full[:, ki][:, :, ki].contiguous()

    def _collocate(self) -> None:
        """The collocation grid, the points of it in S = outside ``B_delta``, and the kept basis on it."""
        X, cbox, omega = collocation_grid(self.program.collocation, self.program.collocation_box, self.basis)
        self.collocation_all = X
        self.collocation_box = cbox
        in_s = torch.linalg.vector_norm(X - self.delta_center, dim=1) > self.program.delta
        if not bool(in_s.any()):
            raise ValidationError("no collocation point lies outside B_delta: S is empty on the collocation grid")
        self.in_S = in_s
        self.omega = omega
        self.Psi_all = collocation_matrix(self.basis_kept, X, self.basis.centers, self.solver_options.drop_tol)

    def _forbid(self, forbidden: ForbiddenSpec) -> None:
        """The forbidden set: its collocation mask, ``c_F = int_F Psi``, and the source switched off in it."""
        self.forbidden = forbidden
        self.forbidden_mask: Tensor | None = None
        self.c_forbidden: Tensor | None = None
        found = forbidden_set(forbidden, self.delta_center, self.basis_kept, self.collocation_all, self.omega,
                              self.Psi_all)
        if found is not None:
            self.forbidden_mask, self.c_forbidden = found
            self.source = source_outside(self.source, self.c_forbidden, self.basis_kept)

    # ------------------------------------------------------------------ program
    def to_cvxpy(self) -> cp.Problem:
        """The program as a :class:`cvxpy.Problem` (built once, cached).

        Named members: ``self.variables`` {"v": (K',), "w0".."w{m-1}": (K',)} (plus "t" for the SOC epigraph),
        ``self.parameters`` {"source": (K',) source coefficients h, "r": control weight}, ``self.expressions``
        {"rho": rho on the collocation points, "rho_bar": list per channel, "generator": -(M0 v + Mg W)}. Users may
        build ``cp.Problem(p.objective, p.constraints + extra)`` or pass ``extra_constraints`` to :meth:`solve`.
        """
        if self._problem is not None:
            return self._problem
        p = self.program
        Kk, m = self.K_kept, self.m
        M0 = self.M0.numpy()
        Mg = self.Mg.numpy()
        nonneg = POSITIVITY[p.positivity]
        v = cp.Variable(Kk, name="v", nonneg=nonneg)
        ws = [cp.Variable(Kk, name=f"w{j}") for j in range(m)]
        hpar = cp.Parameter(Kk, name="source", value=self.source.numpy())
        rpar = cp.Parameter(name="r", nonneg=True, value=self.r)
        gen = -(M0 @ v + sum(Mg[j] @ ws[j] for j in range(m)))
        if self.discount > 0:
            gen = gen + self.discount * v
        cons: list[Any] = [GENERATOR_CONSTRAINTS[p.constraint].build(gen, hpar)]
        Psi_all = self.Psi_all.numpy()
        in_s = self.in_S.numpy()
        parts = ProgramParts(v=v, ws=ws, r=rpar, psi=Psi_all[in_s], omega=self.omega.numpy()[in_s],
                             rho=Psi_all @ v, rho_bar=[Psi_all @ w for w in ws], basis=self.basis_kept, program=p)
        if not nonneg:
            cons.append(parts.rho >= 0)
        obj: Any = self.d.numpy() @ v
        self.variables = {"v": v, **{f"w{j}": w for j, w in enumerate(ws)}}
        term = control_cost(parts)
        cons += term.constraints
        self.variables.update(term.variables)
        obj = obj + term.cost
        cons += input_bound_constraints(parts, self.input_bound)
        if self.c_forbidden is not None:
            assert self.forbidden_mask is not None  # set together with c_forbidden in _forbid
            cons += forbidden_constraints(parts, self.c_forbidden, self.forbidden_mask, Psi_all, self.forbidden_tol)
        self.parameters = {"source": hpar, "r": rpar}
        self.expressions = {"rho": parts.rho, "rho_bar": parts.rho_bar, "generator": gen}
        self._problem = cp.Problem(cp.Minimize(obj), cons)
        return self._problem

    # ------------------------------------------------------------------ diagnostics
    def mass_balance(self) -> Tensor:
        """``(K',)`` s-weighted column sums ``s'M0`` of the reduced drift generator (s = int Psi of the kept bumps).

        Integrating the equality against 1 gives ``-s'(M0 v + Mg W) = s'h > 0``: feasibility needs columns with
        ``s'M0 < 0`` (mass leaking into B_delta). All >= 0 means infeasible (paper correction 7,
        docs/THEORY.md#correction-7)."""
        s = self.basis_kept.integral().detach().cpu().to(torch.float64)
        return s @ self.M0

    def _source_current(self) -> Tensor:
        """The source the program holds now (``parameters["source"]`` may have been changed since building)."""
        hpar = self.parameters.get("source")
        return self.source if hpar is None or hpar.value is None else torch.as_tensor(hpar.value,
                                                                                        dtype=torch.float64)

    def _residual(self, v: Tensor, W: Tensor) -> float:
        a0 = self.M0 @ v - self.discount * v
        ag = torch.einsum("jab,bj->a", self.Mg, W)
        g = -(a0 + ag)
        h = self._source_current()
        # relative to the size of the terms, as the solvers' own tolerances are (data-driven generators are large
        # and ill-conditioned: |M0 v| >> |h| is common)
        scale = max(float(h.abs().max()) + float(a0.abs().max()) + float(ag.abs().max()), 1e-300)
        return GENERATOR_CONSTRAINTS[self.program.constraint].residual(g, h) / scale

    def _violation(self, prob: cp.Problem) -> float:
        """Largest violation of the constraints after the generator one (checked by :meth:`_residual`), each
        relative to ``|h|_inf`` plus the size of its own arguments (how solver tolerances scale)."""
        hscale = float(self._source_current().abs().max())
        worst = 0.0
        for c in list(prob.constraints)[1:]:
            try:
                viol = np.asarray(c.violation(), dtype=float)
                size = max((float(np.max(np.abs(a.value))) for a in c.args if a.value is not None), default=0.0)
            except (ValueError, TypeError):  # no value (should not happen after a successful solve)
                return math.inf
            if viol.size:
                worst = max(worst, float(np.max(viol)) / max(hscale + size, 1e-300))
        return worst

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        solver: str | None = None,
        extra_constraints: Sequence[Any] | None = None,
        verbose: bool = False,
        residual_tol: float | None = None,
    ) -> DensityOCPSolution:
        """Solve with the primary solver, falling back in order; return the solution and the controller.

        ``solver`` names one solver to use alone (default: ``solver_options.name``, then its ``fallbacks``);
        ``residual_tol`` defaults to ``solver_options.residual_tol``. Raises :class:`InfeasibleProblemError`
        (status, the mass-balance diagnostic and every attempt in the message) when a solver certifies
        infeasibility/unboundedness, and :class:`SolverError` when all solvers fail or the returned point violates
        the constraints by more than ``residual_tol`` (relative). A fallback solver or an inaccurate status emits
        :class:`SolverInaccurateWarning`.
        """
        so = self.solver_options
        tol = so.residual_tol if residual_tol is None else residual_tol
        prob = self.to_cvxpy()
        if extra_constraints:
            prob = cp.Problem(prob.objective, list(prob.constraints) + list(extra_constraints))
        order = [solver] if solver is not None else [so.name, *so.fallbacks]
        attempts: list[tuple[str, str]] = []
        t0 = time.perf_counter()
        for k, s in enumerate(order):
            try:
                progress_note(solver=s)  # shown in the runner's counter while the solve runs
                prob.solve(solver=s, verbose=verbose, **dict(so.options.get(s, {})))
            except cp.error.SolverError as e:
                attempts.append((s, f"error: {e}"))
                continue
            except (ArithmeticError, RuntimeError, ValueError) as e:  # raised inside the solver library itself
                attempts.append((s, f"error: {type(e).__name__}: {e}"))
                continue
            status = str(prob.status)
            attempts.append((s, status))
            if status in (cp.INFEASIBLE, cp.UNBOUNDED):
                self._raise_infeasible(status, attempts)
            if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
                point = self._point()
                if point is None:
                    attempts[-1] = (s, status + " (no values)")
                    continue
                res = max(self._residual(*point), self._violation(prob))
                if res > tol:
                    attempts[-1] = (s, f"{status} but constraint residual {res:.3e} > {tol:.1e}")
                    continue
                if status == cp.OPTIMAL_INACCURATE or k > 0:
                    warnings.warn(
                        f"DensityOCP: solution from {s} with status {status} (attempts: {attempts}); {_SOLVER_HINT}",
                        SolverInaccurateWarning,
                        stacklevel=2,
                    )
                return self._solution(*point, prob, status, s, attempts, res, time.perf_counter() - t0)
            # infeasible_inaccurate / unbounded_inaccurate: let the next solver confirm
        if any(st in (cp.INFEASIBLE_INACCURATE, cp.UNBOUNDED_INACCURATE) for _, st in attempts):
            self._raise_infeasible(attempts[-1][1], attempts)
        raise SolverError(f"DensityOCP: no solver returned a usable solution; attempts: {attempts}. Change: "
                          f"{config_key('solver.residual_tol')} when a residual is just above it; {_SOLVER_HINT}",
                          status=attempts[-1][1] if attempts else None, attempts=attempts)

    def _point(self) -> tuple[Tensor, Tensor] | None:
        """``(v (K',), W (K', m))`` of the last solve, or None when the solver left no values."""
        v_var = self.variables["v"]
        if v_var.value is None:
            return None
        v = torch.from_numpy(np.asarray(v_var.value, dtype=float).copy())
        W = torch.stack([torch.from_numpy(np.asarray(self.variables[f"w{j}"].value, dtype=float).copy())
                         for j in range(self.m)], dim=1)
        return v, W

    def _raise_infeasible(self, status: str, attempts: list[tuple[str, str]]) -> None:
        mb = self.mass_balance()
        # a column leaks when its mass defect is above rounding (exactly conserving generators give ~1e-16)
        tol = 1e-10 * max(float(self.M0.abs().max()), 1e-300) * float(self.basis_kept.integral().abs().max())
        leaking = int((mb < -tol).sum())
        p = self.program
        diagnosis = {"mass_balance": mb, "leaking_columns": leaking, "K_kept": self.K_kept, "delta": p.delta,
                     "constraint": p.constraint}
        if status.startswith("unbounded"):
            hint = ("the objective is unbounded below: a negative state_cost, or a user objective/constraint that "
                    "leaves a feasible ray along which the cost decreases")
        else:
            hint = (f"{leaking} leaking columns; none leaking makes the equality with 1'h > 0 infeasible, paper "
                    "correction 7 (docs/THEORY.md#correction-7). Change: a larger "
                    f"{config_key('program.delta')} (removes more of B_delta), "
                    f"{config_key('program.constraint')}: inequality, a looser {config_key('program.input_bound')}, "
                    f"a larger basis box ({config_key('basis.init_args.scale')}) or forbidden_tol")
        raise InfeasibleProblemError(
            f"DensityOCP is {status} (attempts: {attempts}). Diagnostics: K kept = {self.K_kept} of "
            f"{self.basis.K} (delta = {p.delta}); s-weighted column sums s'M0 of the reduced generator: min "
            f"{float(mb.min()):.3e}, max {float(mb.max()):.3e}; constraint = {p.constraint!r}, "
            f"input_bound = {None if self.input_bound is None else self.input_bound.tolist()}"
            f", forbidden set {'given' if self.forbidden is not None else 'none'}. {hint}.",
            status=status, attempts=attempts, diagnosis=diagnosis,
        )

    def _solution(
        self, v: Tensor, W: Tensor, prob: cp.Problem, status: str, solver: str, attempts: list[tuple[str, str]],
        res: float, elapsed: float,
    ) -> DensityOCPSolution:
        rho = self.Psi_all @ v
        state_cost = float(self.d @ v)
        obj = float(prob.value)
        ctrl = DensityController(self.basis_kept, v, W)
        info = {
            "K_kept": self.K_kept,
            "n_collocation": int(self.collocation_all.shape[0]),
            "control_cost_kind": self.program.control_cost,
        }
        if self.c_forbidden is not None:
            info["forbidden_mass"] = float(self.c_forbidden @ v)
            info["total_mass"] = float(self.basis_kept.integral().detach().cpu().to(torch.float64) @ v)
        return DensityOCPSolution(
            v=v, W=W, controller=ctrl, objective=obj, state_cost=state_cost, status=status, solver=solver,
            attempts=attempts, residual=res, min_density=float(rho.min()), solve_time=elapsed, info=info,
        )


def stabilization_program(
    generators: Any,
    basis: nn.Module,
    system: Any = None,
    margin: float = 1.0,
    program: ProgramOptions | None = None,
    solver: SolverOptions | None = None,
    *,
    h0: SourceSpec = None,
    forbidden: ForbiddenSpec = None,
    forbidden_tol: float = 0.0,
) -> DensityOCP:
    """Stochastic stabilisation as a feasibility problem (the paper's eq. (feasibility), with ``M1 -> M1 - M0``):

        -(M0 v + sum_j Mg_j w_j) >= margin * h  (> 0),    v >= 0,

    on the basis without B_delta (paper correction 7, docs/THEORY.md#correction-7); ``h`` = ``program.h0_scale``
    on the kept centres unless ``h0`` says otherwise (then ``margin * h0``). The feasible set is a translated cone;
    to pick a point the objective is ``program.effort * |W|_1`` (least control coefficients), bounded below.
    ``program`` defaults to :data:`STABILIZATION_PROGRAM` and must keep its ``constraint="inequality"`` and
    ``control_cost="none"`` (derive it with ``dataclasses.replace(STABILIZATION_PROGRAM, ...)``); the state cost is
    zero and ``r`` is ``system.r`` (1 without a system). Solve with ``.solve()``; the controller is
    ``Psi'W / Psi'v``. Returns the :class:`DensityOCP`, so constraints can be added.
    """
    margin = check_positive(margin, "margin")
    program = _options(STABILIZATION_PROGRAM if program is None else program, ProgramOptions, "program")
    if program.constraint != "inequality" or program.control_cost != "none":
        raise ValidationError("stabilization_program fixes constraint='inequality' and control_cost='none', got "
                              f"{program.constraint!r} and {program.control_cost!r}: start from "
                              "dataclasses.replace(STABILIZATION_PROGRAM, ...)")
    r = getattr(system, "r", 1.0) if system is not None else 1.0
    K = int(getattr(basis, "K", 0))
    if h0 is None:
        program = replace(program, h0_scale=margin * program.h0_scale)
    elif isinstance(h0, (int, float)) and not isinstance(h0, bool):
        h0 = margin * check_positive(h0, "h0")
    elif isinstance(h0, Tensor):
        h0 = margin * h0
    elif callable(h0):
        fn = h0
        h0 = lambda x: margin * fn(x)  # noqa: E731
    else:  # a bool or a list used to be wrapped as if callable and failed later with a TypeError
        raise ValidationError(f"h0 must be None, a positive float, a Tensor or a callable, got {type(h0).__name__}")
    return DensityOCP(generators, basis, system, program, solver, r=r, h0=h0,
                      state_cost=torch.zeros(K, dtype=torch.float64), forbidden=forbidden,
                      forbidden_tol=forbidden_tol)
