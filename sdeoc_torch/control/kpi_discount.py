"""The discount continuation of Koopman policy iteration (see :mod:`sdeoc_torch.control.kpi`, "Robustness").

A policy that is not stabilising (closed-loop spectral abscissa ``s >= 0``) is evaluated discounted,
``(Lc - lambda I) W = -b``, well posed for ``lambda > s``. ``lambda`` starts above ``s`` (or at ``lambda0``), is
multiplied by ``decay`` per iteration, never falls below ``s + margin`` while the policy is not stabilising, and is
set to 0 once under ``floor``. Only undiscounted iterations can declare convergence; a run that ends discounted or
not stabilising raises.

``mode = "fixed"`` runs the same schedule from ``lambda0`` (default 3) without the spectrum: on a dictionary
whose Galerkin projection is not dissipative in the sample measure (Gaussian RBFs on the box) the projected
closed loop of a stabilising law can have eigenvalues with positive real part, so the spectrum is no test there;
the returned law is then to be checked on paths (:class:`~sdeoc_torch.options.MonteCarloCheck`).
"""

from __future__ import annotations

import warnings
from typing import Any

from torch import Tensor

from ..errors import ConvergenceWarning
from ..options import DiscountOptions

__all__ = ["discount_for", "next_schedule", "stop_unconverged"]


def discount_for(d: DiscountOptions, strict: bool, it: int, s: float, sched: float, hist: Any,
                 spec: Tensor) -> tuple[float, float]:
    """``(lambda, schedule)`` of iteration ``it`` with spectral abscissa ``s``; ``hist`` (a ``_History``) builds the
    DivergenceError of a non-stabilising policy under ``mode = "none"`` with ``strict``."""
    stabilising = s < 0.0
    if d.mode == "none":
        if not stabilising and strict:
            raise hist.fail(
                f"KPI iteration {it}: policy is not stabilising (closed-loop generator spectral abscissa "
                f"{s:.4g} >= 0); plain policy iteration needs a stabilising policy. Use discount='auto'.",
                it, spec, 0.0,
            )
        return 0.0, sched
    if d.mode == "fixed":  # lambda0 decay^it whatever the spectrum says (the returned law is checked by paths)
        if it == 0:
            sched = 3.0 if d.lambda0 is None else d.lambda0
        return sched, sched
    if it == 0:
        if d.lambda0 is not None:
            sched = d.lambda0 if (d.mode == "continuation" or not stabilising) else 0.0
        elif d.mode == "continuation":
            sched = 3.0
        else:
            sched = 0.0 if stabilising else max(2.0 * s, s + d.margin)
    lam = max(sched, s + d.margin) if not stabilising else sched
    return lam, sched


def next_schedule(d: DiscountOptions, lam: float) -> float:
    """The schedule after an iteration evaluated at ``lam``: ``decay * lam``, 0 under ``floor``."""
    sched = d.decay * lam
    return 0.0 if sched < d.floor else sched


def stop_unconverged(hist: Any, max_iter: int, tol: float, fixed: bool = False) -> None:
    """After ``max_iter`` without convergence: raise unless the last iteration was undiscounted and stabilising
    (``fixed``: the spectrum is not a test, only undiscounted), then warn."""
    if hist.lambdas[-1] > 0.0 or (hist.abscissae[-1] >= 0.0 and not fixed):
        raise hist.fail(
            f"KPI did not reach a stabilising undiscounted policy in {max_iter} iterations "
            f"(last lambda {hist.lambdas[-1]:.4g}, spectral abscissa {hist.abscissae[-1]:.4g})",
            len(hist.values) - 1, hist.spectra[-1], hist.lambdas[-1],
        )
    warnings.warn(
        f"KPI stopped at max_iter = {max_iter} with change {hist.changes[-1]:.3g} >= tol = {tol:g}",
        ConvergenceWarning,
        stacklevel=3,  # stop_unconverged <- fit <- the caller of fit
    )
