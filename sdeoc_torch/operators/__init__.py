"""Operator estimation: streaming Gram matrices, EDMD, NSDMD, and control generators."""

from .edmd import edmd, koopman_generator, pf_from_koopman
from .gedmd import GeneratorAccumulator, gedmd
from .generators import (
    ESTIMATORS,
    EXCITATIONS,
    TransferGenerators,
    check_excitation,
    design_moments,
    estimate_generators,
    excitation_modes,
    generators_from_grams,
    mass_correct,
    unit_step_moments,
)
from .gram import GramAccumulator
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
    "check_excitation",
    "design_moments",
    "excitation_modes",
    "unit_step_moments",
]
