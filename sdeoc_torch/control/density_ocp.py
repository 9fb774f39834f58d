"""The P-F convex optimal control program in the density variables (the paper's Theorem 1, Section V.C).

Finite-dimensional program (single input shown; one ``w_j`` per input channel in general)::

    minimise    d'v + r * sum_c omega_c |Psi(x_c)'W|^2 / Psi(x_c)'v              (perspective, default)
    subject to  -(M0 v + sum_j Mg_j w_j) = m        (or >= m: the relaxation)
                v >= 0                               (or Psi(x_c)'v >= 0 on the collocation points)
                -M_j Psi'v <= Psi'w_j <= M_j Psi'v   (optional input bound |u_j| <= M_j, linear)
                int_F Psi'v <= eps                   (optional state constraint, forbidden set F)

with ``rho = Psi'v`` the occupation density, ``rho_bar_j = Psi'w_j = u_j rho``, ``d = int q Psi``, ``h0 = Psi'm``,
and the controller ``u(x) = Psi(x)'W / Psi(x)'v`` (:class:`DensityController`).

Corrections to the paper (SPEC):

* error 4: the control generator is ``Mg = M1 - M0`` (per unit step), not ``M1``.
* error 5: the printed kappa relaxation ``w'Dw / kappa`` with ``s 1'v <= kappa`` (kappa free above) is unbounded:
  kappa -> inf removes the control cost. Repaired (``control_cost="kappa"``) by tying kappa to its lower limit,
  ``kappa = s 1'v`` (``s = max_k sup psi_k``), giving ``sum_j w_j' D w_j / (s 1'v)`` with ``D = int_S Psi Psi'``: a
  jointly convex ``quad_over_lin``, bounded below. Since ``rho <= s 1'v`` pointwise for v >= 0, it is a *lower*
  bound of the true control cost ``int rho_bar^2 / rho`` (it under-penalises control where rho is small); the
  perspective cost (default) is the faithful discretisation.
* error 6: the input bound is linear, ``-M rho <= rho_bar <= M rho`` (not ``rho_bar^2 <= M rho``).
* error 7: an exactly mass-conserving generator makes the equality with ``1'm > 0`` infeasible; the basis
  functions centred in ``B_delta`` are removed (the reduced matrices leak mass into the origin only).

Choices (stated): positivity ``v >= 0`` by default (then ``rho >= 0`` everywhere, so the controller's denominator
never changes sign between collocation points); ``h0 = Psi'1`` on the kept centres (SPEC); the perspective cost is
summed over a uniform collocation grid outside ``B_delta`` (cell-volume weights); the input bound is imposed on the
coefficients by default (``|w_jk| <= M_j v_k`` implies ``|u_j| <= M_j`` *everywhere*, since u is then a convex
combination of the ratios ``w_jk / v_k``) or on the collocation points.

The cost ``sum_c omega_c ||a_c||^2 / b_c`` is built either from ``cvxpy.quad_over_lin`` atoms (one per point) or
as the identical vectorised second-order-cone epigraph ``||(2 a_c, t_c - b_c)|| <= t_c + b_c``; cvxpy compiles the
former slowly (measured: 2000 points x 225 bumps, 346 s vs 33 s), so ``perspective_backend="auto"`` uses
quad_over_lin up to 256 points and the SOC form above.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cvxpy as cp
import numpy as np
import torch
from torch import Tensor, nn

from .._validation import as_box, as_states, check_int, check_positive
from ..errors import InfeasibleProblemError, SolverError, SolverInaccurateWarning, ValidationError

__all__ = [
    "DensityController",
    "DensityOCP",
    "DensityOCPSolution",
    "stabilization_program",
]

ForbiddenSpec = Tensor | Sequence | Callable[[Tensor], Tensor] | None


class DensityController(nn.Module):
    """``u(x) = Psi(x)'W / Psi(x)'v`` with the density ``rho(x) = Psi(x)'v``.

    Args:
        basis: the (reduced) basis ``(B, n) -> (B, K)``.
        v: ``(K,)`` density coefficients. W: ``(K, m)`` coefficients of ``rho_bar``.
        min_density: where ``rho(x) <= min_density`` (far outside the basis, where every bump underflows) the
            controller returns 0 instead of 0/0.

    forward: x ``(B, n)`` -> ``(B, m)``; :meth:`density`: ``(B,)``; :meth:`rho_bar`: ``(B, m)``.
    """

    v: Tensor
    W: Tensor

    def __init__(self, basis: nn.Module, v: Tensor, W: Tensor, min_density: float = 1e-300) -> None:  # noqa: N803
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

    def density(self, x: Tensor) -> Tensor:
        """``rho(x) = Psi(x)'v``: ``(B, n) -> (B,)``."""
        return self.basis(x) @ self.v.to(dtype=x.dtype, device=x.device)

    def rho_bar(self, x: Tensor) -> Tensor:
        """``rho_bar(x) = Psi(x)'W``: ``(B, n) -> (B, m)``."""
        return self.basis(x) @ self.W.to(dtype=x.dtype, device=x.device)

    def control_and_density(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``(u(x), rho(x))`` from one basis evaluation: ``(B, n) -> ((B, m), (B,))`` (blending needs both)."""
        psi = self.basis(x)
        rho = psi @ self.v.to(dtype=psi.dtype, device=psi.device)
        rb = psi @ self.W.to(dtype=psi.dtype, device=psi.device)
        ok = rho > self.min_density
        safe = torch.where(ok, rho, torch.ones_like(rho))
        u = torch.where(ok.unsqueeze(-1), rb / safe.unsqueeze(-1), torch.zeros_like(rb)).to(x.dtype)
        return u, rho.to(x.dtype)

    def forward(self, x: Tensor) -> Tensor:
        return self.control_and_density(x)[0]


@dataclass
class DensityOCPSolution:
    """Outcome of :meth:`DensityOCP.solve`.

    Attributes:
        v: ``(K',)`` density coefficients on the kept basis; W: ``(K', m)``.
        controller: :class:`DensityController` on the kept basis.
        objective: optimal value; state_cost ``d'v``; control_cost the (discretised) control term.
        status: cvxpy status; solver: the solver that produced it; attempts: ``[(solver, status or error), ...]``.
        residual: ``|-(M0 v + Mg W) - m|_inf / |m|_inf`` (equality) or the worst violation (inequality).
        min_density: minimum of ``rho`` on the collocation points.
        solve_time: wall seconds.
    """

    v: Tensor
    W: Tensor
    controller: DensityController
    objective: float
    state_cost: float
    control_cost: float
    status: str
    solver: str
    attempts: list[tuple[str, str]]
    residual: float
    min_density: float
    solve_time: float
    info: dict[str, Any] = field(default_factory=dict)


def _as_f64(t: Any, name: str) -> Tensor:
    if isinstance(t, np.ndarray):
        t = torch.from_numpy(t)
    if not isinstance(t, Tensor) or not t.is_floating_point():
        raise ValidationError(f"{name} must be a floating tensor, got {type(t).__name__}")
    t = t.detach().to(device="cpu", dtype=torch.float64)
    if not bool(torch.isfinite(t).all()):
        raise ValidationError(f"{name} contains NaN or inf")
    return t


def _unpack_generators(generators: Any, M0: Any, Mg: Any, basis: Any) -> tuple[Tensor, Tensor]:
    """(M0 (K, K), Mg (m, K, K)) in the P-F convention from a generators object or raw matrices."""
    if generators is not None:
        if M0 is not None or Mg is not None:
            raise ValidationError("give either generators or (M0, Mg), not both")
        if isinstance(generators, (tuple, list)) and len(generators) == 2:
            M0, Mg = generators
            kind = "pf"
        else:
            if not (hasattr(generators, "M0") and hasattr(generators, "Mg")):
                raise ValidationError(
                    f"generators must have M0 and Mg (TransferGenerators / GalerkinGenerators) or be a pair, got "
                    f"{type(generators).__name__}"
                )
            M0, Mg = generators.M0, generators.Mg
            kind = str(getattr(generators, "kind", "pf"))
    else:
        if M0 is None or Mg is None:
            raise ValidationError("generators (or both M0 and Mg) are required")
        kind = "pf"
    M0 = _as_f64(M0, "M0")
    Mg = _as_f64(Mg, "Mg")
    K = int(basis.K)
    if M0.shape != (K, K):
        raise ValidationError(f"M0 must have shape (K, K) = ({K}, {K}) for this basis, got {tuple(M0.shape)}")
    if Mg.dim() == 2:
        Mg = Mg.unsqueeze(0)
    if Mg.dim() != 3 or Mg.shape[1:] != (K, K):
        raise ValidationError(f"Mg must have shape (m, K, K) with K = {K}, got {tuple(Mg.shape)}")
    if kind == "koopman":
        # Koopman generator coefficients L (phi = Psi'c -> Psi'(L c)) to P-F on densities: Lambda^{-1} L' Lambda
        Lam = basis.gram().detach().to(torch.float64).cpu()
        chol = torch.linalg.cholesky(Lam)
        M0 = torch.cholesky_solve(M0.T @ Lam, chol)
        Mg = torch.stack([torch.cholesky_solve(Mg[j].T @ Lam, chol) for j in range(Mg.shape[0])])
    elif kind != "pf":
        raise ValidationError(f"generators.kind must be 'pf' or 'koopman', got {kind!r}")
    return M0, Mg


def _forbidden_parts(forbidden: ForbiddenSpec, n: int) -> tuple[list[Tensor], Callable[[Tensor], Tensor] | None]:
    if forbidden is None:
        return [], None
    if callable(forbidden) and not isinstance(forbidden, Tensor):
        return [], forbidden  # type: ignore[return-value]
    t = torch.as_tensor(forbidden, dtype=torch.float64) if not isinstance(forbidden, Tensor) else forbidden
    t = t.to(torch.float64)
    if t.dim() == 2:
        return [as_box(t, n, "forbidden")], None
    if t.dim() == 3:
        return [as_box(b, n, f"forbidden[{i}]") for i, b in enumerate(t)], None
    raise ValidationError(f"forbidden must be a box (n, 2), a stack of boxes (k, n, 2) or a callable, got {t.shape}")


def _in_boxes(x: Tensor, boxes: list[Tensor]) -> Tensor:
    inside = torch.zeros(x.shape[0], dtype=torch.bool)
    for b in boxes:
        inside |= ((x >= b[:, 0]) & (x <= b[:, 1])).all(dim=1)
    return inside


class DensityOCP:
    """The P-F convex program built from generators, a basis and the problem data.

    Args:
        generators: :class:`~sdeoc_torch.operators.TransferGenerators`, :class:`GalerkinGenerators`, any object
            with ``M0 (K, K)`` and ``Mg (m, K, K)`` (``kind`` "pf", or "koopman": converted with
            ``Lambda^{-1} L' Lambda``), or a pair ``(M0, Mg)``. Alternatively pass ``M0=``, ``Mg=``.
        basis: the full basis (a :class:`~sdeoc_torch.bases.GaussianRBF`, K functions) the generators live on.
        system: optional; supplies ``r``, ``m`` and ``q`` (``q_matrix`` for the closed-form ``d = int q Psi``, else
            quadrature of ``system.q`` on the collocation grid).
        r: control weight (> 0); default ``system.r``.
        state_cost: ``(K,)`` ``d = int q Psi`` on the full basis (overrides the system's q).
        delta: radius of ``B_delta``: bumps with ``|c_k - center| <= delta`` are removed (0 = none; SPEC: 0.5).
        delta_center: the equilibrium (default the origin).
        h0: initial density: None = ``Psi'1`` on the kept centres (SPEC); a float ``a`` = ``a * 1``; a ``(K,)``
            tensor on the full basis (entries of removed bumps dropped) or ``(K',)`` on the kept one; or a callable
            ``(B, n) -> (B,)`` sampled at the kept centres (``m_k = h0(c_k)``).
        constraint: "equality" or "inequality" (``-(M0 v + Mg W) >= m``).
        control_cost: "perspective" (default), "kappa" (the paper's relaxation with error 5 repaired) or "none"
            (feasibility; the objective is then ``d'v + effort * |W|_1`` to keep it bounded).
        perspective_backend: "auto", "quad_over_lin" or "soc".
        collocation: ``(C, n)`` points, or an int (or one int per dimension) = points per dimension on
            ``collocation_box``; default
            ``3 K^(1/n)`` per dimension (at most 24 per dimension for n = 3), on the centres' hull widened by one
            width.
        collocation_box: ``(n, 2)`` box for the default grid.
        positivity: "coefficients" (v >= 0, default) or "collocation" (``Psi(x_c)'v >= 0``).
        input_bound: None, a float M (all channels) or ``(m,)``: ``|u_j| <= M_j``.
        input_bound_mode: "coefficients" (``|w_jk| <= M_j v_k``, holds everywhere; needs positivity
            "coefficients") or "collocation" (``|Psi'w_j| <= M_j Psi'v`` on the collocation points).
        forbidden: the forbidden set F = R^c: a box ``(n, 2)``, a stack of disjoint boxes ``(k, n, 2)``, or a
            callable ``(B, n) -> (B,)`` bool (integrated by collocation quadrature). Must not contain the origin.
            The source h0 is switched off on bumps with more than 1e-3 of their mass in F. Use it with
            ``constraint="inequality"``: with the coefficient-wise equality the bumps near F lose their freedom
            and the solves come back inaccurate (measured on a scalar problem; the inequality form solved to
            optimality with zero closed-loop time in F).
        forbidden_tol: ``int_F rho <= forbidden_tol`` (0 = the paper's equality).
        effort: weight of ``|W|_1`` when control_cost="none".
        solver: primary cvxpy solver (default "CLARABEL"); fallback_solvers: tried in order when it errors or is
            inaccurate (default ("SCS",)); solver_options: ``{solver: {kwargs}}``.
        drop_tol: entries of the collocation matrix below ``drop_tol`` are zeroed (sparsity; Gaussians underflow).
    """

    def __init__(
        self,
        generators: Any = None,
        basis: nn.Module | None = None,
        system: Any = None,
        *,
        M0: Tensor | None = None,  # noqa: N803
        Mg: Tensor | None = None,  # noqa: N803
        r: float | None = None,
        state_cost: Tensor | None = None,
        delta: float = 0.5,
        delta_center: Tensor | Sequence[float] | None = None,
        h0: Tensor | float | Callable[[Tensor], Tensor] | None = None,
        constraint: str = "equality",
        control_cost: str = "perspective",
        perspective_backend: str = "auto",
        collocation: Tensor | int | Sequence[int] | None = None,
        collocation_box: Tensor | Sequence | None = None,
        positivity: str = "coefficients",
        input_bound: float | Sequence[float] | Tensor | None = None,
        input_bound_mode: str = "coefficients",
        forbidden: ForbiddenSpec = None,
        forbidden_tol: float = 0.0,
        effort: float = 1e-6,
        solver: str = "CLARABEL",
        fallback_solvers: Sequence[str] = ("SCS",),
        solver_options: dict[str, dict[str, Any]] | None = None,
        drop_tol: float = 1e-14,
    ) -> None:
        if basis is None or not all(hasattr(basis, a) for a in ("K", "n", "centers", "widths")):
            raise ValidationError("basis must be a GaussianRBF-like basis with K, n, centers, widths")
        self.basis = basis
        n, K = int(basis.n), int(basis.K)
        self.n = n
        self.M0_full, self.Mg_full = _unpack_generators(generators, M0, Mg, basis)
        m = int(self.Mg_full.shape[0])
        if system is not None:
            if int(getattr(system, "n", n)) != n:
                raise ValidationError(f"system has n = {system.n} but the basis is on R^{n}")
            if int(getattr(system, "m", m)) != m:
                raise ValidationError(f"system has m = {system.m} inputs but Mg has {m} channels")
        self.m = m
        self.system = system
        if r is None:
            if system is None:
                raise ValidationError("r is required when no system is given")
            r = system.r
        self.r = check_positive(r, "r")
        # ---- options
        for name, val, allowed in (
            ("constraint", constraint, ("equality", "inequality")),
            ("control_cost", control_cost, ("perspective", "kappa", "none")),
            ("perspective_backend", perspective_backend, ("auto", "quad_over_lin", "soc")),
            ("positivity", positivity, ("coefficients", "collocation")),
            ("input_bound_mode", input_bound_mode, ("coefficients", "collocation")),
        ):
            if val not in allowed:
                raise ValidationError(f"{name} must be one of {allowed}, got {val!r}")
        if control_cost == "kappa" and positivity != "coefficients":
            raise ValidationError("control_cost='kappa' needs positivity='coefficients' (rho <= s 1'v needs v >= 0)")
        if input_bound is not None and input_bound_mode == "coefficients" and positivity != "coefficients":
            raise ValidationError("input_bound_mode='coefficients' needs positivity='coefficients'")
        self.constraint, self.control_cost = constraint, control_cost
        self.perspective_backend, self.positivity = perspective_backend, positivity
        self.input_bound_mode = input_bound_mode
        self.effort = check_positive(effort, "effort")
        self.forbidden_tol = check_positive(forbidden_tol, "forbidden_tol", allow_zero=True)
        self.drop_tol = check_positive(drop_tol, "drop_tol", allow_zero=True)
        if not isinstance(solver, str) or not solver:
            raise ValidationError(f"solver must be a cvxpy solver name, got {solver!r}")
        installed = set(cp.installed_solvers())
        for s in (solver, *fallback_solvers):
            if s not in installed:
                raise ValidationError(f"solver {s!r} is not installed (installed: {sorted(installed)})")
        self.solver = solver
        self.fallback_solvers = tuple(fallback_solvers)
        self.solver_options = dict(solver_options or {})
        # ---- input bound
        if input_bound is None:
            self.input_bound: Tensor | None = None
        else:
            ib = torch.as_tensor(input_bound, dtype=torch.float64).reshape(-1)
            if ib.numel() == 1:
                ib = ib.expand(m).clone()
            if ib.shape != (m,) or not bool(torch.isfinite(ib).all()) or not bool((ib > 0).all()):
                raise ValidationError(f"input_bound must be a positive scalar or ({m},) positive values, got "
                                      f"{input_bound!r}")
            self.input_bound = ib
        # ---- B_delta removal (SPEC error 7)
        self.delta = check_positive(delta, "delta", allow_zero=True)
        cen = torch.zeros(n, dtype=torch.float64) if delta_center is None else torch.as_tensor(
            delta_center, dtype=torch.float64).reshape(-1)
        if cen.shape != (n,) or not bool(torch.isfinite(cen).all()):
            raise ValidationError(f"delta_center must have n = {n} finite entries, got {delta_center!r}")
        self.delta_center = cen
        centers = basis.centers.detach().to(device="cpu", dtype=torch.float64)
        removed = torch.linalg.vector_norm(centers - cen, dim=1) <= self.delta if self.delta > 0 else torch.zeros(
            K, dtype=torch.bool)
        if bool(removed.all()):
            raise ValidationError(f"delta = {self.delta} removes all {K} basis functions: S = R^n \\ B_delta has no "
                                  "basis left")
        self.removed = removed
        self.keep = ~removed
        self.kept_index = self.keep.nonzero().reshape(-1)
        self.basis_kept = basis.remove(removed) if bool(removed.any()) else basis.select(self.kept_index)
        Kk = int(self.kept_index.numel())
        self.K_kept = Kk
        ki = self.kept_index
        self.M0 = self.M0_full[ki][:, ki].contiguous()
        self.Mg = self.Mg_full[:, ki][:, :, ki].contiguous()
        # ---- collocation grid
        widths = basis.widths.detach().to(device="cpu", dtype=torch.float64)
        if isinstance(collocation, Tensor):
            X = as_states(collocation.detach().cpu(), n, "collocation").to(torch.float64)
            cbox = torch.stack([X.min(0).values, X.max(0).values], 1)
            vol = float((cbox[:, 1] - cbox[:, 0]).clamp(min=1e-12).prod())
            omega = torch.full((X.shape[0],), vol / X.shape[0], dtype=torch.float64)
        else:
            if collocation_box is None:
                lo = (centers - widths).min(0).values
                hi = (centers + widths).max(0).values
                cbox = torch.stack([lo, hi], 1)
            else:
                cbox = as_box(collocation_box, n, "collocation_box")
            if collocation is None:
                per = int(math.ceil(3 * K ** (1.0 / n)))
                pers = [min(per, {1: 2000, 2: 80, 3: 24}.get(n, 10))] * n
            elif isinstance(collocation, int):
                pers = [check_int(collocation, "collocation", minimum=2)] * n
            else:
                pers = [check_int(k, "collocation", minimum=2) for k in collocation]
                if len(pers) != n:
                    raise ValidationError(f"collocation must give one count per dimension ({n}), got {len(pers)}")
            axes = [torch.linspace(float(cbox[d, 0]), float(cbox[d, 1]), pers[d], dtype=torch.float64)
                    for d in range(n)]
            X = torch.cartesian_prod(*axes).reshape(-1, n)
            h = (cbox[:, 1] - cbox[:, 0]) / torch.tensor([k - 1 for k in pers], dtype=torch.float64)
            omega = torch.full((X.shape[0],), float(h.prod()), dtype=torch.float64)
        self.collocation_all = X
        self.collocation_box = cbox
        in_S = torch.linalg.vector_norm(X - cen, dim=1) > self.delta
        if not bool(in_S.any()):
            raise ValidationError("no collocation point lies outside B_delta: S is empty on the collocation grid")
        self.in_S = in_S
        self.omega = omega
        with torch.no_grad():
            Psi_all = self.basis_kept(X.to(basis.centers.device, basis.centers.dtype)).detach().cpu().to(
                torch.float64)
        if self.drop_tol > 0:
            Psi_all = torch.where(Psi_all.abs() < self.drop_tol, torch.zeros_like(Psi_all), Psi_all)
        self.Psi_all = Psi_all
        # ---- state cost d = int q Psi (kept)
        if state_cost is not None:
            d = _as_f64(state_cost, "state_cost").reshape(-1)
            if d.shape == (K,):
                d = d[ki]
            elif d.shape != (Kk,):
                raise ValidationError(f"state_cost must have shape ({K},) or ({Kk},), got {tuple(d.shape)}")
        elif system is not None and getattr(system, "q_matrix", None) is not None:
            d = self.basis_kept.integral_quadratic(system.q_matrix).detach().cpu().to(torch.float64)
        elif system is not None:
            qv = system.q(X).detach().to(torch.float64)
            d = Psi_all.T @ (omega * qv)
        else:
            raise ValidationError("state_cost is required when no system is given")
        self.d = d
        # ---- h0 = Psi'm
        self.m_vec = self._h0_coefficients(h0, K, Kk)
        # ---- forbidden set
        self._boxes, self._forb_fn = _forbidden_parts(forbidden, n)
        self.forbidden = forbidden
        self.c_forbidden: Tensor | None = None
        if forbidden is not None:
            zero = torch.zeros(1, n, dtype=torch.float64) + cen
            if self._forb_fn is not None:
                at0 = torch.as_tensor(self._forb_fn(zero)).reshape(-1)
                if at0.numel() != 1:
                    raise ValidationError("forbidden(x) must return one bool per row of x")
                fmask = torch.as_tensor(self._forb_fn(X)).reshape(-1).to(torch.bool)
                if fmask.shape != (X.shape[0],):
                    raise ValidationError("forbidden(x) must return a (B,) bool tensor")
                cF = Psi_all.T @ (omega * fmask.to(torch.float64))
            else:
                at0 = _in_boxes(zero, self._boxes)
                fmask = _in_boxes(X, self._boxes)
                cF = sum(self.basis_kept.integral(b).detach().cpu().to(torch.float64) for b in self._boxes)
            if bool(at0.any()):
                raise ValidationError("forbidden set contains the origin (the equilibrium): no stabilising law exists")
            self.forbidden_mask = fmask
            self.c_forbidden = torch.as_tensor(cF)
            # h0 must not put mass into F: zero the source of bumps with more than 1e-3 of their mass in F
            frac = self.c_forbidden / self.basis_kept.integral().detach().cpu().to(torch.float64)
            self.m_vec = torch.where(frac > 1e-3, torch.zeros_like(self.m_vec), self.m_vec)
            if not bool((self.m_vec > 0).any()):
                raise ValidationError("h0 vanishes outside the forbidden set")
        self._problem: cp.Problem | None = None
        self.variables: dict[str, cp.Variable] = {}
        self.parameters: dict[str, cp.Parameter] = {}
        self.expressions: dict[str, Any] = {}

    # ------------------------------------------------------------------ data
    def _h0_coefficients(self, h0: Any, K: int, Kk: int) -> Tensor:
        if h0 is None:
            return torch.ones(Kk, dtype=torch.float64)
        if isinstance(h0, (int, float)) and not isinstance(h0, bool):
            return check_positive(h0, "h0") * torch.ones(Kk, dtype=torch.float64)
        if callable(h0) and not isinstance(h0, Tensor):
            # sampled at the kept centres (m_k = h0(c_k)): non-negative, and h0 = 1 gives the SPEC default. An L2
            # projection would be more faithful pointwise but has oscillating, partly negative coefficients on an
            # overlapping basis, which the coefficient-wise equality turns into a distorted law (measured).
            cen = self.basis_kept.centers.detach().cpu().to(torch.float64)
            vals = torch.as_tensor(h0(cen)).to(torch.float64).reshape(-1)
            if vals.shape != (Kk,) or not bool(torch.isfinite(vals).all()):
                raise ValidationError("h0(x) must return finite (B,) values")
            if bool((vals < 0).any()) or not bool((vals > 0).any()):
                raise ValidationError("h0 must be non-negative and not identically zero on the kept centres")
            return vals
        t = _as_f64(h0, "h0").reshape(-1)
        if t.shape == (K,):
            t = t[self.kept_index]
        elif t.shape != (Kk,):
            raise ValidationError(f"h0 must have shape ({K},) (full basis) or ({Kk},) (kept basis), got {t.shape}")
        if bool((t < 0).any()) or not bool((t > 0).any()):
            raise ValidationError("h0 coefficients must be >= 0 and not all zero")
        return t

    # ------------------------------------------------------------------ program
    def to_cvxpy(self) -> cp.Problem:
        """The program as a :class:`cvxpy.Problem` (built once, cached).

        Named members: ``self.variables`` {"v": (K',), "w0".."w{m-1}": (K',)} (plus "t" for the SOC epigraph),
        ``self.parameters`` {"m": (K',) h0 coefficients, "r": control weight}, ``self.expressions`` {"rho": rho on
        the collocation points, "rho_bar": list per channel, "generator": -(M0 v + Mg W)}. Users may build
        ``cp.Problem(p.objective, p.constraints + extra)`` or pass ``extra_constraints`` to :meth:`solve`.
        """
        if self._problem is not None:
            return self._problem
        Kk, m = self.K_kept, self.m
        M0 = self.M0.numpy()
        Mg = self.Mg.numpy()
        v = cp.Variable(Kk, name="v", nonneg=self.positivity == "coefficients")
        ws = [cp.Variable(Kk, name=f"w{j}") for j in range(m)]
        mpar = cp.Parameter(Kk, name="m", value=self.m_vec.numpy())
        rpar = cp.Parameter(name="r", nonneg=True, value=self.r)
        gen = -(M0 @ v + sum(Mg[j] @ ws[j] for j in range(m)))
        cons: list[Any] = [gen == mpar] if self.constraint == "equality" else [gen >= mpar]
        Psi_all = self.Psi_all.numpy()
        Psi = Psi_all[self.in_S.numpy()]
        omega = self.omega.numpy()[self.in_S.numpy()]
        rho_all = Psi_all @ v
        rb_all = [Psi_all @ w for w in ws]
        if self.positivity == "collocation":
            cons.append(rho_all >= 0)
        d = self.d.numpy()
        obj: Any = d @ v
        self.variables = {"v": v, **{f"w{j}": w for j, w in enumerate(ws)}}
        if self.control_cost == "perspective":
            a = [Psi @ w for w in ws]
            b = Psi @ v
            C = Psi.shape[0]
            backend = self.perspective_backend
            if backend == "auto":
                backend = "quad_over_lin" if C <= 256 else "soc"
            sw = np.sqrt(omega)
            if backend == "quad_over_lin":
                terms = []
                for c in range(C):
                    num = cp.hstack([sw[c] * a[j][c] for j in range(m)]) if m > 1 else sw[c] * a[0][c]
                    terms.append(cp.quad_over_lin(num, b[c]))
                obj = obj + rpar * cp.sum(cp.hstack(terms))
            else:
                t = cp.Variable(C, name="t")
                # omega_c |a_c|^2 / b_c <= t_c  <=>  |(2 sqrt(omega_c) a_c, t_c - b_c)| <= t_c + b_c
                stacked = cp.vstack([2 * cp.multiply(sw, a[j]) for j in range(m)] + [t - b])
                cons.append(cp.SOC(t + b, stacked, axis=0))
                self.variables["t"] = t
                obj = obj + rpar * cp.sum(t)
        elif self.control_cost == "kappa":
            Dm = self.basis_kept.gram().detach().cpu().to(torch.float64)
            L = torch.linalg.cholesky(0.5 * (Dm + Dm.T) + 1e-12 * float(Dm.diagonal().max()) * torch.eye(Kk))
            Lt = L.T.numpy()
            s = float(self.basis_kept.sup_norm().max())
            stacked = cp.hstack([Lt @ w for w in ws])
            obj = obj + rpar * cp.quad_over_lin(stacked, s * cp.sum(v))
        else:
            obj = obj + self.effort * sum(cp.norm1(w) for w in ws)
        if self.input_bound is not None:
            for j in range(m):
                M = float(self.input_bound[j])
                if self.input_bound_mode == "coefficients":
                    cons += [ws[j] <= M * v, ws[j] >= -M * v]
                else:
                    cons += [rb_all[j] <= M * rho_all, rb_all[j] >= -M * rho_all]
        if self.c_forbidden is not None:
            cF = self.c_forbidden.numpy().copy()
            cF[cF < 1e-14 * max(cF.max(), 1e-300)] = 0.0
            cons.append(cF @ v <= self.forbidden_tol)
            fm = self.forbidden_mask.numpy()
            if self.positivity == "collocation" and fm.any():
                cons.append(Psi_all[fm] @ v <= self.forbidden_tol)
        self.parameters = {"m": mpar, "r": rpar}
        self.expressions = {"rho": rho_all, "rho_bar": rb_all, "generator": gen}
        self._problem = cp.Problem(cp.Minimize(obj), cons)
        return self._problem

    # ------------------------------------------------------------------ diagnostics
    def mass_balance(self) -> Tensor:
        """``(K',)`` s-weighted column sums ``s'M0`` of the reduced drift generator (s = int Psi of the kept bumps).

        Integrating the equality against 1 gives ``-s'(M0 v + Mg W) = s'm > 0``: feasibility needs columns with
        ``s'M0 < 0`` (mass leaking into B_delta). All >= 0 means infeasible (SPEC error 7)."""
        s = self.basis_kept.integral().detach().cpu().to(torch.float64)
        return s @ self.M0

    def _m_current(self) -> Tensor:
        mpar = self.parameters.get("m")
        return self.m_vec if mpar is None or mpar.value is None else torch.as_tensor(mpar.value, dtype=torch.float64)

    def _residual(self, v: Tensor, W: Tensor) -> float:
        a0 = self.M0 @ v
        ag = torch.einsum("jab,bj->a", self.Mg, W)
        g = -(a0 + ag)
        mv = self._m_current()
        # relative to the size of the terms, as the solvers' own tolerances are (data-driven generators are large
        # and ill-conditioned: |M0 v| >> |m| is common)
        scale = max(float(mv.abs().max()) + float(a0.abs().max()) + float(ag.abs().max()), 1e-300)
        if self.constraint == "equality":
            return float((g - mv).abs().max()) / scale
        return float((mv - g).clamp(min=0).max()) / scale

    def _violation(self, prob: cp.Problem) -> float:
        """Largest violation of the constraints after the generator one (checked by :meth:`_residual`), each
        relative to ``|m|_inf`` plus the size of its own arguments (how solver tolerances scale)."""
        mscale = float(self._m_current().abs().max())
        worst = 0.0
        for c in list(prob.constraints)[1:]:
            try:
                viol = np.asarray(c.violation(), dtype=float)
                size = max((float(np.max(np.abs(a.value))) for a in c.args if a.value is not None), default=0.0)
            except (ValueError, TypeError):  # no value (should not happen after a successful solve)
                return math.inf
            if viol.size:
                worst = max(worst, float(np.max(viol)) / max(mscale + size, 1e-300))
        return worst

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        solver: str | None = None,
        extra_constraints: Sequence[Any] | None = None,
        verbose: bool = False,
        residual_tol: float = 1e-4,
    ) -> DensityOCPSolution:
        """Solve with the primary solver, falling back in order; return the solution and the controller.

        Raises :class:`InfeasibleProblemError` (status, the mass-balance diagnostic and every attempt in the
        message) when a solver certifies infeasibility/unboundedness, and :class:`SolverError` when all solvers
        fail or the returned point violates the constraints by more than ``residual_tol`` (relative). A fallback
        solver or an inaccurate status emits :class:`SolverInaccurateWarning`.
        """
        prob = self.to_cvxpy()
        if extra_constraints:
            prob = cp.Problem(prob.objective, list(prob.constraints) + list(extra_constraints))
        order = [solver] if solver is not None else [self.solver, *self.fallback_solvers]
        attempts: list[tuple[str, str]] = []
        t0 = time.perf_counter()
        for k, s in enumerate(order):
            opts = dict(self.solver_options.get(s, {}))
            try:
                prob.solve(solver=s, verbose=verbose, **opts)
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
                v_var = self.variables["v"]
                if v_var.value is None:
                    attempts[-1] = (s, status + " (no values)")
                    continue
                v = torch.from_numpy(np.asarray(v_var.value, dtype=float).copy())
                W = torch.stack([torch.from_numpy(np.asarray(self.variables[f"w{j}"].value, dtype=float).copy())
                                 for j in range(self.m)], dim=1)
                res = max(self._residual(v, W), self._violation(prob))
                if res > residual_tol:
                    attempts[-1] = (s, f"{status} but constraint residual {res:.3e} > {residual_tol:.1e}")
                    continue
                if status == cp.OPTIMAL_INACCURATE or k > 0:
                    warnings.warn(
                        f"DensityOCP: solution from {s} with status {status} (attempts: {attempts})",
                        SolverInaccurateWarning,
                        stacklevel=2,
                    )
                return self._solution(v, W, prob, status, s, attempts, res, time.perf_counter() - t0)
            if status in (cp.INFEASIBLE_INACCURATE, cp.UNBOUNDED_INACCURATE):
                continue  # let the next solver confirm
        # all failed
        if any(st in (cp.INFEASIBLE_INACCURATE, cp.UNBOUNDED_INACCURATE) for _, st in attempts):
            self._raise_infeasible(attempts[-1][1], attempts)
        raise SolverError(f"DensityOCP: no solver returned a usable solution; attempts: {attempts}",
                          status=attempts[-1][1] if attempts else None, attempts=attempts)

    def _raise_infeasible(self, status: str, attempts: list[tuple[str, str]]) -> None:
        mb = self.mass_balance()
        # a column leaks when its mass defect is above rounding (exactly conserving generators give ~1e-16)
        tol = 1e-10 * max(float(self.M0.abs().max()), 1e-300) * float(self.basis_kept.integral().abs().max())
        leaking = int((mb < -tol).sum())
        diagnosis = {"mass_balance": mb, "leaking_columns": leaking, "K_kept": self.K_kept, "delta": self.delta,
                     "constraint": self.constraint}
        if status.startswith("unbounded"):
            hint = ("the objective is unbounded below: a negative state_cost, or a user objective/constraint that "
                    "leaves a feasible ray along which the cost decreases")
        else:
            hint = (f"{leaking} leaking columns; none leaking makes the equality with 1'm > 0 infeasible, SPEC "
                    "error 7. Removing more of B_delta (larger delta), constraint='inequality', "
                    "a looser input bound or forbidden_tol may restore feasibility")
        raise InfeasibleProblemError(
            f"DensityOCP is {status} (attempts: {attempts}). Diagnostics: K kept = {self.K_kept} of "
            f"{self.basis.K} (delta = {self.delta}); s-weighted column sums s'M0 of the reduced generator: min "
            f"{float(mb.min()):.3e}, max {float(mb.max()):.3e}; constraint = {self.constraint!r}, "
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
            "control_cost_kind": self.control_cost,
        }
        if self.c_forbidden is not None:
            info["forbidden_mass"] = float(self.c_forbidden @ v)
            info["total_mass"] = float(self.basis_kept.integral().detach().cpu().to(torch.float64) @ v)
        return DensityOCPSolution(
            v=v, W=W, controller=ctrl, objective=obj, state_cost=state_cost, control_cost=obj - state_cost,
            status=status, solver=solver, attempts=attempts, residual=res, min_density=float(rho.min()),
            solve_time=elapsed, info=info,
        )


def stabilization_program(
    generators: Any,
    basis: nn.Module,
    system: Any = None,
    margin: float = 1.0,
    delta: float = 0.5,
    input_bound: float | Sequence[float] | None = None,
    effort: float = 1.0,
    h0: Tensor | float | Callable[[Tensor], Tensor] | None = None,
    **kwargs: Any,
) -> DensityOCP:
    """Stochastic stabilisation as a feasibility problem (the paper's eq. (feasibility), with ``M1 -> M1 - M0``):

        -(M0 v + sum_j Mg_j w_j) >= margin * m  (> 0),    v >= 0,

    on the basis without B_delta (SPEC error 7); ``m`` = 1 on the kept centres unless ``h0`` says otherwise. The
    feasible set is a translated cone; to pick a point the objective is ``effort * |W|_1`` (least control
    coefficients), bounded below. Solve with ``.solve()``; the controller is ``Psi'W / Psi'v``. ``kwargs`` go to
    :class:`DensityOCP` (e.g. ``forbidden``, ``solver``). Returns the :class:`DensityOCP`, so constraints can be added.
    """
    margin = check_positive(margin, "margin")
    for bad in ("constraint", "control_cost", "state_cost"):
        if bad in kwargs:
            raise ValidationError(f"stabilization_program fixes {bad!r}; do not pass it")
    r = kwargs.pop("r", None)
    if r is None:
        r = getattr(system, "r", 1.0) if system is not None else 1.0
    K = int(getattr(basis, "K", 0))
    if h0 is None:
        h0 = margin
    elif isinstance(h0, (int, float)) and not isinstance(h0, bool):
        h0 = margin * check_positive(h0, "h0")
    elif isinstance(h0, Tensor):
        h0 = margin * h0
    else:
        fn = h0
        h0 = lambda x: margin * fn(x)  # noqa: E731
    return DensityOCP(
        generators, basis, system=system, r=r, delta=delta, h0=h0, constraint="inequality", control_cost="none",
        input_bound=input_bound, effort=effort, state_cost=torch.zeros(K, dtype=torch.float64), **kwargs,
    )
