"""The data of the P-F density program (torch only, no cvxpy), in the order :class:`~sdeoc_torch.control.DensityOCP`
builds them: the generators in the P-F convention, the bumps removed in ``B_delta``, the collocation grid, the state
cost ``d = int q Psi``, the source coefficients and the forbidden set.

Notation: ``K`` bumps in the full basis, ``K'`` kept ones outside ``B_delta``, ``m`` inputs, ``C`` collocation
points; the source (the initial density ``h0 = Psi'h``) has coefficients ``h`` on the kept bumps.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from .._validation import as_box, as_states, check_positive
from ..bases import GaussianRBF
from ..errors import ValidationError

__all__ = [
    "ForbiddenSpec",
    "SourceSpec",
    "as_f64",
    "unpack_generators",
    "input_bound_per_channel",
    "removal_mask",
    "collocation_grid",
    "collocation_matrix",
    "state_cost_coefficients",
    "source_coefficients",
    "forbidden_set",
    "source_outside",
]

#: a box ``(n, 2)``, a stack of boxes ``(k, n, 2)``, or a callable ``(B, n) -> (B,)`` bool
ForbiddenSpec = Tensor | Sequence | Callable[[Tensor], Tensor] | None
#: None (``h0_scale * 1``), a float ``a`` (``a * 1``), ``(K,)`` / ``(K',)`` coefficients, or ``(B, n) -> (B,)``
SourceSpec = Tensor | float | Callable[[Tensor], Tensor] | None

#: default points of the collocation grid per centre spacing, by dimension (``ceil(c K^(1/n))`` per dimension; 2
#: where not listed). 2-D went from 3 to 2: the same laws at a third of the program's time (benchmarks/RECIPES.md,
#: "Basis selection by the closed loop"); 1-D keeps 3, where the program is cheap and 2 lets the law wiggle
COLLOCATION_PER_SPACING = {1: 3}
#: default points per dimension of the collocation grid are capped by the dimension (the cost grows like C K)
_MAX_POINTS_PER_DIM = {1: 2000, 2: 80, 3: 24}
#: from this dimension on the default collocation is scattered (a grid of q^n points outgrows the program)
SCATTERED_FROM_DIM = 4
#: the default scattered collocation: this many points per basis function, at most MAX_SCATTERED_POINTS
SCATTERED_POINTS_PER_FUNCTION = 8
MAX_SCATTERED_POINTS = 20_000


def as_f64(t: Any, name: str) -> Tensor:
    """A finite float64 CPU copy of a tensor or an ndarray."""
    if isinstance(t, np.ndarray):
        t = torch.from_numpy(t)
    if not isinstance(t, Tensor) or not t.is_floating_point():
        raise ValidationError(f"{name} must be a floating tensor, got {type(t).__name__}")
    t = t.detach().to(device="cpu", dtype=torch.float64)
    if not bool(torch.isfinite(t).all()):
        raise ValidationError(f"{name} contains NaN or inf")
    return t


def _generator_pair(generators: Any, M0: Any, Mg: Any) -> tuple[Any, Any, str]:
    """``(M0, Mg, kind)`` from a generators object, a pair, or the raw matrices."""
    if generators is None:
        if M0 is None or Mg is None:
            raise ValidationError("generators (or both M0 and Mg) are required")
        return M0, Mg, "pf"
    if M0 is not None or Mg is not None:
        raise ValidationError("give either generators or (M0, Mg), not both")
    if isinstance(generators, (tuple, list)) and len(generators) == 2:
        return generators[0], generators[1], "pf"
    if not (hasattr(generators, "M0") and hasattr(generators, "Mg")):
        raise ValidationError(
            f"generators must have M0 and Mg (TransferGenerators / GalerkinGenerators) or be a pair, got "
            f"{type(generators).__name__}"
        )
    return generators.M0, generators.Mg, str(getattr(generators, "kind", "pf"))


def unpack_generators(generators: Any, M0: Any, Mg: Any, basis: Any) -> tuple[Tensor, Tensor]:
    """(M0 (K, K), Mg (m, K, K)) in the P-F convention from a generators object or raw matrices."""
    M0, Mg, kind = _generator_pair(generators, M0, Mg)
    M0 = as_f64(M0, "M0")
    Mg = as_f64(Mg, "Mg")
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


def input_bound_per_channel(bound: Any, m: int) -> Tensor | None:
    """``(m,)`` positive bounds ``M_j`` from None, one float (all channels) or one per channel."""
    if bound is None:
        return None
    ib = torch.as_tensor(bound, dtype=torch.float64).reshape(-1)
    if ib.numel() == 1:
        ib = ib.expand(m).clone()
    if ib.shape != (m,) or not bool(torch.isfinite(ib).all()) or not bool((ib > 0).all()):
        raise ValidationError(f"program.input_bound must be a positive scalar or ({m},) positive values, got "
                              f"{bound!r}")
    return ib


def removal_mask(basis: GaussianRBF, delta: float, delta_center: Sequence[float] | None) -> tuple[Tensor, Tensor]:
    """``(center (n,), removed (K,) bool)``: the bumps with ``|c_k - center| <= delta`` (none for delta = 0)."""
    n, K = int(basis.n), int(basis.K)
    cen = torch.zeros(n, dtype=torch.float64) if delta_center is None else torch.as_tensor(
        delta_center, dtype=torch.float64).reshape(-1)
    if cen.shape != (n,) or not bool(torch.isfinite(cen).all()):
        raise ValidationError(f"program.delta_center must have n = {n} finite entries, got {delta_center!r}")
    centers = basis.centers.detach().to(device="cpu", dtype=torch.float64)
    removed = torch.linalg.vector_norm(centers - cen, dim=1) <= delta if delta > 0 else torch.zeros(
        K, dtype=torch.bool)
    if bool(removed.all()):
        raise ValidationError(f"delta = {delta} removes all {K} basis functions: S = R^n \\ B_delta has no "
                              "basis left")
    return cen, removed


def _points_per_dimension(collocation: int | Sequence[int] | None, K: int, n: int) -> list[int]:
    if collocation is None:
        per = math.ceil(COLLOCATION_PER_SPACING.get(n, 2) * K ** (1.0 / n))
        return [min(per, _MAX_POINTS_PER_DIM.get(n, 10))] * n
    if isinstance(collocation, int):
        return [collocation] * n
    pers = list(collocation)
    if len(pers) != n:
        raise ValidationError(f"program.collocation must give one count per dimension ({n}), got {len(pers)}")
    return pers


def _scattered_points(cbox: Tensor, C: int) -> tuple[Tensor, Tensor, Tensor]:
    """``C`` scrambled Sobol points on ``cbox`` (fixed scramble seed: the program is a deterministic function of its
    data), each weighted with ``volume / C`` (quasi-Monte Carlo quadrature)."""
    n = cbox.shape[0]
    u = torch.quasirandom.SobolEngine(n, scramble=True, seed=0).draw(C, dtype=torch.float64)
    X = cbox[:, 0] + u * (cbox[:, 1] - cbox[:, 0])
    vol = float((cbox[:, 1] - cbox[:, 0]).prod())
    return X, cbox, torch.full((C,), vol / C, dtype=torch.float64)


def collocation_grid(collocation: Tensor | int | Sequence[int] | None, box: Any,
                     basis: GaussianRBF) -> tuple[Tensor, Tensor, Tensor]:
    """``(X (C, n), box (n, 2), omega (C,))``: the collocation points, their box and quadrature weights.

    Explicit points get equal weights (the volume of their hull over C); a grid of ``q_d`` points per dimension on
    ``box`` (default the centres' hull widened by one width) gets the cell volume ``prod_d h_d``. By default
    (``collocation`` None) in ``n >= SCATTERED_FROM_DIM`` dimensions the points are ``min(8 K, 2e4)`` scrambled Sobol
    points on ``box`` with weights ``volume / C`` instead of a grid.
    """
    n, K = int(basis.n), int(basis.K)
    if isinstance(collocation, Tensor):
        X = as_states(collocation.detach().cpu(), n, "program.collocation").to(torch.float64)
        cbox = torch.stack([X.min(0).values, X.max(0).values], 1)
        vol = float((cbox[:, 1] - cbox[:, 0]).clamp(min=1e-12).prod())
        return X, cbox, torch.full((X.shape[0],), vol / X.shape[0], dtype=torch.float64)
    if box is None:
        centers = basis.centers.detach().to(device="cpu", dtype=torch.float64)
        widths = basis.widths.detach().to(device="cpu", dtype=torch.float64)
        cbox = torch.stack([(centers - widths).min(0).values, (centers + widths).max(0).values], 1)
    else:
        cbox = as_box(box, n, "program.collocation_box")
    if collocation is None and n >= SCATTERED_FROM_DIM:
        return _scattered_points(cbox, min(SCATTERED_POINTS_PER_FUNCTION * K, MAX_SCATTERED_POINTS))
    pers = _points_per_dimension(collocation, K, n)
    axes = [torch.linspace(float(cbox[d, 0]), float(cbox[d, 1]), pers[d], dtype=torch.float64) for d in range(n)]
    X = torch.cartesian_prod(*axes).reshape(-1, n)
    h = (cbox[:, 1] - cbox[:, 0]) / torch.tensor([k - 1 for k in pers], dtype=torch.float64)
    return X, cbox, torch.full((X.shape[0],), float(h.prod()), dtype=torch.float64)


def collocation_matrix(basis_kept: nn.Module, X: Tensor, like: Tensor, drop_tol: float) -> Tensor:
    """``(C, K')`` float64 ``Psi(x_c)'`` of the kept basis, evaluated on ``like``'s device and dtype; entries below
    ``drop_tol`` are zeroed (Gaussians underflow far from their centre: sparsity for the solver)."""
    with torch.no_grad():
        Psi = basis_kept(X.to(like.device, like.dtype)).detach().cpu().to(torch.float64)
    if drop_tol > 0:
        Psi = torch.where(Psi.abs() < drop_tol, torch.zeros_like(Psi), Psi)
    return Psi


def state_cost_coefficients(state_cost: Any, system: Any, basis_kept: GaussianRBF, kept_index: Tensor, K: int,
                            X: Tensor, omega: Tensor, Psi: Tensor) -> Tensor:
    """``(K',)`` ``d = int q Psi`` on the kept bumps: given (``(K,)`` or ``(K',)``), closed form from
    ``system.q_matrix``, else quadrature of ``system.q`` on the collocation points ``X`` with weights ``omega``."""
    Kk = int(kept_index.numel())
    if state_cost is not None:
        d = as_f64(state_cost, "state_cost").reshape(-1)
        if d.shape == (K,):
            return d[kept_index]
        if d.shape != (Kk,):
            raise ValidationError(f"state_cost must have shape ({K},) or ({Kk},), got {tuple(d.shape)}")
        return d
    if system is not None and getattr(system, "q_matrix", None) is not None:
        return basis_kept.integral_quadratic(system.q_matrix).detach().cpu().to(torch.float64)
    if system is not None:
        qv = system.q(X).detach().to(torch.float64)
        return Psi.T @ (omega * qv)
    raise ValidationError("state_cost is required when no system is given")


def source_coefficients(h0: SourceSpec, h0_scale: float, basis_kept: GaussianRBF, kept_index: Tensor,
                        K: int) -> Tensor:
    """``(K',)`` source coefficients ``h`` (``h0 = Psi'h``) on the kept bumps, non-negative and not all zero.

    ``h0`` None: ``h0_scale * 1``; a float ``a``: ``a * 1``; ``(K,)`` coefficients on the full basis (removed bumps
    dropped) or ``(K',)`` on the kept one; a callable sampled at the kept centres (``h_k = h0(c_k)``). An explicit
    ``h0`` with ``h0_scale != 1`` is ambiguous and refused.
    """
    Kk = int(kept_index.numel())
    if h0 is None:
        return h0_scale * torch.ones(Kk, dtype=torch.float64)
    if h0_scale != 1.0:
        raise ValidationError(f"give h0 or program.h0_scale (= {h0_scale}), not both")
    if isinstance(h0, (int, float)) and not isinstance(h0, bool):
        return check_positive(h0, "h0") * torch.ones(Kk, dtype=torch.float64)
    if callable(h0) and not isinstance(h0, Tensor):
        # sampled at the kept centres: non-negative, and h0 = 1 gives the default. An L2 projection would be more
        # faithful pointwise but has oscillating, partly negative coefficients on an overlapping basis, which the
        # coefficient-wise equality turns into a distorted law
        cen = basis_kept.centers.detach().cpu().to(torch.float64)
        vals = torch.as_tensor(h0(cen)).to(torch.float64).reshape(-1)
        if vals.shape != (Kk,) or not bool(torch.isfinite(vals).all()):
            raise ValidationError("h0(x) must return finite (B,) values")
        if bool((vals < 0).any()) or not bool((vals > 0).any()):
            raise ValidationError("h0 must be non-negative and not identically zero on the kept centres")
        return vals
    t = as_f64(h0, "h0").reshape(-1)
    if t.shape == (K,):
        t = t[kept_index]
    elif t.shape != (Kk,):
        raise ValidationError(f"h0 must have shape ({K},) (full basis) or ({Kk},) (kept basis), got {t.shape}")
    if bool((t < 0).any()) or not bool((t > 0).any()):
        raise ValidationError("h0 coefficients must be >= 0 and not all zero")
    return t


def _forbidden_parts(forbidden: ForbiddenSpec, n: int) -> tuple[list[Tensor], Callable[[Tensor], Tensor] | None]:
    if forbidden is None:
        return [], None
    if callable(forbidden) and not isinstance(forbidden, Tensor):
        return [], forbidden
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


def forbidden_set(forbidden: ForbiddenSpec, center: Tensor, basis_kept: GaussianRBF, X: Tensor, omega: Tensor,
                  Psi: Tensor) -> tuple[Tensor, Tensor] | None:
    """``(mask (C,), c_F (K',))`` of the forbidden set F (None when there is none): which collocation points lie in
    F, and ``c_F = int_F Psi`` (closed form for boxes, collocation quadrature for a callable). F must not contain
    ``center`` (the equilibrium)."""
    boxes, fn = _forbidden_parts(forbidden, int(center.numel()))
    if forbidden is None:
        return None
    zero = torch.zeros(1, center.numel(), dtype=torch.float64) + center
    c_forb: Tensor | int  # sum() over an empty list of boxes is the int 0
    if fn is not None:
        at0 = torch.as_tensor(fn(zero)).reshape(-1)
        if at0.numel() != 1:
            raise ValidationError("forbidden(x) must return one bool per row of x")
        fmask = torch.as_tensor(fn(X)).reshape(-1).to(torch.bool)
        if fmask.shape != (X.shape[0],):
            raise ValidationError("forbidden(x) must return a (B,) bool tensor")
        c_forb = Psi.T @ (omega * fmask.to(torch.float64))
    else:
        at0 = _in_boxes(zero, boxes)
        fmask = _in_boxes(X, boxes)
        c_forb = sum(basis_kept.integral(b).detach().cpu().to(torch.float64) for b in boxes)
    if bool(at0.any()):
        raise ValidationError("forbidden set contains the origin (the equilibrium): no stabilising law exists")
    return fmask, torch.as_tensor(c_forb)


def source_outside(source: Tensor, c_forbidden: Tensor, basis_kept: GaussianRBF) -> Tensor:
    """The source with the bumps that have more than 1e-3 of their mass in F switched off (h0 must not put mass
    into F); refused when nothing is left."""
    frac = c_forbidden / basis_kept.integral().detach().cpu().to(torch.float64)
    out = torch.where(frac > 1e-3, torch.zeros_like(source), source)
    if not bool((out > 0).any()):
        raise ValidationError("h0 vanishes outside the forbidden set")
    return out
