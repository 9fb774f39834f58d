"""Riccati equations: discrete and continuous (stochastic) LQR, one implementation for the whole library.

Every function returns ``(K, P)``: the gain ``K (m, n)`` of ``u = -K x`` and the value / Lyapunov matrix
``P (n, n)`` (float64 tensors). The stochastic CARE of a linear SDE with multiplicative noise
``sum_k C_k x dW_k`` is

    A'P + P A + Pi(P) + Q - P B R^{-1} B' P = 0,       Pi(P) = sum_k C_k' P C_k,

with ``vec(Pi(P)) = noise_operator @ vec(P)`` (row-major ``vec``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.linalg
import torch
from torch import Tensor

from .errors import SolverError, ValidationError

__all__ = ["dlqr", "lqr", "noise_operator_from_matrices", "solve_stochastic_care"]


def _np(t: Tensor | np.ndarray | float | Sequence, name: str, ndim: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(t.detach().cpu().numpy() if isinstance(t, Tensor) else t, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValidationError(f"{name} must be numeric: {e}") from None
    if ndim is not None:
        if a.ndim == 0 and ndim == 2:
            a = a.reshape(1, 1)
        if a.ndim != ndim:
            raise ValidationError(f"{name} must be {ndim}-D, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValidationError(f"{name} contains NaN or inf")
    return a


def weight_matrices(Q: Tensor | np.ndarray | float, R: Tensor | np.ndarray | float, n: int,
                    m: int) -> tuple[np.ndarray, ...]:
    """Checked, symmetrised ``(Q (n, n) PSD, R (m, m) PD)``; a scalar R means ``R I``."""
    Q_ = _np(Q, "Q", 2)
    if Q_.shape != (n, n):
        raise ValidationError(f"Q must have shape ({n}, {n}), got {Q_.shape}")
    Q_ = 0.5 * (Q_ + Q_.T)
    if np.linalg.eigvalsh(Q_).min() < -1e-12 * max(1.0, np.abs(Q_).max()):
        raise ValidationError("Q must be positive semidefinite")
    R_ = _np(R, "R")
    if R_.ndim == 0:
        if not R_ > 0:
            raise ValidationError(f"R must be > 0, got {float(R_)}")
        R_ = float(R_) * np.eye(m)
    if R_.shape != (m, m):
        raise ValidationError(f"R must be a positive scalar or a ({m}, {m}) matrix, got shape {R_.shape}")
    R_ = 0.5 * (R_ + R_.T)
    if np.linalg.eigvalsh(R_).min() <= 0:
        raise ValidationError("R must be positive definite")
    return Q_, R_


def _check_ab(A: Tensor | np.ndarray, B: Tensor | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    A_ = _np(A, "A", 2)
    n = A_.shape[0]
    if A_.shape != (n, n):
        raise ValidationError(f"A must be square, got shape {A_.shape}")
    B_ = _np(B, "B")
    if B_.ndim == 1:
        B_ = B_.reshape(-1, 1)
    if B_.ndim != 2 or B_.shape[0] != n:
        raise ValidationError(f"B must have shape ({n}, m), got {B_.shape}")
    return A_, B_


def noise_operator_from_matrices(C: Tensor | np.ndarray | Sequence) -> Tensor:
    """``Pi = sum_k kron(C_k', C_k')`` ``(n*n, n*n)`` for noise ``sum_k C_k x dW_k`` (``C``: ``(p, n, n)``)."""
    Cs = _np(C, "C")
    if Cs.ndim == 2:
        Cs = Cs[None]
    if Cs.ndim != 3 or Cs.shape[1] != Cs.shape[2]:
        raise ValidationError(f"C must have shape (p, n, n), got {Cs.shape}")
    n = Cs.shape[1]
    Pi = np.zeros((n * n, n * n))
    for Ck in Cs:
        Pi += np.kron(Ck.T, Ck.T)
    return torch.from_numpy(Pi)




def dlqr(
    A: Tensor | np.ndarray, B: Tensor | np.ndarray, Q: Tensor | np.ndarray | float, R: Tensor | np.ndarray | float
) -> tuple[Tensor, Tensor]:
    """Discrete-time LQR: ``x_{k+1} = A x_k + B u_k``, cost ``sum x'Qx + u'Ru``; ``(K (m, n), P (n, n))``, u = -K x.

    ``P`` solves ``P = A'PA - A'PB (R + B'PB)^{-1} B'PA + Q`` (scipy ``solve_discrete_are``),
    ``K = (R + B'PB)^{-1} B'PA``. For a sampled continuous problem pass ``Q dt``, ``R dt`` (MATLAB ``lqrd``'s
    first-order discretisation): then ``P`` approximates the continuous-time value matrix.
    Raises :class:`SolverError` when no stabilising solution exists.
    """
    A_, B_ = _check_ab(A, B)
    n, m = B_.shape
    Q_, R_ = weight_matrices(Q, R, n, m)
    try:
        P = scipy.linalg.solve_discrete_are(A_, B_, Q_, R_)
    except (np.linalg.LinAlgError, ValueError) as e:
        raise SolverError(f"dlqr: no stabilising solution of the discrete Riccati equation ({e})") from e
    K = np.linalg.solve(R_ + B_.T @ P @ B_, B_.T @ P @ A_)
    if not np.all(np.isfinite(P)) or np.abs(np.linalg.eigvals(A_ - B_ @ K)).max() >= 1.0:
        raise SolverError("dlqr: the Riccati solution does not stabilise (A, B)")
    return torch.from_numpy(K.copy()), torch.from_numpy(0.5 * (P + P.T))


def lqr(
    A: Tensor | np.ndarray,
    B: Tensor | np.ndarray,
    Q: Tensor | np.ndarray | float,
    R: Tensor | np.ndarray | float,
    noise_operator: Tensor | np.ndarray | None = None,
    tol: float = 1e-12,
    max_iter: int = 200,
) -> tuple[Tensor, Tensor]:
    """Continuous-time (stochastic) LQR: ``(K (m, n), P (n, n))`` with ``u = -K x`` and value ``x'Px``.

    Solves ``A'P + PA + Pi(P) + Q - P B R^{-1} B' P = 0`` where ``vec(Pi(P)) = noise_operator @ vec(P)``
    (None: ``Pi = 0``, the ordinary CARE via scipy). With noise: fixed-point iterations
    ``P <- CARE(A, B, Q + Pi(P), R)`` from the deterministic solution until the gain is mean-square stabilising
    (the spectrum of ``X -> Acl'X + X Acl + Pi(X)`` in the open left half plane), then Newton-Kleinman steps.
    Raises :class:`SolverError` when the pair is not (mean-square) stabilisable.
    """
    A_, B_ = _check_ab(A, B)
    n, m = B_.shape
    Q_, R_ = weight_matrices(Q, R, n, m)
    Rinv = np.linalg.inv(R_)

    def care(Qe: np.ndarray) -> np.ndarray:
        try:
            return scipy.linalg.solve_continuous_are(A_, B_, Qe, R_)
        except (np.linalg.LinAlgError, ValueError) as e:
            raise SolverError(f"lqr: (A, B) is not stabilisable / the Riccati equation has no solution ({e})") from e

    P = care(Q_)
    K = Rinv @ B_.T @ P
    if noise_operator is not None:
        Pi = _np(noise_operator, "noise_operator", 2)
        if Pi.shape != (n * n, n * n):
            raise ValidationError(f"noise_operator must have shape ({n * n}, {n * n}), got {Pi.shape}")
        eye = np.eye(n)

        def pi(X: np.ndarray) -> np.ndarray:
            Y = (Pi @ X.reshape(-1)).reshape(n, n)
            return 0.5 * (Y + Y.T)

        def op(K_: np.ndarray) -> np.ndarray:
            Acl = A_ - B_ @ K_
            return np.kron(Acl.T, eye) + np.kron(eye, Acl.T) + Pi

        def ms_stable(K_: np.ndarray) -> bool:
            return bool(np.linalg.eigvals(op(K_)).real.max() < 0)

        for _ in range(max_iter):
            if ms_stable(K):
                break
            P = care(Q_ + pi(P))
            K = Rinv @ B_.T @ P
            if not np.all(np.isfinite(P)) or np.abs(P).max() > 1e14:
                break
        if not ms_stable(K):
            raise SolverError("lqr: no mean-square stabilising gain (the multiplicative noise is too strong)")
        for _ in range(max_iter):
            P_new = np.linalg.solve(op(K), -(Q_ + K.T @ R_ @ K).reshape(-1)).reshape(n, n)
            P_new = 0.5 * (P_new + P_new.T)
            K = Rinv @ B_.T @ P_new
            done = np.abs(P_new - P).max() <= tol * max(1.0, np.abs(P_new).max())
            P = P_new
            if done:
                break
        res = A_.T @ P + P @ A_ + pi(P) + Q_ - P @ B_ @ Rinv @ B_.T @ P
        if np.abs(res).max() > 1e-7 * max(1.0, np.abs(P).max()) ** 2:
            raise SolverError(f"lqr: Riccati residual {np.abs(res).max():.3e} too large")
    return torch.from_numpy(K.copy()), torch.from_numpy(0.5 * (P + P.T))


def solve_stochastic_care(
    A: Tensor | np.ndarray,
    B: Tensor | np.ndarray,
    Q: Tensor | np.ndarray,
    R: Tensor | np.ndarray | float,
    C: Tensor | np.ndarray | Sequence | None = None,
    tol: float = 1e-12,
    max_iter: int = 500,
) -> tuple[Tensor, Tensor]:
    """Stabilising solution of the generalised (stochastic) continuous-time Riccati equation.

    For ``dx = (A x + B u) dt + sum_k C_k x dW_k`` and cost ``E int x'Qx + u'Ru dt`` the value is ``x'Px`` with

        A'P + P A + sum_k C_k' P C_k + Q - P B R^{-1} B' P = 0,      u* = -R^{-1} B' P x

    (Wonham 1968). Scalar check: ``2 a P + s^2 P + q - b^2 P^2 / r = 0``.

    Method: fixed-point iterations ``P <- CARE(A, B, Q + sum C'PC, R)`` (scipy) from the deterministic solution until
    the feedback is mean-square stabilising, then Newton-Kleinman steps (each a generalised Lyapunov equation solved
    as an n^2 linear system), which converge quadratically and monotonically from a mean-square stabilising gain.

    Args: A ``(n, n)``, B ``(n, m)``, Q ``(n, n)`` PSD, R ``(m, m)`` PD or a scalar ``r`` (R = r I),
    C ``(p, n, n)`` (or a list of ``(n, n)``; None = no multiplicative noise).
    Returns ``(K (m, n), P (n, n))`` float64 with ``u = -K x`` (the order of :func:`lqr` and :func:`dlqr`;
    before 0.2 this function returned ``(P, K)``).
    Raises :class:`SolverError` when the pair is not (mean-square) stabilisable.
    """
    A_ = np.asarray(torch.as_tensor(A, dtype=torch.float64), dtype=float)
    B_ = np.asarray(torch.as_tensor(B, dtype=torch.float64), dtype=float)
    Q_ = np.asarray(torch.as_tensor(Q, dtype=torch.float64), dtype=float)
    n = A_.shape[0]
    if A_.shape != (n, n) or B_.ndim != 2 or B_.shape[0] != n or Q_.shape != (n, n):
        raise ValidationError(
            f"solve_stochastic_care: need A (n, n), B (n, m), Q (n, n); got {A_.shape}, {B_.shape}, {Q_.shape}"
        )
    m = B_.shape[1]
    R_ = np.asarray(torch.as_tensor(R, dtype=torch.float64), dtype=float)
    if R_.ndim == 0:
        R_ = float(R_) * np.eye(m)
    if R_.shape != (m, m) or np.linalg.eigvalsh(0.5 * (R_ + R_.T)).min() <= 0:
        raise ValidationError(f"R must be a positive definite ({m}, {m}) matrix or a positive scalar, got {R_}")
    if C is None:
        Cs = np.zeros((0, n, n))
    else:
        Cs = np.asarray(torch.as_tensor(np.asarray(C, dtype=float) if not isinstance(C, Tensor) else C), dtype=float)
        if Cs.ndim == 2:
            Cs = Cs[None]
        if Cs.ndim != 3 or Cs.shape[1:] != (n, n):
            raise ValidationError(f"C must have shape (p, {n}, {n}), got {Cs.shape}")
    # one implementation of the algorithm: lqr with the general noise operator, vec(sum_k C_k'PC_k) = Pi vec(P)
    Pi = noise_operator_from_matrices(Cs) if len(Cs) else None
    return lqr(A_, B_, Q_, R_, noise_operator=Pi, tol=tol, max_iter=max_iter)
