"""sdeoc_torch: data-driven stochastic optimal control through linear transfer operators.

The numerical core (systems, data, bases, operators, control) imports neither Lightning nor
TensorBoard; those live in :mod:`sdeoc_torch.lightning` and ``train.py``.
"""

from . import errors
from .errors import (
    ArtifactError,
    ConvergenceWarning,
    DivergenceError,
    IllConditionedWarning,
    InfeasibleProblemError,
    SDEOCError,
    SolverError,
    SolverInaccurateWarning,
    ValidationError,
)

__version__ = "0.1.0"

__all__ = [
    "errors",
    "SDEOCError",
    "ValidationError",
    "InfeasibleProblemError",
    "SolverError",
    "DivergenceError",
    "ArtifactError",
    "ConvergenceWarning",
    "IllConditionedWarning",
    "SolverInaccurateWarning",
]
