"""Options as frozen dataclasses, shared by the library functions, the pipelines and the YAML configs.

One dataclass per concern, each checked once in ``__post_init__`` (so a bad value fails where it is written, with
its dotted name):

* :class:`DataDesign` -- how one-step data are generated (step, sizes, initial states, margin, noise, inputs, seed);
  shared by :func:`~sdeoc_torch.operators.estimate_generators`, the P-F and KPI pipelines and the learned basis.
* :class:`EstimationOptions` -- which estimator turns the data moments into generators;
  :class:`NSDMDOptions` -- how the NSDMD estimators solve their constrained least squares.
* :class:`ProgramOptions`, :class:`SolverOptions` -- the P-F density program and how it is solved.
* :class:`LocalLQROptions` -- the local LQR near the origin and the region where it is blended in.
* :class:`PolicyIterationOptions`, :class:`DiscountOptions`, :class:`MonteCarloCheck` -- Koopman policy iteration.
* :class:`BasisSelection` -- the default basis chosen among candidates by a closed-loop Monte Carlo (both methods).

In YAML each is a nested mapping under its pipeline argument, e.g. ``method.init_args.design.n_states``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import Tensor

from ._validation import check_int, check_positive
from .errors import ValidationError

__all__ = [
    "RECIPES",
    "DESIGN_SIZE",
    "DELTA_PER_SPACING",
    "COVERAGE_SHARE",
    "STATE_DESIGNS",
    "EXCITATIONS",
    "DataDesign",
    "EstimationOptions",
    "NSDMDOptions",
    "ProgramOptions",
    "SolverOptions",
    "LocalLQROptions",
    "PolicyIterationOptions",
    "DiscountOptions",
    "MonteCarloCheck",
    "BOX_SCALE_CANDIDATES",
    "GENERATOR_SOURCES",
    "FITTED_CANDIDATES",
    "DEGREE_CANDIDATES",
    "VALUE_SCALE_CANDIDATES",
    "BasisSelection",
    "excitation_modes",
]

#: initial-state designs of the one-step data (see :class:`~sdeoc_torch.data.OneStepSampler`)
STATE_DESIGNS = ("grid", "sobol", "uniform")
#: input designs of the one-step data: name -> description
EXCITATIONS = {
    "step": "u = 0 and u = a e_j per input (the paper: a = 1)",
    "symmetric": "u = +a e_j and u = -a e_j per input (no u = 0 mode)",
}


#: where :class:`EstimationOptions` takes its generators from: one-step data of the design, the model's own fields, or
#: the fields of an SDE fitted to the simulator's transitions
GENERATOR_SOURCES = ("data", "model", "fitted")

#: the named recipes: option class -> field -> value. A field left None takes its recipe's value ("plant" unless
#: ``recipe`` says otherwise); a value given explicitly always wins. "plant": what works on plant-like data (fresh
#: noise per input mode, a symmetric input design whose amplitude follows a rule (None here: see
#: :func:`sdeoc_torch.sources.resolve_design`), a data margin of 3 basis widths, gEDMD, mass correction). "paper":
#: the paper's design (common noise, u in {0, 1}, no margin, EDMD, no mass correction), for reproduction.
RECIPES: dict[str, dict[str, dict[str, Any]]] = {
    "plant": {"DataDesign": {"common_noise": False, "excitation": "symmetric", "amplitude": None, "margin": 3.0},
              "EstimationOptions": {"estimator": "gedmd", "mass_correction": True}},
    "paper": {"DataDesign": {"common_noise": True, "excitation": "step", "amplitude": 1.0, "margin": 0.0},
              "EstimationOptions": {"estimator": "edmd", "mass_correction": False}},
}
#: the default data size ``(N, R)`` of the P-F method and of :func:`~sdeoc_torch.operators.estimate_generators`
#: (gEDMD touches the basis at the N states only, so R successors are cheap)
DESIGN_SIZE = (20000, 1000)
#: the default radius of ``B_delta`` in units of the basis's centre spacing (median nearest-neighbour distance):
#: it removes the bump at the origin (or the ring nearest to it) and no other
DELTA_PER_SPACING = 0.8
#: the hand-over to the local LQR where data are thin (LocalLQROptions.coverage_share): a basis function counts as
#: covered when its data mass is at least this share of the median function's
COVERAGE_SHARE = 0.1


def _choice(value: Any, allowed: Sequence[str], name: str) -> str:
    if value not in allowed:
        raise ValidationError(f"{name} must be one of {tuple(allowed)}, got {value!r}")
    return str(value)


def _set(obj: Any, **values: Any) -> None:
    """Store checked values on a frozen dataclass (``__post_init__`` normalises types, e.g. list -> tuple)."""
    for k, v in values.items():
        object.__setattr__(obj, k, v)


def _filled(obj: Any) -> Any:
    """``obj`` with its fields left None set from its recipe (a field the recipe leaves to a rule stays None)."""
    table = RECIPES[obj.recipe][type(obj).__name__]
    unset = {k: v for k, v in table.items() if getattr(obj, k) is None and v is not None}
    return replace(obj, **unset) if unset else obj


def _with_recipe(obj: Any, recipe: str | None) -> Any:
    """``obj`` under ``recipe`` (its fields left None will take that recipe's values; None: unchanged)."""
    return obj if recipe is None or recipe == obj.recipe else replace(obj, recipe=recipe)


def excitation_modes(m: int, excitation: str = "step", amplitude: float = 1.0) -> dict[str, Any]:
    """The input modes of the one-step data, ``key -> input spec`` for :meth:`OneStepSampler.chunk`, in the order
    :func:`~sdeoc_torch.operators.unit_step_moments` expects.

    "step": ``{"zero": "zero", "step0": ("step", 0, a), ...}``; "symmetric": ``{"plus0": ("step", 0, a),
    "minus0": ("step", 0, -a), ...}``.

    Why an amplitude: with independent noise per input mode (a real plant) the control generator is a difference
    of two noisy estimates divided by ``a``; its noise falls like ``1/a``. For gEDMD on a control-affine system the
    drift moments are exactly linear in u, so any ``a`` is unbiased; for EDMD (one step of the flow) the one-sided
    difference has an ``O(a dt)`` bias and the symmetric one ``O((a dt)^2)``. The symmetric design uses all its
    data for both ``M0`` (the mean) and ``Mg`` (the difference): for the same number of pairs, half the noise
    variance of ``M0`` and a quarter of that of ``Mg`` compared with "step".
    """
    m = check_int(m, "m")
    a = check_positive(amplitude, "amplitude")
    _choice(excitation, tuple(EXCITATIONS), "excitation")
    if excitation == "step":
        return {"zero": "zero", **{f"step{j}": ("step", j, a) for j in range(m)}}
    out: dict[str, Any] = {}
    for j in range(m):
        out[f"plus{j}"] = ("step", j, a)
        out[f"minus{j}"] = ("step", j, -a)
    return out


@dataclass(frozen=True)
class DataDesign:
    """How one-step Euler-Maruyama data are generated from a simulator.

    Attributes:
        dt: sampling step [s].
        n_states: N initial states (for ``states="grid"`` rounded to ``q^n``); None: the method's default
            (:meth:`sized`; :data:`DESIGN_SIZE` outside a method).
        n_realizations: R successors per state; None as for ``n_states``.
        states: initial-state design over the sampling box: "grid" (product midpoint grid), "sobol" (scrambled,
            seeded) or "uniform" (i.i.d.).
        margin: the sampling box is the basis box widened by this many (largest) basis widths on every side.
            The fitted Galerkin projection is w.r.t. the sampled measure: with 0 the outermost bumps have about
            half their mass where no data are. Recipe (None): "plant" 3 (0 for a basis without widths), "paper" 0.
        common_noise: the same noise for every input mode (a simulator can; a plant cannot). Recipe (None):
            "plant" False, "paper" True.
        excitation: the input design, a key of :data:`EXCITATIONS` ("step": u = 0 and u = a e_j; "symmetric":
            u = +-a e_j). Recipe (None): "plant" "symmetric", "paper" "step".
        amplitude: the input amplitude ``a`` (with fresh noise the control generator's noise falls like 1/a).
            Recipe (None): "paper" 1; "plant" the rule of :func:`sdeoc_torch.sources.resolve_design` (the input
            moves the state a quarter of the basis spacing per step), applied once the system and basis are known.
        seed: seed of all the data (a derived seed is used for the local-LQR data).
        max_chunk_elements: memory bound of a data chunk (entries of its successor tensor).
        recipe: the :data:`RECIPES` entry that fills the fields left None ("plant" or "paper").
    """

    dt: float = 0.01
    n_states: int | None = None
    n_realizations: int | None = None
    states: str = "grid"
    margin: float | None = None
    common_noise: bool | None = None
    excitation: str | None = None
    amplitude: float | None = None
    seed: int = 0
    max_chunk_elements: int = 2**22
    recipe: str = "plant"

    def __post_init__(self) -> None:
        # fields left None stay None (the recipe's, resolved by filled() / sources.resolve_design where used): a
        # config round trip then keeps "not given" apart from "given", and a later recipe still applies
        _set(self, dt=check_positive(self.dt, "design.dt"),
             n_states=None if self.n_states is None else check_int(self.n_states, "design.n_states"),
             n_realizations=None if self.n_realizations is None
             else check_int(self.n_realizations, "design.n_realizations"),
             states=_choice(self.states, STATE_DESIGNS, "design.states"),
             margin=None if self.margin is None else check_positive(self.margin, "design.margin", allow_zero=True),
             common_noise=None if self.common_noise is None else bool(self.common_noise),
             excitation=None if self.excitation is None else _choice(self.excitation, tuple(EXCITATIONS),
                                                                      "design.excitation"),
             amplitude=None if self.amplitude is None else check_positive(self.amplitude, "design.amplitude"),
             seed=check_int(self.seed, "design.seed", minimum=0),
             max_chunk_elements=check_int(self.max_chunk_elements, "design.max_chunk_elements"),
             recipe=_choice(self.recipe, tuple(RECIPES), "design.recipe"))

    def with_recipe(self, recipe: str | None) -> DataDesign:
        """This design under ``recipe`` (the fields left None take its values; None: unchanged)."""
        return _with_recipe(self, recipe)

    def filled(self) -> DataDesign:
        """This design with the fields left None set from its recipe and :data:`DESIGN_SIZE` (the "plant"
        amplitude stays None: it needs the system and basis, :func:`sdeoc_torch.sources.resolve_design`)."""
        return _filled(self.sized(*DESIGN_SIZE))

    def sized(self, n_states: int, n_realizations: int) -> DataDesign:
        """This design with the sizes left None set to these (a method's default data size)."""
        if self.n_states is not None and self.n_realizations is not None:
            return self
        return replace(self, n_states=n_states if self.n_states is None else self.n_states,
                       n_realizations=n_realizations if self.n_realizations is None else self.n_realizations)

    def modes(self, m: int) -> dict[str, Any]:
        """The input modes of this design (:func:`excitation_modes`); the amplitude must be known (see
        :func:`sdeoc_torch.sources.resolve_design` for the "plant" rule)."""
        if self.excitation is None or self.amplitude is None:
            raise ValidationError("design.amplitude is None (the plant recipe's rule): resolve the design for a "
                                  "system and basis first (sdeoc_torch.sources.resolve_design), or set "
                                  "design.amplitude")
        return excitation_modes(m, self.excitation, self.amplitude)

    def resolved(self) -> bool:
        """Whether every field is set (no recipe value or rule left to apply)."""
        return None not in (self.n_states, self.n_realizations, self.margin, self.common_noise, self.excitation,
                            self.amplitude)


@dataclass(frozen=True)
class NSDMDOptions:
    """How :func:`~sdeoc_torch.operators.nsdmd` solves its simplex-constrained least squares.

    Attributes:
        rtol, atol: the certified stop ``gap <= rtol * objective + atol`` (``gap``: the Frank-Wolfe duality gap,
            an upper bound on ``objective - min``).
        solver: "ipm" (default): a primal-dual interior point on a working set of entries
            (:mod:`~sdeoc_torch.operators.interior_point`), then ADMM for whatever it leaves uncertified; "fista":
            accelerated projected gradient with the active-set polish (the solver before the interior point).
        max_iter: budget of first-order iterations (ADMM or FISTA); when it runs out a ConvergenceWarning gives the
            gap reached.
        check_every: first-order iterations between two certificate checks (and callback reports).
        warmup: "ipm" with the "edmd" weighting: ADMM iterations (stopping early once certified) whose iterate
            starts the interior point's working set; the dense system of that weighting costs the cube of the
            working set, so it pays to start from a good one (0: start from the initial point).
        polish: the exact phase: for "ipm" the interior point (False: ADMM alone), for "fista" an active-set solve
            before FISTA ("paper") and a KKT solve on every support that stops changing between two checks (kept
            only when no worse).
        max_free: the dense ("edmd") interior-point rounds and the "fista" KKT solve are skipped beyond this many
            free entries (their cost grows like the cube of that count).
    """

    rtol: float = 1e-9
    atol: float = 0.0
    max_iter: int = 20000
    check_every: int = 10
    polish: bool = True
    max_free: int = 4000
    solver: str = "ipm"
    warmup: int = 500

    def __post_init__(self) -> None:
        _set(self, rtol=check_positive(self.rtol, "nsdmd.rtol", allow_zero=True),
             atol=check_positive(self.atol, "nsdmd.atol", allow_zero=True),
             max_iter=check_int(self.max_iter, "nsdmd.max_iter"),
             check_every=check_int(self.check_every, "nsdmd.check_every"),
             polish=bool(self.polish), max_free=check_int(self.max_free, "nsdmd.max_free", minimum=0),
             solver=_choice(self.solver, ("ipm", "fista"), "nsdmd.solver"),
             warmup=check_int(self.warmup, "nsdmd.warmup", minimum=0))


@dataclass(frozen=True)
class EstimationOptions:
    """How generators are obtained.

    Attributes:
        generators: "data" (estimated from one-step data), "model" (Galerkin generators of the known model:
            separates estimation error from formulation error) or "fitted" (P-F: Galerkin generators of a
            control-affine SDE fitted to transitions drawn from the simulator, :func:`~sdeoc_torch.methods.
            fitted_model`).
        estimator: a key of :data:`sdeoc_torch.operators.ESTIMATORS`.
        reg: Tikhonov term added to the Gram matrix.
        mass_correction: make P-F generators mass conserving (a reflecting basis box): without it, leaving the
            box is a free exit for the control program. Recipe (None): "plant" True, "paper" False.
        nsdmd: the solver options of the NSDMD estimators (:class:`NSDMDOptions`; the others ignore it).
        recipe: the :data:`RECIPES` entry that fills the fields left None (``estimator``: "plant" "gedmd",
            "paper" "edmd").
    """

    generators: str = "data"
    estimator: str | None = None
    reg: float = 0.0
    mass_correction: bool | None = None
    nsdmd: NSDMDOptions = field(default_factory=NSDMDOptions)
    recipe: str = "plant"

    def with_recipe(self, recipe: str | None) -> EstimationOptions:
        """These options under ``recipe`` (the fields left None take its values; None: unchanged)."""
        return _with_recipe(self, recipe)

    def filled(self, kind: str = "pf") -> EstimationOptions:
        """These options with the fields left None set from their recipe; for Koopman generators (``kind``
        "koopman") a mass correction left to the recipe is off (it is a property of P-F generators)."""
        if kind != "pf" and self.mass_correction is None:
            return _filled(replace(self, mass_correction=False))
        return _filled(self)

    def __post_init__(self) -> None:
        _set(self, generators=_choice(self.generators, GENERATOR_SOURCES, "estimation.generators"),
             reg=check_positive(self.reg, "estimation.reg", allow_zero=True),
             mass_correction=None if self.mass_correction is None else bool(self.mass_correction),
             recipe=_choice(self.recipe, tuple(RECIPES), "estimation.recipe"))
        if self.estimator is not None and not isinstance(self.estimator, str):
            raise ValidationError(f"estimation.estimator must be a string, got {self.estimator!r}")
        if not isinstance(self.nsdmd, NSDMDOptions):
            raise ValidationError(f"estimation.nsdmd must be an NSDMDOptions (e.g. NSDMDOptions(max_iter=2000)), "
                                  f"got {type(self.nsdmd).__name__}")


@dataclass(frozen=True)
class ProgramOptions:
    """The P-F density program (:class:`~sdeoc_torch.control.DensityOCP`).

    Attributes:
        delta: radius of ``B_delta``: bumps with ``|c_k - delta_center| <= delta`` are removed (0 = none); the
            paper's correction 7 (docs/THEORY.md): an exactly mass-conserving generator makes the equality
            infeasible otherwise. None (default): :data:`DELTA_PER_SPACING` times the basis's centre spacing
            (:meth:`with_basis_spacing`).
        delta_center: the equilibrium (default the origin).
        constraint: "equality" or "inequality" (``-(M0 v + Mg W) >= m``).
        control_cost: "perspective" (default), "kappa" (the paper's relaxation, repaired) or "none" (feasibility).
        perspective_backend: "auto", "quad_over_lin" or "soc".
        positivity: "coefficients" (v >= 0) or "collocation" (``Psi(x_c)'v >= 0``).
        input_bound: None, a float M (all channels) or one per channel: ``|u_j| <= M_j``.
        input_bound_mode: "coefficients" (``|w_jk| <= M_j v_k``: holds everywhere) or "collocation".
        collocation: points per dimension of the collocation grid (an int or one per dimension); default
            ``c K^(1/n)`` per dimension, c = 3 in 1-D and 2 otherwise (capped; ``COLLOCATION_PER_SPACING``), on
            ``collocation_box``. In Python also an explicit ``(C, n)`` Tensor of points (equal weights on their
            hull; kept as given, checked by the program).
        collocation_box: ``(n, 2)`` box of the collocation grid (default the centres' hull widened by one width).
        effort: weight of ``|W|_1`` when ``control_cost="none"``.
        h0_scale: the source is ``h0 = h0_scale * Psi'1`` on the kept centres (an explicit ``h0`` replaces it;
            giving both with ``h0_scale != 1`` is refused).
    """

    delta: float | None = None
    delta_center: tuple[float, ...] | None = None
    constraint: str = "equality"
    control_cost: str = "perspective"
    perspective_backend: str = "auto"
    positivity: str = "coefficients"
    input_bound: float | tuple[float, ...] | None = None
    input_bound_mode: str = "coefficients"
    collocation: int | tuple[int, ...] | Tensor | None = None
    collocation_box: tuple[tuple[float, float], ...] | None = None
    effort: float = 1e-6
    h0_scale: float = 1.0

    def __post_init__(self) -> None:
        for name, allowed in (("constraint", ("equality", "inequality")),
                              ("control_cost", ("perspective", "kappa", "none")),
                              ("perspective_backend", ("auto", "quad_over_lin", "soc")),
                              ("positivity", ("coefficients", "collocation")),
                              ("input_bound_mode", ("coefficients", "collocation"))):
            _choice(getattr(self, name), allowed, f"program.{name}")
        if self.control_cost == "kappa" and self.positivity != "coefficients":
            raise ValidationError("control_cost='kappa' needs positivity='coefficients' (rho <= s 1'v needs v >= 0)")
        if (self.input_bound is not None and self.input_bound_mode == "coefficients"
                and self.positivity != "coefficients"):
            raise ValidationError("input_bound_mode='coefficients' needs positivity='coefficients'")
        col = self.collocation
        if col is not None and not isinstance(col, Tensor):  # explicit points are checked against the basis later
            col = (check_int(col, "program.collocation", minimum=2) if isinstance(col, int)
                   else tuple(check_int(k, "program.collocation", minimum=2) for k in col))
        _set(self, delta=None if self.delta is None else check_positive(self.delta, "program.delta", allow_zero=True),
             collocation=col,
             delta_center=None if self.delta_center is None else tuple(float(v) for v in self.delta_center),
             input_bound=self.input_bound if not isinstance(self.input_bound, Sequence)
             else tuple(float(v) for v in self.input_bound),
             collocation_box=None if self.collocation_box is None
             else tuple((float(lo), float(hi)) for lo, hi in self.collocation_box),
             effort=check_positive(self.effort, "program.effort"),
             h0_scale=check_positive(self.h0_scale, "program.h0_scale"))

    def with_basis_spacing(self, spacing: float | None) -> ProgramOptions:
        """These options with ``delta`` fixed: unchanged when given, else ``DELTA_PER_SPACING * spacing``
        (``spacing``: the basis's centre spacing, :func:`sdeoc_torch.bases.centre_spacing`; None for a basis
        without centres, which then needs an explicit ``delta``)."""
        if self.delta is not None:
            return self
        if spacing is None:
            raise ValidationError("program.delta has no default for a basis without centres: set program.delta")
        return replace(self, delta=DELTA_PER_SPACING * float(spacing))


@dataclass(frozen=True)
class SolverOptions:
    """How the P-F program is solved.

    Attributes:
        name: primary cvxpy solver. fallbacks: tried in order when it errors or is inaccurate.
        options: ``{solver: {keyword: value}}`` passed to ``cvxpy.Problem.solve``.
        residual_tol: accepted relative constraint residual of the returned point.
        drop_tol: entries of the collocation matrix below it are zeroed: the solver's factorisations carry the
            matrix, and far from its centre a Gaussian bump adds nothing the program can see
            (benchmarks/RECIPES.md, "P-F's program time with two inputs").
    """

    name: str = "CLARABEL"
    fallbacks: tuple[str, ...] = ("SCS",)
    options: dict[str, dict[str, Any]] = field(default_factory=dict)
    residual_tol: float = 1e-4
    drop_tol: float = 1e-6

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValidationError(f"solver.name must be a cvxpy solver name, got {self.name!r}")
        _set(self, fallbacks=tuple(self.fallbacks), options=dict(self.options),
             residual_tol=check_positive(self.residual_tol, "solver.residual_tol"),
             drop_tol=check_positive(self.drop_tol, "solver.drop_tol", allow_zero=True))


@dataclass(frozen=True)
class LocalLQROptions:
    """The local LQR near the origin (fitted from data) and where it is blended in.

    Attributes:
        radius: half-width of the box around the origin where the local linear model is fitted; None (default):
            the program's ``delta`` (the region the P-F program leaves to the local law), or a tenth of the smallest
            half-width of the box when ``delta = 0``.
        n_states, n_realizations: its one-step data (the step and noise mode are the :class:`DataDesign`'s).
        method: "stochastic" (generalised Riccati with the estimated noise), "continuous" or "discrete".
        blend_radius: support of the local density ``{x'Px < blend_radius^2}`` (P: the local value matrix); None
            (default): the smallest such level set that contains the ball ``|x| <= 2 delta``, i.e.
            ``2 delta sqrt(lambda_max(P))`` (with the fit radius for ``delta`` when ``delta = 0``).
        blend_scale: its scale against the global density (default large: the local law rules its region up to a
            thin boundary layer, where it hands over to the global one).
        coverage_share: where the estimation data do not reach, the law is handed over to the local LQR
            (:class:`~sdeoc_torch.control.coverage.CoveredController`): a basis function counts as covered when its
            data mass is at least this share of the median function's; 0: the hand-over only past the outermost
            bumps (:class:`~sdeoc_torch.control.coverage.BoxWeight`), as for designed data. None (default):
            :data:`COVERAGE_SHARE` for a log, 0 for designed data (their states cover the basis box and a margin
            beyond it by construction).
    """

    radius: float | None = None
    n_states: int = 400
    n_realizations: int = 200
    method: str = "stochastic"
    blend_radius: float | None = None
    blend_scale: float = 1e6
    coverage_share: float | None = None

    def __post_init__(self) -> None:
        _set(self, radius=None if self.radius is None else check_positive(self.radius, "local.radius"),
             n_states=check_int(self.n_states, "local.n_states"),
             n_realizations=check_int(self.n_realizations, "local.n_realizations"),
             method=_choice(self.method, ("stochastic", "continuous", "discrete"), "local.method"),
             blend_radius=None if self.blend_radius is None
             else check_positive(self.blend_radius, "local.blend_radius"),
             blend_scale=check_positive(self.blend_scale, "local.blend_scale"),
             coverage_share=None if self.coverage_share is None
             else check_positive(self.coverage_share, "local.coverage_share", allow_zero=True))

    def coverage_for(self, logged: bool) -> float:
        """The coverage share in use: ``coverage_share``, or the rule of its docstring (0: no hand-over)."""
        if self.coverage_share is not None:
            return self.coverage_share
        return COVERAGE_SHARE if logged else 0.0

    def fit_radius(self, system: Any, delta: float) -> float:
        """The half-width of the fit box: ``radius``, or the rule of its docstring."""
        if self.radius is not None:
            return self.radius
        if delta > 0:
            return float(delta)
        box = system.box
        return 0.1 * float((0.5 * (box[:, 1] - box[:, 0])).min())

    def blend_level(self, value_matrix: Any, delta: float, fit_radius: float) -> float:
        """The blend region's level ``c`` of ``{x'Px < c^2}``: ``blend_radius``, or the rule of its docstring."""
        if self.blend_radius is not None:
            return self.blend_radius
        ball = 2.0 * (delta if delta > 0 else fit_radius)
        P = torch.as_tensor(value_matrix, dtype=torch.float64)
        return ball * float(torch.linalg.eigvalsh(0.5 * (P + P.T)).max()) ** 0.5


@dataclass(frozen=True)
class PolicyIterationOptions:
    """Koopman policy iteration (:class:`~sdeoc_torch.control.KoopmanPolicyIteration`).

    Attributes:
        closed_loop: "data" (fresh one-step data under each policy), "projected" (``L0 + sum_j Pi(k_j) Lg_j``) or
            "pointwise" (generator-EDMD moments with the policy multiplied in at each sample state, from the
            design's data only: :mod:`sdeoc_torch.control.kpi_pointwise`).
        evaluation: "lstsq", "solve" or "series" (the paper's truncated series).
        series_terms: terms of the series (default ``15 n``).
        max_iter: iteration budget (default 200: room for the discount continuation to finish from a
            non-stabilising ``k0``; a run that converges stops early). tol: convergence test on
            ``|W_i - W_{i-1}| / max(1, |W_i|)``.
        reg: Tikhonov term added to Gram matrices (EDMD and projections).
        q_tol: relative residual above which ``q`` counts as not representable in the basis.
        zero_gradient: also enforce ``grad V(0) = 0``.
        strict: without a discount, raise on a non-stabilising policy (False: evaluate it anyway, for studies).
    """

    closed_loop: str = "data"
    evaluation: str = "lstsq"
    series_terms: int | None = None
    max_iter: int = 200
    tol: float = 1e-4
    reg: float = 0.0
    q_tol: float = 1e-6
    zero_gradient: bool = True
    strict: bool = True

    def __post_init__(self) -> None:
        _set(self, closed_loop=_choice(self.closed_loop, ("data", "projected", "pointwise"),
                                               "policy_iteration.closed_loop"),
             evaluation=_choice(self.evaluation, ("lstsq", "solve", "series"), "policy_iteration.evaluation"),
             series_terms=None if self.series_terms is None
             else check_int(self.series_terms, "policy_iteration.series_terms", minimum=0),
             max_iter=check_int(self.max_iter, "policy_iteration.max_iter"),
             tol=check_positive(self.tol, "policy_iteration.tol"),
             reg=check_positive(self.reg, "policy_iteration.reg", allow_zero=True),
             q_tol=check_positive(self.q_tol, "policy_iteration.q_tol"),
             zero_gradient=bool(self.zero_gradient), strict=bool(self.strict))


@dataclass(frozen=True)
class DiscountOptions:
    """The discount continuation of policy iteration: evaluate with ``(Lc - lambda I) W = -b``, lambda -> 0.

    Attributes:
        mode: "auto" (discount only while the policy is not stabilising), "continuation" (always start
            discounted), "fixed" (``lambda0 decay^i`` whatever the spectrum, which then tests nothing: check the
            law on paths) or "none" (plain policy iteration).
        lambda0: first discount (default ``max(2 s0, s0 + margin)`` for a non-stabilising ``k0`` with spectral
            abscissa ``s0``; 3.0 for "continuation").
        decay: factor per iteration (0 < decay < 1). margin: ``lambda >= s + margin`` while ``s >= 0``.
        floor: a discount below it is set to 0.
    """

    mode: str = "auto"
    lambda0: float | None = None
    decay: float = 0.6
    margin: float = 0.25
    floor: float = 1e-3

    def __post_init__(self) -> None:
        decay = check_positive(self.decay, "discount.decay")
        if decay >= 1.0:
            raise ValidationError(f"discount.decay must be in (0, 1), got {self.decay!r}")
        _set(self, mode=_choice(self.mode, ("auto", "continuation", "fixed", "none"), "discount.mode"), decay=decay,
             lambda0=None if self.lambda0 is None else check_positive(self.lambda0, "discount.lambda0",
                                                                      allow_zero=True),
             margin=check_positive(self.margin, "discount.margin"),
             floor=check_positive(self.floor, "discount.floor", allow_zero=True))


@dataclass(frozen=True)
class MonteCarloCheck:
    """A closed-loop Monte Carlo check of the returned policy on the true SDE (``paths = 0``: off).

    Attributes:
        paths: paths from ``x0 ~ U(box)``. T: horizon [s]. dt: Euler-Maruyama step (default the data step).
        max_diverged: a DivergenceError is raised when a larger share of the paths diverges.
        min_near_origin: with noise that vanishes at the origin, a DivergenceError is raised when a smaller share
            of the paths ends within 5% of the box's largest side of the origin (0: off; a law that holds paths
            away from the origin without letting them diverge passes ``max_diverged``).
    """

    paths: int = 0
    T: float = 20.0
    dt: float | None = None
    max_diverged: float = 0.01
    min_near_origin: float = 0.0

    def __post_init__(self) -> None:
        _set(self, paths=check_int(self.paths, "check.paths", minimum=0), T=check_positive(self.T, "check.T"),
             dt=None if self.dt is None else check_positive(self.dt, "check.dt"),
             max_diverged=check_positive(self.max_diverged, "check.max_diverged", allow_zero=True),
             min_near_origin=check_positive(self.min_near_origin, "check.min_near_origin", allow_zero=True))
        if self.min_near_origin > 1.0:
            raise ValidationError(f"check.min_near_origin is a share in [0, 1], got {self.min_near_origin!r}")


#: box scales (about D) of the P-F default grid tried by :class:`BasisSelection` in 1-D and 2-D: the library's
#: 1.8 (room for the paths that leave D and for the edge of a reflecting basis box) and D itself (all functions
#: where the judged paths start). Neither wins everywhere (benchmarks/RECIPES.md, "Basis selection by the closed
#: loop").
BOX_SCALE_CANDIDATES = (1.8, 1.0)
#: generator sources tried by :class:`BasisSelection` next to the designed data's gEDMD in 1-D and 2-D: the Galerkin
#: generators of an SDE fitted to the simulator's transitions. Neither wins everywhere: the fitted fields average
#: the noise out (additive noise) but assume fields close to cubic (benchmarks/RECIPES.md)
FITTED_CANDIDATES = ("fitted",)
#: monomial degrees of KPI's default dictionary tried by :class:`BasisSelection` in 1-D and 2-D: 0..2 (a quadratic
#: cost, the linear laws) and 0..4 (more of a law far from linear; on some systems its moments break the iteration)
DEGREE_CANDIDATES = ((0, 2), (0, 4))
#: box scales (about D) of KPI's default dictionary (its RBF grid and the policy iteration's states) tried by
#: :class:`BasisSelection` in 1-D and 2-D after the degrees: D itself and 1.8 x D. The value on a box has no
#: boundary condition, so it is least determined at the box's edge, where judged paths start; the larger box moves
#: that edge away, at the price of coarser RBFs on D (benchmarks/RECIPES.md, "KPI's value box")
VALUE_SCALE_CANDIDATES = (1.0, 1.8)


@dataclass(frozen=True)
class BasisSelection:
    """The default basis chosen among candidates by the closed loop on the simulator (P-F: the grid's box; KPI:
    the monomial degrees of its dictionary).

    Each candidate is the whole method on its basis (P-F: data, generators, local LQR, program; KPI:
    identification, policy iteration and KPI's own check); the closed loop of each law is simulated from the same
    states and noise (``check``: paths from ``x0 ~ U(D)``, horizon, step) and the law with the fewest diverged
    paths, then the lowest mean cost, is kept. A KPI candidate that fails (a DivergenceError) is left out; when all
    fail the first one's error is raised. Every candidate is reported (``metrics["basis_selection"]``).

    Attributes:
        scales: P-F: the box scales of the grid tried. None (default): :data:`BOX_SCALE_CANDIDATES` when the
            config names no basis, the data come from a simulator and n <= 2; otherwise no selection (nor with one
            scale or none).
        degrees: KPI: ``(lo, hi)`` monomial degrees of :class:`~sdeoc_torch.kpi_basis.KPIDictionary` tried. None
            (default): :data:`DEGREE_CANDIDATES` under the same conditions.
        blend: P-F: where the origin is not the target (a discounted cost under noise that does not vanish at 0,
            :func:`~sdeoc_torch.methods.origin_is_the_target`), the kept candidate's law blended with its local LQR
            (``local.blend_level``'s rule) is one more candidate, scored without a new program; never when
            ``local.blend_radius`` is given (the law is then blended already). None (default): under the
            conditions of ``scales``.
        value_scales: KPI: the box scales of the dictionary (``KPIDictionary.scale``) tried after the degrees, the
            first with every degree, each other one more candidate with the degree kept. None (default):
            :data:`VALUE_SCALE_CANDIDATES` under the same conditions.
        check: the closed-loop Monte Carlo (its ``max_diverged`` and ``min_near_origin`` are not used here).
        generators: P-F: the generator sources (:data:`GENERATOR_SOURCES`) tried after the box candidates, each one
            more candidate on the box kept among them (the estimation's own source is never repeated). None
            (default): :data:`FITTED_CANDIDATES` under the conditions of ``scales`` when the estimation's source is
            "data".
    """

    scales: tuple[float, ...] | None = None
    degrees: tuple[tuple[int, int], ...] | None = None
    check: MonteCarloCheck = MonteCarloCheck(paths=256)
    generators: tuple[str, ...] | None = None
    value_scales: tuple[float, ...] | None = None
    blend: bool | None = None

    def __post_init__(self) -> None:
        if self.scales is not None:
            _set(self, scales=tuple(check_positive(s, "selection.scales") for s in self.scales))
        if self.blend is not None and not isinstance(self.blend, bool):
            raise ValidationError(f"selection.blend must be true, false or left out, got {self.blend!r}")
        if self.value_scales is not None:
            _set(self, value_scales=tuple(check_positive(s, "selection.value_scales") for s in self.value_scales))
            if len(set(self.value_scales)) < len(self.value_scales):
                raise ValidationError(f"selection.value_scales has a scale twice: {self.value_scales!r}")
        if self.degrees is not None:
            degrees = tuple((check_int(lo, "selection.degrees", minimum=0), check_int(hi, "selection.degrees"))
                            for lo, hi in self.degrees)
            if any(lo > hi for lo, hi in degrees):
                raise ValidationError(f"selection.degrees are (lo, hi) pairs with lo <= hi, got {self.degrees!r}")
            _set(self, degrees=degrees)
        if self.generators is not None:
            _set(self, generators=tuple(_choice(g, GENERATOR_SOURCES, "selection.generators")
                                        for g in self.generators))
        if not isinstance(self.check, MonteCarloCheck):
            raise ValidationError(f"selection.check must be a MonteCarloCheck, got {type(self.check).__name__}")
        if self.check.paths < 1:
            raise ValidationError("selection.check.paths must be >= 1 (turn the selection off with P-F's scales: "
                                  "[], generators: [], blend: false, or KPI's degrees: [], value_scales: [])")

    def scales_for(self, n: int, default_basis: bool, simulator: bool) -> tuple[float, ...]:
        """P-F: the scales to try (empty or one: no selection)."""
        if self.scales is not None:
            return self.scales
        return BOX_SCALE_CANDIDATES if default_basis and simulator and n <= 2 else ()

    def generators_for(self, n: int, default_basis: bool, simulator: bool, estimation: str) -> tuple[str, ...]:
        """P-F: the generator sources to try besides ``estimation`` (the estimation options' own)."""
        if self.generators is not None:
            return tuple(g for g in self.generators if g != estimation)
        return FITTED_CANDIDATES if default_basis and simulator and n <= 2 and estimation == "data" else ()

    def blend_for(self, n: int, default_basis: bool, simulator: bool) -> bool:
        """P-F: whether to try the blended law where the origin is not the target (the caller checks that)."""
        if self.blend is not None:
            return self.blend
        return default_basis and simulator and n <= 2

    def degrees_for(self, n: int, default_basis: bool, simulator: bool) -> tuple[tuple[int, int], ...]:
        """KPI: the dictionary degrees to try (empty or one: no selection among degrees)."""
        if self.degrees is not None:
            return self.degrees
        return DEGREE_CANDIDATES if default_basis and simulator and n <= 2 else ()

    def value_scales_for(self, n: int, default_basis: bool, simulator: bool) -> tuple[float, ...]:
        """KPI: the dictionary's box scales to try (empty or one: no selection)."""
        if self.value_scales is not None:
            return self.value_scales
        return VALUE_SCALE_CANDIDATES if default_basis and simulator and n <= 2 else ()
