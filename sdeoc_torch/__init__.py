"""sdeoc_torch: data-driven stochastic optimal control through linear transfer operators.

The numerical core (systems, data, bases, operators, control, reference, evaluation) imports neither
Lightning nor TensorBoard; those live in :mod:`sdeoc_torch.lightning` and ``train.py``.

Sub-packages and modules, one concept each:

- :mod:`sdeoc_torch.options`: the option dataclasses (data design, estimation, program, solver, local LQR, KPI).
- :mod:`sdeoc_torch.riccati`: (stochastic) LQR, one implementation returning ``(K, P)``.
- :mod:`sdeoc_torch.systems`: control-affine SDEs and the benchmark problems.
- :mod:`sdeoc_torch.data`: one-step Euler-Maruyama data in bounded chunks, closed-loop simulation.
- :mod:`sdeoc_torch.transitions`: logged transitions ``(x, u) -> y`` (``TransitionData``, ``.npz`` files).
- :mod:`sdeoc_torch.collect`: logging a system, a Gymnasium environment or a simulator by exploration.
- :mod:`sdeoc_torch.fitted_sde`: a control-affine SDE fitted to a log (what the methods run on by default).
- :mod:`sdeoc_torch.bases`: ``GaussianRBF`` and ``Monomials`` dictionaries (``nn.Module``).
- :mod:`sdeoc_torch.operators`: Gram accumulation, ``edmd``, ``nsdmd``, transfer generators.
- :mod:`sdeoc_torch.control`: ``DensityOCP`` (P-F convex method), ``KoopmanPolicyIteration``, local LQR, blending.
- :mod:`sdeoc_torch.reference`, :mod:`sdeoc_torch.evaluation`: grid HJB reference and the judging protocol.
- :mod:`sdeoc_torch.methods`: one function per method (the recipes the pipelines, benchmarks and examples share).
- :mod:`sdeoc_torch.pipelines`: the methods as stages for ``train.py`` (``PFControl``, ``KPIControl``).
- :mod:`sdeoc_torch.artifacts`: saving and loading controllers as safetensors (no pickle).
- :mod:`sdeoc_torch.export`: controllers as ``torch.export`` / ONNX programs that run without sdeoc_torch.

Optional extras, not imported here so that the package works without them (import the module to use one):

- :mod:`sdeoc_torch.interop` (``[control]``): models, linearisations and feedback laws as ``control.StateSpace``.
- :mod:`sdeoc_torch.envs` (``[gym]``): ``make_env``, a system as a ``gymnasium.Env``.
"""

from . import errors
from .artifacts import load_controller, load_value, save_controller, save_value
from .bases import Basis, GaussianRBF, Monomials, basis_from_spec, width_from_authors_sigma
from .collect import ExplorationOptions, collect
from .control import (
    BlendedController,
    DensityController,
    DensityOCP,
    DensityOCPSolution,
    KoopmanPolicyIteration,
    LocalDensity,
    PolynomialPolicy,
    ValueFunction,
    design_local_lqr,
    fit_local_linear_model,
    galerkin_generators,
    stabilization_program,
)
from .data import OneStepChunk, OneStepSampler, SimulationResult, simulate
from .distributed import all_reduce_accumulators, sharded_gram_pass
from .errors import (
    ArtifactError,
    ConvergenceWarning,
    DivergenceError,
    IllConditionedWarning,
    InfeasibleProblemError,
    NonFiniteError,
    SDEOCError,
    SolverError,
    SolverInaccurateWarning,
    ValidationError,
)
from .evaluation import EvaluationResult, baseline_controllers, evaluate_controllers, lqr_of_linearization
from .export import export_controller
from .fitted_sde import FittedSDE, SDEFitOptions, fit_sde
from .learning import (
    VAMP2,
    BasisLearningOptions,
    FitResult,
    LearnedRBF,
    ParameterBounds,
    PredictionError,
    fit_basis,
    vamp2_score,
)
from .methods import PFResult, initial_policy, kpi_controller, local_lqr_from_data, pf_control, pf_controller
from .operators import (
    ESTIMATORS,
    Estimator,
    GeneratorAccumulator,
    GramAccumulator,
    NSDMDResult,
    TransferGenerators,
    edmd,
    estimate_generators,
    gedmd,
    koopman_generator,
    mass_correct,
    nsdmd,
    pf_from_koopman,
    project_simplex,
    register_estimator,
)
from .options import (
    BasisSelection,
    DataDesign,
    DiscountOptions,
    EstimationOptions,
    LocalLQROptions,
    MonteCarloCheck,
    NSDMDOptions,
    PolicyIterationOptions,
    ProgramOptions,
    SolverOptions,
)
from .reference import HJBSolution, grid_generator, solve_hjb_grid
from .riccati import dlqr, lqr, solve_stochastic_care
from .sources import design_sampler
from .systems import (
    ControlAffineSDE,
    DuffingPF,
    LinearSDE,
    Luo2dKPI,
    OrnsteinUhlenbeck,
    ScalarCubic,
    ScalarKPI,
    ScalarPF,
    VanDerPol3PF,
    get_system,
)
from .transitions import (
    LoggedDataWarning,
    TransitionData,
    TransitionDataset,
    check_box,
    check_enough,
    load_transitions,
    save_transitions,
)

__version__ = "0.1.0"

__all__ = [
    "errors",
    # errors
    "SDEOCError",
    "ValidationError",
    "InfeasibleProblemError",
    "SolverError",
    "DivergenceError",
    "ArtifactError",
    "NonFiniteError",
    "ConvergenceWarning",
    "IllConditionedWarning",
    "SolverInaccurateWarning",
    # systems and data
    "ControlAffineSDE",
    "ScalarCubic",
    "ScalarPF",
    "ScalarKPI",
    "DuffingPF",
    "VanDerPol3PF",
    "Luo2dKPI",
    "LinearSDE",
    "OrnsteinUhlenbeck",
    "get_system",
    "solve_stochastic_care",
    "lqr",
    "dlqr",
    "design_sampler",
    # logged data
    "TransitionData",
    "TransitionDataset",
    "LoggedDataWarning",
    "load_transitions",
    "save_transitions",
    "check_enough",
    "check_box",
    "ExplorationOptions",
    "collect",
    "FittedSDE",
    "SDEFitOptions",
    "fit_sde",
    # options
    "DataDesign",
    "EstimationOptions",
    "NSDMDOptions",
    "ProgramOptions",
    "SolverOptions",
    "LocalLQROptions",
    "PolicyIterationOptions",
    "DiscountOptions",
    "MonteCarloCheck",
    "BasisSelection",
    # recipes
    "PFResult",
    "pf_control",
    "pf_controller",
    "local_lqr_from_data",
    "initial_policy",
    "kpi_controller",
    "OneStepChunk",
    "OneStepSampler",
    "SimulationResult",
    "simulate",
    # bases
    "Basis",
    "GaussianRBF",
    "Monomials",
    "basis_from_spec",
    "width_from_authors_sigma",
    # operators
    "GramAccumulator",
    "GeneratorAccumulator",
    "edmd",
    "gedmd",
    "koopman_generator",
    "pf_from_koopman",
    "project_simplex",
    "nsdmd",
    "NSDMDResult",
    "TransferGenerators",
    "estimate_generators",
    "mass_correct",
    "ESTIMATORS",
    "Estimator",
    "register_estimator",
    # control
    "DensityOCP",
    "DensityController",
    "DensityOCPSolution",
    "LocalDensity",
    "design_local_lqr",
    "fit_local_linear_model",
    "stabilization_program",
    "BlendedController",
    "galerkin_generators",
    "KoopmanPolicyIteration",
    "PolynomialPolicy",
    "ValueFunction",
    # reference and judging
    "solve_hjb_grid",
    "HJBSolution",
    "grid_generator",
    "evaluate_controllers",
    "EvaluationResult",
    "baseline_controllers",
    "lqr_of_linearization",
    # learnable bases
    "VAMP2",
    "PredictionError",
    "LearnedRBF",
    "BasisLearningOptions",
    "ParameterBounds",
    "FitResult",
    "fit_basis",
    "vamp2_score",
    # scale-out
    "sharded_gram_pass",
    "all_reduce_accumulators",
    # artifacts
    "load_controller",
    "save_controller",
    "load_value",
    "save_value",
    "export_controller",
]
