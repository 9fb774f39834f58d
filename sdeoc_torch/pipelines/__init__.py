"""Method orchestration: one pipeline class per method, run as a sequence of stages.

:class:`PFControl` and :class:`KPIControl` wire the recipe functions of :mod:`sdeoc_torch.methods` into stages
(:mod:`.stages`) that :func:`run_pipeline` (a plain loop) or the Lightning runner drive; :class:`Pipeline` is the
base of a user's own method. The basis factories used in configs live in :mod:`sdeoc_torch.basis_factories` and are
re-exported here.
"""

from ..basis_factories import BasisFactory, MonomialBasis, RBFGrid, build_basis
from .base import EvaluationConfig, Pipeline, check_moved_keys, flat_options, jsonable, run_pipeline
from .kpi import KPI_MOVED_KEYS, KPIControl
from .logged import LoggedData, LogSource
from .pf import PF_MOVED_KEYS, PFControl
from .stages import Reporter, Stage, StepStage, StreamStage

__all__ = [
    "Reporter",
    "StreamStage",
    "StepStage",
    "Stage",
    "BasisFactory",
    "RBFGrid",
    "MonomialBasis",
    "build_basis",
    "EvaluationConfig",
    "Pipeline",
    "KPIControl",
    "LoggedData",
    "LogSource",
    "PFControl",
    "KPI_MOVED_KEYS",
    "PF_MOVED_KEYS",
    "check_moved_keys",
    "flat_options",
    "jsonable",
    "run_pipeline",
]
