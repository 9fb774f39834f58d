"""One library function per method: the recipes, written once.

The pipelines (``train.py``), the benchmarks and the API tour all call these, so a recipe cannot drift between
copies:

* :func:`local_lqr_from_data` -- the local (stochastic) LQR fitted from one-step data near the origin;
* :func:`local_lqr_from_transitions` -- the same local LQR fitted from logged transitions near the origin;
* :func:`pf_controller` -- the P-F convex program on given generators, its law (:func:`pf_law`) blended with a
  local LQR;
* :func:`pf_control` -- the whole P-F method from a simulator: generators (data, model or a fitted SDE), local LQR,
  program;
* :func:`fitted_model` -- a control-affine SDE fitted to transitions drawn from a simulator;
* :func:`stabilising_local_lqr` -- the local LQR with its state weight raised until its closed loop passes a check;
* :func:`initial_policy`, :func:`kpi_controller` -- Koopman policy iteration from a named initial policy.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import torch
from torch import Tensor, nn

from .bases import Basis, Monomials, centre_spacing
from .control.blending import BlendedController, LocalDensity
from .control.closed_loop import check_passed, checked_closed_loop
from .control.coverage import BoxWeight, CoveredController
from .control.density_ocp import DensityOCP, DensityOCPSolution
from .control.kpi import KoopmanPolicyIteration, KPIResult
from .control.lqr import (
    LinearFeedback,
    LocalLQR,
    design_local_lqr,
    fit_linear_dmd,
    fit_local_linear_model,
    state_cost_matrix,
)
from .control.model_based import galerkin_generators
from .data import OneStepSampler
from .errors import ValidationError
from .fitted_sde import FittedSDE, SDEFitOptions, fit_sde
from .operators import estimate_generators
from .options import (
    DataDesign,
    DiscountOptions,
    EstimationOptions,
    LocalLQROptions,
    MonteCarloCheck,
    PolicyIterationOptions,
    ProgramOptions,
    SolverOptions,
)
from .sources import design_transitions
from .systems import discount_of, noise_vanishes_at_origin
from .task import Task

__all__ = ["PFResult", "INITIAL_POLICIES", "LINEAR_TOLERANCE", "REGION_LADDER", "linear_region", "origin_is_the_target",
           "resolve_program",
           "local_lqr_from_data",
           "local_lqr_from_transitions", "stabilising_local_lqr", "GAIN_LADDER", "K0_CHECK",
           "pf_controller", "pf_law", "blends_by_default", "pf_control", "pf_generators", "fitted_model",
           "initial_policy", "kpi_controller"]

#: names of the initial policies of :func:`initial_policy`
INITIAL_POLICIES = ("zero", "lqr", "local_lqr", "stabilising_lqr", "analytic")

#: the closed-loop check of :func:`stabilising_local_lqr` when none is given (paths from U(box), horizon 20)
K0_CHECK = MonteCarloCheck(paths=256, min_near_origin=0.99)
#: factors of the state weight Q of :func:`stabilising_local_lqr`, tried in turn (1: the local LQR itself)
GAIN_LADDER = (1.0, 10.0, 100.0, 1000.0)


@dataclass
class PFResult:
    """What :func:`pf_controller` returns: the law (:func:`pf_law`: the program's, blended with the local LQR or
    not, handed over to it past the bumps), the program's solution, the program, the local LQR."""

    controller: nn.Module
    solution: DensityOCPSolution
    ocp: DensityOCP
    local: LocalLQR


def local_lqr_from_data(system: Any, design: DataDesign, options: LocalLQROptions | None = None,
                        delta: float = 0.0) -> LocalLQR:
    """Fit a local linear model (with its noise operator) from one-step data in ``[-radius, radius]^n`` and design
    the local LQR (``options.method``). ``radius`` is ``options.fit_radius(system, delta)`` (``delta``: the P-F
    program's, the region it leaves to the local law). The data use the design's step and noise mode and the seed
    ``design.seed + 1`` (independent of the generators' data). ``Q`` is
    :func:`~sdeoc_torch.control.lqr.state_cost_matrix` (``system.q_matrix``, else half the Hessian of q at 0)."""
    options = LocalLQROptions() if options is None else options
    model = _local_model(system, design, options, delta)
    return design_local_lqr(model, state_cost_matrix(system), system.r, method=options.method,
                            discount=discount_of(system))


def _local_model(system: Any, design: DataDesign, options: LocalLQROptions, delta: float) -> Any:
    """The local linear model of :func:`local_lqr_from_data` (its data: the design's step and noise mode, seed
    ``design.seed + 1``)."""
    design = design.filled()
    return fit_local_linear_model(system, design.dt, options.fit_radius(system, delta), n_states=options.n_states,
                                  n_realizations=options.n_realizations, seed=design.seed + 1,
                                  common_noise=bool(design.common_noise))


def stabilising_local_lqr(system: Any, design: DataDesign, check: MonteCarloCheck | None = None,
                          options: LocalLQROptions | None = None) -> tuple[LinearFeedback, dict[str, Any]]:
    """The local LQR of :func:`local_lqr_from_data` with its state weight ``Q`` multiplied by each factor of
    :data:`GAIN_LADDER` in turn until its closed loop on the simulator passes ``check`` (at most
    ``check.max_diverged`` of the paths from ``x0 ~ U(box)`` diverged and, where the noise vanishes at 0, at least
    ``check.min_near_origin`` near the origin): policy iteration needs a first policy that stabilises the whole
    box, and the linearisation's law may hold only a neighbourhood of 0 (a gain that fades or a drift that grows
    towards the box edge). One fitted model serves every factor. If none passes, the local LQR itself (a higher
    gain that does not pass either is no better start). ``check`` None or without paths: :data:`K0_CHECK`.
    Returns ``(law, record)``: the factor kept and every factor's score."""
    check = K0_CHECK if check is None or check.paths == 0 else check
    options = LocalLQROptions() if options is None else options
    model = _local_model(system, design, options, 0.0)
    Q, origin_fixed, dt = state_cost_matrix(system), noise_vanishes_at_origin(system), float(design.filled().dt)
    scores: dict[float, dict[str, float]] = {}
    laws: dict[float, LinearFeedback] = {}
    kept, passed = GAIN_LADDER[0], False
    for factor in GAIN_LADDER:
        law = design_local_lqr(model, factor * Q, system.r, method=options.method,
                               discount=discount_of(system)).controller
        laws[factor], scores[factor] = law, checked_closed_loop(system, law, check, dt, design.seed)
        if check_passed(scores[factor], check, origin_fixed):
            kept, passed = factor, True
            break
    return laws[kept], {"q_factor": kept, "passed": passed,
                        "tried": [{"q_factor": f, **s} for f, s in scores.items()]}


#: the region left to the local LQR is linear to this relative accuracy (see :func:`linear_region`)
LINEAR_TOLERANCE = 0.015
#: candidate half-widths of that region, in centre spacings (the first is the spacing rule of ``program.delta``)
REGION_LADDER = (0.8, 1.2, 1.6, 2.0, 2.5)


def _nonlinearity(system: Any, design: DataDesign, radius: float, n_states: int, n_realizations: int) -> float:
    """Relative RMS of the part of the drift on ``[-radius, radius]^n`` that a cubic polynomial explains beyond a
    linear one, from u = 0 one-step data (the drift of each state is the mean of its R successors; the noise of
    those means, estimated from their spread, is subtracted so that noise does not read as curvature)."""
    n = int(system.n)
    sampler = OneStepSampler(system, design.dt, n_states, n_realizations, states="sobol", seed=design.seed + 2,
                             box=[[-radius, radius]] * n, max_chunk_elements=n_states * n_realizations * n)
    xs, drifts, noise_var = [], [], []
    for ch in sampler.chunks(inputs="zero", common_noise=False):
        steps = (ch.y - ch.x.unsqueeze(1)) / design.dt  # (B, R, n)
        xs.append(ch.x)
        drifts.append(steps.mean(dim=1))
        noise_var.append(steps.var(dim=1).sum(dim=1) / steps.shape[1])  # variance of each state's mean drift
    x, d = torch.cat(xs).to(torch.float64), torch.cat(drifts).to(torch.float64)
    cubic = Monomials(n, degree=(1, 3))(x)
    lin = x
    fit_lin = lin @ torch.linalg.lstsq(lin, d, driver="gelsd").solution
    fit_cub = cubic @ torch.linalg.lstsq(cubic, d, driver="gelsd").solution
    extra = cubic.shape[1] - n  # regressors beyond the linear ones: each soaks up noise of one mean per column
    excess = float((fit_cub - fit_lin).pow(2).sum()) - extra * float(torch.cat(noise_var).mean())
    return max(excess, 0.0) ** 0.5 / max(float(fit_lin.pow(2).sum()) ** 0.5, 1e-300)


def linear_region(system: Any, design: DataDesign, spacing: float, *, n_states: int = 2000,
                  n_realizations: int = 200) -> float:
    """The half-width left to the local LQR (``program.delta`` when left to the rule): the largest ``f * spacing``,
    ``f`` in :data:`REGION_LADDER`, whose box around the origin has a drift linear to :data:`LINEAR_TOLERANCE`
    (:func:`_nonlinearity`, from the system's one-step data only); the smallest when none is. Why: a larger
    region lets the local law act where it is accurate; beyond it the P-F law is needed."""
    design = design.filled()
    best = REGION_LADDER[0] * float(spacing)
    for f in REGION_LADDER[1:]:
        if _nonlinearity(system, design, f * float(spacing), n_states, n_realizations) > LINEAR_TOLERANCE:
            break
        best = f * float(spacing)
    return best


def origin_is_the_target(system: Any) -> bool:
    """Whether the P-F recipe's structure at the origin applies: ``B_delta`` (where the paths end, the density's
    singularity) and the local LQR blended in there. Not for a discounted cost with noise that does not vanish at the
    origin: the discounted occupation density is finite there (``gamma rho`` is the program's sink) and the optimum
    need not hold the state at 0 (the discounted double well lets it sit near the wells; benchmarks/RECIPES.md)."""
    return discount_of(system) <= 0 or noise_vanishes_at_origin(system)


def resolve_program(program: ProgramOptions | None, basis: Any, system: Any = None,
                    design: DataDesign | None = None) -> ProgramOptions:
    """``program`` with ``delta`` fixed: as given; 0 where :func:`origin_is_the_target` is false; else, for a basis
    with centres, :func:`linear_region` from the simulator ``system``'s data, or the spacing rule
    ``DELTA_PER_SPACING * spacing`` (its smallest value) when there is no simulator (``system`` None, e.g. logged
    data)."""
    program = ProgramOptions() if program is None else program
    spacing = centre_spacing(basis)
    if program.delta is None and system is not None and not origin_is_the_target(system):
        return replace(program, delta=0.0)
    if program.delta is not None or spacing is None or system is None:
        return program.with_basis_spacing(spacing)
    return replace(program, delta=linear_region(system, DataDesign() if design is None else design, spacing))


def pf_controller(generators: Any, basis: nn.Module, system: Any, local: LocalLQR,
                  program: ProgramOptions | None = None, solver: SolverOptions | None = None,
                  blend: LocalLQROptions | None = None, *, h0: Any = None, forbidden: Any = None,
                  forbidden_tol: float = 0.0, coverage: nn.Module | None = None,
                  blended: bool | None = None) -> PFResult:
    """Solve the P-F program (:class:`DensityOCP`) on ``generators`` and make its law (:func:`pf_law`).
    ``h0``, ``forbidden``, ``forbidden_tol``: the program's source and state constraint (:class:`DensityOCP`).
    Raises what :meth:`DensityOCP.solve` raises (infeasible, solver failure)."""
    ocp = DensityOCP(generators, basis, system, program, solver, h0=h0, forbidden=forbidden,
                     forbidden_tol=forbidden_tol)
    sol = ocp.solve()
    law = pf_law(sol, ocp, system, local, blend, coverage=coverage, blended=blended)
    return PFResult(controller=law, solution=sol, ocp=ocp, local=local)


def blends_by_default(system: Any, blend: LocalLQROptions) -> bool:
    """Whether :func:`pf_law` blends the local LQR in when not told: where :func:`origin_is_the_target` (or with
    no system), or where ``blend.blend_radius`` is given."""
    return blend.blend_radius is not None or system is None or origin_is_the_target(system)


def pf_law(solution: DensityOCPSolution, ocp: DensityOCP, system: Any, local: LocalLQR,
           blend: LocalLQROptions | None = None, *, coverage: nn.Module | None = None,
           blended: bool | None = None) -> nn.Module:
    """The law of a solved P-F program: blended with ``local``'s on the region ``{x'Px < c^2}`` (``P``: the local
    value matrix, ``c = blend.blend_level(P, delta, fit radius)``: by default the smallest such region that
    contains ``|x| <= 2 delta``) with scale ``blend.blend_scale`` when ``blended`` (default: where
    :func:`origin_is_the_target` or ``blend.blend_radius`` is given), else the program's law alone. Either law is
    handed over to the local one by ``coverage`` (:class:`CoveredController`; a log's weight), by default past the
    outermost bumps only (:meth:`BoxWeight.of_basis`: 1 on the centres' box): there the law is a ratio of Gaussian
    tails, which can take any value, and noise takes some paths there (benchmarks/RECIPES.md)."""
    blend = LocalLQROptions() if blend is None else blend
    if blended is None:
        blended = blends_by_default(system, blend)
    law: nn.Module = solution.controller
    if blended:
        delta = float(ocp.program.delta or 0.0)  # the program's delta as the program applied it
        level = blend.blend_level(local.P, delta, blend.fit_radius(system, delta))
        law = BlendedController(solution.controller, local.controller,
                                LocalDensity.from_radius(local.P, level, scale=blend.blend_scale))
    weight = coverage if coverage is not None else BoxWeight.of_basis(ocp.basis)
    if weight is not None:
        law = CoveredController(law, local.controller, weight)
    return law


def pf_generators(system: Any, basis: nn.Module, design: DataDesign, estimation: EstimationOptions,
                  box: Any = None) -> Any:
    """The generators of the P-F method: Galerkin generators of the model (``estimation.generators="model"``) or of
    the SDE fitted to the simulator (``"fitted"``, :func:`fitted_model`), or :func:`estimate_generators` on the
    design's data (``"data"``; ``box``: the sampling box before the margin)."""
    estimation = estimation.filled()
    if estimation.generators == "data":
        return estimate_generators(system, basis, design, estimation, kind="pf", box=box)
    model = fitted_model(system, design, basis, box) if estimation.generators == "fitted" else system
    return galerkin_generators(model, basis, mass_correction=bool(estimation.mass_correction))


def fitted_model(system: Any, design: DataDesign, basis: Any = None, box: Any = None,
                 options: SDEFitOptions | None = None) -> FittedSDE:
    """The control-affine SDE fitted (:func:`~sdeoc_torch.fitted_sde.fit_sde`) to transitions of the simulator
    ``system`` drawn on the design's box (:func:`~sdeoc_torch.sources.design_transitions`), with the system's cost;
    every drawn row enters the fit. Why: the fitted fields have a few dozen coefficients regressed on all the
    transitions, so their noise averages out where one-step generators of each basis function stay noisy (additive
    noise; benchmarks/DISCOUNT.md), but they assume fields close to cubic on the box."""
    data = design_transitions(system, design, basis, box)
    task = Task.from_system(system)
    mid, half = task.box.mean(dim=1), 0.5 * (task.box[:, 1] - task.box[:, 0])
    reach = float(((data.x - mid).abs() / half).max()) * (1.0 + 1e-9)
    opts = SDEFitOptions() if options is None else options
    return fit_sde(data, task, replace(opts, scale=max(reach, opts.scale)))


def pf_control(system: Any, basis: nn.Module, design: DataDesign | None = None,
               estimation: EstimationOptions | None = None, program: ProgramOptions | None = None,
               solver: SolverOptions | None = None, local: LocalLQROptions | None = None,
               box: Any = None) -> PFResult:
    """The whole P-F method from a simulator: generators (:func:`pf_generators`), local LQR
    (:func:`local_lqr_from_data`), program and blended law (:func:`pf_controller`)."""
    design = DataDesign() if design is None else design
    estimation = EstimationOptions() if estimation is None else estimation
    generators = pf_generators(system, basis, design, estimation, box)
    program = resolve_program(program, basis, system, design)
    delta = float(program.delta or 0.0)
    return pf_controller(generators, basis, system, local_lqr_from_data(system, design, local, delta), program,
                         solver, local)


def initial_policy(system: Any, k0: str | Tensor | Callable[[Tensor], Tensor] | None,
                   design: DataDesign | None = None, check: MonteCarloCheck | None = None) -> Any:
    """``k0`` for :meth:`KoopmanPolicyIteration.fit`: "zero" (None), "lqr" (the stochastic LQR of the
    linearisation, :meth:`ControlAffineSDE.stochastic_lqr`), "local_lqr" (the local LQR fitted from one-step data
    near the origin, :func:`local_lqr_from_data` with ``design``'s step, noise mode and seed: no model needed),
    "stabilising_lqr" (:func:`stabilising_local_lqr` with ``check``), "analytic" (the
    system's closed-form law), or a coefficient tensor / callable passed through."""
    if not isinstance(k0, str):
        return k0
    if k0 not in INITIAL_POLICIES:
        raise ValidationError(f"k0 must be one of {INITIAL_POLICIES}, a coefficient tensor or a callable, got {k0!r}")
    if k0 == "zero":
        return None
    if k0 == "lqr":
        return LinearFeedback(system.stochastic_lqr()[0])
    if k0 == "local_lqr":
        return local_lqr_from_data(system, DataDesign() if design is None else design).controller
    if k0 == "stabilising_lqr":
        return stabilising_local_lqr(system, DataDesign() if design is None else design, check)[0]
    return system.analytic_policy


def kpi_controller(system: Any, basis: Basis, design: DataDesign | None = None,
                   options: PolicyIterationOptions | None = None, discount: DiscountOptions | None = None,
                   check: MonteCarloCheck | None = None, k0: Any = "zero", *, policy_basis: Basis | None = None,
                   callback: Callable[[dict[str, Any]], None] | None = None) -> KPIResult:
    """Koopman policy iteration from ``k0`` (:func:`initial_policy`); returns the :class:`KPIResult`
    (``.policy()``, ``.value_function()``)."""
    kpi = KoopmanPolicyIteration(system, basis, design, options, discount, check, policy_basis=policy_basis)
    return kpi.fit(initial_policy(system, k0), callback=callback)


#: logged transitions needed in the fit box per unknown of the local model (drift row or noise regression)
_LOCAL_ROWS_PER_UNKNOWN = 10


def local_lqr_from_transitions(system: Any, data: Any, options: LocalLQROptions | None = None,
                               delta: float = 0.0) -> LocalLQR:
    """The local LQR of :func:`local_lqr_from_data`, fitted on a log instead of designed data.

    The transitions of ``data`` (``x`` ``(N, n)``, ``u`` ``(N, m)``, ``y`` ``(N, n)``, ``dt``:
    :class:`~sdeoc_torch.transitions.TransitionData`) whose state lies in the box ``[-radius, radius]^n`` around the
    origin (``radius = options.fit_radius(system, delta)``, the box :func:`local_lqr_from_data` samples) give the
    local model by least squares of ``(y - x) / dt`` on ``[x, u]`` and its noise operator from the residuals
    (:func:`~sdeoc_torch.control.fit_linear_dmd` with ``noise_from="residuals"``); the LQR is then designed exactly
    as there (``options.method``, ``Q = system.q_matrix`` or the identity, ``system.r``, the discount).
    ``system``: a ControlAffineSDE or a task with ``n``, ``r`` (``box`` when ``delta = 0`` and no
    ``options.radius``; optional ``q_matrix``, ``discount``): only the cost is read, never the dynamics.
    ``options.n_states`` and ``options.n_realizations`` do not apply (the log fixes the data).

    Raises ValidationError when fewer than ``10 max(n + m, n (n + 1) / 2 + 1)`` transitions
    lie in the box (the message gives how many were found and are needed), or when their inputs are a linear
    function of their states (a feedback without excitation cannot tell ``B`` from ``A``)."""
    options = LocalLQROptions() if options is None else options
    radius = options.fit_radius(system, delta)
    x, u, y = data.x, data.u, data.y
    n, m = int(x.shape[1]), int(u.shape[1])
    inside = (x.abs() <= radius).all(dim=1)
    found, need = int(inside.sum()), _LOCAL_ROWS_PER_UNKNOWN * max(n + m, n * (n + 1) // 2 + 1)
    if found < need:
        raise ValidationError(
            f"the local LQR fit found {found} logged transitions with |x_i| <= {radius:g} (its box around the "
            f"origin) and needs at least {need} ({_LOCAL_ROWS_PER_UNKNOWN} per unknown of the local model): give a "
            "larger local.radius, or log more data near the origin")
    xb, ub, yb = x[inside], u[inside], y[inside]
    sv = torch.linalg.svdvals(torch.cat([xb, ub], dim=1).to(torch.float64))
    if not float(sv[-1]) > 1e-8 * float(sv[0]):
        raise ValidationError(
            f"the inputs of the {found} logged transitions with |x_i| <= {radius:g} are (nearly) a linear function "
            "of their states (a feedback without excitation): the local model cannot tell B from A. Log with an "
            "excitation added to the inputs, or give a larger local.radius")
    model = fit_linear_dmd(xb, yb, ub, float(data.dt), estimate_noise=options.method == "stochastic",
                           noise_from="residuals")
    q_matrix = getattr(system, "q_matrix", None)
    Q = q_matrix if q_matrix is not None else torch.eye(n, dtype=torch.float64)
    return design_local_lqr(model, Q, system.r, method=options.method, discount=discount_of(system))
