"""Gaussian radial basis functions with closed-form integrals (the Perron-Frobenius / density side).

``psi_k(x) = exp(-sum_d (x_d - c_kd)^2 / (2 s_kd^2))``: ``s`` is a standard deviation (the authors' ``sigma`` is
``sqrt(2) s``; see :func:`~sdeoc_torch.bases.width_from_authors_sigma`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from .._validation import as_box, check_int, check_positive
from ..errors import ValidationError
from .base import Basis, TensorLike, _as_float_tensor, _softplus, inverse_softplus

__all__ = ["GaussianRBF"]

_SQRT2 = math.sqrt(2.0)
_SQRT_PI_2 = math.sqrt(math.pi / 2.0)
_SQRT_2PI = math.sqrt(2.0 * math.pi)


def _erf_diff(a: Tensor, b: Tensor) -> Tensor:
    """``erf(b) - erf(a)`` for ``a <= b`` without cancellation in the tails (uses erfc on the far side)."""
    pos = a >= 0
    neg = b <= 0
    plain = torch.erf(b) - torch.erf(a)
    right = torch.erfc(a) - torch.erfc(b)  # both args >= 0: erfc small, no cancellation against 1
    left = torch.erfc(-b) - torch.erfc(-a)
    return torch.where(pos, right, torch.where(neg, left, plain))


def _gauss_of_d2(d2: Tensor) -> Tensor:
    """``exp(-d2/2)`` for ``d2 >= 0`` (negatives from cancellation clamp to 0), exactly 0 below ``sqrt(tiny)``.

    Values under ``sqrt(finfo.tiny)`` (1.5e-154 in float64, 1.1e-19 in float32) are returned as 0 so that neither
    ``exp`` nor the products ``psi_k psi_l`` of a Gram sum ever go subnormal: subnormal arithmetic is many times
    slower on x86 (measured: benchmarks/RESULTS.md). The change is below ``1.5e-154`` absolute. In place when no
    gradient is needed (the Gram hot loop).
    """
    tiny = torch.finfo(d2.dtype).tiny
    # clamp a little past the cut so exp never sees an underflowing argument, then zero everything <= sqrt(tiny)
    lim = -math.log(tiny) + 2.0
    if torch.is_grad_enabled() and d2.requires_grad:
        psi = torch.exp(-0.5 * d2.clamp(0.0, lim))
        return torch.where(psi > math.sqrt(tiny), psi, torch.zeros((), dtype=d2.dtype, device=d2.device))
    return torch.threshold_(d2.clamp_(0.0, lim).mul_(-0.5).exp_(), math.sqrt(tiny), 0.0)




class GaussianRBF(Basis):
    """Gaussian radial basis ``psi_k(x) = exp(-sum_d (x_d - c_kd)^2 / (2 s_kd^2))``, values in ``(0, 1]``.

    Args:
        centers: ``(K, n)`` centres ``c``.
        widths: standard deviations ``s > 0``: a scalar, ``(K,)`` (one per centre, isotropic), ``(1, n)`` (one per
            dimension, shared) or ``(K, n)``; always stored as ``(K, n)``. Authors' ``sigma`` = ``sqrt(2) s``.
        trainable_centers: ``centers`` is an :class:`nn.Parameter` (else a buffer). Same attribute name either way,
            so state dicts load across the two.
        trainable_widths: the raw widths ``raw_widths`` (``widths = softplus(raw_widths)``) are a Parameter.
        dtype: storage dtype (float64 by default: closed forms and estimation run in float64).
        device: storage device.

    Attributes:
        centers: ``(K, n)`` buffer or Parameter.
        raw_widths: ``(K, n)`` buffer or Parameter, ``widths = softplus(raw_widths)``.
        widths: ``(K, n)`` property; set with :meth:`_set_widths`.
    """

    centers: Tensor
    raw_widths: Tensor

    def __init__(
        self,
        centers: TensorLike,
        widths: TensorLike,
        trainable_centers: bool = False,
        trainable_widths: bool = False,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        if not dtype.is_floating_point:
            raise ValidationError(f"dtype must be a floating dtype, got {dtype}")
        c = _as_float_tensor(centers, "centers", dtype, torch.device(device) if device is not None else None)
        if c.dim() == 1:
            c = c.reshape(-1, 1)  # K centres of a 1-D basis
        if c.dim() != 2 or c.shape[0] == 0 or c.shape[1] == 0:
            raise ValidationError(f"centers must have shape (K, n) with K, n >= 1, got {tuple(c.shape)}")
        self._K, self._n = int(c.shape[0]), int(c.shape[1])
        self.trainable_centers = bool(trainable_centers)
        self.trainable_widths = bool(trainable_widths)
        if self.trainable_centers:
            self.centers = nn.Parameter(c)
        else:
            self.register_buffer("centers", c)
        self._set_widths(widths)

    # ------------------------------------------------------------------ parameters
    @property
    def n(self) -> int:
        return self._n

    @property
    def K(self) -> int:
        return self._K

    @property
    def widths(self) -> Tensor:
        """Standard deviations ``s``, ``(K, n)``, positive (softplus of :attr:`raw_widths`)."""
        return _softplus(self.raw_widths)

    @widths.setter
    def widths(self, value: TensorLike) -> None:
        self._set_widths(value)

    def _broadcast_widths(self, widths: TensorLike, name: str = "widths") -> Tensor:
        ref = self.centers
        s = _as_float_tensor(widths, name, ref.dtype, ref.device)
        K, n = self._K, self._n
        if s.dim() == 0:
            s = s.expand(K, n)
        elif s.dim() == 1 and s.shape[0] == K:
            s = s.reshape(K, 1).expand(K, n)
        elif s.dim() == 2 and s.shape in ((K, n), (1, n)):
            s = s.expand(K, n)
        else:
            raise ValidationError(
                f"{name} must be a scalar, (K,) = ({K},), (1, n) = (1, {n}) or (K, n) = ({K}, {n}), "
                f"got {tuple(s.shape)}"
            )
        if not bool((s > 0).all()):
            raise ValidationError(f"{name} must be > 0, got min {float(s.min()):.6g}")
        # 1/s^2 and s^2 enter every formula; both must stay finite in the storage dtype
        if not bool(torch.isfinite(s.reciprocal().square()).all() and torch.isfinite(s.square()).all()):
            raise ValidationError(
                f"{name} out of range for {s.dtype}: 1/s^2 or s^2 overflows (min {float(s.min()):.3g}, "
                f"max {float(s.max()):.3g})"
            )
        return s.contiguous()

    def _set_widths(self, widths: TensorLike) -> None:
        """Set the widths (scalar, ``(K,)``, ``(1, n)`` or ``(K, n)``; finite, > 0) through ``raw = softplus^-1(s)``.

        The one place raw widths are written: used by ``__init__`` and by users. A trainable ``raw_widths`` stays the
        same Parameter object (updated in place), so optimisers holding it keep working.
        """
        raw = inverse_softplus(self._broadcast_widths(widths))
        current: Tensor | None = self._parameters.get("raw_widths", None)
        if current is None:
            current = self._buffers.get("raw_widths", None)
        if current is not None:
            with torch.no_grad():
                current.copy_(raw)
        elif self.trainable_widths:
            self.raw_widths = nn.Parameter(raw)
        else:
            self.register_buffer("raw_widths", raw)

    def extra_repr(self) -> str:
        return (
            f"K={self.K}, n={self.n}, trainable_centers={self.trainable_centers}, "
            f"trainable_widths={self.trainable_widths}, dtype={self.centers.dtype}"
        )

    # ------------------------------------------------------------------ constructors
    @classmethod
    def grid(
        cls,
        box: Tensor | Sequence,
        num_per_dim: int | Sequence[int],
        width: TensorLike | None = None,
        margin: float | Sequence[float] = 0.0,
        **kw: Any,
    ) -> GaussianRBF:
        """Centres on a tensor grid over ``box`` enlarged by ``margin`` on every side.

        Per dimension ``d`` the centres are ``linspace(lo_d - margin_d, hi_d + margin_d, num_d)`` (one centre at the
        midpoint when ``num_d = 1``); centre ``k`` runs over the grid with the **last** dimension fastest
        (``itertools.product`` order). ``width`` is a scalar, a per-dimension ``(n,)`` sequence, or any shape
        :class:`GaussianRBF` accepts; **default: the grid spacing** ``h_d = (hi_d - lo_d + 2 margin_d)/(num_d - 1)``
        per dimension (the full enlarged length when ``num_d = 1``), i.e. ``s = h``, authors' ``sigma = sqrt(2) h``.
        ``kw`` go to ``__init__`` (trainability, dtype, device).
        """
        b = as_box(box, None, "box")
        n = b.shape[0]
        nums = _per_dim_ints(num_per_dim, n, "num_per_dim")
        m = _per_dim_floats(margin, n, "margin", allow_zero=True)
        axes, spacing = [], []
        for d in range(n):
            lo, hi = float(b[d, 0]) - m[d], float(b[d, 1]) + m[d]
            if nums[d] == 1:
                axes.append(torch.tensor([(lo + hi) / 2], dtype=torch.float64))
                spacing.append(hi - lo)
            else:
                axes.append(torch.linspace(lo, hi, nums[d], dtype=torch.float64))
                spacing.append((hi - lo) / (nums[d] - 1))
        centers = torch.cartesian_prod(*axes).reshape(-1, n)
        K = centers.shape[0]
        if width is None:
            w: TensorLike = torch.tensor(spacing, dtype=torch.float64).reshape(1, n)
        else:
            w = _per_dim_width(width, K, n)
        return cls(centers, w, **kw)

    @classmethod
    def random(
        cls,
        box: Tensor | Sequence,
        K: int,
        width: TensorLike,
        generator: torch.Generator | None = None,
        seed: int | None = None,
        **kw: Any,
    ) -> GaussianRBF:
        """``K`` centres drawn uniformly in ``box`` (``(n, 2)``) with ``generator`` (or a fresh one seeded with
        ``seed``, default 0, so the result is always reproducible). ``width`` as in :meth:`grid` (no default)."""
        b = as_box(box, None, "box")
        K = check_int(K, "K", minimum=1)
        if generator is None:
            generator = torch.Generator().manual_seed(0 if seed is None else check_int(seed, "seed", minimum=0))
        elif not isinstance(generator, torch.Generator):
            raise ValidationError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        n = b.shape[0]
        u = torch.rand(K, n, generator=generator, dtype=torch.float64, device=generator.device)
        centers = b[:, 0].to(u.device) + u * (b[:, 1] - b[:, 0]).to(u.device)
        return cls(centers.cpu(), _per_dim_width(width, K, n), **kw)

    def select(self, index: Tensor | Sequence[int]) -> GaussianRBF:
        """New basis with the centres ``index`` (long indices or a ``(K,)`` bool mask of centres to keep), same
        widths and trainability; tensors are detached copies."""
        idx = self._as_index(index, "index")
        return GaussianRBF(
            self.centers.detach()[idx].clone(),
            self.widths.detach()[idx].clone(),
            trainable_centers=self.trainable_centers,
            trainable_widths=self.trainable_widths,
            dtype=self.centers.dtype,
            device=self.centers.device,
        )

    def remove(self, mask: Tensor | Sequence[bool]) -> GaussianRBF:
        """New basis without the centres where ``mask`` (``(K,)`` bool) is True, e.g.
        ``basis.remove(basis.centers_within(delta))`` drops the bumps centred in the ball ``B_delta``."""
        mk = self._as_mask(mask, "mask")
        if bool(mk.all()):
            raise ValidationError(f"mask removes all {self.K} centres; at least one must stay")
        return self.select(~mk)

    def centers_within(self, radius: float, center: TensorLike | None = None) -> Tensor:
        """``(K,)`` bool: ``|c_k - center|_2 <= radius`` (``center`` defaults to the origin)."""
        r = check_positive(radius, "radius", allow_zero=True)
        c = self.centers.detach()
        if center is not None:
            p = _as_float_tensor(center, "center", c.dtype, c.device).reshape(-1)
            if p.numel() != self.n:
                raise ValidationError(f"center must have n = {self.n} entries, got {p.numel()}")
            c = c - p
        return torch.linalg.vector_norm(c, dim=1) <= r

    def _as_mask(self, mask: Any, name: str) -> Tensor:
        m = torch.as_tensor(mask, device=self.centers.device)
        if m.dtype != torch.bool or m.shape != (self.K,):
            raise ValidationError(
                f"{name} must be a bool tensor of shape (K,) = ({self.K},), got {m.dtype} {tuple(m.shape)}"
            )
        return m

    def _as_index(self, index: Any, name: str) -> Tensor:
        idx = torch.as_tensor(index, device=self.centers.device)
        if idx.dtype == torch.bool:
            idx = self._as_mask(idx, name).nonzero().reshape(-1)
        elif idx.dtype not in (torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8) or idx.dim() != 1:
            raise ValidationError(
                f"{name} must be a 1-D integer index or a (K,) bool mask, got {idx.dtype} {tuple(idx.shape)}"
            )
        idx = idx.long()
        if idx.numel() == 0:
            raise ValidationError(f"{name} selects no centres; at least one must stay")
        if bool(((idx < -self.K) | (idx >= self.K)).any()):
            raise ValidationError(f"{name} has entries out of range for K = {self.K}")
        return idx

    # ------------------------------------------------------------------ evaluation
    def _features(self, x: Tensor) -> Tensor:
        # Hot loop of the Gram accumulation: (B, K) exponentials. The squared scaled distance
        #   d2_k = sum_d w_kd (x_d - c_kd)^2,  w = 1/s^2
        # is expanded as (x*x) @ w' - 2 x @ (c*w)' + sum_d c_kd^2 w_kd: one (B, 2n) x (2n, K) matmul, no (B, K, n)
        # intermediate, for any width shape. Shifting x and c by a fixed reference point (the centres' midpoint,
        # exact since d2 depends on x - c only) keeps the magnitudes, hence the cancellation error, small.
        # The absolute error of d2 is about eps * max|x - ref|^2 / s^2 (tests/bases/test_bases.py bounds it), too
        # large in float32, so low-precision inputs accumulate d2 in float64 and round once before the exp.
        work = x.dtype if (x.dtype == torch.float64 or x.device.type == "mps") else torch.float64
        xw = x.to(work)
        c = self.centers.to(dtype=work, device=x.device)
        wgt = self.widths.to(dtype=work, device=x.device).reciprocal().square()
        ref = 0.5 * (c.detach().amax(dim=0) + c.detach().amin(dim=0))
        cs, xs = c - ref, xw - ref
        lhs = torch.cat([xs * xs, xs], dim=1)  # (B, 2n)
        rhs = torch.cat([wgt, -2.0 * cs * wgt], dim=1).t()  # (2n, K)
        const = (cs * cs * wgt).sum(dim=1)  # (K,)
        d2 = torch.addmm(const, lhs, rhs)  # (B, K)
        return _gauss_of_d2(d2.to(x.dtype))

    def _diffs(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        # Exact-difference path: a = (x - c) / s^2 (B, K, n), the weights w = 1/s^2 (K, n) and psi (B, K).
        c = self.centers.to(dtype=x.dtype, device=x.device)
        wgt = self.widths.to(dtype=x.dtype, device=x.device).reciprocal().square()
        diff = x[:, None, :] - c[None]
        a = diff * wgt
        psi = _gauss_of_d2((diff * a).sum(dim=-1))
        return a, wgt, psi

    def _jacobian(self, x: Tensor) -> Tensor:
        a, _, psi = self._diffs(x)
        return -psi[..., None] * a

    def _hessian(self, x: Tensor) -> Tensor:
        a, wgt, psi = self._diffs(x)
        outer = a[..., :, None] * a[..., None, :]  # (B, K, n, n)
        return psi[..., None, None] * (outer - torch.diag_embed(wgt)[None])

    # ------------------------------------------------------------------ closed forms
    def _box(self, box: Any) -> Tensor | None:
        if box is None:
            return None
        return as_box(box, self.n, "box").to(dtype=self.centers.dtype, device=self.centers.device)

    def _moments_1d(self, box: Tensor | None, order: int) -> list[Tensor]:
        """Per-dimension 1-D moments ``int x^j exp(-(x - c)^2/(2 s^2)) dx`` over ``box`` (R when None), ``j <= order``.

        Returns ``[M0, M1, M2][: order + 1]``, each ``(K, n)``. With ``u = x - c``, ``e(u) = exp(-u^2/(2 s^2))``:
        ``I0 = s sqrt(pi/2) (erf(u_hi/(s sqrt2)) - erf(u_lo/(s sqrt2)))``, ``I1 = s^2 (e(u_lo) - e(u_hi))``,
        ``I2 = s^2 I0 + s^2 (u_lo e(u_lo) - u_hi e(u_hi))`` and ``M0 = I0``, ``M1 = I1 + c I0``,
        ``M2 = I2 + 2 c I1 + c^2 I0``.
        """
        c, s = self.centers, self.widths
        if box is None:
            i0 = _SQRT_2PI * s
            i1 = torch.zeros_like(s)
            i2 = s * s * i0
        else:
            ulo, uhi = box[:, 0] - c, box[:, 1] - c  # (K, n)
            i0 = _SQRT_PI_2 * s * _erf_diff(ulo / (_SQRT2 * s), uhi / (_SQRT2 * s))
            elo, ehi = torch.exp(-0.5 * (ulo / s) ** 2), torch.exp(-0.5 * (uhi / s) ** 2)
            i1 = s * s * (elo - ehi)
            i2 = s * s * i0 + s * s * (ulo * elo - uhi * ehi)
        out = [i0, i1 + c * i0, i2 + 2.0 * c * i1 + c * c * i0]
        return out[: order + 1]

    def gram(self, box: Tensor | Sequence | None = None) -> Tensor:
        """``Lambda = int Psi Psi' dx``, ``(K, K)``, over ``R^n`` (``box=None``) or over ``box`` ``(n, 2)``.

        Per dimension the product of two Gaussians ``(a, s)``, ``(b, t)`` is ``exp(-(a-b)^2/(2(s^2+t^2)))`` times a
        Gaussian with mean ``(a t^2 + b s^2)/(s^2+t^2)`` and variance ``v = s^2 t^2/(s^2+t^2)``; its integral over R is
        ``sqrt(2 pi v)`` (over an interval: erf). ``Lambda`` is the product over dimensions.
        """
        bx = self._box(box)
        c, s = self.centers, self.widths
        s2 = s * s
        out = torch.ones(self.K, self.K, dtype=c.dtype, device=c.device)
        for d in range(self.n):  # one dimension at a time: O(K^2) memory, not O(K^2 n)
            ss = s2[:, None, d] + s2[None, :, d]  # (K, K)
            diff = c[:, None, d] - c[None, :, d]
            sd = (s2[:, None, d] * s2[None, :, d] / ss).sqrt()
            if bx is None:
                mass = _SQRT_2PI * sd
            else:
                mean = (c[:, None, d] * s2[None, :, d] + c[None, :, d] * s2[:, None, d]) / ss
                lo, hi = (bx[d, 0] - mean) / (_SQRT2 * sd), (bx[d, 1] - mean) / (_SQRT2 * sd)
                mass = _SQRT_PI_2 * sd * _erf_diff(lo, hi)
            term = torch.exp(-0.5 * diff * diff / ss) * mass
            out = out * term
        return out

    def integral(self, box: Tensor | Sequence | None = None) -> Tensor:
        """``int_box psi_k dx``, ``(K,)`` (``box`` ``(n, 2)``; None = ``R^n``, giving ``prod_d sqrt(2 pi) s_kd``)."""
        (m0,) = self._moments_1d(self._box(box), 0)
        return m0.prod(dim=1)

    def integral_quadratic(self, Q: TensorLike, box: Tensor | Sequence | None = None) -> Tensor:
        """``int_box x'Qx psi_k(x) dx``, ``(K,)``, for ``Q`` ``(n, n)`` (a scalar when n = 1; box None = ``R^n``).

        Only the symmetric part of ``Q`` matters (``x'Qx = x'(Q+Q')x/2``), so any square ``Q`` is accepted. Uses
        ``int x_i x_j psi = M1_i M1_j prod_{d != i,j} M0_d`` (``i != j``) and ``M2_i prod_{d != i} M0_d``.
        """
        n = self.n
        q = _as_float_tensor(Q, "Q", self.centers.dtype, self.centers.device)
        if q.dim() == 0 and n == 1:
            q = q.reshape(1, 1)
        if q.shape != (n, n):
            raise ValidationError(f"Q must have shape (n, n) = ({n}, {n}), got {tuple(q.shape)}")
        q = 0.5 * (q + q.t())
        m0, m1, m2 = self._moments_1d(self._box(box), 2)
        out = torch.zeros(self.K, dtype=m0.dtype, device=m0.device)
        for i in range(n):
            for j in range(n):
                factors = []
                for d in range(n):
                    if i == j == d:
                        factors.append(m2[:, d])
                    elif d in (i, j):
                        factors.append(m1[:, d])
                    else:
                        factors.append(m0[:, d])
                out = out + q[i, j] * torch.stack(factors, dim=1).prod(dim=1)
        return out

    def sup_norm(self, box: Tensor | Sequence | None = None) -> Tensor:
        """``sup_x |psi_k(x)|``, ``(K,)``: 1 over ``R^n``; over a box, ``psi_k`` at the box point nearest ``c_k``."""
        bx = self._box(box)
        c = self.centers
        if bx is None:
            return torch.ones(self.K, dtype=c.dtype, device=c.device)
        nearest = torch.maximum(torch.minimum(c, bx[:, 1]), bx[:, 0])
        u = (nearest - c) / self.widths
        return torch.exp(-0.5 * (u * u).sum(dim=1))

    # ------------------------------------------------------------------ serialisation
    def _spec_args(self) -> dict[str, Any]:
        return {
            "centers": self.centers.detach().cpu().tolist(),
            "widths": self.widths.detach().cpu().tolist(),
            "trainable_centers": self.trainable_centers,
            "trainable_widths": self.trainable_widths,
            "dtype": str(self.centers.dtype).removeprefix("torch."),
        }

    @classmethod
    def _from_spec_args(cls, args: dict[str, Any]) -> GaussianRBF:
        dt = args.pop("dtype", "float64")
        dtype = getattr(torch, dt, None) if isinstance(dt, str) else None
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValidationError(f"spec['args']['dtype'] = {dt!r} is not a floating torch dtype")
        return cls(**args, dtype=dtype)


def _per_dim_ints(value: int | Sequence[int], n: int, name: str) -> list[int]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return [check_int(value, name, minimum=1)] * n
    vals = list(value) if isinstance(value, (Sequence, Tensor)) else None
    if vals is None or len(vals) != n:
        raise ValidationError(f"{name} must be an int or a sequence of n = {n} ints, got {value!r}")
    return [check_int(int(v) if isinstance(v, Tensor) else v, name, minimum=1) for v in vals]


def _per_dim_floats(value: float | Sequence[float], n: int, name: str, allow_zero: bool) -> list[float]:
    if isinstance(value, (Sequence, Tensor)) and not isinstance(value, str):
        vals = [float(v) for v in value]
        if len(vals) != n:
            raise ValidationError(f"{name} must be a number or a sequence of n = {n} numbers, got {value!r}")
    else:
        vals = [value] * n
    return [check_positive(v, name, allow_zero=allow_zero) for v in vals]


def _per_dim_width(width: TensorLike, K: int, n: int) -> TensorLike:
    # grid/random read a 1-D width of length n as per-dimension (written (1, n) for __init__), even when K = n;
    # otherwise pass through.
    try:
        w = width.detach() if isinstance(width, Tensor) else torch.as_tensor(width, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        return width  # __init__ raises the ValidationError naming "widths"
    if w.dim() == 1 and w.shape[0] == n:
        return w.reshape(1, n)
    return width

