"""Streaming Gram matrices ``G``, ``A`` from one-step data, in constant memory and exactly mergeable."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from .._validation import check_finite, check_int
from ..errors import ValidationError

__all__ = ["GramAccumulator"]


class GramAccumulator:
    """Accumulate ``G = (1/N) sum_i Psi(x_i) Psi(x_i)'`` and ``A = (1/(N R)) sum_i sum_l Psi(x_i) Psi(y_i^l)'``.

    basis: module mapping ``(B, n) -> (B, K)``; dtype: accumulator dtype (float64 by default, also the
    dtype the basis is evaluated in); max_elements: cap on the ``(rows, K)`` feature block evaluated
    at once, so memory is ``O(max_elements + K^2)`` whatever ``N``, ``R`` and the chunk size.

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
    (rows of chunks whose ``new_states`` is True, i.e. first appearance of a state).
    """

    def __init__(self, basis: nn.Module | Any, dtype: torch.dtype = torch.float64, max_elements: int = 2**21) -> None:
        if not callable(basis):
            raise ValidationError(f"basis must be callable (B, n) -> (B, K), got {type(basis).__name__}")
        if dtype not in (torch.float64, torch.float32):
            raise ValidationError(f"dtype must be torch.float64 or torch.float32, got {dtype}")
        self.basis = basis
        self.dtype = dtype
        self.max_elements = check_int(max_elements, "max_elements", minimum=1)
        self.K: int | None = int(basis.K) if hasattr(basis, "K") else None
        self.n: int | None = int(basis.n) if hasattr(basis, "n") else None
        self.S_xx: torch.Tensor | None = None
        self.S_xy: torch.Tensor | None = None
        self.n_pairs = 0
        self.n_states = 0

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
        B, Rc, n = y.shape
        if B == 0 or Rc == 0:
            raise ValidationError(f"empty chunk: x {tuple(x.shape)}, y {tuple(y.shape)}")
        check_finite(x, "x")
        check_finite(y, "y")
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
            self.S_xx.addmm_(px.t(), px, alpha=float(Rc))
            self.S_xy.addmm_(px.t(), py)
        self.n_pairs += B * Rc
        if new_states:
            self.n_states += B

    # -- results
    def _check_ready(self) -> None:
        if self.S_xx is None or self.n_pairs == 0:
            raise ValidationError("GramAccumulator has no data yet (call update first)")

    @property
    def G(self) -> torch.Tensor:  # noqa: N802 -- the paper's symbol
        """``(K, K)`` ``(1/N) sum_i Psi(x_i) Psi(x_i)'`` (symmetric)."""
        self._check_ready()
        G = self.S_xx / self.n_pairs
        return 0.5 * (G + G.t())

    @property
    def A(self) -> torch.Tensor:  # noqa: N802
        """``(K, K)`` ``(1/(N R)) sum_{i,l} Psi(x_i) Psi(y_i^l)'``."""
        self._check_ready()
        return self.S_xy / self.n_pairs

    # -- distribution
    def merge(self, other: GramAccumulator) -> GramAccumulator:
        """Add another accumulator's data into this one (in place; returns self). Counts add exactly."""
        if not isinstance(other, GramAccumulator):
            raise ValidationError(f"other must be a GramAccumulator, got {type(other).__name__}")
        if other.S_xx is None:
            return self
        if self.K is not None and other.K != self.K:
            raise ValidationError(f"cannot merge accumulators with K = {self.K} and K = {other.K}")
        self._init(int(other.K), other.S_xx.device)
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
