"""Controller synthesis: Koopman policy iteration, P-F convex programs, local LQR, blending.

Each submodule appends its own import line and ``__all__`` entries below.
"""

__all__: list[str] = []

from .kpi import KoopmanPolicyIteration  # noqa: E402
from .kpi_result import KPIResult, PolynomialPolicy, ValueFunction  # noqa: E402

__all__ += ["KoopmanPolicyIteration", "KPIResult", "PolynomialPolicy", "ValueFunction"]

from .blending import BlendedController, LocalDensity  # noqa: E402
from .density_ocp import (  # noqa: E402
    STABILIZATION_PROGRAM,
    DensityController,
    DensityOCP,
    DensityOCPSolution,
    stabilization_program,
)
from .lqr import (  # noqa: E402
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
from .model_based import GalerkinGenerators, galerkin_generators, quadrature_rule  # noqa: E402

__all__ += ["BlendedController", "LocalDensity"]
__all__ += ["STABILIZATION_PROGRAM", "DensityController", "DensityOCP", "DensityOCPSolution", "stabilization_program"]
__all__ += ["LinearFeedback", "LocalLinearModel", "LocalLQR", "design_local_lqr", "dlqr", "fit_linear_dmd",
            "fit_local_linear_model", "lqr", "noise_operator_from_matrices"]
__all__ += ["GalerkinGenerators", "galerkin_generators", "quadrature_rule"]
