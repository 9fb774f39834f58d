"""NSDMD: Perron-Frobenius matrices with non-negative, mass-preserving (column-stochastic) structure.

The estimate is ``P = P_hat'`` where every row of ``P_hat`` lies on the probability simplex, so ``P``
is non-negative with unit column sums. Three ways to pick ``P_hat`` from the Gram matrices
``G = E[Psi(x) Psi(x)']``, ``A = E[Psi(x) Psi(y)']`` and ``Lam = ∫ Psi Psi'`` (see :func:`nsdmd`).

Solvers (``weighting`` "paper" and "edmd"): both objectives are convex quadratics
``f(X) = ||Ghat X W - C||_F^2`` with ``Ghat = G Lam^-1`` and ``W = I`` or ``Lam``, i.e.
``f(X) = <X, H X S> - 2 <B, X> + c`` with ``H = Ghat'Ghat``, ``S = W W'``, ``B = Ghat' C W'``.
The Hessian is the Kronecker product ``2 S ⊗ H``. ``H`` is often numerically singular (bumps the data do not
reach; overlapping bumps square cond(G)), which is what the default solver is built for:

* "ipm": a primal-dual interior point on a working set of entries (:mod:`.interior_point`): for "paper" the
  Newton systems split into one small block per column of ``X``, for "edmd" they are dense on the working set,
  which an ADMM warm-up chooses. Its iteration count hardly depends on cond(H).
  ADMM then finishes anything it leaves uncertified (and is the whole solver with ``polish=False``): ``X = Z``
  splitting with the simplex projection on ``Z`` and the quadratic step solved exactly in the eigenbases of ``H``
  and ``S`` (cached: each iteration is four ``K x K`` GEMMs).
* "fista": accelerated projected gradient with the gradient-based adaptive restart of O'Donoghue & Candès
  (2015), step ``1 / L`` with the exact Lipschitz constant ``L = 2 lambda_max(H) lambda_max(S)``, and exact face
  solves when the support settles (:mod:`.active_set`); slow on ill-conditioned data.

Every solver stops on the Frank-Wolfe duality gap ``gap(X) = <grad f(X), X> - sum_i min_j grad f(X)_ij``,
which by convexity bounds ``f(X) - f*`` from above: the reported ``gap`` is a certificate, not a
heuristic. Iterates are always feasible (each is a simplex projection), so the constraints hold to
rounding (~1e-15) whatever happens.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch

from ..errors import ConvergenceWarning, ValidationError
from ..options import NSDMDOptions
from .active_set import _active_set_paper, _polish
from .edmd import _square
from .interior_point import _flush, working_set_ipm
from .simplex import _project_simplex_michelot, project_simplex

__all__ = ["NSDMDResult", "nsdmd", "nsdmd_objective"]

_WEIGHTINGS = ("paper", "edmd", "pinv")
_POLISH_CHANGE = 0.0  # 0: polish only when the support repeats exactly (measured: looser triggers cost more)
_ADMM_RHO = 1e-2  # ADMM penalty as a fraction of the Hessian's largest eigenvalue


@dataclass
class NSDMDResult:
    """Result of :func:`nsdmd`. Batch dims ``...`` are those of the broadcast inputs.

    P: ``(..., K, K)`` P-F matrix on density coefficients (``rho = Psi'v -> Psi'(P v)``), entries >= 0,
       columns summing to 1. ``P_hat = P'`` is the row-stochastic optimisation variable.
    objective: ``(...,)`` ``||Ghat P_hat W - C||_F^2`` at the solution for the weighting used
       ("pinv" reports the "paper" objective of its matrix, for comparison).
    residual: ``(...,)`` certified optimality measure: the Frank-Wolfe duality gap, an upper bound on
       ``objective - min``; NaN for "pinv" (not an optimiser).
    pg_norm: ``(...,)`` projected-gradient norm ``L ||X - proj(X - grad/L)||_F`` (zero iff optimal).
    iterations: interior-point iterations ("ipm", summed over its rounds) or active-set face solves ("fista" with
       ``polish``), plus first-order (ADMM or FISTA) iterations; the largest over the batch.
    converged: ``(...,)`` bool, gap <= rtol * objective + atol.
    """

    P: torch.Tensor
    objective: torch.Tensor
    residual: torch.Tensor
    pg_norm: torch.Tensor
    iterations: int
    converged: torch.Tensor
    weighting: str
    #: per check (every ``check_every`` iterations) when ``history=True``: dicts with ``iteration``,
    #: ``objective`` ``(...,)`` list, ``gap`` ``(...,)`` list, ``active`` (problems still running); else None
    history: list[dict] | None = None

    @property
    def P_hat(self) -> torch.Tensor:
        """``(..., K, K)`` the row-stochastic variable ``P'``."""
        return self.P.transpose(-1, -2)




def _quadratic_data(G: torch.Tensor, A: torch.Tensor, Lam: torch.Tensor, weighting: str):
    """Return Ghat, C, W (None = identity) with f(X) = ||Ghat X W - C||_F^2; all ``(b, K, K)``."""
    L, info = torch.linalg.cholesky_ex(Lam)
    if bool((info != 0).any()):
        raise ValidationError("Lam must be symmetric positive definite (Cholesky failed)")
    # Ghat = G Lam^-1 = (Lam^-1 G')' since Lam is symmetric.
    Ghat = torch.cholesky_solve(G.transpose(-1, -2), L).transpose(-1, -2)
    if weighting == "paper":
        C = torch.cholesky_solve(A.transpose(-1, -2), L).transpose(-1, -2)
        return Ghat, C, None
    return Ghat, A, Lam


def nsdmd_objective(G: torch.Tensor, A: torch.Tensor, Lam: torch.Tensor, P: torch.Tensor,
                    weighting: str = "paper") -> torch.Tensor:
    """``||G Lam^-1 P' W - C||_F^2`` for a P-F matrix ``P`` (``(..., K, K)``) -> ``(...,)``.

    "paper": ``W = I, C = A Lam^-1``; "edmd": ``W = Lam, C = A`` (the EDMD residual ``||G K - A||``
    with ``K = Lam^-1 P' Lam``). Computed from the residual matrix, not the expanded quadratic, so it
    keeps its relative accuracy when the fit is good.
    """
    w = "paper" if weighting == "pinv" else weighting
    G = _square(G, "G")
    A, Lam, P = (_square(M, nm, (G, "G")) for M, nm in ((A, "A"), (Lam, "Lam"), (P, "P")))
    Ghat, C, W = _quadratic_data(G, A, Lam, w)
    R = Ghat @ P.transpose(-1, -2)
    if W is not None:
        R = R @ W
    return ((R - C) ** 2).sum(dim=(-1, -2))


def nsdmd(
    G: torch.Tensor,
    A: torch.Tensor,
    Lam: torch.Tensor,
    weighting: str = "paper",
    options: NSDMDOptions | None = None,
    *,
    P0: torch.Tensor | None = None,
    callback: Callable[[dict], None] | None = None,
    history: bool = False,
) -> NSDMDResult:
    """Non-negative, Markov (column-stochastic) P-F matrix from Gram matrices.

    G: ``(..., K, K)`` ``(1/N) sum Psi(x_i) Psi(x_i)'``; A: ``(..., K, K)`` ``(1/(NR)) sum Psi(x_i) Psi(y_i^l)'``;
    Lam: ``(..., K, K)`` ``∫ Psi Psi'`` (symmetric positive definite). Batch dims broadcast, so
    ``M0`` and every ``M1_j`` can be solved in one call (``G`` shared, ``A`` stacked).

    weighting:
      * ``"paper"``: ``min ||G Lam^-1 P_hat - A Lam^-1||_F`` s.t. rows of ``P_hat`` on the simplex
        (the paper's "efficient" coordinates, eq. (nsdmd)).
      * ``"edmd"``: ``min ||G Lam^-1 P_hat Lam - A||_F``, i.e. the EDMD residual ``||G K - A||`` of the
        Koopman matrix ``K = Lam^-1 P_hat Lam`` (the paper's eq. (nsdmd_algo), the same constraints).
      * ``"pinv"``: ``P_hat = proj(rownormalise(pinv(G) A))`` -- the Koopman EDMD matrix with its rows
        divided by their sums and projected onto the simplex, read directly as ``P'`` (``Lam`` is
        then not used; this is the public-code heuristic, not a least-squares solution).

    ``options`` (:class:`~sdeoc_torch.options.NSDMDOptions`, default ``NSDMDOptions()``): the solver and its
    stopping rule, each applied to every problem of the batch. Every solver (module docstring) stops when the
    Frank-Wolfe certificate passes, ``gap <= rtol * objective + atol``; when the first-order budget ``max_iter``
    runs out first it warns ConvergenceWarning with the gap reached. The default "ipm": for "edmd", up to
    ``warmup`` ADMM iterations; then the working-set interior point
    (:func:`~sdeoc_torch.operators.interior_point.working_set_ipm`, each problem of the batch on its own); then
    ADMM for up to ``max_iter`` iterations on any problem still uncertified (``polish=False``: ADMM alone).
    Start: ``P0`` if given (projected), else the better (by objective) of the identity (``P ≈ I`` for small dt)
    and the projected unconstrained least-squares solution. With ``solver="fista"`` and ``polish`` the previous
    solver runs: for "paper" an exact active-set solve (``active_set._active_set_paper``), then FISTA with a KKT
    solve on every support that stops changing between two checks (skipped beyond ``max_free`` free entries, kept
    when no worse).
    Everything is float64 on the inputs' device.

    ``callback(info)``: called at every check (every ``check_every`` first-order iterations, after each
    interior-point round or active-set face solve) with
    ``info = {"iteration": int, "objective": list[float], "gap": list[float], "active": int,
    "weighting": str}`` (lists over the flattened batch; ``objective`` is the expanded quadratic, ``gap`` the
    Frank-Wolfe certificate); e.g. a Lightning module logs it. ``history=True`` also keeps those dicts in
    :attr:`NSDMDResult.history`. Both default off and then cost nothing (no extra host syncs).

    Returns :class:`NSDMDResult` with ``P = P_hat'`` of shape ``(..., K, K)``.
    """
    G, A, Lam, batch = _batched_inputs(G, A, Lam, weighting)
    cfg = NSDMDOptions() if options is None else options
    if not isinstance(cfg, NSDMDOptions):
        raise ValidationError(f"options must be an NSDMDOptions, got {type(cfg).__name__}")
    if weighting == "pinv":
        return _pinv_result(G, A, Lam, batch)
    q = _quadratic(G, A, Lam, weighting)
    X = _start(q, G, A, Lam, P0, batch)
    if callback is not None and not callable(callback):
        raise ValidationError(f"callback must be callable(info: dict), got {type(callback).__name__}")
    monitor = _Monitor(callback, history, weighting)
    active = torch.ones(X.shape[0], dtype=torch.bool, device=G.device)
    if cfg.solver == "fista":
        it = 0
        if cfg.polish and q.S is None:
            # "paper": exact active-set solve first (column-separable faces); FISTA only finishes what it leaves.
            it, active = _exact_phase(X, q, cfg, monitor, 0, active, _active_set_one(X, q, cfg))
        X, it = _fista(X, q, cfg, it, active, monitor)
    else:
        it = 0
        if cfg.polish and q.S is not None and cfg.warmup:
            X, it, active = _admm(X, q, cfg, 0, cfg.warmup, active, monitor)
        if cfg.polish and bool(active.any()):
            it, active = _exact_phase(X, q, cfg, monitor, it, active, _ipm_one(X, q, cfg))
        X, it, _ = _admm(X, q, cfg, it, cfg.max_iter, active, monitor)
    res = _result(X, G, A, Lam, q, cfg, weighting, batch, it)
    res.history = monitor.hist if history else None
    return res


# ---------------------------------------------------------------------------------------------------------------
# the steps of nsdmd
# ---------------------------------------------------------------------------------------------------------------


def _certified_scalar(cfg: NSDMDOptions) -> Callable[[float, float], bool]:
    """The certified stopping test ``gap <= rtol * max(f, 0) + atol`` for one problem (Python floats)."""
    return lambda f, gap: gap <= cfg.rtol * max(f, 0.0) + cfg.atol


def _certified(cfg: NSDMDOptions, f: torch.Tensor, gap: torch.Tensor) -> torch.Tensor:
    """The same test over the batch, ``(b,)`` bool."""
    return gap <= cfg.rtol * f.clamp_min(0.0) + cfg.atol


@dataclass
class _Quadratic:
    """``f(X) = <X, H X S> - 2 <B, X> + c0`` for ``b`` problems (``S`` None: the identity, "paper") and the exact
    Lipschitz constant ``Lip`` ``(b, 1, 1)`` of its gradient."""

    H: torch.Tensor
    S: torch.Tensor | None
    B: torch.Tensor
    c0: torch.Tensor
    Lip: torch.Tensor

    def hxs(self, X: torch.Tensor) -> torch.Tensor:
        Y = self.H @ X
        return Y if self.S is None else Y @ self.S

    def problem(self, i: int) -> _Quadratic:
        """Problem ``i`` alone, as a batch of one (an ``(1, K, K)`` iterate is then judged by its own objective; on
        the whole batch it would broadcast against every problem's data)."""
        s = slice(i, i + 1)
        return _Quadratic(self.H[s], None if self.S is None else self.S[s], self.B[s], self.c0[s], self.Lip[s])

    def obj_grad(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        HXS = self.hxs(X)
        f = (X * HXS).sum(dim=(-1, -2)) - 2 * (self.B * X).sum(dim=(-1, -2)) + self.c0
        return f, 2.0 * (HXS - self.B)


class _Monitor:
    """Reports checks to ``callback`` and keeps them when ``history``; with both off it does nothing (no host
    syncs)."""

    def __init__(self, callback: Callable[[dict], None] | None, history: bool, weighting: str) -> None:
        self.callback, self.keep, self.weighting = callback, history, weighting
        self.on = callback is not None or history
        self.hist: list[dict] = []

    def emit(self, it: int, f_cur: torch.Tensor, gap: torch.Tensor, active: torch.Tensor) -> None:
        if self.on:
            info = {"iteration": it, "objective": f_cur.tolist(), "gap": gap.tolist(),
                    "active": int(active.sum()), "weighting": self.weighting}
            if self.keep:
                self.hist.append(info)
            if self.callback is not None:
                self.callback(dict(info))


def _fw_gap(X: torch.Tensor, grad_x: torch.Tensor) -> torch.Tensor:
    """Frank-Wolfe duality gap ``<g, X> - sum_i min_j g_ij`` (an upper bound on ``f(X) - f*``), ``(b,)``."""
    return ((grad_x * X).sum(dim=(-1, -2)) - grad_x.min(dim=-1).values.sum(dim=-1)).clamp_min(0.0)


def _batched_inputs(G: torch.Tensor, A: torch.Tensor, Lam: torch.Tensor, weighting: str
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Size]:
    """Checked inputs broadcast and flattened to ``(b, K, K)`` each, and the batch shape."""
    if weighting not in _WEIGHTINGS:
        raise ValidationError(f"weighting must be one of {_WEIGHTINGS}, got {weighting!r}")
    G = _square(G, "G")
    A, Lam = (_square(M, nm, (G, "G")) for M, nm in ((A, "A"), (Lam, "Lam")))
    K = G.shape[-1]
    if A.shape[-1] != K or Lam.shape[-1] != K:
        raise ValidationError(f"G, A, Lam must share K; got {tuple(G.shape)}, {tuple(A.shape)}, {tuple(Lam.shape)}")
    try:
        batch = torch.broadcast_shapes(G.shape[:-2], A.shape[:-2], Lam.shape[:-2])
    except RuntimeError:
        raise ValidationError(
            f"batch dims of G {tuple(G.shape)}, A {tuple(A.shape)}, Lam {tuple(Lam.shape)} do not broadcast"
        ) from None
    b = math.prod(batch)
    G, A, Lam = (M.expand(*batch, K, K).reshape(b, K, K) for M in (G, A, Lam))
    return G, A, Lam, batch


def _pinv_result(G: torch.Tensor, A: torch.Tensor, Lam: torch.Tensor, batch: torch.Size) -> NSDMDResult:
    """The "pinv" heuristic: ``P_hat = proj(rownormalise(pinv(G) A))``; no optimiser, so no certificate."""
    b, K = G.shape[0], G.shape[-1]
    Kmat = torch.linalg.pinv(G, hermitian=True) @ A
    s = Kmat.sum(dim=-1, keepdim=True)
    s = torch.where(s.abs() > 1e-300, s, torch.ones_like(s))
    X = project_simplex(Kmat / s)
    P = X.transpose(-1, -2)
    obj = nsdmd_objective(G, A, Lam, P, "paper")
    nan = torch.full((b,), float("nan"), dtype=torch.float64, device=G.device)
    return NSDMDResult(P.reshape(*batch, K, K), obj.reshape(batch), nan.reshape(batch), nan.reshape(batch), 0,
                       torch.ones(batch, dtype=torch.bool, device=G.device), "pinv")


def _quadratic(G: torch.Tensor, A: torch.Tensor, Lam: torch.Tensor, weighting: str) -> _Quadratic:
    """The expanded quadratic of the "paper" or "edmd" objective for ``(b, K, K)`` inputs."""
    b = G.shape[0]
    Ghat, C, W = _quadratic_data(G, A, Lam, weighting)
    H = Ghat.transpose(-1, -2) @ Ghat  # (b, K, K) symmetric PSD
    H = _flush(0.5 * (H + H.transpose(-1, -2)))
    if W is None:
        S = None
        B = Ghat.transpose(-1, -2) @ C
        lam_s = torch.ones(b, dtype=torch.float64, device=G.device)
    else:
        S = W @ W.transpose(-1, -2)
        S = _flush(0.5 * (S + S.transpose(-1, -2)))
        B = Ghat.transpose(-1, -2) @ C @ W.transpose(-1, -2)
        lam_s = torch.linalg.eigvalsh(S)[..., -1]
    c0 = (C**2).sum(dim=(-1, -2))
    lam_h = torch.linalg.eigvalsh(H)[..., -1]
    # Exact Lipschitz constant of grad f = 2 (H X S - B); a hair above it guards against eigvalsh rounding.
    Lip = (2.0 * lam_h * lam_s * (1 + 1e-10)).clamp_min(1e-300).reshape(b, 1, 1)
    return _Quadratic(H, S, B, c0, Lip)


def _start(q: _Quadratic, G: torch.Tensor, A: torch.Tensor, Lam: torch.Tensor, P0: torch.Tensor | None,
           batch: torch.Size) -> torch.Tensor:
    """Feasible starting point ``(b, K, K)``: ``P0'`` projected, else the better of ``I`` and the projected
    unconstrained least-squares solution ``Lam K Lam^-1``."""
    b, K = G.shape[0], G.shape[-1]
    if P0 is not None:
        P0 = _square(P0, "P0", (G, "G"))
        return project_simplex(P0.expand(*batch, K, K).reshape(b, K, K).transpose(-1, -2))
    eye = torch.eye(K, dtype=torch.float64, device=G.device)
    X = eye.expand(b, K, K).clone()
    Lc, info = torch.linalg.cholesky_ex(G)
    if bool((info == 0).all()):
        Kmat = torch.cholesky_solve(A, Lc)
        Lam_c = torch.linalg.cholesky(Lam)
        Xu = torch.cholesky_solve((Lam @ Kmat).transpose(-1, -2), Lam_c).transpose(-1, -2)  # Lam K Lam^-1
        if bool(torch.isfinite(Xu).all()):
            Xu = project_simplex(Xu)
            better = (q.obj_grad(Xu)[0] < q.obj_grad(X)[0]).reshape(b, 1, 1)
            X = torch.where(better, Xu, X)
    return X


_OneSolve = Callable[[int, Callable[[int, float, float], None] | None], int]


def _active_set_one(X: torch.Tensor, q: _Quadratic, cfg: NSDMDOptions) -> _OneSolve:
    """Problem ``i`` by :func:`_active_set_paper` ("paper"), written into ``X[i]``; returns its face solves."""
    def solve(i: int, report: Callable[[int, float, float], None] | None) -> int:
        X[i], n = _active_set_paper(X[i], q.H[i], q.B[i], q.c0[i], _certified_scalar(cfg), report=report)
        return n

    return solve


def _ipm_one(X: torch.Tensor, q: _Quadratic, cfg: NSDMDOptions) -> _OneSolve:
    """Problem ``i`` by :func:`working_set_ipm`, written into ``X[i]``; returns its interior-point iterations."""
    def solve(i: int, report: Callable[[int, float, float], None] | None) -> int:
        S = None if q.S is None else q.S[i]
        X[i], stats = working_set_ipm(X[i], q.H[i], S, q.B[i], q.c0[i], (cfg.rtol, cfg.atol), cfg.max_free,
                                      report=report)
        return stats.iterations

    return solve


def _exact_phase(X: torch.Tensor, q: _Quadratic, cfg: NSDMDOptions, monitor: _Monitor, it0: int,
                 active: torch.Tensor, solve: _OneSolve) -> tuple[int, torch.Tensor]:
    """``solve`` on every ``active`` problem of the batch (``X`` is updated in place); returns ``it0`` plus the
    largest count it reports and the mask of problems left uncertified."""
    b = X.shape[0]
    f_cur, grad_x = q.obj_grad(X)
    gap = _fw_gap(X, grad_x)
    logs: list[list[tuple[int, float, float]]] = [[] for _ in range(b)]
    n_max = 0
    for i in active.nonzero().flatten().tolist():
        log = logs[i]

        def report(n: int, f: float, g: float, log: list[tuple[int, float, float]] = log) -> None:
            log.append((n, f, g))

        n_max = max(n_max, solve(i, report if monitor.on else None))
    # one check per step, reported after the batch is solved (each problem holds its last value)
    certified = _certified_scalar(cfg)
    for r in sorted({n for log in logs for n, _, _ in log if n < n_max}):
        fs, gs, act = f_cur.clone(), gap.clone(), 0
        for i, log in enumerate(logs):
            seen_i = [(f, g) for n, f, g in log if n <= r]
            if seen_i:
                fs[i], gs[i] = seen_i[-1]
            act += bool(active[i]) and not (seen_i and certified(*seen_i[-1]))
        monitor.emit(it0 + r, fs, gs, torch.arange(b, device=X.device) < act)  # only its count is reported
    f_cur, grad_x = q.obj_grad(X)
    gap = _fw_gap(X, grad_x)
    active = active & ~_certified(cfg, f_cur, gap)
    monitor.emit(it0 + n_max, f_cur, gap, active)
    return it0 + n_max, active


def _admm(X: torch.Tensor, q: _Quadratic, cfg: NSDMDOptions, it0: int, budget: int, active: torch.Tensor,
          monitor: _Monitor) -> tuple[torch.Tensor, int, torch.Tensor]:
    """ADMM on the ``active`` problems for up to ``budget`` iterations after ``it0``, checked every
    ``check_every``: ``X = Z`` split, ``Z`` on the simplex rows, the quadratic step ``(2 S ⊗ H + rho I) x = r``
    solved exactly in the cached eigenbases of ``H`` and ``S``. Returns the (feasible) ``Z``, the last iteration
    and the problems still uncertified."""
    lh, Uh = torch.linalg.eigh(q.H)
    if q.S is None:
        Us, lam = None, 2.0 * lh.clamp_min(0.0).unsqueeze(-1)  # (b, K, 1): the same for every column
    else:
        ls, Us = torch.linalg.eigh(q.S)
        lam = 2.0 * lh.clamp_min(0.0).unsqueeze(-1) * ls.clamp_min(0.0).unsqueeze(-2)
    rho = (_ADMM_RHO * lam.amax(dim=(-1, -2), keepdim=True)).clamp_min(1e-300)
    inv = 1.0 / (lam + rho)
    # scaled dual at its fixed point for Z: the first X-step returns Z and the first Z-step is a projected gradient
    # step, so a near-optimal start (the interior point's) stays near-optimal instead of being thrown away
    Z, B2 = X.clone(), 2.0 * q.B
    U = -q.obj_grad(Z)[1] / rho
    it = it0
    for it in range(it0 + 1, it0 + budget + 1) if bool(active.any()) else ():
        T = Uh.transpose(-1, -2) @ (B2 + rho * (Z - U))
        T = (T if Us is None else T @ Us) * inv
        Xn = Uh @ T if Us is None else Uh @ T @ Us.transpose(-1, -2)
        Zn = _project_simplex_michelot(Xn + U)
        a3 = active.reshape(-1, 1, 1)
        U = torch.where(a3, U + Xn - Zn, U)
        Z = torch.where(a3, Zn, Z)
        if (it - it0) % cfg.check_every and it != it0 + budget:
            continue
        f_cur, grad_x = q.obj_grad(Z)
        gap = _fw_gap(Z, grad_x)
        active = active & ~_certified(cfg, f_cur, gap)
        monitor.emit(it, f_cur, gap, active)
        if not bool(active.any()):
            break
    return Z, it, active


def _fista(X: torch.Tensor, q: _Quadratic, cfg: NSDMDOptions, it0: int, active: torch.Tensor, monitor: _Monitor
           ) -> tuple[torch.Tensor, int]:
    """Accelerated projected gradient with adaptive restart on the ``active`` problems for up to ``max_iter``
    iterations after ``it0``, checked every ``check_every``. Returns the iterate and the last iteration."""
    b = X.shape[0]
    Y = X.clone()
    t = torch.ones(b, 1, 1, dtype=torch.float64, device=X.device)
    supports = _Supports(b)
    it = it0
    for it in range(it0 + 1, it0 + cfg.max_iter + 1) if bool(active.any()) else ():
        grad_y = 2.0 * (q.hxs(Y) - q.B)
        Xn = _project_simplex_michelot(Y - grad_y / q.Lip)
        # Adaptive restart: momentum points uphill when <Y - Xn, Xn - X> > 0.
        restart = ((Y - Xn) * (Xn - X)).sum(dim=(-1, -2), keepdim=True) > 0
        tn = 0.5 * (1 + torch.sqrt(1 + 4 * t * t))
        Yn = torch.where(restart, Xn, Xn + ((t - 1) / tn) * (Xn - X))
        tn = torch.where(restart, torch.ones_like(tn), tn)
        a3 = active.reshape(b, 1, 1)
        X, Y, t = torch.where(a3, Xn, X), torch.where(a3, Yn, Y), torch.where(a3, tn, t)
        if (it - it0) % cfg.check_every and it != it0 + cfg.max_iter:
            continue
        f_cur, grad_x = q.obj_grad(X)
        gap = _fw_gap(X, grad_x)
        done = _certified(cfg, f_cur, gap)
        if cfg.polish:
            _polish_stable_supports(X, Y, t, q, cfg, active & ~done, done, f_cur, gap, supports)
        active = active & ~done
        monitor.emit(it, f_cur, gap, active)
        if not bool(active.any()):
            break
    return X, it


def _result(X: torch.Tensor, G: torch.Tensor, A: torch.Tensor, Lam: torch.Tensor, q: _Quadratic, cfg: NSDMDOptions,
            weighting: str, batch: torch.Size, it: int) -> NSDMDResult:
    """The result for the final iterate ``X`` (certificate, projected-gradient norm), warning when it is not
    certified."""
    P = X.transpose(-1, -2)
    obj = nsdmd_objective(G, A, Lam, P, weighting)
    _, grad_x = q.obj_grad(X)
    gap = _fw_gap(X, grad_x)
    pg = q.Lip.reshape(-1) * torch.linalg.matrix_norm(X - project_simplex(X - grad_x / q.Lip))
    converged = gap <= cfg.rtol * obj + cfg.atol
    # The check used the expanded quadratic; the final flag uses the residual-form objective.
    if not bool(converged.all()):
        bad = (~converged).nonzero().flatten().tolist()
        rel = (gap / obj.clamp_min(1e-300))[~converged]
        warnings.warn(
            f"nsdmd ({weighting}) stopped at max_iter = {cfg.max_iter} before the optimality test passed for "
            f"{len(bad)} of {X.shape[0]} problems: duality gap {gap[~converged].max().item():.3e} "
            f"(relative {rel.max().item():.3e}, rtol {cfg.rtol:g}); the iterate is feasible but not optimal",
            ConvergenceWarning,
            stacklevel=3,  # the caller of nsdmd
        )
    K = X.shape[-1]
    return NSDMDResult(P.reshape(*batch, K, K), obj.reshape(batch), gap.reshape(batch), pg.reshape(batch), it,
                       converged.reshape(batch), weighting)


class _Supports:
    """Per problem: the support seen at the last check and the last support polished."""

    def __init__(self, b: int) -> None:
        self.last: list[torch.Tensor | None] = [None] * b
        self.polished: list[torch.Tensor | None] = [None] * b


def _polish_stable_supports(X: torch.Tensor, Y: torch.Tensor, t: torch.Tensor, q: _Quadratic, cfg: NSDMDOptions,
                            running: torch.Tensor, done: torch.Tensor, f_cur: torch.Tensor, gap: torch.Tensor,
                            supports: _Supports) -> None:
    """Once the support of a ``running`` problem is the same at two checks in a row, jump to the exact minimiser
    on that face (:func:`_polish`) when it is no worse; ``X, Y, t, done, f_cur, gap`` are updated in place."""
    for i in running.nonzero().flatten().tolist():
        supp = X[i] > 0
        # nearly stable support (at most _POLISH_CHANGE of it changed since the last check): try the exact face
        # solve; polishing is cheap next to the iterations it saves, and the certificate decides
        last = supports.last[i]
        stable = last is not None and int((supp ^ last).sum()) <= max(1, int(_POLISH_CHANGE * int(supp.sum())))
        supports.last[i] = supp
        polished = supports.polished[i]
        if not stable or (polished is not None and torch.equal(supp, polished)):
            continue
        supports.polished[i] = supp
        Xp = _polish(X[i], q.H[i], None if q.S is None else q.S[i], q.B[i], cfg.max_free)
        if Xp is None:
            continue
        fp, gp = q.problem(i).obj_grad(Xp.unsqueeze(0))
        if bool(fp[0] <= f_cur[i]):
            X[i], Y[i], t[i] = Xp, Xp, 1.0
            gap_p = _fw_gap(Xp.unsqueeze(0), gp)[0]
            done[i] = bool(gap_p <= cfg.rtol * fp[0].clamp_min(0.0) + cfg.atol)
            f_cur[i], gap[i] = fp[0], gap_p  # what the callback reports is the polished iterate
