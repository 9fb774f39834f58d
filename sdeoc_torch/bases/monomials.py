"""Graded-lex monomials (the Koopman / policy-iteration side), with the coefficients of a quadratic form."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

from .._validation import check_int
from ..errors import ValidationError
from .base import Basis, TensorLike, _as_float_tensor

__all__ = ["Monomials"]


class Monomials(Basis):
    """Monomials ``x^e = prod_d x_d^{e_d}`` with total degree in ``[lo, hi]``, in graded lexicographic order.

    Order: by total degree ascending; within a degree, exponent vectors in **descending** lexicographic order
    (``x1`` before ``x2``). For n = 2, degree (1, 2): ``[x1, x2, x1^2, x1 x2, x2^2]``. For n = 2, degree (1, 4): 14
    terms. ``include_constant`` prepends the constant ``1`` (the same as ``lo = 0``).

    Args:
        n: state dimension.
        degree: ``(lo, hi)`` with ``0 <= lo <= hi``, or an int ``hi`` meaning ``(1, hi)``.
        include_constant: prepend the degree-0 term (no effect if ``lo = 0``).

    Attributes:
        exponents: ``(K, n)`` long buffer.
    """

    exponents: Tensor

    def __init__(self, n: int, degree: int | Sequence[int] = (1, 4), include_constant: bool = False) -> None:
        super().__init__()
        self._n = check_int(n, "n", minimum=1)
        # a bool is an int to isinstance but no degree; it is refused here, before the int branch, with the
        # message its failed unpacking gave
        if isinstance(degree, (bool, str, bytes)):
            raise ValidationError(f"degree must be an int or a pair (lo, hi), got {degree!r}")
        if isinstance(degree, (int, float)):
            lo, hi = 1, check_int(degree, "degree", minimum=1)
        else:
            try:
                lo_, hi_ = degree
            except (TypeError, ValueError):
                raise ValidationError(f"degree must be an int or a pair (lo, hi), got {degree!r}") from None
            lo = check_int(lo_, "degree[0] (lo)", minimum=0)
            hi = check_int(hi_, "degree[1] (hi)", minimum=0)
            if hi < lo:
                raise ValidationError(f"degree must have lo <= hi, got ({lo}, {hi})")
        self.degree = (lo, hi)
        self.include_constant = bool(include_constant)
        degrees = list(range(lo, hi + 1))
        if self.include_constant and lo > 0:
            degrees = [0, *degrees]
        exps = [e for deg in degrees for e in _exponents_of_degree(self._n, deg)]
        self.register_buffer("exponents", torch.tensor(exps, dtype=torch.long).reshape(-1, self._n))
        self._index = {e: k for k, e in enumerate(exps)}
        self._max_deg = hi

    @property
    def n(self) -> int:
        return self._n

    @property
    def K(self) -> int:
        return int(self.exponents.shape[0])

    @property
    def names(self) -> list[str]:
        """E.g. ``["x1", "x2", "x1^2", "x1 x2", "x2^2"]``; the constant is ``"1"``."""
        out = []
        for e in self._index:
            parts = [f"x{d + 1}" if p == 1 else f"x{d + 1}^{p}" for d, p in enumerate(e) if p > 0]
            out.append(" ".join(parts) if parts else "1")
        return out

    def index_of(self, exponent: Sequence[int]) -> int:
        """Feature index of the monomial with exponent tuple ``exponent`` (length n), e.g. ``(1, 1)`` -> x1 x2."""
        try:
            e = tuple(int(v) for v in exponent)
        except (TypeError, ValueError):
            raise ValidationError(f"exponent must be a sequence of n = {self.n} ints, got {exponent!r}") from None
        if len(e) != self.n:
            raise ValidationError(f"exponent must have n = {self.n} entries, got {len(e)}")
        if e not in self._index:
            raise ValidationError(f"exponent {e} is not in this basis (degree {self.degree}, n = {self.n})")
        return self._index[e]

    def coefficients_of(
        self, terms: Mapping[tuple[int, ...], float], dtype: torch.dtype = torch.float64
    ) -> Tensor:
        """Coefficient vector ``c`` ``(K,)`` with ``Phi(x)'c = sum_e terms[e] x^e``; ValidationError if a term with a
        non-zero coefficient is not in the basis."""
        c = torch.zeros(self.K, dtype=dtype, device=self.exponents.device)
        for e, v in terms.items():
            if v == 0:
                continue
            key = tuple(int(p) for p in e)
            if key not in self._index:
                raise ValidationError(f"basis cannot represent the term with exponent {key} (degree {self.degree})")
            c[self._index[key]] += float(v)
        return c

    def coefficients_of_quadratic(self, Q: TensorLike, dtype: torch.dtype = torch.float64) -> Tensor:
        """``c`` ``(K,)`` with ``Phi(x)'c = x'Qx`` for ``Q`` ``(n, n)`` (scalar when n = 1): ``c[x_i^2] = Q_ii``,
        ``c[x_i x_j] = Q_ij + Q_ji``. ValidationError "basis cannot represent q" without the degree-2 terms."""
        n = self.n
        q = _as_float_tensor(Q, "Q", torch.float64, None)
        if q.dim() == 0 and n == 1:
            q = q.reshape(1, 1)
        if q.shape != (n, n):
            raise ValidationError(f"Q must have shape (n, n) = ({n}, {n}), got {tuple(q.shape)}")
        terms: dict[tuple[int, ...], float] = {}
        for i in range(n):
            for j in range(i, n):
                e = [0] * n
                e[i] += 1
                e[j] += 1
                v = float(q[i, i]) if i == j else float(q[i, j] + q[j, i])
                terms[tuple(e)] = terms.get(tuple(e), 0.0) + v
        missing = [e for e, v in terms.items() if v != 0 and e not in self._index]
        if missing:
            raise ValidationError(
                f"basis cannot represent q = x'Qx: degree-2 terms {missing} are missing (degree {self.degree})"
            )
        return self.coefficients_of(terms, dtype=dtype)

    def extra_repr(self) -> str:
        return f"n={self.n}, degree={self.degree}, include_constant={self.include_constant}, K={self.K}"

    # ------------------------------------------------------------------ evaluation
    def _powers(self, x: Tensor) -> Tensor:
        """``P[b, d, p] = x[b, d]^p`` for ``p = 0..hi``, ``(B, n, hi + 1)`` by repeated products (0^0 = 1)."""
        cols = [torch.ones_like(x)]
        for _ in range(self._max_deg):
            cols.append(cols[-1] * x)
        return torch.stack(cols, dim=-1)

    def _derivative(self, x: Tensor, alpha: Tensor) -> Tensor:
        """``d^alpha x^e`` for every monomial ``e`` and every multi-index row of ``alpha`` ``(A, n)``: ``(B, K, A)``.

        ``d^alpha x^e = prod_d ff(e_d, alpha_d) x_d^(e_d - alpha_d)`` with the falling factorial ``ff`` (zero when
        ``alpha_d > e_d``)."""
        e = self.exponents.to(x.device)[:, None, :]  # (K, 1, n)
        a = alpha.to(x.device)[None, :, :]  # (1, A, n)
        coef = torch.ones(e.shape[0], a.shape[1], dtype=x.dtype, device=x.device)
        for j in range(int(alpha.max()) if alpha.numel() else 0):
            coef = coef * torch.where(a > j, (e - j).clamp(min=0), torch.ones_like(e)).prod(dim=-1).to(x.dtype)
        red = (e - a).clamp(min=0)  # (K, A, n)
        pw = self._powers(x)  # (B, n, P)
        out = coef[None].expand(x.shape[0], -1, -1).clone()
        for d in range(self.n):
            out = out * pw[:, d, :][:, red[..., d]]  # (B, K, A)
        return out

    def _features(self, x: Tensor) -> Tensor:
        return self._derivative(x, torch.zeros(1, self.n, dtype=torch.long))[..., 0]

    def _jacobian(self, x: Tensor) -> Tensor:
        return self._derivative(x, torch.eye(self.n, dtype=torch.long))

    def _hessian(self, x: Tensor) -> Tensor:
        eye = torch.eye(self.n, dtype=torch.long)
        alpha = (eye[:, None, :] + eye[None, :, :]).reshape(self.n * self.n, self.n)
        return self._derivative(x, alpha).reshape(x.shape[0], self.K, self.n, self.n)

    def _spec_args(self) -> dict[str, Any]:
        return {"n": self.n, "degree": list(self.degree), "include_constant": self.include_constant}


def _exponents_of_degree(n: int, deg: int) -> list[tuple[int, ...]]:
    """All exponent tuples of length n summing to deg, in descending lexicographic order."""
    if n == 1:
        return [(deg,)]
    # first exponent from deg down to 0, the rest recursively: descending lex order, no (deg+1)^n enumeration
    return [(first, *rest) for first in range(deg, -1, -1) for rest in _exponents_of_degree(n - 1, deg - first)]
