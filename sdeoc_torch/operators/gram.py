"""Streaming Gram matrices ``G``, ``A`` from one-step data, in constant memory and exactly mergeable."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from .._validation import check_device, check_finite, check_int
from ..bases import GaussianRBF
from ..errors import ValidationError

__all__ = ["GramAccumulator"]


_F64_TINY = torch.finfo(torch.float64).tiny
_SQRT_TINY = math.sqrt(_F64_TINY)  # the basis flushes values <= this to 0 (GaussianRBF forward semantics)
_LOG_SQRT_TINY = math.log(_SQRT_TINY)  # -354.4
_ARG_FLOOR = -700.0  # exp(-700) = 9.9e-305 is a normal number: exp stays on its fast path (no subnormal/underflow)


class _RBFPlan:
    """GEMM operands for summing Gaussian-RBF features over realisations, one cache-sized block at a time.

    With ``z = y - ref`` (``ref`` the centres' midpoint, as in :meth:`GaussianRBF.forward`) the exponent is
    ``-0.5 sum_d w_kd (z_d - c_kd)^2 = [z^2, z, 1] @ rhs`` with ``rhs = [-0.5 w; w c; -0.5 sum_d w c^2]``
    (``(2n + 1, K)``), so one GEMM with the bias folded in writes the exponent and ``exp_`` runs in place.
    Per block the exact range of the exponent over the block's bounding box of ``z`` decides (a) which centres
    cannot reach ``sqrt(tiny)`` anywhere in the block (their features are flushed to 0 by the basis; we skip
    them, which is exact), and (b) whether any exponent can fall below -700 (only then a clamp pass is needed to
    keep ``exp`` off its much slower underflow path).
    """

    def __init__(self, basis: Any, device: torch.device) -> None:
        c = basis.centers.detach().to(dtype=torch.float64, device=device)
        w = basis.widths.detach().to(dtype=torch.float64, device=device).reciprocal().square()
        self.ref = 0.5 * (c.amax(dim=0) + c.amin(dim=0))
        self.c = c - self.ref  # (K, n)
        self.w = w  # (K, n)
        const = -0.5 * (self.c * self.c * w).sum(dim=1, keepdim=True)
        self.rhs_t = torch.cat([-0.5 * w, w * self.c, const], dim=1).contiguous()  # (K, 2n + 1); rows sliceable
        self.K, self.n = c.shape

    def arg_bounds(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact max and min of the exponent over boxes ``[lo, hi]`` (``(nb, n)`` each, in z) -> ``(nb, K)`` x 2."""
        amax = torch.zeros(lo.shape[0], self.K, dtype=lo.dtype, device=lo.device)
        amin = torch.zeros_like(amax)
        for d in range(self.n):  # one dimension at a time: (nb, K) temporaries only
            c, w = self.c[:, d], -0.5 * self.w[:, d]
            a, b = lo[:, d : d + 1] - c, c - hi[:, d : d + 1]  # (nb, K)
            near = torch.maximum(a, b).clamp_(min=0.0)
            far = torch.maximum(a.neg_(), b.neg_())
            amax.addcmul_(near.square_(), w)
            amin.addcmul_(far.square_(), w)
        return amax, amin


def _is_plain_rbf(basis: Any) -> bool:
    return isinstance(basis, GaussianRBF) and type(basis)._features is GaussianRBF._features


class _SeparablePlan:
    """Tensor-product structure of a Gaussian-RBF grid: centres ``c_k = (u_1[i_1], ..., u_n[i_n])`` with the last
    index fastest (as :meth:`GaussianRBF.grid` lays them out) and widths that depend on the dimension only. Then
    ``psi_k(y) = prod_d phi_d(y_d)[i_d]`` with ``phi_d(y_d) = exp(-(y_d - u_d)^2 / (2 s_d^2))``: a point needs
    ``sum_d q_d`` exponentials and ``K`` products instead of ``K`` exponentials and a ``(2n + 1)``-deep GEMM.
    Factors and partial products below ``sqrt(tiny)`` are flushed to 0, which is exactly the basis' own flush
    (every other factor is <= 1, so such a product could only end below ``sqrt(tiny)``)."""

    def __init__(self, axes: list[torch.Tensor], inv2s2: torch.Tensor) -> None:
        self.axes = axes  # n tensors (q_d,)
        self.inv2s2 = inv2s2  # (n,)  1 / (2 s_d^2)

    @staticmethod
    def detect(basis: Any, device: torch.device) -> _SeparablePlan | None:
        c = basis.centers.detach().to(dtype=torch.float64, device=device)
        s = basis.widths.detach().to(dtype=torch.float64, device=device)
        K, n = c.shape
        # widths shared along each dimension (to rounding: grid() computes them per centre)
        if n < 2 or not torch.allclose(s, s[:1].expand_as(s), rtol=1e-13, atol=0.0):
            return None
        axes = [torch.unique(c[:, d]) for d in range(n)]
        if math.prod(int(a.numel()) for a in axes) != K:
            return None
        grid = torch.cartesian_prod(*axes).reshape(K, n)
        if not torch.equal(grid, c):
            return None
        return _SeparablePlan(axes, 0.5 / s[0].square())

    def factors(self, y: torch.Tensor) -> list[torch.Tensor]:
        """``(..., n) -> [(..., q_d)]``: the 1-D factors, flushed below ``sqrt(tiny)``."""
        out = []
        for d, u in enumerate(self.axes):
            f = (y[..., d : d + 1] - u).square_().mul_(-self.inv2s2[d]).clamp_(min=_ARG_FLOOR).exp_()
            out.append(torch.threshold_(f, _SQRT_TINY, 0.0))
        return out

    def realisation_sums(self, y: torch.Tensor) -> torch.Tensor:
        """``y`` ``(b, r, n)`` -> ``sum_l psi(y_bl)`` ``(b, K)``.

        The first ``n - 1`` factors are multiplied out (flushed below ``sqrt(tiny)``, like the basis), and the sum
        over realisations with the last factor is one batched GEMM: ``(b, K / q_n, r) @ (b, r, q_n)``. Products
        inside that GEMM are not flushed one by one, so an entry can differ from the sum of flushed features by at
        most ``r * sqrt(tiny)`` (absolute), and no product is subnormal (both factors are >= ``sqrt(tiny)``).
        """
        fs = self.factors(y)
        head = fs[0]
        for f in fs[1:-1]:
            head = (head[..., :, None] * f[..., None, :]).flatten(-2)
            torch.threshold_(head, _SQRT_TINY, 0.0)
        return torch.bmm(head.transpose(1, 2), fs[-1]).flatten(1)


class GramAccumulator:
    """Accumulate ``G = (1/N) sum_i Psi(x_i) Psi(x_i)'`` and ``A = (1/(N R)) sum_i sum_l Psi(x_i) Psi(y_i^l)'``.

    basis: module mapping ``(B, n) -> (B, K)``; dtype: accumulator dtype (float64 by default, also the
    dtype the basis is evaluated in); max_elements: cap on the ``(rows, K)`` feature block evaluated
    at once (default ``2**17`` = 1 MiB of float64, sized to stay in a core's L2 cache), so working memory
    is ``O(max_elements + K^2)`` plus ``O(chunk)`` whatever ``N`` and ``R``; fast: use the Gaussian-RBF
    kernel (:class:`~sdeoc_torch.bases.GaussianRBF`, float64) described in :meth:`_update_rbf`, which
    gives the same sums as evaluating ``basis`` (``fast=False``, the path for any other basis).

    Bookkeeping (exact when a state's R realisations are split over several chunks): we keep the
    pair-weighted sums ``S_xx = sum_chunks Rc * sum_b Psi(x_b) Psi(x_b)'`` and
    ``S_xy = sum_chunks sum_b Psi(x_b) (sum_l Psi(y_bl))'`` and the pair count ``n_pairs = sum B * Rc``.
    Then ``G = S_xx / n_pairs`` and ``A = S_xy / n_pairs``: with R realisations per state
    ``S_xx / n_pairs = (R sum_i Psi Psi') / (N R)``, so every initial state counts exactly once in ``G``
    however its realisations are chunked (a weight ``Rc / R`` per appearance). With unequal
    realisation counts both matrices are the same pair-weighted averages (a weighted least squares).
    The sums over realisations are taken before the GEMM: one ``(K, B) x (B, K)`` product per block.
    Partial results from several workers add exactly in their counts (integers) and up to float64
    rounding in the sums: :meth:`merge`, :meth:`state_dict`.

    Attributes: ``G``, ``A``: ``(K, K)``; ``n_pairs``: pairs seen; ``n_states``: initial states seen
    (rows of chunks whose ``new_states`` is True, i.e. first appearance of a state); ``evaluated`` /
    ``skipped``: successor features computed with ``exp`` / skipped as provably zero (fast path).
    """

    def __init__(self, basis: nn.Module | Any, dtype: torch.dtype = torch.float64, max_elements: int = 2**17,
                 fast: bool = True) -> None:
        if not callable(basis):
            raise ValidationError(f"basis must be callable (B, n) -> (B, K), got {type(basis).__name__}")
        if dtype not in (torch.float64, torch.float32):
            raise ValidationError(f"dtype must be torch.float64 or torch.float32, got {dtype}")
        self.basis = basis
        self.dtype = dtype
        self.max_elements = check_int(max_elements, "max_elements", minimum=1)
        self.fast = bool(fast)
        self.K: int | None = int(basis.K) if hasattr(basis, "K") else None
        self.n: int | None = int(basis.n) if hasattr(basis, "n") else None
        self.S_xx: torch.Tensor | None = None
        self.S_xy: torch.Tensor | None = None
        self.n_pairs = 0
        self.n_states = 0
        #: realisation features evaluated with exp / skipped as provably below sqrt(tiny) (fast path only)
        self.evaluated = 0
        self.skipped = 0
        self._plan: _RBFPlan | None = None
        self._plan_key: tuple | None = None
        self._sep: _SeparablePlan | None = None
        self._sep_key: tuple | None = None
        self._buf: torch.Tensor | None = None

    # -- accumulation
    def _features(self, z: torch.Tensor) -> torch.Tensor:
        out = self.basis(z.to(self.dtype))
        if out.dim() != 2 or out.shape[0] != z.shape[0]:
            raise ValidationError(f"basis must map (B, n) -> (B, K); got {tuple(out.shape)} for {tuple(z.shape)}")
        return out.to(self.dtype)

    def _init(self, K: int, device: torch.device) -> None:
        if self.K is not None and K != self.K:
            raise ValidationError(f"basis returned K = {K} features, expected {self.K}")
        self.K = K
        if self.S_xx is None:
            self.S_xx = torch.zeros(K, K, dtype=self.dtype, device=device)
            self.S_xy = torch.zeros(K, K, dtype=self.dtype, device=device)

    def update(self, chunk: Any) -> None:
        """Add a :class:`~sdeoc_torch.data.OneStepChunk` (uses ``chunk.x`` ``(B, n)``, ``chunk.y`` ``(B, Rc, n)``)."""
        if not (hasattr(chunk, "x") and hasattr(chunk, "y")):
            raise ValidationError(f"chunk must have x (B, n) and y (B, Rc, n), got {type(chunk).__name__}")
        self.update_xy(chunk.x, chunk.y, new_states=bool(getattr(chunk, "new_states", True)))

    @torch.no_grad()
    def update_xy(self, x: torch.Tensor, y: torch.Tensor, new_states: bool = True) -> None:
        """Add states ``x`` ``(B, n)`` with successors ``y`` ``(B, Rc, n)`` (Rc realisations each).

        ``new_states``: False when these states already appeared in an earlier chunk (more of their
        realisations); only the state count depends on it, the sums are right either way.
        """
        for t, nm in ((x, "x"), (y, "y")):
            if not isinstance(t, torch.Tensor) or not t.is_floating_point():
                raise ValidationError(f"{nm} must be a floating torch.Tensor, got {type(t).__name__}")
        if x.dim() != 2 or y.dim() != 3 or y.shape[0] != x.shape[0] or y.shape[2] != x.shape[1]:
            raise ValidationError(f"x must be (B, n) and y (B, Rc, n); got x {tuple(x.shape)}, y {tuple(y.shape)}")
        if self.n is not None and x.shape[1] != self.n:
            raise ValidationError(f"x must have n = {self.n} columns, got {tuple(x.shape)}")
        B, Rc, _n = y.shape
        if B == 0 or Rc == 0:
            raise ValidationError(f"empty chunk: x {tuple(x.shape)}, y {tuple(y.shape)}")
        check_device(y, x.device, "y", "x")
        if self.S_xx is not None:
            check_device(x, self.S_xx.device, "x", "this accumulator's sums (kept on the device of its first chunk)")
        check_finite(x, "x")
        if self.fast and self.dtype == torch.float64 and _is_plain_rbf(self.basis):
            sep = self._get_separable(x.device)
            if sep is not None:
                self._update_separable(sep, x, y)
            else:
                self._update_rbf(x, y)
        else:
            self._update_generic(x, y)
        self.n_pairs += B * Rc
        if new_states:
            self.n_states += B

    def _update_generic(self, x: torch.Tensor, y: torch.Tensor) -> None:
        check_finite(y, "y")
        B, Rc, n = y.shape
        # Rows per block so that a (rows * Rc, K) feature block stays under max_elements.
        K_guess = self.K or 1
        rows = max(1, self.max_elements // max(1, Rc * K_guess))
        for b0 in range(0, B, rows):
            xb = x[b0 : b0 + rows]
            px = self._features(xb)  # (b, K)
            self._init(px.shape[1], px.device)
            K = px.shape[1]
            yb = y[b0 : b0 + rows]
            bsz = xb.shape[0]
            if bsz * Rc * K <= self.max_elements or Rc == 1:
                py = self._features(yb.reshape(bsz * Rc, n)).reshape(bsz, Rc, K).sum(dim=1)
            else:  # a single state row has more realisations than fit: split over l as well
                lstep = max(1, self.max_elements // (bsz * K))
                py = torch.zeros(bsz, K, dtype=self.dtype, device=px.device)
                for l0 in range(0, Rc, lstep):
                    ys = yb[:, l0 : l0 + lstep]
                    py += self._features(ys.reshape(-1, n)).reshape(bsz, ys.shape[1], K).sum(dim=1)
            self._add(px, py, Rc)

    def _add(self, px: torch.Tensor, py: torch.Tensor, Rc: int) -> None:
        """Add one block to the sums: ``S_xx += Rc px'px`` (each state stands for its Rc pairs), ``S_xy += px'py``
        with ``py`` the per-state sums of the successors' features ``(b, K)``."""
        assert self.S_xx is not None and self.S_xy is not None  # allocated together by _init before every _add
        self.S_xx.addmm_(px.t(), px, alpha=float(Rc))
        self.S_xy.addmm_(px.t(), py)

    def _basis_key(self, device: torch.device) -> tuple:
        """Identity of the basis' current centres/widths: plans are rebuilt when it changes (e.g. an optimiser
        updated trainable centres or widths in place)."""
        b = self.basis
        return (device, b.centers.data_ptr(), b.centers._version, b.raw_widths.data_ptr(), b.raw_widths._version)

    def _get_separable(self, device: torch.device) -> _SeparablePlan | None:
        key = self._basis_key(device)
        if self._sep_key != key:
            self._sep, self._sep_key = _SeparablePlan.detect(self.basis, device), key
        return self._sep

    def _update_separable(self, sep: _SeparablePlan, x: torch.Tensor, y: torch.Tensor) -> None:
        """Tensor-grid fast path (:class:`_SeparablePlan`) over blocks of whole states, sized so the block's
        ``(rows, Rc, K / q_n)`` partial products stay under ``max_elements`` (at least one state per block).
        Every successor feature is computed (none skipped), so ``evaluated`` grows by ``B * Rc * K``."""
        check_finite(y, "y")
        B, Rc, _n = y.shape
        y = y.to(torch.float64)
        K = math.prod(int(a.numel()) for a in sep.axes)
        self._init(K, x.device)
        px = self._features(x.to(torch.float64))
        py = torch.zeros(B, K, dtype=torch.float64, device=x.device)
        per_state = Rc * (K // int(sep.axes[-1].numel()))
        rows = max(1, self.max_elements // per_state)
        for b0 in range(0, B, rows):
            yb = y[b0 : b0 + rows]
            py[b0 : b0 + yb.shape[0]] = sep.realisation_sums(yb)
        torch.threshold_(py, _SQRT_TINY, 0.0)
        self.evaluated += B * Rc * K
        self._add(px, py, Rc)

    def _get_plan(self, device: torch.device) -> _RBFPlan:
        key = self._basis_key(device)
        if self._plan is None or self._plan_key != key:
            self._plan, self._plan_key = _RBFPlan(self.basis, device), key
        return self._plan

    def _update_rbf(self, x: torch.Tensor, y: torch.Tensor) -> None:
        """Gaussian-RBF fast path: blocked GEMM + exp + realisation sum, each block cache-resident.

        Same sums as the generic path: ``px = basis(x)`` exactly (flush below ``sqrt(tiny)`` included); the
        realisation sums ``py`` skip centres that the exact exponent bound puts below ``sqrt(tiny) / e`` for the
        whole block (the basis would return exact zeros there), clamp exponents at -700 only in blocks where they
        can go lower, and flush ``py`` entries ``<= sqrt(tiny)`` after the sum. So ``A`` differs from the sum of
        flushed features by at most ``Rc * sqrt(tiny) = O(1e-151)`` per entry (absolute), and ``G`` not at all.
        ``y`` is checked for NaN/inf through the blocks' bounding boxes (min/max propagate them).
        """
        B, Rc, n = y.shape
        dev = x.device
        x = x.to(torch.float64)
        y = y.to(torch.float64)
        plan = self._get_plan(dev)
        K = plan.K
        x, y, rows, lstep = _block_shape(x, y, K, self.max_elements)
        lhs_t = _exponent_lhs(y, plan)
        lo, hi, blocks = _block_boxes(lhs_t[n : 2 * n].view(n, B, Rc), rows, lstep)
        if not bool(torch.isfinite(lo).all() and torch.isfinite(hi).all()):
            check_finite(y, "y")  # raises with the row count
        self._init(K, dev)
        px = self._features(x)
        meta = _centre_ranges(plan, lo, hi)
        py, n_eval = self._realisation_sums(lhs_t, plan, blocks, meta, (B, Rc, rows, lstep))
        torch.threshold_(py, _SQRT_TINY, 0.0)
        self.evaluated += n_eval
        self.skipped += B * Rc * K - n_eval
        self._add(px, py, Rc)

    def _realisation_sums(self, lhs_t: torch.Tensor, plan: _RBFPlan, blocks: list[tuple[int, int, int, int]],
                          meta: list[list[int]], shape: tuple[int, int, int, int]) -> tuple[torch.Tensor, int]:
        """``py`` ``(B, K)``: per state the sum of its successors' features, block by block over the centre range
        ``[k0, k1)`` each block can reach (``meta`` rows ``(k0, k1, clamp)``); also the features evaluated."""
        B, Rc = shape[:2]
        K, dev = plan.K, lhs_t.device
        need = max(((b1 - b0) * (l1 - l0) * (k1 - k0) for (b0, b1, l0, l1), (k0, k1, _) in zip(blocks, meta,
                    strict=True) if k1 > k0), default=1)
        if self._buf is None or self._buf.numel() < need or self._buf.device != dev:
            self._buf = torch.empty(need, dtype=torch.float64, device=dev)
        py = torch.zeros(B, K, dtype=torch.float64, device=dev)
        rhs = plan.rhs_t.t()  # (2n + 1, K) view
        lhs = lhs_t.t()  # (M, 2n + 1) view (column-major: BLAS reads it transposed, no copy)
        buf = self._buf
        n_eval = 0
        for (s0, s1, l0, l1), (k0, k1, cl) in zip(blocks, meta, strict=True):
            if k1 <= k0:
                continue
            nr, kk = (s1 - s0) * (l1 - l0), k1 - k0
            r0 = s0 * Rc + l0
            out = buf[: nr * kk].view(nr, kk)
            torch.mm(lhs[r0 : r0 + nr], rhs[:, k0:k1], out=out)
            if cl:
                out.clamp_(min=_ARG_FLOOR, max=0.0)
            out.exp_()
            # realisation sum: a strided reduction (a GEMM against block-diagonal ones does 2 * rows flops per
            # feature and measured up to 1.35x slower in total, benchmarks/SCALING.md)
            py[s0:s1, k0:k1] += out.view(s1 - s0, l1 - l0, kk).sum(dim=1)
            n_eval += nr * kk
        return py, n_eval

    # -- results
    def _check_ready(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(S_xx, S_xy)``; ValidationError while there is no data."""
        if self.S_xx is None or self.n_pairs == 0:
            raise ValidationError("GramAccumulator has no data yet (call update first)")
        assert self.S_xy is not None  # set and cleared together with S_xx
        return self.S_xx, self.S_xy

    @property
    def G(self) -> torch.Tensor:
        """``(K, K)`` ``(1/N) sum_i Psi(x_i) Psi(x_i)'`` (symmetric)."""
        S_xx, _ = self._check_ready()
        G = S_xx / self.n_pairs
        return 0.5 * (G + G.t())

    @property
    def A(self) -> torch.Tensor:
        """``(K, K)`` ``(1/(N R)) sum_{i,l} Psi(x_i) Psi(y_i^l)'``."""
        _, S_xy = self._check_ready()
        return S_xy / self.n_pairs

    # -- distribution
    def merge(self, other: GramAccumulator) -> GramAccumulator:
        """Add another accumulator's data into this one (in place; returns self). Counts add exactly."""
        if not isinstance(other, GramAccumulator):
            raise ValidationError(f"other must be a GramAccumulator, got {type(other).__name__}")
        if other.S_xx is None:
            return self
        if self.K is not None and other.K != self.K:
            raise ValidationError(f"cannot merge accumulators with K = {self.K} and K = {other.K}")
        # other's K and S_xy are set together with its S_xx; self's sums exist after _init
        assert other.K is not None and other.S_xy is not None
        self._init(int(other.K), other.S_xx.device)
        assert self.S_xx is not None and self.S_xy is not None
        self.S_xx += other.S_xx.to(self.S_xx)
        self.S_xy += other.S_xy.to(self.S_xy)
        self.n_pairs += other.n_pairs
        self.n_states += other.n_states
        return self

    def state_dict(self) -> dict[str, Any]:
        """Tensors and integers only (safe with ``torch.load(weights_only=True)``); sums can be all-reduced."""
        return {"S_xx": self.S_xx, "S_xy": self.S_xy, "n_pairs": int(self.n_pairs), "n_states": int(self.n_states),
                "K": self.K}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict` (replaces the current sums)."""
        try:
            S_xx, S_xy, n_pairs, n_states = state["S_xx"], state["S_xy"], int(state["n_pairs"]), int(state["n_states"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValidationError(f"state must come from GramAccumulator.state_dict(): {e}") from None
        if S_xx is None:
            self.S_xx = self.S_xy = None
            self.n_pairs = self.n_states = 0
            return
        if self.K is not None and S_xx.shape != (self.K, self.K):
            raise ValidationError(f"state has sums of shape {tuple(S_xx.shape)}, expected K = {self.K}")
        if S_xy.shape != S_xx.shape or n_pairs < 0 or n_states < 0:
            raise ValidationError("state is inconsistent (shapes or counts)")
        self.K = int(S_xx.shape[0])
        self.S_xx, self.S_xy = S_xx.to(self.dtype).clone(), S_xy.to(self.dtype).clone()
        self.n_pairs, self.n_states = n_pairs, n_states


def _locality_order(x: torch.Tensor, rows: int) -> torch.Tensor:
    """Permutation of the ``(B, n)`` states that puts nearby states next to each other (cells of a coarse grid
    with about ``rows`` states each, visited in row-major order), so a block of ``rows`` consecutive states has a
    small bounding box. Only the order of summation changes."""
    B, n = x.shape
    if n == 1:
        return torch.argsort(x[:, 0])
    q = max(1, round((B / rows) ** (1.0 / n)))
    lo, hi = x.amin(dim=0), x.amax(dim=0)
    cell = ((x - lo) / (hi - lo).clamp_min(1e-300) * q).long().clamp_(0, q - 1)
    key = torch.zeros(B, dtype=torch.long, device=x.device)
    for d in range(n):
        key = key * q + cell[:, d]
    # within a cell, order by the last coordinate so the blocks that split a cell stay compact too
    return torch.argsort(key.to(torch.float64) * (hi[-1] - lo[-1] + 1.0) + (x[:, -1] - lo[-1]), stable=True)


def _block_shape(x: torch.Tensor, y: torch.Tensor, K: int, cap: int
                 ) -> tuple[torch.Tensor, torch.Tensor, int, int]:
    """Blocks of the fast RBF path: ``rows`` states by ``lstep`` realisations with ``rows * lstep * K <= cap``
    where possible. Returns ``(x, y, rows, lstep)``; whole states are reordered so a block is spatially compact
    (only the summation order changes)."""
    B, Rc, _ = y.shape
    if Rc * K <= cap:  # several whole states per block
        rows, lstep = min(B, max(1, cap // (Rc * K))), Rc
        if rows > 1 and B > rows:
            perm = _locality_order(x, rows)
            x, y = x[perm], y[perm]
    else:  # one state per block, its realisations split in (near) equal pieces of at most cap // K
        rows = 1
        pieces = -(-Rc // max(1, cap // K))
        lstep = -(-Rc // pieces)
    return x, y, rows, lstep


def _exponent_lhs(y: torch.Tensor, plan: _RBFPlan) -> torch.Tensor:
    """``lhs^T = [z^2; z; 1]`` with ``z = y - ref``, ``(2n + 1, B Rc)``, so every row is written contiguously."""
    B, Rc, n = y.shape
    M = B * Rc
    lhs_t = torch.empty(2 * n + 1, M, dtype=torch.float64, device=y.device)
    yf = y.reshape(M, n)
    for d in range(n):
        torch.sub(yf[:, d], plan.ref[d], out=lhs_t[n + d])
        torch.mul(lhs_t[n + d], lhs_t[n + d], out=lhs_t[d])
    lhs_t[2 * n].fill_(1.0)
    return lhs_t


def _block_boxes(z3: torch.Tensor, rows: int, lstep: int
                 ) -> tuple[torch.Tensor, torch.Tensor, list[tuple[int, int, int, int]]]:
    """Bounding boxes ``lo, hi`` ``(nb, n)`` of ``z`` ``(n, B, Rc)`` per block (reductions over the realisations,
    then over states; NaN/inf propagate), and the blocks as ``(s0, s1, l0, l1)`` state and realisation ranges."""
    n, B, Rc = z3.shape
    if lstep == Rc:
        lo_s, hi_s = z3.amin(dim=2), z3.amax(dim=2)  # (n, B)
        pad = (-B) % rows
        if pad:  # repeat the last state: min/max unchanged
            lo_s = torch.cat([lo_s, lo_s[:, -1:].expand(n, pad)], dim=1)
            hi_s = torch.cat([hi_s, hi_s[:, -1:].expand(n, pad)], dim=1)
        lo, hi = lo_s.view(n, -1, rows).amin(dim=2).t(), hi_s.view(n, -1, rows).amax(dim=2).t()
        return lo, hi, [(s0, min(B, s0 + rows), 0, Rc) for s0 in range(0, B, rows)]
    per = -(-Rc // lstep)
    pad = per * lstep - Rc
    zp = torch.cat([z3, z3[:, :, -1:].expand(n, B, pad)], dim=2) if pad else z3
    zp = zp.reshape(n, B * per, lstep)
    lo, hi = zp.amin(dim=2).t(), zp.amax(dim=2).t()
    return lo, hi, [(s, s + 1, l0, min(Rc, l0 + lstep)) for s in range(B) for l0 in range(0, Rc, lstep)]


def _centre_ranges(plan: _RBFPlan, lo: torch.Tensor, hi: torch.Tensor) -> list[list[int]]:
    """Per block ``[k0, k1, clamp]``: the centres ``[k0, k1)`` whose exponent can reach ``log sqrt(tiny) - 1``
    somewhere in the block (the others are exact zeros), and whether an exponent in that range can fall below
    the floor -700 (only then the block needs a clamp pass). One host sync for all blocks."""
    K, dev = plan.K, lo.device
    amax, amin = plan.arg_bounds(lo, hi)  # (nb, K)
    act = amax > _LOG_SQRT_TINY - 1.0
    ar = torch.arange(K, device=dev)
    k_lo = torch.where(act, ar, K).amin(dim=1)
    k_hi = torch.where(act, ar, -1).amax(dim=1) + 1
    inrange = (ar >= k_lo[:, None]) & (ar < k_hi[:, None])
    clamp = ((amin < _ARG_FLOOR) & inrange).any(dim=1)
    return torch.stack([k_lo, k_hi, clamp.long()], dim=1).tolist()
