"""Primal-dual interior point on a working set, for the simplex-constrained quadratics of NSDMD.

One problem: ``min f(X) = <X, H X S> - 2 <B, X> + c0`` over row-stochastic ``X`` (``(K, K)``, every row on the
probability simplex); ``S`` None is the identity (the "paper" weighting). A working set ``W`` (``(K, K)`` bool) holds
the entries allowed to be non-zero. On ``W`` the problem is the QP ``min 1/2 x'Qx + q'x`` s.t. ``E x = 1``,
``x >= 0`` with ``Q = 2 (S ⊗ H)_WW``, ``q = -2 B_W`` and ``E`` the row-membership matrix; Mehrotra's
predictor-corrector solves it (:func:`_mehrotra`). Each Newton system ``(Q + Z/X) dx - E'dy = r`` is reduced to the
``K x K`` Schur complement ``E (Q + Z/X)^-1 E'``:

* "paper": ``Q`` is block diagonal by the columns of ``X`` (block ``2 H_FjFj`` for the rows ``F_j`` of column ``j`` in
  ``W``): batched Cholesky factorisations of the blocks, columns of similar size padded together
  (:class:`_ColumnBlocks`), ``sum_j |F_j|^3 / 3 + K^3 / 3`` per iteration;
* "edmd": ``Q`` is dense, one Cholesky of size ``|W|`` (:class:`_DenseBlock`), ``|W|^3 / 3`` per iteration.

Why an interior point: ``H = Ghat'Ghat`` is often numerically singular (bumps without data, overlapping bumps:
cond(G) squared), so the face solves of an active-set method hit singular blocks and first-order methods crawl; the
barrier term ``Z/X > 0`` keeps every system positive definite, and the iteration count hardly depends on cond(H).
The Newton steps keep the row sums at rounding level (the certificate needs them), see :func:`_newton`.

Working set (:func:`working_set_ipm`): the support of the start and the entries of smallest gradient per row. After
each round, the entries outside ``W`` with a negative reduced cost ``g_ij - <g_i, x_i>`` enter (the most negative
first) and the entries that sit at zero leave; the next round restarts from the last point. Rounds before the last
are solved only to a fraction of the last gap. When no entry enters after a round solved to full accuracy, the
restricted optimum satisfies the optimality conditions of the full problem; the caller certifies every answer with
the Frank-Wolfe duality gap over all ``K^2`` entries.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from .simplex import project_simplex

_STEP = 0.995  # fraction of the way to the boundary an interior step may go
_MAX_IPM = 120  # Mehrotra iterations per round: a safety cap, far above what a round needs
_BUCKET = 0.75  # columns down to this fraction of a bucket's largest share its padded blocks
_SHIFT = 10.0  # warm start after W changes: x and z are lifted by this many sqrt(mu) off the boundary
_LEAVE = 0.1  # an entry with x < _LEAVE * z (scaled) at a round's end leaves W (it sits at zero)
# entries per row taken into W at the start / added per round: the "paper" blocks are cheap, the dense "edmd"
# system costs |W|^3, so it grows slowly
_SEED = {"paper": 16, "edmd": 4}
_GROW = {"paper": 32, "edmd": 4}


def _flush(Q: torch.Tensor) -> torch.Tensor:
    """``Q`` ``(..., m, m)`` with entries below ``1e-150`` of each matrix's largest set to 0 (in place): far-apart
    bumps give entries down to the subnormal range, where arithmetic is many times slower (benchmarks/SCALING.md);
    the change is far below rounding."""
    return Q.masked_fill_(Q.abs() < 1e-150 * Q.abs().amax(dim=(-1, -2), keepdim=True), 0.0)


class _Bucket:
    """Columns of similar size of the "paper" QP: one ``(m, m)`` block ``2 H_FjFj`` per column (local index ``c``),
    padded with the identity to the largest ``m`` of the bucket; ``pos`` is an entry's place in its column."""

    def __init__(self, H: torch.Tensor, rows: torch.Tensor, c: torch.Tensor, pos: torch.Tensor, nc: int, K: int
                 ) -> None:
        dev = H.device
        m = int(pos.max()) + 1
        self.shape = (nc, m)
        self.slot = c * m + pos  # entry -> place in the padded (nc, m) layout
        idx = torch.zeros(nc * m, dtype=torch.long, device=dev)
        idx[self.slot] = rows
        valid = torch.zeros(nc * m, dtype=torch.bool, device=dev)
        valid[self.slot] = True
        idx, valid = idx.view(nc, m), valid.view(nc, m)
        vm = valid[:, :, None] & valid[:, None, :]
        self.Q = _flush(torch.where(vm, 2.0 * H[idx[:, :, None], idx[:, None, :]], 0.0))
        self.pad_one = (~valid).to(H.dtype).reshape(-1)  # 1 on the diagonal of padded slots: blocks stay definite
        self.in_block = vm.reshape(-1).nonzero().squeeze(1)  # the (valid, valid) places of the padded blocks
        self.schur_at = (idx[:, :, None] * K + idx[:, None, :]).reshape(-1)[self.in_block]
        self.Qi = self.Q

    def pad(self, v: torch.Tensor) -> torch.Tensor:
        out = torch.zeros(self.shape[0] * self.shape[1], dtype=v.dtype, device=v.device)
        out[self.slot] = v
        return out.view(*self.shape, 1)

    def factor(self, d: torch.Tensor, M: torch.Tensor) -> bool:
        """Factor ``Q + diag(d)`` and add ``E (Q + D)^-1 E'`` into ``M`` (``(K * K,)``); False if not definite."""
        diag = (self.pad(d).reshape(-1) + self.pad_one).view(self.shape)
        L, info = torch.linalg.cholesky_ex(self.Q + torch.diag_embed(diag))
        if bool((info != 0).any()):
            return False
        # padded slots decouple (zero off-diagonal), so their identity block never mixes into a valid slot
        self.Qi = torch.cholesky_inverse(L)
        M.index_add_(0, self.schur_at, self.Qi.reshape(-1)[self.in_block])
        return True


class _ColumnBlocks:
    """``Q + diag(d)`` of the "paper" QP on entries ``(rows, cols)`` (sorted by column, then row): ``Q`` is block
    diagonal, one block per column of ``X``; columns are grouped in :class:`_Bucket` s of similar size so padding
    to the largest column costs little (column sizes vary by 10x: poorly determined columns take many rows)."""

    def __init__(self, H: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, K: int) -> None:
        cnt = torch.bincount(cols, minlength=K)
        pos = torch.arange(cols.numel(), device=H.device) - (torch.cumsum(cnt, 0) - cnt)[cols]
        order = torch.argsort(cnt, descending=True, stable=True)
        sizes = cnt[order].tolist()
        self.K, self.parts = K, []
        start = 0
        while start < K and sizes[start] > 0:
            stop = start + 1
            # a bucket holds the columns within _BUCKET of its largest; all small columns share the last one
            while stop < K and sizes[stop] > 0 and (sizes[stop] >= _BUCKET * sizes[start] or sizes[start] <= 16):
                stop += 1
            local = torch.full((K,), -1, dtype=torch.long, device=H.device)
            local[order[start:stop]] = torch.arange(stop - start, device=H.device)
            ent = (local[cols] >= 0).nonzero().squeeze(1)
            self.parts.append((ent, _Bucket(H, rows[ent], local[cols[ent]], pos[ent], stop - start, K)))
            start = stop

    def _apply(self, v: torch.Tensor, inverse: bool) -> torch.Tensor:
        out = torch.empty_like(v)
        for ent, bk in self.parts:
            out[ent] = ((bk.Qi if inverse else bk.Q) @ bk.pad(v[ent])).reshape(-1)[bk.slot]
        return out

    def matvec(self, x: torch.Tensor) -> torch.Tensor:
        return self._apply(x, False)

    def factor(self, d: torch.Tensor) -> torch.Tensor | None:
        """Factor ``Q + diag(d)``; returns the Schur complement ``(K, K)`` or None when a block is not definite."""
        M = torch.zeros(self.K * self.K, dtype=d.dtype, device=d.device)
        if not all(bk.factor(d[ent], M) for ent, bk in self.parts):
            return None
        return M.view(self.K, self.K)

    def solve(self, r: torch.Tensor) -> torch.Tensor:
        return self._apply(r, True)


class _DenseBlock:
    """``Q + diag(d)`` of the "edmd" QP, ``Q = 2 H_rr ∘ S_cc`` (``|W| x |W|``), and its Schur complement."""

    def __init__(self, H: torch.Tensor, S: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, K: int) -> None:
        self.Q = _flush(2.0 * H[rows][:, rows] * S[cols][:, cols])
        self.rows, self.K = rows, K
        n = rows.numel()
        self.Et = torch.zeros(n, K, dtype=H.dtype, device=H.device)
        self.Et[torch.arange(n, device=H.device), rows] = 1.0
        self.L = torch.empty_like(self.Q)  # reused by every factorisation (the largest array here)

    def matvec(self, x: torch.Tensor) -> torch.Tensor:
        return self.Q @ x

    def factor(self, d: torch.Tensor) -> torch.Tensor | None:
        self.L.copy_(self.Q).diagonal().add_(d)
        L, info = torch.linalg.cholesky_ex(self.L)
        if int(info) != 0:
            return None
        self.L = L
        Y = torch.linalg.solve_triangular(L, self.Et, upper=False)  # L^-1 E': the Schur complement is Y'Y
        return Y.t() @ Y

    def solve(self, r: torch.Tensor) -> torch.Tensor:
        # two triangular solves: cholesky_solve copies the factor on every call
        t = torch.linalg.solve_triangular(self.L, r.unsqueeze(-1), upper=False)
        return torch.linalg.solve_triangular(self.L.t(), t, upper=True).squeeze(-1)


_Block = _ColumnBlocks | _DenseBlock
_Point = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # (x, y, z) of the restricted QP


def _to_boundary(v: torch.Tensor, dv: torch.Tensor) -> float:
    """Largest ``a <= 1`` with ``v + a dv >= 0`` (``v > 0``)."""
    return min(1.0, float(torch.where(dv < 0, -v / dv, float("inf")).min()))


class _Rows:
    """Row sums ``E v`` of entry vectors (entry ``e`` lies in row ``rows[e]``)."""

    def __init__(self, rows: torch.Tensor, K: int) -> None:
        self.rows, self.K = rows, K

    def __call__(self, v: torch.Tensor) -> torch.Tensor:
        return torch.zeros(self.K, dtype=v.dtype, device=v.device).index_add_(0, self.rows, v)


def _newton(blk: _Block, LM: torch.Tensor, E: _Rows, x: torch.Tensor, z: torch.Tensor, rd: torch.Tensor,
            rp: torch.Tensor, rc: torch.Tensor) -> _Point:
    """Newton direction ``(dx, dy, dz)`` of the restricted KKT system with complementarity target ``rc``
    (``Z dx + X dz = rc``), from the factored block system and Schur complement ``LM``."""
    t = blk.solve(rc / x - rd)
    dy = torch.cholesky_solve((-rp - E(t)).unsqueeze(-1), LM).squeeze(-1)
    dx = t + blk.solve(dy[E.rows])
    # E dx = -rp exactly: near the end the Schur complement is badly conditioned (degenerate faces), and the row
    # sums must stay at rounding level for the certificate; the correction is spread in proportion to x
    dx -= ((E(dx) + rp) / E(x))[E.rows] * x
    return dx, dy, (rc - z * dx) / x


def _centre(blk: _Block, q: torch.Tensor, E: _Rows) -> _Point:
    """Start: ``x`` the centre of each row's face, ``y`` below every reduced gradient so that ``z >= 1``."""
    x = 1.0 / E(torch.ones_like(q))[E.rows]
    g = blk.matvec(x) + q
    y = torch.full((E.K,), float("inf"), dtype=q.dtype, device=q.device).scatter_reduce_(0, E.rows, g, "amin") - 1.0
    return x, y, g - y[E.rows]


def _mehrotra(blk: _Block, q: torch.Tensor, c0: float, rows: torch.Tensor, K: int, tol: tuple[float, float],
              start: _Point | None = None) -> tuple[_Point, int]:
    """Mehrotra predictor-corrector for ``min 1/2 x'Qx + q'x + c0`` s.t. ``E x = 1, x >= 0`` (scaled to O(1) by the
    caller), from ``start`` (a point of an earlier call, possibly lifted) or the centre.

    Stops when the complementarity ``x'z`` is below ``tol = (rtol, atol)`` at the current objective with a 1000x
    margin and the row sums are one to ``1e-13`` (with vanishing residuals ``x'z`` bounds the objective error of the
    restricted problem, and so about the Frank-Wolfe gap), when a step stalls or a factorisation fails, or after
    ``_MAX_IPM`` iterations. Returns the last point (``x > 0``) and the iterations.
    """
    E = _Rows(rows, K)
    x, y, z = _centre(blk, q, E) if start is None else start
    n, it = q.numel(), 0
    for it in range(1, _MAX_IPM + 1):  # noqa: B007 -- the count is returned
        g = blk.matvec(x) + q
        rd, rp, xz = g - y[rows] - z, E(x) - 1.0, float(x @ z)
        f = float(0.5 * (x @ (g + q))) + c0
        if xz <= 1e-3 * (tol[0] * max(f, 0.0) + tol[1]) and float(rp.abs().max()) <= 1e-13:
            break
        M = blk.factor(z / x)
        if M is None:
            break
        LM, info = torch.linalg.cholesky_ex(M)
        if int(info) != 0:
            break
        dxa, _, dza = _newton(blk, LM, E, x, z, rd, rp, -x * z)  # predictor (affine scaling)
        aa = min(_to_boundary(x, dxa), _to_boundary(z, dza))
        sigma = (float((x + aa * dxa) @ (z + aa * dza)) / xz) ** 3
        dx, dy, dz = _newton(blk, LM, E, x, z, rd, rp, sigma * xz / n - x * z - dxa * dza)  # corrector
        a = _STEP * min(_to_boundary(x, dx), _to_boundary(z, dz))
        if a < 1e-10:
            break
        x, y, z = x + a * dx, y + a * dy, z + a * dz
    return (x, y, z), it


@dataclass
class WorkingSetStats:
    """What :func:`working_set_ipm` did: interior-point iterations over all rounds, rounds, final ``|W|``."""

    iterations: int = 0
    rounds: int = 0
    size: int = 0


class _Problem:
    """One problem ``<X, H X S> - 2 <B, X> + c0`` (``S`` None: the identity) and its certificate test."""

    def __init__(self, H: torch.Tensor, S: torch.Tensor | None, B: torch.Tensor, c0: torch.Tensor,
                 tol: tuple[float, float]) -> None:
        self.H, self.S, self.B, self.c0, self.tol = H, S, B, float(c0), tol
        self.kind = "paper" if S is None else "edmd"
        scale = float(torch.linalg.eigvalsh(H)[-1])
        if S is not None:
            scale *= float(torch.linalg.eigvalsh(S)[-1])
        self.scale = max(scale, 1e-300)  # the restricted QPs are solved with Q scaled to norm ~1

    def grad(self, X: torch.Tensor) -> torch.Tensor:
        HX = self.H @ X
        return 2.0 * ((HX if self.S is None else HX @ self.S) - self.B)

    def fgap(self, X: torch.Tensor) -> tuple[float, float, torch.Tensor]:
        """Objective, Frank-Wolfe gap ``<g, X> - sum_i min_j g_ij`` and gradient of a feasible ``X``."""
        g = self.grad(X)
        f = float((X * (0.5 * g - self.B)).sum()) + self.c0
        return f, float(((g * X).sum() - g.min(dim=-1).values.sum()).clamp_min(0.0)), g

    def certified(self, f: float, gap: float) -> bool:
        return gap <= self.tol[0] * max(f, 0.0) + self.tol[1]

    def restrict(self, rows: torch.Tensor, cols: torch.Tensor) -> tuple[_Block, torch.Tensor]:
        """The scaled QP on the entries ``(rows, cols)``: its block system and linear term."""
        K, Hs = self.H.shape[-1], self.H / self.scale
        blk: _Block = _ColumnBlocks(Hs, rows, cols, K) if self.S is None else _DenseBlock(Hs, self.S, rows, cols, K)
        return blk, -2.0 * self.B[rows, cols] / self.scale


def working_set_ipm(X0: torch.Tensor, H: torch.Tensor, S: torch.Tensor | None, B: torch.Tensor, c0: torch.Tensor,
                    tol: tuple[float, float], max_free: int, max_rounds: int = 100,
                    report: Callable[[int, float, float], None] | None = None
                    ) -> tuple[torch.Tensor, WorkingSetStats]:
    """Working-set interior point for one problem from a feasible ``X0`` ``(K, K)``; returns the first certified
    ``X`` (rows projected onto the simplex), else the one of lowest objective, and its :class:`WorkingSetStats`.

    It stops once ``gap <= rtol * max(f, 0) + atol`` (``tol = (rtol, atol)``), when no entry has a negative reduced
    cost after a round solved to full accuracy, before a dense ("edmd") round with more than ``max_free`` entries,
    or after ``max_rounds`` rounds. ``report(iterations, f, gap)`` is called after every round. Early rounds are
    solved only to a fraction of the last gap (they only have to find the working set); after ``W`` changes the
    interior point restarts from the last point lifted off the boundary. Every row of ``W`` keeps its largest
    entry, so the restricted problem is always feasible.
    """
    pb = _Problem(H, S, B, c0, tol)
    fbest, gbest, g = pb.fgap(X0)
    best, stats = X0, WorkingSetStats()
    if pb.certified(fbest, gbest):
        return best, stats
    K = X0.shape[-1]
    W = X0 > 0
    W.scatter_(1, g.topk(min(K, _SEED[pb.kind]), dim=1, largest=False).indices, True)
    loose = gbest  # the tolerance of the next round: a fraction of the last gap, 0 = full accuracy
    point: _Point | None = None
    rows = cols = torch.empty(0, dtype=torch.long, device=X0.device)
    changed = True  # W differs from the working set of `point` (entries can enter and leave in the same round)
    while stats.rounds < max_rounds and (S is None or int(W.sum()) <= max_free):
        if changed:
            cols_new, rows_new = W.t().nonzero(as_tuple=True)  # by column, then row (the column blocks' order)
            blk, qv = pb.restrict(rows_new, cols_new)
            point = None if point is None else _warm(point, (rows, cols), (rows_new, cols_new), K)
            rows, cols, changed = rows_new, cols_new, False
        point, it = _mehrotra(blk, qv, pb.c0 / pb.scale, rows, K, (tol[0], max(tol[1], loose) / pb.scale), point)
        stats.iterations, stats.rounds, stats.size = stats.iterations + it, stats.rounds + 1, rows.numel()
        X = torch.zeros_like(X0)
        X[rows, cols] = point[0].clamp_min(0.0)
        X = project_simplex(X)
        f, gap, g = pb.fgap(X)
        if report is not None:
            report(stats.iterations, f, gap)
        if pb.certified(f, gap):
            return X, stats  # even when an earlier round's objective is lower by rounding: that one is uncertified
        if f <= fbest:
            best, fbest = X, f
        add = _entering(X, g, W, _GROW[pb.kind], 1e-2 * (tol[0] * max(f, 0.0) + tol[1]) / K)
        if not bool(add.any()):
            if loose == 0.0:
                break  # optimal on W up to the interior point's accuracy: nothing more to add
            loose = 0.0  # the same working set to full accuracy: continue from where it stopped
            continue
        W = (W | add) & ~_leaving(point, rows, cols, K)
        loose, changed = gap, True
    return best, stats


def _warm(point: _Point, old: tuple[torch.Tensor, torch.Tensor], new: tuple[torch.Tensor, torch.Tensor], K: int
          ) -> _Point:
    """The last interior point moved to a new working set: kept entries keep ``x, z``, new ones start at zero, and
    all are lifted by ``_SHIFT sqrt(mu)`` (an interior point restarted on the boundary stalls)."""
    x0, y0, z0 = point
    where = torch.full((K, K), -1, dtype=torch.long, device=x0.device)
    where[old[0], old[1]] = torch.arange(old[0].numel(), device=x0.device)
    at = where[new[0], new[1]]
    kept = at >= 0
    lift = _SHIFT * max(float(x0 @ z0) / x0.numel(), 1e-30) ** 0.5
    x = torch.full((new[0].numel(),), lift, dtype=x0.dtype, device=x0.device)
    z = x.clone()
    x[kept] += x0[at[kept]]
    z[kept] += z0[at[kept]]
    return x, y0, z


def _entering(X: torch.Tensor, g: torch.Tensor, W: torch.Tensor, per_row: int, floor: float) -> torch.Tensor:
    """Entries outside ``W`` with a negative reduced cost ``g_ij - <g_i, x_i>`` below ``-min(floor, 1e-13 max_j
    |g_ij|)`` (``floor``: a share of the certificate's tolerance per row), at most ``per_row`` per row, the most
    negative first; ``(K, K)`` bool."""
    ref = (g * X).sum(dim=-1, keepdim=True)
    tol = (1e-13 * g.abs().amax(dim=-1, keepdim=True)).clamp_max(floor)
    red = torch.where(W, torch.zeros_like(g), g - ref)
    vals, idx = red.topk(min(per_row, g.shape[-1]), dim=-1, largest=False)
    return torch.zeros_like(W).scatter_(1, idx, vals < -tol)


def _leaving(point: _Point, rows: torch.Tensor, cols: torch.Tensor, K: int) -> torch.Tensor:
    """Entries of ``W`` that sit at zero at the end of a round (``x < _LEAVE z``), except each row's largest:
    ``(K, K)`` bool. Dropping them keeps the dense systems small; one that is needed again re-enters."""
    x, _, z = point
    xmax = torch.zeros(K, dtype=x.dtype, device=x.device).scatter_reduce_(0, rows, x, "amax")
    drop = (x < _LEAVE * z) & (x < xmax[rows])
    out = torch.zeros(K, K, dtype=torch.bool, device=x.device)
    out[rows[drop], cols[drop]] = True
    return out
