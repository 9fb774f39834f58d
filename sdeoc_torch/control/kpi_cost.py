"""How Koopman policy iteration carries the running cost q: held by the value basis, or, when the user opts in
(``policy_iteration.q_tol`` above the residual), as its least-squares projection on the basis, with the residual
stated (``KPIResult.meta["q_residual"]``, ``metrics["kpi"]["q_residual"]``) and a warning."""

from __future__ import annotations

import warnings

from ..diagnostics import config_key
from ..errors import ConvergenceWarning, ValidationError

__all__ = ["Q_REPRESENTED", "check_q_residual"]

#: relative residual of q's projection below which q counts as held by the basis (rounding, not an approximation)
Q_REPRESENTED = 1e-6


def check_q_residual(rel: float, q_tol: float) -> None:
    """Refuse or accept q's projection on the value basis from its relative least-squares residual ``rel`` on the
    sample states.

    Raises: :class:`ValidationError` when ``rel > q_tol`` (or is NaN), naming both remedies. Warns
    (:class:`ConvergenceWarning`) when ``Q_REPRESENTED < rel <= q_tol``: the value and the law are then those of
    the projected cost, not of q.
    """
    if not rel <= q_tol:
        raise ValidationError(
            f"basis cannot represent q: relative least-squares residual {rel:.3g} > q_tol = {q_tol:g} "
            f"on the sample states. Change: a value basis that contains q's terms (a quadratic cost needs the "
            f"degree-2 terms, e.g. MonomialBasis degree [1, 4]), or, for a cost no finite basis holds, accept "
            f"its projection: {config_key('policy_iteration.q_tol')} above the residual (e.g. {1.5 * rel:.2g})"
        )
    if rel > Q_REPRESENTED:
        warnings.warn(
            f"q is carried as its least-squares projection on the value basis (relative residual {rel:.3g} on the "
            f"sample states, accepted by q_tol = {q_tol:g}): the value and the law are those of the projected cost; "
            "KPIResult.meta['q_residual'] states the residual",
            ConvergenceWarning,
            stacklevel=4,
        )
