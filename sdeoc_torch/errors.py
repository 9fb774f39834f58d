"""Exception and warning hierarchy of sdeoc_torch.

Every error the library raises on purpose derives from :class:`SDEOCError`, so callers can catch
the whole family with one clause. Input errors also derive from :class:`ValueError`, so code written
against the standard library's conventions keeps working.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = [
    "SDEOCError",
    "ValidationError",
    "InfeasibleProblemError",
    "SolverError",
    "DivergenceError",
    "ArtifactError",
    "NonFiniteError",
    "SDEOCWarning",
    "ConvergenceWarning",
    "IllConditionedWarning",
    "SolverInaccurateWarning",
]


class SDEOCError(Exception):
    """Base class of every error raised by sdeoc_torch."""


class ValidationError(SDEOCError, ValueError):
    """An argument has the wrong shape, dtype, value or range. The message names the argument."""


class _SolveFailureError(SDEOCError):
    """Shared constructor of the solver errors: the message plus, optionally, the structured facts behind it.

    Attributes (all optional, so ``raise InfeasibleProblemError("text")`` keeps working):
        status: the solver status that decided (e.g. ``"infeasible"``, ``"unbounded"``), or None.
        attempts: ``[(solver, status or error text), ...]`` in the order tried.
        diagnosis: a dict of diagnostic numbers (e.g. constraint residuals, the mass balance of a generator).
    """

    def __init__(
        self,
        message: str,
        *,
        status: str | None = None,
        attempts: Sequence[tuple[str, str]] | None = None,
        diagnosis: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(message)
        self.status = status
        self.attempts = list(attempts) if attempts is not None else []
        self.diagnosis = dict(diagnosis) if diagnosis is not None else {}


class InfeasibleProblemError(_SolveFailureError):
    """A convex program is infeasible or unbounded; the message carries the solver status and what was tried
    (also as ``.status``, ``.attempts`` and ``.diagnosis`` where the raiser fills them)."""


class SolverError(_SolveFailureError):
    """A numerical solver failed for a reason other than infeasibility (all fallbacks exhausted); ``.attempts``
    lists what was tried where the raiser fills it."""


class DivergenceError(SDEOCError):
    """An iterative method diverged (e.g. policy iteration with a non-stabilising policy).

    ``.diagnosis``: a dict saying where and why (iteration, spectrum, discount, ...); empty when not given.
    """

    def __init__(self, message: str, *, diagnosis: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.diagnosis: dict[str, Any] = dict(diagnosis) if diagnosis is not None else {}


class ArtifactError(SDEOCError):
    """A saved artifact is corrupt, truncated, foreign, or would execute code when loaded."""


class NonFiniteError(SDEOCError, FloatingPointError):
    """A logged metric or an accumulator of a running stage became NaN or inf (message: stage, tensor, step)."""


class SDEOCWarning(UserWarning):
    """Base class of every warning emitted by sdeoc_torch."""


class ConvergenceWarning(SDEOCWarning):
    """An iterative solver stopped at its iteration budget before its optimality test passed."""


class IllConditionedWarning(SDEOCWarning):
    """A matrix is (nearly) singular; the message gives its condition number and the regularisation applied."""


class SolverInaccurateWarning(SDEOCWarning):
    """A convex solver returned an inaccurate solution, or a fallback solver was used."""
