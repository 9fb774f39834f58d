"""Exact face solves and active-set methods for the simplex-constrained quadratics of NSDMD.

A face is a support pattern ``F`` (``(K, K)`` bool) of the row-stochastic variable ``X``: entries off ``F`` are
zero and every row sums to one. On a face the problem is an equality-constrained QP solved exactly; the active-set
methods move between faces until the face repeats, and the caller certifies the result with the Frank-Wolfe gap.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from .simplex import project_simplex


def _column_face_solve(F: torch.Tensor, H: torch.Tensor, B: torch.Tensor) -> torch.Tensor | None:
    """Minimiser of ``<X, H X> - 2 <B, X>`` on the affine face {X_ij = 0 off F, X 1 = 1}, ``(K, K)``; or None.

    The Hessian is block diagonal by columns, so column ``j`` (free rows ``F_j``) gives
    ``x_j = H_FjFj^-1 (b_j + nu)_Fj`` and the row sums give one ``K x K`` system ``M nu = r`` with
    ``M = sum_j E_j H_FjFj^-1 E_j'``. All columns at once: the ``H_FjFj`` are gathered into a ``(K, m, m)``
    batch (``m = max_j |F_j|``, padded with the identity) and Cholesky-factored together; cost
    ``K m^3 / 3 + K^3 / 3``. On the face the gradient ``2 (H X - B)`` equals ``2 nu_i`` on row ``i``'s free entries.
    """
    K = F.shape[-1]
    dev, dt = H.device, H.dtype
    Ft = F.transpose(0, 1)  # Ft[j, i] = F[i, j]: free rows of column j
    cnt = Ft.sum(dim=1)
    if bool((F.sum(dim=1) == 0).any()):
        return None
    m = int(cnt.max())
    if m == 0:
        return None
    pos = Ft.cumsum(dim=1) - 1
    jj, ii = Ft.nonzero(as_tuple=True)
    idx = torch.zeros(K, m, dtype=torch.long, device=dev)
    idx[jj, pos[jj, ii]] = ii
    valid = torch.arange(m, device=dev)[None, :] < cnt[:, None]  # (K, m)
    vm = valid[:, :, None] & valid[:, None, :]
    Hp = torch.where(vm, H[idx[:, :, None], idx[:, None, :]], torch.eye(m, dtype=dt, device=dev))
    L, info = torch.linalg.cholesky_ex(Hp)
    if bool((info != 0).any()):
        return None
    Hinv = torch.where(vm, torch.cholesky_inverse(L), 0.0)
    bp = torch.where(valid, B.transpose(0, 1).gather(1, idx), 0.0)  # (K, m): b_j restricted to F_j
    hb = (Hinv @ bp.unsqueeze(-1)).squeeze(-1)
    M = torch.zeros(K * K, dtype=dt, device=dev)
    M.index_add_(0, (idx[:, :, None] * K + idx[:, None, :]).reshape(-1), Hinv.reshape(-1))
    r = torch.ones(K, dtype=dt, device=dev)
    r.index_add_(0, idx.reshape(-1), -torch.where(valid, hb, 0.0).reshape(-1))
    nu, info = torch.linalg.solve_ex(M.reshape(K, K), r)
    if int(info) != 0 or not bool(torch.isfinite(nu).all()):
        return None
    xp = hb + (Hinv @ torch.where(valid, nu[idx], 0.0).unsqueeze(-1)).squeeze(-1)
    X = torch.zeros(K, K, dtype=dt, device=dev)
    X[ii, jj] = xp[valid]
    return X if bool(torch.isfinite(X).all()) else None


class _BestIterate:
    """Best feasible iterate (by objective) of one "paper" problem ``<X, HX> - 2<B, X> + c0``, and the face-solve
    count ``n`` that :func:`_active_set_paper` reports and returns."""

    def __init__(self, X: torch.Tensor, H: torch.Tensor, B: torch.Tensor, c0: torch.Tensor, tol: Callable,
                 report: Callable[[int, float, float], None] | None) -> None:
        self.H, self.B, self.c0, self.tol, self.report = H, B, c0, tol, report
        self.best = X
        self.fbest, self.gbest = self.fgap(X)
        self.n = 0

    def fgap(self, Z: torch.Tensor) -> tuple[float, float]:
        g = 2.0 * (self.H @ Z - self.B)
        f = float((Z * (0.5 * g - self.B)).sum() + self.c0)  # <Z, HZ> - 2<B, Z> + c0
        gap = float(((g * Z).sum() - g.min(dim=-1).values.sum()).clamp_min(0.0))
        return f, gap

    def consider(self, Z: torch.Tensor) -> bool:
        """Keep ``Z`` when it is no worse; True when it passes the caller's stopping test."""
        f, gap = self.fgap(Z)
        if self.report is not None:
            self.report(self.n, f, gap)
        if f <= self.fbest:
            self.best, self.fbest, self.gbest = Z, f, gap
        return self.tol(f, gap)


def _active_set_paper(X: torch.Tensor, H: torch.Tensor, B: torch.Tensor, c0: torch.Tensor, tol: Callable,
                      max_pdas: int = 50, max_classic: int = 200,
                      report: Callable[[int, float, float], None] | None = None
                      ) -> tuple[torch.Tensor, int]:
    """Active-set solve of the "paper" problem from a feasible ``X`` ``(K, K)``; returns (best feasible X, face solves).

    Phase 1, primal-dual active set (Hintermüller, Ito & Kunisch 2002, the semismooth Newton method for the
    complementarity ``min(X, Lambda) = 0``): solve on the face, then free every zero entry with a negative
    multiplier ``Lambda_ij = g_ij - 2 nu_i`` and fix every free entry that came out negative -- all at once, so a
    support far from the optimal one is corrected in a few solves. It stops when the face repeats (then the face
    solution is the exact optimum) or at a cycle (PDAS is not globally convergent for non-M-matrix Hessians).
    Phase 2 (after a cycle), the classical monotone primal active set from the last PDAS point: ratio-test steps
    that fix one blocking entry, and at a feasible face minimiser free the most negative multiplier of each row.
    Every candidate is made feasible (clamp + simplex projection) and the best by objective is returned; the
    caller certifies it with the Frank-Wolfe gap (``tol(f, gap) -> bool`` stops early).
    """
    run = _BestIterate(X, H, B, c0, tol, report)
    last = _pdas(run, X, max_pdas)
    if last is not None:
        _primal_active_set(run, last, max_classic)
    return run.best, run.n


def _pdas(run: _BestIterate, X: torch.Tensor, max_pdas: int) -> torch.Tensor | None:
    """Phase 1 of :func:`_active_set_paper`; returns the last PDAS point for phase 2, or None when it is done."""
    H, B = run.H, run.B
    F = X > 0
    seen: set[bytes] = set()
    Xp = X
    for _ in range(max_pdas):
        Xf = _column_face_solve(F, H, B)
        run.n += 1
        if Xf is None:
            return None
        Xp = project_simplex(Xf.clamp_min(0.0))
        if run.consider(Xp):
            return None
        g = 2.0 * (H @ Xf - B)
        nu2 = torch.where(F, g, 0.0).sum(dim=-1, keepdim=True) / F.sum(dim=-1, keepdim=True)
        Fn = (F & (Xf > 0)) | (~F & (g - nu2 < 0))
        Fn = Fn | ((Fn.sum(dim=-1, keepdim=True) == 0) & (Xf == Xf.max(dim=-1, keepdim=True).values))
        if torch.equal(Fn, F):
            break  # the face repeats: Xf is the optimum up to rounding; the certificate decides
        key = Fn.cpu().numpy().tobytes()
        if key in seen:
            break
        seen.add(key)
        F = Fn
    return Xp


def _primal_active_set(run: _BestIterate, Xp: torch.Tensor, max_classic: int) -> None:
    """Phase 2 of :func:`_active_set_paper`: monotone primal active set from ``Xp`` with its tiny entries removed."""
    H, B = run.H, run.B
    Z = torch.where(Xp > 1e-12, Xp, 0.0)
    Z = Z / Z.sum(dim=-1, keepdim=True)
    F = Z > 0
    for _ in range(max_classic):
        Xf = _column_face_solve(F, H, B)
        run.n += 1
        if Xf is None:
            return
        neg = F & (Xf < 0)
        if bool(neg.any()):
            # ratio test: step towards Xf until the first free entry hits zero, and fix it
            ratio = torch.where(neg, Z / (Z - Xf), torch.full_like(Z, float("inf")))
            a = ratio.min()
            hit = neg & (ratio <= a * (1 + 1e-12))
            Z = torch.where(hit, 0.0, (Z + a * (Xf - Z)).clamp_min(0.0))
            F = F & ~hit
            Z = Z * F
            Z = Z / Z.sum(dim=-1, keepdim=True)
            continue
        Z = project_simplex(Xf.clamp_min(0.0))
        if run.consider(Z):
            return
        g = 2.0 * (H @ Z - B)
        mu = torch.where(F, g, torch.full_like(g, float("inf"))).min(dim=-1, keepdim=True).values
        red = torch.where(F, torch.zeros_like(g), g - mu)
        w = red.min(dim=-1, keepdim=True).values
        add = (red == w) & (w < 0)
        if not bool(add.any()):
            return
        F = F | add


def _face_solve(F: torch.Tensor, H: torch.Tensor, S: torch.Tensor | None, B: torch.Tensor) -> torch.Tensor | None:
    """Minimiser of f on the affine face {X_ij = 0 off F, X 1 = 1} (signs unconstrained), ``(K, K)``.

    With ``S = I`` ("paper") the Hessian is block diagonal by columns: :func:`_column_face_solve`.
    Otherwise the KKT system of size ``|F| + K`` with ``Q = 2 (S ⊗ H)_FF``.
    """
    K = F.shape[-1]
    if S is None:
        return _column_face_solve(F, H, B)
    rows, cols = F.nonzero(as_tuple=True)
    nf = rows.numel()
    Q = 2.0 * H[rows][:, rows]
    Q = Q * (S[cols][:, cols] if S is not None else (cols[:, None] == cols[None, :]).to(Q.dtype))
    kkt = torch.zeros(nf + K, nf + K, dtype=H.dtype, device=H.device)
    kkt[:nf, :nf] = Q
    kkt[nf + rows, torch.arange(nf, device=H.device)] = 1.0
    kkt[:nf, nf:] = kkt[nf:, :nf].T
    rhs = torch.cat([2.0 * B[rows, cols], torch.ones(K, dtype=H.dtype, device=H.device)])
    sol, info = torch.linalg.solve_ex(kkt, rhs)
    if int(info) != 0 or not bool(torch.isfinite(sol).all()):
        return None
    X = torch.zeros(K, K, dtype=H.dtype, device=H.device)
    X[rows, cols] = sol[:nf]
    return X


def _polish(X: torch.Tensor, H: torch.Tensor, S: torch.Tensor | None, B: torch.Tensor, max_free: int,
            rounds: int = 3) -> torch.Tensor | None:
    """A few primal active-set rounds started from the support of the FISTA iterate ``X`` ``(K, K)``.

    Each round solves the equality-constrained QP on the current face exactly (KKT system of size
    ``|F| + K`` with ``Q = 2 (S ⊗ H)_FF``); negative entries leave the face, and, once feasible, the
    zero entry with the most negative reduced gradient in each row enters it. Returns a feasible
    ``X`` (rows on the simplex) or None. Skipped when ``|F| > max_free`` (cost ``O(|F|^3)``).
    """
    F = X > 0
    best = None
    for _ in range(rounds):
        if int(F.sum()) > max_free:
            return best
        Xf = _face_solve(F, H, S, B)
        if Xf is None:
            return best
        neg = F & (Xf < 0)
        if bool(neg.any()):
            F = F & ~neg
            F = F | (F.sum(dim=-1, keepdim=True) == 0) & (X == X.max(dim=-1, keepdim=True).values)
            continue
        best = project_simplex(Xf.clamp_min(0.0))  # removes rounding in the row sums; a no-op otherwise
        g = 2.0 * ((H @ best) if S is None else (H @ best @ S)) - 2.0 * B
        mu = torch.where(F, g, torch.full_like(g, float("inf"))).min(dim=-1, keepdim=True).values
        red = torch.where(F, torch.zeros_like(g), g - mu)
        worst = red.min(dim=-1, keepdim=True)
        add = (red == worst.values) & (worst.values < -1e-12 * g.abs().max())
        if not bool(add.any()):
            return best
        F = F | add
    return best
