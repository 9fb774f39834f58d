"""Model-based P-F generators: Galerkin projection of the Fokker-Planck operator on a basis.

When the model ``dx = (f + g u) dt + sigma n dW`` is known, the generators the convex program needs can be computed
instead of estimated, which separates *estimation* error (data-driven EDMD/NSDMD) from *formulation* error (basis,
removal of B_delta, h0, box, collocation). The paper's "model-based approximation" section describes this variant in
one paragraph; the convention below is the one consistent with the data-driven path.

Convention (the same as :mod:`sdeoc_torch.operators`): a density is ``rho(x) = Psi(x)'v``; the P-F generator
``L* rho = -div(F rho) + 1/2 sum_ij d_i d_j (a_ij rho)`` (``a = sigma^2 n n'``) is represented on coefficients by the
L2 (Galerkin) projection onto span(Psi):

    Lambda (M v) = int Psi (L* Psi)' dx v       =>     M = Lambda^{-1} int (L Psi) Psi' dx,

where ``L phi = F . grad phi + 1/2 tr(a Hess phi)`` is the Koopman (backward) generator and we used
``int psi_i L* psi_j = int (L psi_i) psi_j``. This is exactly the limit of the data-driven
``P = Lambda^{-1} K' Lambda``, ``M = (P - I)/dt`` with EDMD ``K = G^{-1} A`` on uniformly spread samples: with
``G -> Lambda_box / vol`` and ``A -> int Psi (U_dt Psi)' / vol``, ``(P - I)/dt -> Lambda^{-1} int (L Psi) Psi'``.
The drift generator uses ``F = f`` (u = 0, with the diffusion); channel j uses ``F = g_j`` with no diffusion
(``L_j phi = g_j . grad phi``), i.e. the paper's ``M1 - M0`` for a unit step on channel j.

Integrals are by quadrature: a uniform tensor grid (the trapezoid rule, spectrally accurate for Gaussian-decaying
integrands when the spacing is a fraction of the narrowest width and the grid extends several widths past the
centres) or Monte Carlo (uniform samples, seeded).

**Mass correction (reflecting box).** The true generator conserves mass, ``int L* rho = 0``, i.e. ``s'M = 0`` with
``s = int Psi``. The projected one does not: where the basis ends, ``s' Lambda^{-1} Psi`` (the projection of the
constant 1) falls off and mass leaks out of the represented region. This leak is fatal for the convex program
(leaving the basis box is a free exit and the optimiser pushes mass out instead of steering it to the origin;
measured: benchmarks/PF_CONTROL.md). :func:`sdeoc_torch.operators.mass_correct` removes it by putting the defect on
the diagonal, ``M <- M - diag(s'M / s)``: mass that would leave through bump j stays in bump j (a reflecting boundary
at the edge of the basis). Column sums (s-weighted) are then exactly zero; removing the bumps in B_delta afterwards
makes the reduced matrices sub-stochastic with the only leak into the origin (paper correction 7
(docs/THEORY.md#correction-7)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from .._validation import as_box, check_int, check_positive
from ..errors import ValidationError
from ..operators.generators import mass_correct

__all__ = ["GalerkinGenerators", "galerkin_generators", "quadrature_rule"]


@dataclass
class GalerkinGenerators:
    """P-F generators on density coefficients from the model.

    Attributes:
        M0: ``(K, K)`` drift + diffusion generator (u = 0).
        Mg: ``(m, K, K)`` control generator per input channel (the action of ``-div(g_j rho)``).
        gram: ``(K, K)`` ``Lambda = int Psi Psi'`` (by the same quadrature).
        mass: ``(K,)`` ``s = int Psi`` (closed form over R^n).
        leak0: ``(K,)`` ``s'M0`` before the mass correction (zero for an exactly conservative generator).
        leak_g: ``(m, K)`` ``s'Mg_j`` before the correction.
        mass_corrected: whether :func:`~sdeoc_torch.operators.mass_correct` was applied.
        kind: always "pf". dt: None (a generator, not a one-step matrix).
        metadata: quadrature details.
    """

    M0: Tensor
    Mg: Tensor
    gram: Tensor
    mass: Tensor
    leak0: Tensor
    leak_g: Tensor
    mass_corrected: bool
    kind: str = "pf"
    dt: float | None = None
    metadata: dict[str, Any] = field(default_factory=dict)


def quadrature_rule(
    box: Tensor | Sequence,
    spacing: float | Sequence[float] | None = None,
    num_per_dim: int | Sequence[int] | None = None,
    method: str = "grid",
    n_points: int | None = None,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
) -> tuple[Tensor, Tensor]:
    """Nodes ``(Q, n)`` and weights ``(Q,)`` on ``box`` ``(n, 2)``.

    method "grid": uniform tensor grid with the given ``spacing`` (per dim) or ``num_per_dim``, endpoints included,
    trapezoid weights. method "monte_carlo": ``n_points`` uniform samples (seeded), weights ``vol / n_points``.
    """
    b = as_box(box, None, "box")
    n = b.shape[0]
    if method == "monte_carlo":
        q = check_int(n_points if n_points is not None else 0, "n_points")
        gen = torch.Generator().manual_seed(int(seed))
        u = torch.rand(q, n, generator=gen, dtype=torch.float64)
        x = b[:, 0] + (b[:, 1] - b[:, 0]) * u
        vol = float((b[:, 1] - b[:, 0]).prod())
        return x.to(dtype), torch.full((q,), vol / q, dtype=dtype)
    if method != "grid":
        raise ValidationError(f"method must be 'grid' or 'monte_carlo', got {method!r}")
    axes, wts = [], []
    for d in range(n):
        lo, hi = float(b[d, 0]), float(b[d, 1])
        if num_per_dim is not None:
            nd = num_per_dim if isinstance(num_per_dim, int) else list(num_per_dim)[d]
            nd = check_int(nd, "num_per_dim", minimum=2)
        else:
            if spacing is None:
                raise ValidationError("give spacing or num_per_dim for the grid rule")
            hd = spacing if isinstance(spacing, (int, float)) else list(spacing)[d]
            hd = check_positive(hd, "spacing")
            nd = max(2, math.ceil((hi - lo) / hd) + 1)
        ax = torch.linspace(lo, hi, nd, dtype=torch.float64)
        h = (hi - lo) / (nd - 1)
        w = torch.full((nd,), h, dtype=torch.float64)
        w[0] = w[-1] = 0.5 * h
        axes.append(ax)
        wts.append(w)
    x = torch.cartesian_prod(*axes).reshape(-1, n)
    w = torch.cartesian_prod(*wts).reshape(-1, n).prod(dim=1)
    return x.to(dtype), w.to(dtype)


def _default_box(basis: Any, margin_widths: float) -> Tensor:
    c = basis.centers.detach().to(torch.float64)
    s = basis.widths.detach().to(torch.float64)
    lo = (c - margin_widths * s).min(dim=0).values
    hi = (c + margin_widths * s).max(dim=0).values
    return torch.stack([lo, hi], dim=1)


def galerkin_generators(
    system: Any,
    basis: Any,
    quadrature: str = "grid",
    points_per_width: float = 3.0,
    margin_widths: float = 7.0,
    n_points: int | None = None,
    box: Tensor | Sequence | None = None,
    mass_correction: bool = True,
    chunk_size: int = 4096,
    seed: int = 0,
) -> GalerkinGenerators:
    """Galerkin P-F generators ``M0`` (u = 0) and ``Mg`` (per input) of ``system`` on ``basis``.

    Args:
        system: a :class:`~sdeoc_torch.systems.ControlAffineSDE` (uses ``f``, ``g``, ``noise``, ``sigma``).
        basis: a non-negative basis with ``forward``, ``jacobian``, ``hessian`` and ``integral()`` (GaussianRBF).
        quadrature: "grid" (default) or "monte_carlo".
        points_per_width: grid spacing = smallest width / points_per_width (3 is accurate to ~1e-10 relative for
            Gaussians: the trapezoid error on a Gaussian of sd s is ~ exp(-2 pi^2 s^2 / h^2)).
        margin_widths: the integration box is the centres' hull widened by this many widths (default 7: the
            integrand, a product of two bumps times a polynomial, is below 1e-10 there).
        n_points: number of Monte Carlo samples (quadrature="monte_carlo").
        box: explicit integration box ``(n, 2)`` (overrides the default).
        mass_correction: apply :func:`~sdeoc_torch.operators.mass_correct` (reflecting box; module docstring).
        chunk_size: quadrature nodes per evaluation batch (memory ``chunk_size * K * n^2`` floats).
        seed: Monte Carlo seed.

    Returns: :class:`GalerkinGenerators` (float64).
    """
    n, m = _check_model(system, basis)
    check_positive(points_per_width, "points_per_width")
    check_positive(margin_widths, "margin_widths")
    chunk_size = check_int(chunk_size, "chunk_size")
    qbox = _default_box(basis, margin_widths) if box is None else as_box(box, n, "box")
    if quadrature == "grid":
        h = float(basis.widths.detach().min()) / points_per_width
        nodes, weights = quadrature_rule(qbox, spacing=h)
    elif quadrature == "monte_carlo":
        if n_points is None:
            raise ValidationError("n_points is required for quadrature='monte_carlo'")
        nodes, weights = quadrature_rule(qbox, method="monte_carlo", n_points=n_points, seed=seed)
    else:
        raise ValidationError(f"quadrature must be 'grid' or 'monte_carlo', got {quadrature!r}")
    gram, B0, Bg = _galerkin_integrals(system, basis, nodes, weights, chunk_size)
    dev = basis.centers.device
    mass = basis.integral().detach().to(torch.float64).to(dev)
    # M = Lambda^{-1} B (Cholesky: Lambda is SPD but ill-conditioned on overlapping bases)
    chol = torch.linalg.cholesky(0.5 * (gram + gram.T))
    M0 = torch.cholesky_solve(B0, chol)
    Mg = torch.stack([torch.cholesky_solve(Bg[j], chol) for j in range(m)]) if m else Bg
    leak0 = mass @ M0
    leak_g = torch.einsum("i,mij->mj", mass, Mg)
    if mass_correction:
        M0 = mass_correct(M0, mass)
        Mg = mass_correct(Mg, mass)
    meta = {
        "quadrature": quadrature,
        "n_nodes": int(nodes.shape[0]),
        "box": qbox.tolist(),
        "points_per_width": float(points_per_width),
        "gram_rel_error_vs_closed_form": _gram_error(basis, gram),
    }
    return GalerkinGenerators(
        M0=M0, Mg=Mg, gram=gram, mass=mass, leak0=leak0, leak_g=leak_g, mass_corrected=bool(mass_correction),
        metadata=meta,
    )


def _check_model(system: Any, basis: Any) -> tuple[int, int]:
    """``(n, m)`` of a system and basis that :func:`galerkin_generators` can use."""
    for attr in ("f", "g", "noise", "n", "m", "sigma"):
        if not hasattr(system, attr):
            raise ValidationError(f"system must be a ControlAffineSDE (missing {attr!r})")
    for attr in ("jacobian", "hessian", "integral", "centers", "widths"):
        if not hasattr(basis, attr):
            raise ValidationError(f"basis must be a GaussianRBF-like basis (missing {attr!r})")
    n, m = int(system.n), int(system.m)
    if int(basis.n) != n:
        raise ValidationError(f"basis is on R^{basis.n} but the system has n = {n}")
    return n, m


def _galerkin_integrals(system: Any, basis: Any, nodes: Tensor, weights: Tensor, chunk_size: int
                        ) -> tuple[Tensor, Tensor, Tensor]:
    """By quadrature, ``chunk_size`` nodes at a time: ``Lambda = int Psi Psi'`` ``(K, K)``, ``B0 = int (L Psi) Psi'``
    ``(K, K)`` (drift + diffusion, u = 0) and ``Bg[j] = int (g_j . grad Psi) Psi'`` ``(m, K, K)``."""
    dev = basis.centers.device
    K, m = int(basis.K), int(system.m)
    gram = torch.zeros(K, K, dtype=torch.float64, device=dev)
    B0 = torch.zeros(K, K, dtype=torch.float64, device=dev)
    Bg = torch.zeros(m, K, K, dtype=torch.float64, device=dev)
    sig2 = float(system.sigma) ** 2
    with torch.no_grad():
        for start in range(0, nodes.shape[0], chunk_size):
            x = nodes[start:start + chunk_size].to(dev)
            w = weights[start:start + chunk_size].to(dev)
            psi = basis(x).to(torch.float64)  # (B, K)
            J = basis.jacobian(x).to(torch.float64)  # (B, K, n)
            F = system.f(x).to(torch.float64)  # (B, n)
            Lpsi = torch.einsum("bkn,bn->bk", J, F)
            if sig2 > 0:
                H = basis.hessian(x).to(torch.float64)  # (B, K, n, n)
                nz = system.noise(x).to(torch.float64)  # (B, n, p)
                a = sig2 * torch.einsum("bip,bjp->bij", nz, nz)
                Lpsi = Lpsi + 0.5 * torch.einsum("bkij,bij->bk", H, a)
            G = system.g(x).to(torch.float64)  # (B, n, m)
            Lg = torch.einsum("bkn,bnm->mbk", J, G)  # (m, B, K)
            pw = psi * w.unsqueeze(1)
            gram += psi.T @ pw
            B0 += Lpsi.T @ pw  # entry (i, j) = int (L psi_i) psi_j
            Bg += torch.einsum("mbi,bj->mij", Lg, pw)
    return gram, B0, Bg


def _gram_error(basis: Any, gram: Tensor) -> float | None:
    """Largest entry of the quadrature Gram's error against the basis' closed form, relative to its largest
    entry; None when the basis has no closed form."""
    try:
        exact = basis.gram().detach().to(torch.float64).to(gram.device)
    except (AttributeError, TypeError, NotImplementedError):
        return None
    return float((gram - exact).abs().max() / exact.abs().max())
