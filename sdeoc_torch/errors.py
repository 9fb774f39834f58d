"""Exception and warning hierarchy of sdeoc_torch.

Every error the library raises on purpose derives from :class:`SDEOCError`, so callers can catch
the whole family with one clause. Input errors also derive from :class:`ValueError`, so code written
against the standard library's conventions keeps working.
"""

from __future__ import annotations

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


class InfeasibleProblemError(SDEOCError):
    """A convex program is infeasible or unbounded; the message carries the solver status and what was tried."""


class SolverError(SDEOCError):
    """A numerical solver failed for a reason other than infeasibility (all fallbacks exhausted)."""


class DivergenceError(SDEOCError):
    """An iterative method diverged (e.g. policy iteration with a non-stabilising policy)."""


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
