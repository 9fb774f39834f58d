"""EDMD Koopman matrices and the P-F matrix by duality."""

from __future__ import annotations

import warnings

import torch

from .._validation import check_device, check_finite, check_positive
from ..errors import IllConditionedWarning, ValidationError

__all__ = ["edmd", "koopman_generator", "pf_from_koopman"]


def _square(M: torch.Tensor, name: str, like: tuple[torch.Tensor, str] | None = None) -> torch.Tensor:
    """Check a ``(..., K, K)`` floating, finite matrix; ``like = (other, its name)``: must share its device."""
    if not isinstance(M, torch.Tensor) or not M.is_floating_point():
        raise ValidationError(f"{name} must be a floating torch.Tensor of shape (..., K, K), got {type(M).__name__}")
    if M.dim() < 2 or M.shape[-1] != M.shape[-2] or M.shape[-1] == 0:
        raise ValidationError(f"{name} must have shape (..., K, K), got {tuple(M.shape)}")
    if like is not None:
        check_device(M, like[0].device, name, like[1])
    check_finite(M.reshape(-1, M.shape[-1]), name)
    return M.to(torch.float64)


def edmd(G: torch.Tensor, A: torch.Tensor, reg: float = 0.0, warn_cond: float = 1e10,
         max_cond: float = 1e14) -> torch.Tensor:
    """Koopman matrix ``K = (G + reg I)^-1 A`` so that ``Psi(y)' ≈ Psi(x)' K`` (least squares).

    G: ``(..., K, K)`` symmetric PSD, A: ``(..., K, K)`` -> ``(..., K, K)`` float64. Solved by Cholesky,
    never by forming an inverse. The condition number of ``G + reg I`` (from its eigenvalues) is
    checked: above ``warn_cond`` an IllConditionedWarning gives it and the regularisation used; above
    ``max_cond`` (or not positive definite) a ridge is added so that the condition number is
    ``max_cond``, and the warning states that ridge.
    """
    G = _square(G, "G")
    A = _square(A, "A", (G, "G"))
    if A.shape[-1] != G.shape[-1]:
        raise ValidationError(f"A must have K = {G.shape[-1]}, got {tuple(A.shape)}")
    reg = check_positive(reg, "reg", allow_zero=True)
    warn_cond = check_positive(warn_cond, "warn_cond")
    max_cond = check_positive(max_cond, "max_cond")
    K = G.shape[-1]
    eye = torch.eye(K, dtype=torch.float64, device=G.device)
    Gs = 0.5 * (G + G.transpose(-1, -2)) + reg * eye
    ev = torch.linalg.eigvalsh(Gs)
    lo, hi = ev[..., 0], ev[..., -1]
    if bool((hi <= 0).any()):
        raise ValidationError("G + reg I has no positive eigenvalue (G is zero or negative definite)")
    cond = torch.where(lo > 0, hi / lo.clamp_min(1e-300), torch.full_like(hi, float("inf")))
    worst = float(cond.max())
    extra = torch.zeros_like(hi)
    if worst > max_cond:
        # ridge d with (hi + d) / (lo + d) = max_cond
        extra = ((hi - max_cond * lo) / (max_cond - 1)).clamp_min(0.0)
        Gs = Gs + extra[..., None, None] * eye
    if worst > warn_cond:
        msg = f"G is ill-conditioned: cond(G + reg I) = {worst:.3e} with reg = {reg:g}"
        if float(extra.max()) > 0:
            msg += f"; added ridge {float(extra.max()):.3e} (cond now {max_cond:.1e})"
        warnings.warn(msg, IllConditionedWarning, stacklevel=2)
    L, info = torch.linalg.cholesky_ex(Gs)
    if bool((info != 0).any()):
        return torch.linalg.solve(Gs, A)
    return torch.cholesky_solve(A, L)


def koopman_generator(K: torch.Tensor, dt: float) -> torch.Tensor:
    """``(K - I) / dt``: ``(..., K, K)`` -> ``(..., K, K)``."""
    K = _square(K, "K")
    dt = check_positive(dt, "dt")
    return (K - torch.eye(K.shape[-1], dtype=K.dtype, device=K.device)) / dt


def pf_from_koopman(K: torch.Tensor, Lam: torch.Tensor) -> torch.Tensor:
    """P-F matrix on density coefficients ``P = Lam^-1 K' Lam`` (``(..., K, K)``).

    From the duality ``<U phi, rho> = <phi, P rho>`` with ``phi = Psi'c``, ``rho = Psi'v`` and
    ``<Psi'c, Psi'v> = c' Lam v``. Lam: ``(K, K)`` symmetric positive definite ``∫ Psi Psi'``.
    """
    K = _square(K, "K")
    Lam = _square(Lam, "Lam", (K, "K"))
    if Lam.shape[-1] != K.shape[-1]:
        raise ValidationError(f"Lam must have K = {K.shape[-1]}, got {tuple(Lam.shape)}")
    L, info = torch.linalg.cholesky_ex(Lam)
    if bool((info != 0).any()):
        raise ValidationError("Lam must be symmetric positive definite (Cholesky failed)")
    return torch.cholesky_solve(K.transpose(-1, -2) @ Lam, L)
