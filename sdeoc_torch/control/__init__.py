"""Controller synthesis: Koopman policy iteration, P-F convex programs, local LQR, blending."""

from .blending import BlendedController, LocalDensity
from .coverage import BoxWeight, CoverageWeight, CoveredController
from .density_ocp import (
    STABILIZATION_PROGRAM,
    DensityController,
    DensityOCP,
    DensityOCPSolution,
    stabilization_program,
)
from .kpi import KoopmanPolicyIteration
from .kpi_result import KPIHistory, KPIResult, PolynomialPolicy, ValueFunction
from .lqr import (
    LinearFeedback,
    LocalLinearModel,
    LocalLQR,
    design_local_lqr,
    dlqr,
    fit_linear_dmd,
    fit_local_linear_model,
    lqr,
    noise_operator_from_matrices,
)
from .model_based import GalerkinGenerators, galerkin_generators, quadrature_rule

__all__ = [
    "BoxWeight",
    "CoverageWeight",
    "CoveredController",
    "KoopmanPolicyIteration",
    "KPIHistory",
    "KPIResult",
    "PolynomialPolicy",
    "ValueFunction",
    "BlendedController",
    "LocalDensity",
    "STABILIZATION_PROGRAM",
    "DensityController",
    "DensityOCP",
    "DensityOCPSolution",
    "stabilization_program",
    "LinearFeedback",
    "LocalLinearModel",
    "LocalLQR",
    "design_local_lqr",
    "dlqr",
    "fit_linear_dmd",
    "fit_local_linear_model",
    "lqr",
    "noise_operator_from_matrices",
    "GalerkinGenerators",
    "galerkin_generators",
    "quadrature_rule",
]
