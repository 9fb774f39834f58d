"""Koopman policy iteration (KPI): data-driven policy iteration for the stochastic HJB equation.

For ``dx = (f(x) + g(x) u) dt + sigma n(x) dW`` and cost ``J = E int q(x) + r |u|^2 dt`` the HJB equation splits
into policy evaluation and improvement (paper, Sec. V-B and VI-C):

* evaluation: ``A_c V = -(q + r |k|^2)`` with ``A_c`` the Koopman generator of the closed loop ``u = k(x)``;
* improvement: ``k_j = -(1/2r) g_j . grad V`` (one row per input ``j``).

Finite-dimensional version on a polynomial basis ``Phi`` ``(K,)`` (:class:`~sdeoc_torch.bases.Monomials`):
``V = Phi'W``, ``q + r|k|^2 ~ Phi'b`` (least squares on the sample states), and EDMD generators estimated from
one-step Euler-Maruyama data (a :class:`~sdeoc_torch.options.DataDesign`):

* ``L0`` from zero-input data, ``L1_j`` from unit-step data on input ``j``, ``Lg_j = L1_j - L0`` (the generator of
  the vector field ``g_j``: ``Phi' Lg_j c ~ g_j . grad (Phi'c)``). With another input design (``design.excitation
  = "symmetric"`` or an amplitude ``a != 1``) the per-mode generators are combined into those of ``u = 0`` and the
  unit steps as :func:`~sdeoc_torch.operators.unit_step_moments` combines moments; this is exact because EDMD
  generators on common sample states are affine in the data moments and the combination weights sum to 1;
* the closed-loop generator ``Lc`` either from fresh data under the current policy (``closed_loop="data"``, the
  paper's main algorithm) or **projected** (``closed_loop="projected"``, the paper's remark: only the part
  ``g k`` changes). With data-driven ``Lg_j`` the closed loop is *not* ``L0 + sum_j k_j Lg_j`` in coefficient space:
  ``k_j (g_j . grad phi)`` is a product of two functions, so it is projected back onto the basis with the
  multiplication operator ``Pi(k_j) = G^{-1} E[Phi k_j Phi']``, giving ``Lc = L0 + sum_j Pi(k_j) Lg_j``
  (``G = E[Phi Phi']`` over the sample states). No new data is needed per iteration;
* or **pointwise** (``closed_loop="pointwise"``): generator-EDMD moments of the design's data with ``k_j(x)``
  multiplied in at every sample state, ``Lc = G^{-1} E[Phi (A0 + sum_j k_j Ag_j)']`` (no projection of the
  product, no one-step or amplitude bias; :mod:`sdeoc_torch.control.kpi_pointwise`).

Policy evaluation solves ``(Lc - lambda I) W = -b`` subject to ``V(0) = Phi(0)'W = 0`` and (``zero_gradient``,
default) ``grad V(0) = 0`` -- true for every value of a stabilising policy, since ``V >= 0`` with ``V(0) = 0`` has its
minimum at the origin; it keeps constant and linear terms, which sample asymmetry otherwise puts into ``W`` and
``k(0) = -(1/2r) g(0)'grad V(0)``, out. ``W = N z`` on the null space ``N`` of the constraint rows, then

* ``"lstsq"`` (default): least squares of the evaluation residual in function space on the sample states,
  ``min (M N z + b)' G (M N z + b)`` with ``M = Lc - lambda I``;
* ``"solve"``: exact solve when there are no constraints (``Phi(0) = 0`` and no gradient rows), otherwise least
  squares in coefficient space (the basis-dependent weighting of the paper's ``Lc W = -b``);
* ``"series"``: the paper's truncated Neumann series ``W = dt sum_{l=0}^{M} Kc^l b`` with
  ``Kc = I + dt (Lc - lambda I)`` and ``M = 15 n`` by default, then projected onto the constraints. Paper
  correction 8 (docs/THEORY.md#correction-8): with ``dt = 0.01`` this covers a horizon of ``0.16 n`` seconds, not
  an infinite horizon; it is kept for reproduction and is not the default.

"lstsq" weights the residual by the sample distribution; "solve" weights it by the basis coefficients and, on a
basis that cannot represent the value, can fit spurious terms; "series" is a finite-horizon value (how far each
is from the grid HJB optimum on the benchmark problems: benchmarks/KPI.md). With a basis that represents the value
what remains is the Euler-Maruyama one-step bias of ``(K - I)/dt``: for ``V = p x^2`` under ``u = a_c x`` it
estimates ``A x^2`` as ``(2 a_c + s^2 + a_c^2 dt) x^2``, so V comes out ``a_c^2 dt / |2 a_c + s^2|`` too large
(measured: benchmarks/KPI.md).

Improvement: ``k_j = -(1/2r) Phi' Lg_j W``. This lies in the value basis, so by default the policy basis *is* the
value basis and the policy coefficients are exactly ``C[:, j] = -(1/2r) Lg_j W`` ``(K, m)``. A different policy basis
``Phi_p`` (``policy_basis=...``, e.g. linear monomials for an LQ problem) gets the least-squares fit of that function
on the sample states: ``C_p = G_p^{-1} E[Phi_p Phi'] C``.

**Robustness (discount continuation).** The paper needs a stabilising initial policy; for ``luo2d_kpi`` its
``k0 = 0`` does not stabilise the whole box (paper correction 9, docs/THEORY.md#correction-9), the closed-loop EDMD
generator has eigenvalues with positive real part, the undiscounted evaluation returns an indefinite "value", and
plain policy iteration wanders. Each iteration computes the spectrum of ``Lc`` (the trivial eigenvalue 0 of the
constant function removed). If the policy is not stabilising (spectral abscissa ``s >= 0``) the evaluation is
discounted, ``(Lc - lambda I) W = -b``, which is the value ``E int e^{-lambda t} (q + r|k|^2) dt`` and is well posed
for ``lambda > s``. ``lambda`` starts above ``s`` and is multiplied by ``discount.decay`` per iteration, but never
below ``s + discount.margin`` while the policy is not stabilising, and is set to 0 once under ``discount.floor``.
Only undiscounted iterations can declare convergence (the schedule: :mod:`sdeoc_torch.control.kpi_discount`).

What the algorithm guarantees: every returned policy has finite coefficients; the last evaluated policy had a
closed-loop generator with spectral abscissa ``< 0`` and the evaluation was undiscounted (``lambda = 0``); the
returned (improved) policy's projected generator is stable too; with ``check.paths > 0`` at most
``check.max_diverged`` of Monte Carlo paths from ``x0 ~ U(box)`` blew up. Otherwise
:class:`~sdeoc_torch.errors.DivergenceError` is raised with a diagnosis (``err.diagnosis``: iteration, spectrum,
spectral abscissa, lambda, history) -- never a NaN controller. What it does **not** guarantee: a stable
finite-dimensional generator is a projection on the data distribution, not a proof of stochastic stability of the
true closed loop (the box edge and the region outside the box are only weakly constrained); convergence of policy
iteration itself is only known for exact evaluation, not for EDMD-projected evaluation; the discounted iterations
are policy iteration for a different (discounted) problem, and nothing guarantees that they reach a stabilising
policy -- if they do not by ``max_iter`` the run raises.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any, TypeVar

import torch
from torch import Tensor, nn

from .._validation import as_states, check_positive
from ..bases import Basis
from ..diagnostics import check_gram, check_sample_size, kpi_remedy, report
from ..errors import ConvergenceWarning, DivergenceError, ValidationError
from ..operators import GramAccumulator, edmd, koopman_generator, unit_step_moments
from ..options import DataDesign, DiscountOptions, MonteCarloCheck, PolicyIterationOptions
from ..sources import design_sampler, resolve_design
from ..systems import discount_of, noise_vanishes_at_origin
from .closed_loop import checked_closed_loop
from .kpi_cost import check_q_residual
from .kpi_discount import discount_for, next_schedule, stop_unconverged
from .kpi_pointwise import PointwiseGenerators
from .kpi_result import KPIHistory, KPIResult, PolynomialPolicy, ValueFunction, _History

__all__ = [
    "KoopmanPolicyIteration",
    "KPI_DESIGN_SIZE",
    "KPI_POINTWISE_SIZE",
    # re-exported: their home was this module before kpi_result.py
    "KPIResult",
    "PolynomialPolicy",
    "ValueFunction",
]

_BATCH = 65536  # rows of Phi(X) evaluated at once when forming moments (memory bound, not a tuning knob)
_W_MAX = 1e12  # value coefficients above this count as blown up

InfoCallback = Callable[[dict[str, Any]], None]
_Option = TypeVar("_Option")


def _option(value: Any, cls: type[_Option], name: str, default: _Option | None = None) -> _Option:
    """``value``, checked to be a ``cls`` (None: ``default``, or ``cls()``)."""
    if value is None:
        return cls() if default is None else default
    if not isinstance(value, cls):
        raise ValidationError(f"{name} must be a sdeoc_torch.options.{cls.__name__}, got {type(value).__name__}")
    return value


KPI_DESIGN_SIZE = (5000, 100)  #: KPI's default ``(N, R)`` (fresh data under every policy: fewer than P-F's)
#: the pointwise closed loop's default ``(N, R)``: its data are drawn once, and each state's drift is the mean of R
#: successors, whose noise the evaluation amplifies where the value is ill-determined (the edge of D;
#: benchmarks/RECIPES.md, "KPI's law past the box and the pointwise data size")
KPI_POINTWISE_SIZE = (5000, 1000)


def _kpi_design(design: DataDesign, pointwise: bool = False) -> DataDesign:
    """KPI's design where the config leaves it open: :data:`KPI_DESIGN_SIZE`, u = 0 and the unit steps (EDMD's
    generators carry an ``O(a^2 dt)`` bias in ``L0`` under u = +-a; the unit step keeps ``O(a dt)`` in ``Lg``);
    for the pointwise closed loop (no amplitude bias) :data:`KPI_POINTWISE_SIZE` and the recipe's input design."""
    if pointwise:
        return design.sized(*KPI_POINTWISE_SIZE)
    return replace(design.sized(*KPI_DESIGN_SIZE),
                   excitation="step" if design.excitation is None else design.excitation,
                   amplitude=1.0 if design.amplitude is None else design.amplitude)


def _check_bases(system: Any, basis: Any, policy_basis: Any) -> None:
    for attr in ("n", "m", "r", "box", "q"):
        if not hasattr(system, attr):
            raise ValidationError(f"system must be a ControlAffineSDE (missing attribute {attr!r})")
    for name, b in (("basis", basis), ("policy_basis", policy_basis)):
        if b is None and name == "policy_basis":
            continue
        if not isinstance(b, Basis):
            raise ValidationError(f"{name} must be a sdeoc_torch Basis, got {type(b).__name__}")
        if b.n != system.n:
            raise ValidationError(f"{name}.n = {b.n} does not match system.n = {system.n}")


class KoopmanPolicyIteration:
    """Data-driven Koopman policy iteration (see the module docstring for the algorithm and its guarantees).

    Args:
        system: a :class:`~sdeoc_torch.systems.ControlAffineSDE` (``n``, ``m``, ``r``, ``box``, ``q``); only used
            as a simulator (data) and for the cost ``q``, ``r`` -- never its ``f``/``g`` directly.
        basis: value basis ``Phi`` with ``K`` features; must represent ``q`` (ValidationError otherwise).
        design: the one-step data (:class:`~sdeoc_torch.options.DataDesign`; default ``DataDesign(states=
            "uniform")``: ``N`` i.i.d. uniform states on ``system.box``, ``R`` successors per state and input
            mode, u = 0 and u = e_j, common noise). ``common_noise`` also holds for every policy's fresh data
            (False: fresh noise per input mode and per iteration); the initial states are the same sample either
            way. A positive ``design.margin`` needs a basis with widths (ValidationError for monomials).
        options: :class:`~sdeoc_torch.options.PolicyIterationOptions` (closed loop, evaluation, iteration budget,
            tolerances, ``zero_gradient``, ``strict``).
        discount: :class:`~sdeoc_torch.options.DiscountOptions`: "auto" (continuation only if ``k0`` is not
            stabilising), "continuation" (always start at ``lambda0``), "none" (plain policy iteration; a
            non-stabilising policy raises DivergenceError when ``options.strict``, otherwise it is evaluated as is).
        check: :class:`~sdeoc_torch.options.MonteCarloCheck` of the returned policy (default off).
        policy_basis: basis of the policy (default: ``basis``, in which the improved policy is exact).
        callbacks: callables ``info -> None`` called after every iteration with ``iteration``, ``W`` ``(K,)``,
            ``k`` ``(Kp, m)`` (the improved policy), ``change``, ``spectral_abscissa``, ``lambda``, ``stabilising``,
            ``residual``.
        device: of the data and the fit (default CPU).
        generators: "data" (default: the design's one-step data) or "model" (with the pointwise closed loop: the
            rows of the system's own fields ``f``, ``g``, ``s s'`` at the design's states, nothing sampled; for a
            model that is known, e.g. an SDE fitted to a log, :class:`~sdeoc_torch.fitted_sde.FittedSDE`).
        box: ``(n, 2)`` box of the design's states (default ``system.box``): where the value is fitted. The Monte
            Carlo check still starts from ``U(system.box)``.

    Attributes set by :meth:`identify` (called by :meth:`fit`): ``L0`` ``(K, K)``, ``Lg`` ``(m, K, K)``, the sample
    states ``X`` ``(N, n)`` and their Gram ``G`` ``(K, K)``.
    """

    # the data pass (identify) sets these; declared here so that the class says what it holds
    L0: Tensor
    Lg: Tensor
    X: Tensor
    G: Tensor
    Gp: Tensor
    Cpv: Tensor
    _G_chol: Tensor
    _Gp_chol: Tensor
    _null: Tensor | None
    _deflate: Tensor | None
    _constraints: Tensor

    def __init__(
        self,
        system: Any,
        basis: Basis,
        design: DataDesign | None = None,
        options: PolicyIterationOptions | None = None,
        discount: DiscountOptions | None = None,
        check: MonteCarloCheck | None = None,
        *,
        policy_basis: Basis | None = None,
        callbacks: Sequence[InfoCallback] = (),
        device: torch.device | str | None = None,
        generators: str = "data",
        box: Any = None,
    ) -> None:
        self._configure(system, basis, options, discount, check, policy_basis, callbacks, device)
        pointwise = self.options.closed_loop == "pointwise"
        if generators not in ("data", "model"):
            raise ValidationError(f"generators must be 'data' or 'model', got {generators!r}")
        if generators == "model" and not pointwise:
            raise ValidationError("generators = 'model' gives the pointwise rows of the model's fields: use "
                                  "PolicyIterationOptions(closed_loop='pointwise')")
        self._model_rows = generators == "model"
        self.design = resolve_design(_kpi_design(_option(design, DataDesign, "design", DataDesign(states="uniform")),
                                                 pointwise), system, basis)
        self.dt = self.design.dt
        # the initial states are fixed by the design's seed: every input mode and policy sees the same ones
        self.sampler = design_sampler(system, self.design, basis, box, device=self.device, dtype=self.dtype)
        self._origin_fixed = noise_vanishes_at_origin(system)
        self._given: tuple[Tensor, Tensor, Tensor] | None = None
        d = self.design
        self._data_meta: dict[str, Any] = {
            "n_realizations": d.n_realizations, "dt": d.dt, "common_noise": d.common_noise, "seed": d.seed,
            "states": d.states, "excitation": d.excitation, "amplitude": d.amplitude}

    def _configure(self, system: Any, basis: Basis, options: PolicyIterationOptions | None,
                   discount: DiscountOptions | None, check: MonteCarloCheck | None, policy_basis: Basis | None,
                   callbacks: Sequence[InfoCallback], device: torch.device | str | None) -> None:
        """What every constructor sets: the problem, the bases and the options."""
        _check_bases(system, basis, policy_basis)
        self.system = system
        self.r = check_positive(system.r, "system.r")
        self.basis = basis
        self.policy_basis = basis if policy_basis is None else policy_basis
        self._same_basis = policy_basis is None or policy_basis is basis or policy_basis.spec() == basis.spec()
        self.options = _option(options, PolicyIterationOptions, "options")
        self.discount = _option(discount, DiscountOptions, "discount")
        self.check = _option(check, MonteCarloCheck, "check")
        self.series_terms = 15 * system.n if self.options.series_terms is None else self.options.series_terms
        for cb in callbacks:
            if not callable(cb):
                raise ValidationError(f"callbacks must be callables, got {type(cb).__name__}")
        self.callbacks = list(callbacks)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = torch.float64
        self._identified = False
        self._model_rows = False  # the constructor's generators = "model"
        self._pointwise: PointwiseGenerators | None = None  # set by identify for closed_loop = "pointwise"
        # the problem's own discount: every evaluation solves (Lc - (gamma + lambda) I) W = -b, lambda -> 0
        self.gamma = discount_of(system)

    @classmethod
    def from_generators(cls, system: Any, basis: Basis, generators: Any, states: Tensor,
                        options: PolicyIterationOptions | None = None, discount: DiscountOptions | None = None,
                        check: MonteCarloCheck | None = None, *, policy_basis: Basis | None = None,
                        callbacks: Sequence[InfoCallback] = (), device: torch.device | str | None = None,
                        noise_free_origin: bool | None = None) -> KoopmanPolicyIteration:
        """Policy iteration on given Koopman generators and sample states: no simulator call at all.

        generators: :class:`~sdeoc_torch.operators.TransferGenerators` of kind "koopman" on ``basis`` (``L0``
        ``(K, K)``, ``Lg`` ``(m, K, K)``, e.g. :func:`~sdeoc_torch.operators.generators_from_transitions` of a
        log); states: ``(N, n)`` sample states for the moments (e.g. the log's ``x``). The closed loop of every
        policy is the projection ``L0 + sum_j Pi(k_j) Lg_j`` (``options.closed_loop`` must be "projected", the
        default here). ``system``: a ControlAffineSDE or a task with ``n``, ``m``, ``box``, ``q``, ``r`` (and
        ``discount``); only its cost is read, and ``check.paths > 0`` simulates it (needs ``f``). noise_free_origin:
        whether the diffusion vanishes at the origin (pins ``V(0) = 0``, ``grad V(0) = 0``); None asks
        ``system.noise_vanishes_at_origin()`` (which evaluates its noise), True for a task without that method.
        Other arguments as for the constructor."""
        self = cls.__new__(cls)
        options = PolicyIterationOptions(closed_loop="projected") if options is None else options
        self._configure(system, basis, options, discount, check, policy_basis, callbacks, device)
        if self.options.closed_loop != "projected":
            raise ValidationError("from_generators has no simulator for fresh closed-loop data: use "
                                  "PolicyIterationOptions(closed_loop='projected')")
        if self.check.paths > 0 and not callable(getattr(system, "f", None)):
            raise ValidationError("check.paths > 0 simulates the true system, and this task has no dynamics: "
                                  "pass MonteCarloCheck(paths=0) or a ControlAffineSDE")
        self._given = _given_generators(generators, states, basis.K, system, self.device)
        self.dt = check_positive(generators.dt, "generators.dt")
        self.design = DataDesign(dt=self.dt, states="uniform")  # the Monte Carlo check's seed only; no data drawn
        fixed = noise_vanishes_at_origin(system) if noise_free_origin is None else noise_free_origin
        self._origin_fixed = bool(fixed)
        self._data_meta = {"data": "given generators", "dt": self.dt, "estimator": getattr(generators, "estimator",
                                                                                              None)}
        return self

    # ------------------------------------------------------------------ data and generators
    def _generator_from(
        self, inputs: Any, noise_stream: str | None = None, keep_states: bool = False
    ) -> tuple[Tensor, Tensor | None]:
        """EDMD generator ``(K, K)`` from one pass of one-step data with the given input mode (same initial states
        for every mode; noise common to all modes, or the named fresh stream when ``common_noise`` is False)."""
        common = bool(self.design.common_noise)
        acc = GramAccumulator(self.basis, dtype=self.dtype)
        xs: list[Tensor] = []
        for chunk in self.sampler.chunks(inputs=inputs, common_noise=common,
                                         noise_stream=None if common else noise_stream):
            acc.update(chunk)
            if keep_states and chunk.new_states:
                xs.append(chunk.x.to(self.dtype))
        what = inputs if isinstance(inputs, (str, tuple)) else f"policy ({noise_stream or 'common noise'})"
        where = {"iteration": None, "inputs": what, "box": torch.as_tensor(self.system.box).tolist(), "dt": self.dt}
        bad = [nm for nm, M in (("G", acc.G), ("A", acc.A)) if not bool(torch.isfinite(M).all())]
        if bad:
            # finite states whose features overflow (e.g. high-degree monomials on a huge box, or a policy that
            # throws the one-step successors far out): edmd would only say "G contains NaN", a matrix the
            # caller never passed
            raise DivergenceError(
                f"KPI data for input {what}: the feature moments {' and '.join(bad)} (E[Phi Phi'], E[Phi(x) Phi(y)']) "
                f"are not finite: the basis features of the one-step data overflow (box {self.system.box}, dt "
                f"{self.dt}); use a smaller box, a lower-degree basis, or a policy that keeps the successors bounded",
                diagnosis={**where, "stage": "data", "non_finite": bad},
            )
        L = koopman_generator(edmd(acc.G, acc.A, reg=self.options.reg), self.dt)
        if not bool(torch.isfinite(L).all()):
            raise DivergenceError(
                f"EDMD generator for input {what} is not finite (data blew up?)",
                diagnosis={**where, "stage": "generator", "non_finite": ["L"]},
            )
        return L, (torch.cat(xs) if keep_states else None)

    def _design_generators(self) -> tuple[Tensor, Tensor, Tensor]:
        """``(L0 (K, K), Lg (m, K, K), X (N, n))``: one generator per input mode of the design, combined into those
        of u = 0 and the unit steps; the sample states from the first pass."""
        per_mode: list[Tensor] = []
        X: Tensor | None = None
        for i, inputs in enumerate(self.design.modes(self.system.m).values()):
            L, xs = self._generator_from(inputs, keep_states=i == 0)
            per_mode.append(L)
            X = xs if i == 0 else X
        assert X is not None
        d = self.design
        if d.excitation == "step" and d.amplitude == 1.0:
            # the paper's design, without recombination: Lg_j = L_{e_j} - L0 (recombining would round)
            L0 = per_mode[0]
            return L0, torch.stack([L1 - L0 for L1 in per_mode[1:]]), X
        unit = unit_step_moments(torch.stack(per_mode), str(d.excitation), float(d.amplitude or 1.0))
        return unit[0], unit[1:] - unit[0], X

    def identify(self) -> None:
        """Estimate ``L0`` ``(K, K)``, ``Lg`` ``(m, K, K)`` and the sample moments. Called by :meth:`fit`."""
        pointwise = self._given is None and self.options.closed_loop == "pointwise"
        if pointwise and self._model_rows:  # the model's own fields at the design's states: nothing sampled
            self._pointwise = PointwiseGenerators.from_model(self.basis, self.system, self.sampler.initial_states(),
                                                             self.dtype)
            self.X = self._pointwise.X
        elif pointwise:
            self._pointwise = PointwiseGenerators(self.basis, self.sampler, self.design.modes(self.system.m),
                                                  self.system.m, bool(self.design.common_noise), self.dtype)
            self.X = self._pointwise.X
        else:
            self.L0, self.Lg, self.X = self._design_generators() if self._given is None else self._given
        K, reg = self.basis.K, self.options.reg
        eye = torch.eye(K, dtype=self.dtype, device=self.X.device)
        # moments over the fixed sample states (the paper's "fixed data set uniformly distributed")
        self.G = self._moment(lambda phi, x: phi.T @ phi) + reg * eye
        N = int(self.X.shape[0])  # N < K and a singular G: a warning with what to change (sdeoc_torch.diagnostics)
        self.diagnostics = [r for r in (report(check_sample_size(N, N, K, kpi_remedy(K))),
                                        report(check_gram(self.G, 0.0, N, remedy=kpi_remedy(K)))) if r is not None]
        self._G_chol = _cholesky(self.G, "G = E[Phi Phi'] over the sample states")
        if self._pointwise is not None:  # the generators of u = 0 and of the inputs' vector fields
            self.L0 = torch.cholesky_solve(self._pointwise.moment(None), self._G_chol)
            self.Lg = torch.cholesky_solve(self._pointwise.control_moments(), self._G_chol)
        self._check_q()
        if not self._same_basis:
            Kp = self.policy_basis.K
            gp = self._moment(lambda phi, x: self.policy_basis(x).T @ self.policy_basis(x))
            self.Gp = gp + reg * torch.eye(Kp, dtype=self.dtype, device=self.X.device)
            self._Gp_chol = _cholesky(self.Gp, "G_p = E[Phi_p Phi_p'] over the sample states")
            self.Cpv = self._moment(lambda phi, x: self.policy_basis(x).T @ phi)  # (Kp, K)
        self._null = self._constraint_null_space()
        self._deflate = self._constant_mode()
        self._identified = True

    def _constraint_null_space(self) -> Tensor | None:
        """``V(0) = Phi(0)'W = 0`` and (zero_gradient) ``grad V(0) = J(0)'W = 0``: ``W = N z`` with ``N`` ``(K, K -
        rank)`` an orthonormal basis of the null space of the constraint rows (None when the rows vanish, e.g.
        monomials of degree >= 2, or when the noise does not vanish at the origin: then neither holds)."""
        zero = torch.zeros(1, self.system.n, dtype=self.dtype, device=self.X.device)
        if not self._origin_fixed:  # noise that does not vanish at 0: V(0) > 0 and grad V(0) is not pinned
            self._constraints = zero[:, :0].new_zeros(0, self.basis.K)
            return None
        rows = [self.basis(zero)]
        if self.options.zero_gradient:
            rows.append(self.basis.jacobian(zero)[0].T)  # (n, K)
        C = torch.cat(rows)
        self._constraints = C
        if float(C.abs().max()) > 0:
            _, S, Vh = torch.linalg.svd(C)
            rank = int((S > 1e-12 * S.max()).sum())
            return Vh[rank:].T.contiguous()
        return None

    def _constant_mode(self) -> Tensor | None:
        """The constant function, if representable, is an exact zero mode of every EDMD generator: an orthonormal
        ``Q`` ``(K, K)`` whose first column is its coefficient direction, so that stability tests can remove it
        (it says nothing about the closed loop); None otherwise."""
        c1 = torch.cholesky_solve(self._moment(lambda phi, x: phi.sum(0, keepdim=True).T), self._G_chol)[:, 0]
        res = self._moment(lambda phi, x: ((phi @ c1 - 1.0) ** 2).sum().reshape(1, 1))[0, 0].sqrt()
        if float(res) < 1e-8:
            Q, _ = torch.linalg.qr((c1 / c1.norm())[:, None], mode="complete")
            return Q
        return None

    def _moment(self, fn: Callable[[Tensor, Tensor], Tensor]) -> Tensor:
        """``(1/N) sum_batches fn(Phi(x_b), x_b)`` over the sample states."""
        out: Tensor | None = None
        for s in range(0, self.X.shape[0], _BATCH):
            x = self.X[s : s + _BATCH]
            v = fn(self.basis(x), x)
            out = v if out is None else out + v
        assert out is not None
        return out / self.X.shape[0]

    def _check_q(self) -> None:
        qx = self._moment(lambda phi, x: (phi * self.system.q(x)[:, None]).sum(0, keepdim=True).T)
        bq = torch.cholesky_solve(qx, self._G_chol)[:, 0]
        num = self._moment(lambda phi, x: ((phi @ bq - self.system.q(x)) ** 2).sum().reshape(1, 1))[0, 0]
        den = self._moment(lambda phi, x: (self.system.q(x) ** 2).sum().reshape(1, 1))[0, 0]
        rel = float((num / den.clamp_min(1e-300)).sqrt())
        self._data_meta["q_residual"] = rel  # in KPIResult.meta: how far the cost KPI optimises is from q
        check_q_residual(rel, self.options.q_tol)

    # ------------------------------------------------------------------ steps
    def initial_policy(self, k0: Tensor | Callable[[Tensor], Tensor] | None) -> Tensor:
        """Policy coefficients ``(Kp, m)`` from ``k0``: None (zero), a coefficient tensor ``(Kp, m)`` (``(Kp,)``
        when m = 1), or a callable ``(B, n) -> (B, m)`` fitted by least squares on the sample states."""
        Kp, m = self.policy_basis.K, self.system.m
        if k0 is None:
            return torch.zeros(Kp, m, dtype=self.dtype, device=self.X.device)
        if isinstance(k0, Tensor) and not isinstance(k0, nn.Module):
            c = k0.to(dtype=self.dtype, device=self.X.device)
            if c.dim() == 1 and m == 1:
                c = c[:, None]
            if c.shape != (Kp, m):
                raise ValidationError(f"k0 coefficients must have shape (Kp, m) = ({Kp}, {m}), got {tuple(k0.shape)}")
            if not bool(torch.isfinite(c).all()):
                raise ValidationError("k0 coefficients contain NaN or inf")
            return c.clone()
        if not callable(k0):
            raise ValidationError(f"k0 must be None, a coefficient tensor or a callable, got {type(k0).__name__}")
        u = k0(self.X)
        if not isinstance(u, Tensor):
            raise ValidationError(f"k0 must return a tensor (B, m), got {type(u).__name__}")
        u = u.to(self.dtype)
        if u.dim() == 1 and m == 1:
            u = u[:, None]
        if u.shape != (self.X.shape[0], m):
            raise ValidationError(f"k0 must map (B, n) -> (B, m = {m}), got output shape {tuple(u.shape)}")
        if not bool(torch.isfinite(u).all()):
            bad = int((~torch.isfinite(u)).any(dim=1).sum())
            raise ValidationError(f"k0 returned NaN or inf at {bad} of {u.shape[0]} sample states")
        phi_p = torch.cat([self.policy_basis(self.X[s : s + _BATCH]) for s in range(0, self.X.shape[0], _BATCH)])
        gp = phi_p.T @ phi_p / u.shape[0] + self.options.reg * torch.eye(Kp, dtype=self.dtype, device=u.device)
        c = torch.linalg.solve(gp, phi_p.T @ u / u.shape[0])
        rel = float((phi_p @ c - u).norm() / u.norm().clamp_min(1e-300))
        if rel > 1e-3:
            warnings.warn(
                f"k0 is not representable in the policy basis (relative residual {rel:.3g}); using its projection",
                ConvergenceWarning,
                stacklevel=2,
            )
        return c

    def _policy_values(self, coef: Tensor, x: Tensor, phi: Tensor) -> Tensor:
        """``k(x)`` ``(B, m)``."""
        return (phi if self._same_basis else self.policy_basis(x)) @ coef

    def cost_coefficients(self, coef: Tensor) -> Tensor:
        """``b`` ``(K,)``: least-squares fit of ``q + r |k|^2`` on the sample states."""
        rhs = self._moment(
            lambda phi, x: phi.T @ (self.system.q(x) + self.r * (self._policy_values(coef, x, phi) ** 2).sum(1))
        )
        return torch.cholesky_solve(rhs[:, None], self._G_chol)[:, 0]

    def projected_generator(self, coef: Tensor) -> Tensor:
        """``Lc = L0 + sum_j Pi(k_j) Lg_j`` ``(K, K)`` with ``Pi(k_j) = G^{-1} E[Phi k_j Phi']``."""
        Lc = self.L0.clone()
        for j in range(self.system.m):

            def moment_j(phi: Tensor, x: Tensor, j: int = j) -> Tensor:
                return (phi * self._policy_values(coef, x, phi)[:, j : j + 1]).T @ phi

            mk = self._moment(moment_j)
            Lc = Lc + torch.cholesky_solve(mk, self._G_chol) @ self.Lg[j]
        return Lc

    def closed_loop_generator(self, coef: Tensor, iteration: int) -> Tensor:
        """Closed-loop generator ``(K, K)`` of ``u = Phi_p' coef``: fresh data or projection (``closed_loop``)."""
        if self.options.closed_loop == "projected":
            return self.projected_generator(coef)
        if self._pointwise is not None:  # the policy multiplied in at every sample state (kpi_pointwise)
            k = self._policy_values(coef, self.X, self._pointwise.Phi)
            return torch.cholesky_solve(self._pointwise.moment(k), self._G_chol)
        policy = PolynomialPolicy(self.policy_basis, coef)
        return self._generator_from(policy, noise_stream=f"kpi-policy-{iteration}")[0]

    def spectrum(self, Lc: Tensor) -> Tensor:
        """Eigenvalues of ``Lc`` (complex ``(K,)``, or ``(K-1,)`` with the constant's zero mode removed)."""
        if self._deflate is not None:
            T = self._deflate.T @ Lc @ self._deflate
            return torch.linalg.eigvals(T[1:, 1:])
        return torch.linalg.eigvals(Lc)

    def evaluate(self, Lc: Tensor, b: Tensor, lam: float = 0.0) -> tuple[Tensor, float]:
        """Policy evaluation: ``W`` ``(K,)`` with ``(Lc - lam I) W = -b`` and ``Phi(0)'W = 0``; returns
        ``(W, relative residual)``."""
        K = Lc.shape[0]
        M = Lc - lam * torch.eye(K, dtype=Lc.dtype, device=Lc.device)
        N = self._null
        evaluation = self.options.evaluation
        if evaluation == "solve":
            if N is None:
                W = _solve(M, -b)
            else:
                W = N @ torch.linalg.lstsq(M @ N, -b[:, None]).solution[:, 0]
        elif evaluation == "lstsq":
            R = self._G_chol.T
            A = R @ M if N is None else R @ M @ N
            z = torch.linalg.lstsq(A, -(R @ b)[:, None]).solution[:, 0]
            W = z if N is None else N @ z
        else:
            Kc = torch.eye(K, dtype=Lc.dtype, device=Lc.device) + self.dt * M
            term = b.clone()
            acc = b.clone()
            for _ in range(self.series_terms):
                term = Kc @ term
                acc = acc + term
            W = self.dt * acc
            if N is not None:  # orthogonal projection onto the constraint set
                W = N @ (N.T @ W)
        res = float((M @ W + b).norm() / b.norm().clamp_min(1e-300))
        return W, res

    def improve(self, W: Tensor) -> Tensor:
        """Policy improvement ``(Kp, m)``: ``C[:, j] = -(1/2r) Lg_j W`` (projected onto the policy basis)."""
        C = -(self.Lg @ W).T / (2.0 * self.r)
        if self._same_basis:
            return C
        return torch.cholesky_solve(self.Cpv @ C, self._Gp_chol)

    # ------------------------------------------------------------------ main loop
    def fit(
        self,
        k0: Tensor | Callable[[Tensor], Tensor] | None = None,
        callback: InfoCallback | None = None,
    ) -> KPIResult:
        """Run policy iteration from ``k0`` (None = zero policy). Returns a :class:`KPIResult`.

        Raises DivergenceError (with ``.diagnosis``) when the iteration cannot produce a stabilising, finite
        policy; ValidationError for bad input (basis cannot represent q, bad k0)."""
        if not self._identified:
            self.identify()
        callbacks = self.callbacks + ([callback] if callback is not None else [])
        hist = _History(policies=[self.initial_policy(k0)])
        converged = self._iterate(hist, callbacks)
        if not converged:
            stop_unconverged(hist, self.options.max_iter, self.options.tol, self.discount.mode == "fixed")
        coef = hist.policies[-1]
        final_spec = self.spectrum(self.closed_loop_generator(coef, -1) if self._pointwise is not None
                                   else self.projected_generator(coef))
        final_s = float(final_spec.real.max()) - self.gamma
        if final_s >= 0.0 and self.discount.mode != "fixed":
            raise hist.fail(
                f"KPI: the returned policy's projected closed-loop generator is not stable (abscissa {final_s:.4g})",
                len(hist.values), final_spec, 0.0,
            )
        result = self._result(hist, converged, final_s)
        if self.check.paths > 0:
            result.mc = self.monte_carlo_check(result.policy())
            if result.mc["diverged_share"] > self.check.max_diverged:
                raise hist.fail(
                    f"KPI: Monte Carlo check failed, {100 * result.mc['diverged_share']:.2f}% of {self.check.paths} "
                    f"closed-loop paths diverged (allowed {100 * self.check.max_diverged:.2f}%)",
                    len(hist.values), final_spec, 0.0,
                )
            if self._origin_fixed and result.mc["near_origin_share"] < self.check.min_near_origin:
                raise hist.fail(
                    f"KPI: Monte Carlo check failed, {100 * result.mc['near_origin_share']:.2f}% of "
                    f"{self.check.paths} closed-loop paths end near the origin (required "
                    f"{100 * self.check.min_near_origin:.2f}%)", len(hist.values), final_spec, 0.0,
                )
        return result

    def _iterate(self, hist: _History, callbacks: list[InfoCallback]) -> bool:
        """Policy iteration from ``hist.policies[-1]``, recording into ``hist``; True when it converged."""
        coef = hist.policies[-1]
        sched = 0.0
        for it in range(self.options.max_iter):
            Lc = self.closed_loop_generator(coef, it)
            if not bool(torch.isfinite(Lc).all()):
                raise hist.fail(f"KPI iteration {it}: closed-loop generator is not finite", it, None, sched)
            spec = self.spectrum(Lc)
            s = float(spec.real.max()) - self.gamma  # the abscissa of the discounted generator Lc - gamma I
            stabilising = s < 0.0 or self.discount.mode == "fixed"  # "fixed": the spectrum is not a test
            lam, sched = discount_for(self.discount, self.options.strict, it, s, sched, hist, spec)
            W, res, new_coef = self._evaluate_and_improve(Lc, coef, lam, it, hist, spec)
            change = math.inf if not hist.values else float((W - hist.values[-1]).norm() / max(1.0, float(W.norm())))
            hist.record(W, new_coef, lam, s, change, res, spec)
            info = {"iteration": it, "W": W, "k": new_coef, "change": change, "spectral_abscissa": s, "lambda": lam,
                    "stabilising": stabilising, "residual": res}
            for cb in callbacks:
                cb(info)
            coef = new_coef
            if lam == 0.0 and stabilising and change < self.options.tol:
                return True
            sched = next_schedule(self.discount, lam)
        return False

    def _evaluate_and_improve(self, Lc: Tensor, coef: Tensor, lam: float, it: int, hist: _History,
                              spec: Tensor) -> tuple[Tensor, float, Tensor]:
        """``(W, relative residual, improved policy)`` of the policy ``coef`` with closed loop ``Lc``."""
        b = self.cost_coefficients(coef)
        W, res = self.evaluate(Lc, b, lam + self.gamma)
        if not bool(torch.isfinite(W).all()) or float(W.abs().max()) > _W_MAX:
            wmax = float(W.abs().max())
            raise hist.fail(f"KPI iteration {it}: value coefficients blew up (|W|max = {wmax:.3g})", it, spec, lam)
        new_coef = self.improve(W)
        if not bool(torch.isfinite(new_coef).all()):
            raise hist.fail(f"KPI iteration {it}: improved policy is not finite", it, spec, lam)
        return W, res, new_coef

    def _result(self, hist: _History, converged: bool, final_s: float) -> KPIResult:
        return KPIResult(
            basis=self.basis,
            policy_basis=self.policy_basis,
            W=hist.values[-1],
            policy_coef=hist.policies[-1],
            history=KPIHistory(
                values=torch.stack(hist.values),
                policies=torch.stack(hist.policies),
                lambdas=torch.tensor(hist.lambdas, dtype=self.dtype),
                spectral_abscissa=torch.tensor(hist.abscissae, dtype=self.dtype),
                changes=torch.tensor(hist.changes, dtype=self.dtype),
                residuals=torch.tensor(hist.residuals, dtype=self.dtype),
                spectra=hist.spectra,
            ),
            converged=converged,
            final_spectral_abscissa=final_s,
            meta={"closed_loop": self.options.closed_loop, "evaluation": self.options.evaluation,
                  "discount": self.discount.mode, "n_states": int(self.X.shape[0]), **self._data_meta},
        )

    def monte_carlo_check(self, policy: nn.Module) -> dict[str, float]:
        """Simulate the closed loop on the true SDE from ``x0 ~ U(box)`` (``check.paths`` paths, horizon
        ``check.T``, step ``check.dt`` or the data step): share of diverged paths, share ending within 5% of the
        box size of the origin, mean cost (:func:`~sdeoc_torch.control.closed_loop.checked_closed_loop`)."""
        return checked_closed_loop(self.system, policy, self.check, self.dt, self.design.seed, dtype=self.dtype,
                                   device=self.device)


def _given_generators(generators: Any, states: Any, K: int, system: Any,
                      device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """``(L0, Lg, X)`` float64 on ``device`` from given Koopman generators and sample states, checked."""
    if getattr(generators, "kind", None) != "koopman":
        raise ValidationError("generators must be TransferGenerators of kind 'koopman' (L0, Lg on the value basis), "
                              f"got {getattr(generators, 'kind', type(generators).__name__)!r}: estimate them with "
                              "kind='koopman'")
    L0, Lg = (t.to(dtype=torch.float64, device=device) for t in (generators.M0, generators.Mg))
    if L0.shape != (K, K) or Lg.shape != (system.m, K, K):
        raise ValidationError(f"generators must have L0 ({K}, {K}) and Lg ({system.m}, {K}, {K}) for this basis and "
                              f"system, got {tuple(L0.shape)} and {tuple(Lg.shape)}")
    X = as_states(states, system.n, "states", dtype=torch.float64).to(device)
    return L0, Lg, X


def _cholesky(G: Tensor, what: str) -> Tensor:
    L, info = torch.linalg.cholesky_ex(G)
    if int(info) != 0:
        raise ValidationError(
            f"{what} is singular (basis functions linearly dependent on the data?); pass reg > 0 or more states"
        )
    return L


def _solve(M: Tensor, rhs: Tensor) -> Tensor:
    try:
        return torch.linalg.solve(M, rhs)
    except RuntimeError:  # exactly singular: fall back to the minimum-norm least-squares solution
        return torch.linalg.lstsq(M, rhs[:, None]).solution[:, 0]
