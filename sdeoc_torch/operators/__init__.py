"""Operator estimation: streaming Gram matrices, EDMD, NSDMD, and control generators."""

from ..options import EXCITATIONS, excitation_modes
from .edmd import edmd, koopman_generator, pf_from_koopman
from .estimators import ESTIMATORS, Estimator, check_contract, get_estimator, register_estimator
from .gedmd import GeneratorAccumulator, gedmd
from .generators import (
    TransferGenerators,
    design_moments,
    estimate_generators,
    generators_from_accumulators,
    generators_from_grams,
    make_accumulators,
    mass_correct,
    unit_step_moments,
)
from .gram import GramAccumulator
from .logged import LOGGED_ESTIMATORS, TransitionAccumulator, generators_from_transitions, solve_transition_moments
from .nsdmd import NSDMDResult, nsdmd, nsdmd_objective
from .simplex import project_simplex

__all__ = [
    "GramAccumulator",
    "GeneratorAccumulator",
    "gedmd",
    "edmd",
    "koopman_generator",
    "pf_from_koopman",
    "project_simplex",
    "nsdmd",
    "nsdmd_objective",
    "NSDMDResult",
    "TransferGenerators",
    "estimate_generators",
    "generators_from_grams",
    "mass_correct",
    "ESTIMATORS",
    "EXCITATIONS",
    "Estimator",
    "check_contract",
    "get_estimator",
    "register_estimator",
    "generators_from_accumulators",
    "make_accumulators",
    "design_moments",
    "excitation_modes",
    "unit_step_moments",
    "LOGGED_ESTIMATORS",
    "TransitionAccumulator",
    "generators_from_transitions",
    "solve_transition_moments",
]
