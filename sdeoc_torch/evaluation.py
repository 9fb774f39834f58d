"""The judging protocol every controller in the project is scored with (docs/JUDGING.md).

:func:`evaluate_controllers`:

* initial states ``x0 ~ Uniform(D)`` (D = ``system.box``), drawn from ``seed`` (or given);
* Monte Carlo on the true SDE (:func:`sdeoc_torch.data.simulate`, Euler-Maruyama with a fine step ``dt``, horizon
  ``T``), in batches of paths so that memory does not grow with ``n_paths`` or ``T``;
* common random numbers: every controller sees the same ``x0`` and the same Brownian increments (per batch one
  seed derived from ``(seed, batch index)``; ``simulate`` draws one ``randn(P, p)`` per step independently of the
  controller);
* the reference: the system's exact optimal law where it declares one (``analytic_exact``, any dimension:
  :class:`~sdeoc_torch.exact.ExactReference`), else the grid-HJB optimal policy
  (:func:`sdeoc_torch.reference.solve_hjb_grid`, or :func:`sdeoc_torch.reference_wide.solve_hjb_wide` for a
  diffusion whose cross terms Kushner's scheme cannot represent), simulated on the same noise, giving ``J*``; scores are
  ``J / J*`` with a paired (delta-method) standard error, plus the mean of the reference value ``V(x0)`` as a
  cross-check of ``J*``;
* the share of paths that end near the origin, ``|x_T|_2 < tol`` (default ``tol = 0.05 * min half-width of D``),
  counting diverged paths as not stabilised;
* diverged paths (``simulate`` flags a path when ``|x|_inf`` exceeds its bound, default 100 x the box size, or turns
  non-finite) are never dropped: their cost is the cost accumulated until divergence, so ``J`` is then a *lower
  bound* on the true cost, and the score says so in ``notes``.

The horizon truncates the infinite-horizon cost: ``J`` is ``E int_0^T``; choose ``T`` so that ``V(x_T)`` is negligible
(the stabilised share and ``mean_final_norm`` tell).

Baselines: :func:`lqr_of_linearization` (continuous-time LQR of the linearisation at the origin, Q = Hessian of q / 2,
R = r I), :func:`analytic_controller` (the system's closed-form law, deterministic optimum where one exists) and
:func:`baseline_controllers` (any of :data:`BASELINES`, each where it exists).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
import torch
from torch import Tensor

from ._validation import as_states, check_int, check_positive
from .control.lqr import LinearFeedback
from .data import simulate
from .errors import SolverError, ValidationError
from .exact import AnalyticController, ExactErrors, ExactReference, exact_law_errors
from .reference import HJBSolution
from .reference_wide import solve_reference
from .systems import noise_vanishes_at_origin

__all__ = [
    "ControllerScore",
    "ReferenceComparison",
    "ReferenceScore",
    "EvaluationResult",
    "LinearFeedback",
    "AnalyticController",
    "evaluate_controllers",
    "lqr_of_linearization",
    "analytic_controller",
    "baseline_controllers",
    "BASELINES",
    "REFERENCE_NAME",
    "EXACT_NAME",
    "ExactReference",
    "ExactErrors",
    "exact_law_errors",
]

#: name under which the grid-HJB policy appears in the scores
REFERENCE_NAME = "hjb_grid"

#: name under which the exact optimal law appears in the scores when it is the reference
EXACT_NAME = "exact_optimum"

#: the baselines :func:`baseline_controllers` can build
BASELINES = ("lqr_linearization", "lqr_stochastic", "analytic", "hjb")

# what a baseline raises when it does not exist for the system (not stabilisable, no closed form, no Riccati root)
_UNAVAILABLE = (SolverError, NotImplementedError, ValidationError)


# ---------------------------------------------------------------------------------------------------------------
# baselines
# ---------------------------------------------------------------------------------------------------------------


def lqr_of_linearization(system: Any) -> LinearFeedback:
    """Continuous-time LQR of the linearisation at the origin: ``u = -K x``, ``K = R^{-1} B' P``.

    ``A, B`` from ``system.linearization()``, ``Q = hess q(0) / 2`` (autograd), ``R = r I``, P from
    :func:`scipy.linalg.solve_continuous_are`. The noise is ignored (the deterministic LQR). When ``B = 0`` at the
    origin (e.g. luo2d_kpi, g(0) = 0) and A is Hurwitz the stabilising solution is the Lyapunov one and ``K = 0``.

    Returns: :class:`LinearFeedback` with buffers ``K (m, n)`` and ``P (n, n)``.
    Raises: :class:`SolverError` when ``(A, B)`` is not stabilisable.
    """
    A, B = system.linearization()
    A = np.asarray(torch.as_tensor(A, dtype=torch.float64), dtype=float)
    B = np.asarray(torch.as_tensor(B, dtype=torch.float64), dtype=float).reshape(A.shape[0], -1)
    x0 = torch.zeros(system.n, dtype=torch.float64)
    H = torch.autograd.functional.hessian(lambda z: system.q(z.unsqueeze(0)).squeeze(0), x0)
    Q = 0.5 * np.asarray(H, dtype=float)
    Q = 0.5 * (Q + Q.T)
    R = float(system.r) * np.eye(B.shape[1])
    if np.abs(B).max() == 0.0:
        if np.linalg.eigvals(A).real.max() >= 0:
            raise SolverError("lqr_of_linearization: B = 0 at the origin and A is not Hurwitz: not stabilisable")
        P = scipy.linalg.solve_continuous_lyapunov(A.T, -Q)
        K = np.zeros((B.shape[1], A.shape[0]))
    else:
        try:
            P = scipy.linalg.solve_continuous_are(A, B, Q, R)
        except (np.linalg.LinAlgError, ValueError) as e:
            raise SolverError(f"lqr_of_linearization: (A, B) not stabilisable (no stabilising ARE root): {e}") from e
        K = np.linalg.solve(R, B.T @ P)
    return LinearFeedback(torch.from_numpy(K), P=torch.from_numpy(np.asarray(P)))


def analytic_controller(system: Any) -> AnalyticController | None:
    """The system's closed-form law as a controller, or None when it has none (NotImplementedError, or a
    SolverError when the closed form does not exist for these parameters)."""
    try:
        system.analytic_policy(torch.zeros(1, system.n, dtype=torch.float64))
    except (NotImplementedError, SolverError):
        return None
    return AnalyticController(system)


def baseline_controllers(
    system: Any,
    names: Sequence[str] = ("lqr_linearization", "analytic"),
    reference: HJBSolution | None = None,
    notes: list[str] | None = None,
) -> dict[str, Callable[[Tensor], Tensor]]:
    """The baseline controllers ``names`` of ``system``, ``{name: controller}`` in the order of ``names``.

    Names (:data:`BASELINES`): ``"lqr_linearization"`` (:func:`lqr_of_linearization`, the deterministic LQR of the
    linearisation), ``"lqr_stochastic"`` (``LinearFeedback(K)`` with ``K`` from ``system.stochastic_lqr()``, the
    LQR of the linearisation with its multiplicative noise), ``"analytic"`` (:func:`analytic_controller`, where the
    system has a closed form) and ``"hjb"`` (``reference.controller()``, the policy of a grid reference).

    A baseline that does not exist for this system (SolverError, NotImplementedError or ValidationError while
    building it; ``"hjb"`` without ``reference``) is left out and, when ``notes`` is a list, the line
    ``"<name> baseline unavailable: <reason>"`` is appended to it.

    Raises: :class:`ValidationError` for a name not in :data:`BASELINES`, a ``reference`` that is not an
    :class:`HJBSolution` or ``notes`` that is not a list.
    """
    names = (names,) if isinstance(names, str) else tuple(names)
    unknown = [nm for nm in names if nm not in BASELINES]
    if unknown:
        raise ValidationError(f"unknown baseline(s) {unknown}; choose from {BASELINES}")
    if reference is not None and not isinstance(reference, HJBSolution):
        raise ValidationError(f"reference must be an HJBSolution or None, got {type(reference).__name__}")
    if notes is not None and not isinstance(notes, list):
        raise ValidationError(f"notes must be a list (lines are appended to it) or None, got {type(notes).__name__}")
    out: dict[str, Callable[[Tensor], Tensor]] = {}
    for name in names:
        if name == "hjb" and reference is None:
            reason = "no grid reference (HJBSolution) was given"
        else:
            try:
                out[name] = _baseline(system, name, reference)
                continue
            except _UNAVAILABLE as e:
                reason = str(e) or type(e).__name__
        if notes is not None:
            notes.append(f"{name} baseline unavailable: {reason}")
    return out


def _baseline(system: Any, name: str, reference: HJBSolution | None) -> Callable[[Tensor], Tensor]:
    """One baseline of :func:`baseline_controllers`; raises one of ``_UNAVAILABLE`` when it does not exist."""
    if name == "lqr_linearization":
        return lqr_of_linearization(system)
    if name == "lqr_stochastic":
        K, _ = system.stochastic_lqr()
        return LinearFeedback(K)
    if name == "analytic":
        system.analytic_policy(torch.zeros(1, system.n, dtype=torch.float64))  # raises where there is no closed form
        return AnalyticController(system)
    assert name == "hjb" and reference is not None
    return reference.controller()


# ---------------------------------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReferenceComparison:
    """A controller's cost against the reference optimum ``J*``, paired on the same x0 and noise.

    Attributes:
        ratio: ``J / J*``; ratio_stderr its paired delta-method standard error.
        diff: ``J - J*``; diff_stderr the paired standard error (common random numbers make it small).
    """

    ratio: float
    ratio_stderr: float
    diff: float
    diff_stderr: float


@dataclass
class ControllerScore:
    """Monte Carlo score of one controller (all on the same x0 and noise).

    Attributes:
        name: controller name.
        J: mean closed-loop cost ``E int_0^T q + r|u|^2 dt``; J_stderr its standard error.
        comparison: the paired comparison with ``J*`` (:class:`ReferenceComparison`; None without reference);
            its fields ``ratio``, ``ratio_stderr``, ``diff`` and ``diff_stderr`` are also readable (read-only, None
            without reference) as attributes of the score itself.
        stabilised: share of paths with ``|x_T| < tol`` and not diverged.
        n_diverged: paths flagged diverged by ``simulate`` (cost counted until divergence).
        J_non_diverged: mean cost over the non-diverged paths only (NaN when all diverged).
        mean_final_norm: mean ``|x_T|`` over the non-diverged paths.
        runtime_s: simulation wall time.
        notes: warnings (divergence, lower bound).
    """

    name: str
    J: float
    J_stderr: float
    comparison: ReferenceComparison | None
    stabilised: float
    n_diverged: int
    n_paths: int
    J_non_diverged: float
    mean_final_norm: float
    runtime_s: float
    notes: list[str] = field(default_factory=list)

    # The comparison's fields stay readable under their names from before the grouping (callers, tests, table()).
    @property
    def ratio(self) -> float | None:
        return None if self.comparison is None else self.comparison.ratio

    @property
    def ratio_stderr(self) -> float | None:
        return None if self.comparison is None else self.comparison.ratio_stderr

    @property
    def diff(self) -> float | None:
        return None if self.comparison is None else self.comparison.diff

    @property
    def diff_stderr(self) -> float | None:
        return None if self.comparison is None else self.comparison.diff_stderr

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable flat dict: the keys and order of the score before ``comparison`` grouped four of
        them (saved metrics files stay readable by the same keys)."""
        return {
            "name": self.name,
            "J": self.J,
            "J_stderr": self.J_stderr,
            "ratio": self.ratio,
            "ratio_stderr": self.ratio_stderr,
            "diff": self.diff,
            "diff_stderr": self.diff_stderr,
            "stabilised": self.stabilised,
            "n_diverged": self.n_diverged,
            "n_paths": self.n_paths,
            "J_non_diverged": self.J_non_diverged,
            "mean_final_norm": self.mean_final_norm,
            "runtime_s": self.runtime_s,
            "notes": list(self.notes),
        }


@dataclass
class ReferenceScore:
    """The reference optimum: ``J*`` (Monte Carlo of the reference policy on the same noise) and its diagnostics.

    Attributes:
        J_star, J_star_stderr: Monte Carlo cost of the reference policy (the grid-HJB policy, or the exact law).
        value_mean, value_stderr: mean of the reference value ``V(x0)`` over the same x0 (its own prediction of J*;
            the grid value has an O(h) upwind bias, and the MC a truncation at T and the Euler-Maruyama bias, so
            expect agreement to a few % for the grid and closer for the exact value).
        solver: :meth:`HJBSolution.summary` of the solve, or :meth:`ExactReference.summary`.
        kind: ``"grid_hjb"`` or ``"exact"``.
    """

    J_star: float
    J_star_stderr: float
    value_mean: float
    value_stderr: float
    solver: dict[str, Any]
    kind: str = "grid_hjb"


@dataclass
class EvaluationResult:
    """Outcome of :func:`evaluate_controllers`. ``result[name]`` gives a :class:`ControllerScore`."""

    system: str
    settings: dict[str, Any]
    scores: dict[str, ControllerScore]
    reference: ReferenceScore | None
    runtime_s: float

    def __getitem__(self, name: str) -> ControllerScore:
        return self.scores[name]

    def __contains__(self, name: object) -> bool:
        return name in self.scores

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict (floats, ints, strings, lists; NaN stays NaN)."""
        return {
            "system": self.system,
            "settings": dict(self.settings),
            "reference": None if self.reference is None else asdict(self.reference),
            "scores": {k: v.to_dict() for k, v in self.scores.items()},
            "runtime_s": self.runtime_s,
        }

    def table(self) -> str:
        """A fixed-width text table: J +- se, J/J* +- se, stabilised share, diverged count, time."""
        s = self.settings
        head = (
            f"{self.system}: n_paths={s['n_paths']}, T={s['T']}, dt={s['dt']}, seed={s['seed']}, "
            f"tol={s['tol']:.3g}"
        )
        if self.reference is not None:
            ref = self.reference
            exact = ref.kind == "exact"
            head += (
                f"\n  J* (MC of {'the exact optimal law' if exact else 'grid-HJB policy'}) = {ref.J_star:.5g}"
                f" +- {ref.J_star_stderr:.2g}; mean {'V*' if exact else 'V_grid'}(x0) = {ref.value_mean:.5g}"
                f" +- {ref.value_stderr:.2g}"
            )
        cols = f"  {'controller':<22} {'J':>12} {'+-se':>9} {'J/J*':>9} {'+-se':>9} {'stab %':>7} {'div':>6} {'s':>7}"
        lines = [head, cols, "  " + "-" * (len(cols) - 2)]
        for sc in self.scores.values():
            ratio = f"{sc.ratio:9.5f}" if sc.ratio is not None else f"{'-':>9}"
            rse = f"{sc.ratio_stderr:9.1e}" if sc.ratio_stderr is not None else f"{'-':>9}"
            lines.append(
                f"  {sc.name:<22} {sc.J:12.5g} {sc.J_stderr:9.2g} {ratio} {rse} {100 * sc.stabilised:7.2f} "
                f"{sc.n_diverged:6d} {sc.runtime_s:7.1f}"
            )
            for note in sc.notes:
                lines.append(f"    note: {note}")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.table()


# ---------------------------------------------------------------------------------------------------------------
# the protocol
# ---------------------------------------------------------------------------------------------------------------


def _derived_seed(seed: int, *ids: int) -> int:
    """A 63-bit seed from ``(seed, *ids)`` (independent streams for x0 and for each batch's noise)."""
    state = np.random.SeedSequence([int(seed), 7919, *(int(i) for i in ids)]).generate_state(1, dtype=np.uint64)
    return int(state[0] >> np.uint64(1))


def evaluate_controllers(
    system: Any,
    controllers: Mapping[str, Callable[[Tensor], Tensor]],
    n_paths: int = 10_000,
    T: float = 10.0,
    dt: float = 1e-3,
    seed: int = 0,
    reference: HJBSolution | ExactReference | bool = True,
    x0: Tensor | None = None,
    tol: float | None = None,
    batch_size: int = 16_384,
    divergence_bound: float | None = None,
    device: torch.device | str | None = None,
) -> EvaluationResult:
    """Score controllers by the judging protocol (docs/JUDGING.md; the module docstring sums it up).

    Args:
        system: the true SDE (a ``ControlAffineSDE``).
        controllers: ``{name: callable (B, n) -> (B, m)}`` (``nn.Module`` welcome). The names ``"hjb_grid"`` and
            ``"exact_optimum"`` are reserved for the reference.
        n_paths: Monte Carlo paths (shared by all controllers).
        T, dt: horizon and Euler-Maruyama step.
        seed: seeds x0 (when not given) and the noise of every batch.
        reference: the reference the scores are relative to, one of
            ``True`` (default): the system's exact optimum when its ``analytic_exact`` is true (in any dimension;
            scored as ``"exact_optimum"``), else a grid-HJB solve, ``solve_reference(system)``
            (:mod:`sdeoc_torch.reference_wide`: 4001 nodes in 1-D and 201 per dimension otherwise, Kushner's scheme
            or, where the diffusion's cross terms refuse it, the wide stencil); a solved
            :class:`HJBSolution` or an :class:`~sdeoc_torch.exact.ExactReference`: used as given (other grid
            settings: pass ``reference=solve_hjb_grid(system, ...)``); ``False``: no reference, so no ratios and
            no reference score. ``None`` is refused (ValidationError) rather than read as either: say True or
            False.
        x0: optional ``(n_paths, n)`` initial states (default Uniform(D) from ``seed``).
        tol: stabilised means ``|x_T|_2 < tol`` (default 0.05 x the smallest half-width of D; infinite when the
            noise does not vanish at the origin: stabilised then means "did not diverge"). The cost is discounted
            by the system's ``discount`` (:func:`~sdeoc_torch.data.simulate`), and so is the reference's.
        batch_size: paths per ``simulate`` call (memory ~ batch_size x (n + m + p) per tensor; independent of T).
        divergence_bound: passed to ``simulate`` (default there: 100 x the largest |box| coordinate).
        device: where to simulate (default: CPU).

    Returns:
        :class:`EvaluationResult`; the reference policy's own score is ``result["hjb_grid"]`` (grid) or
        ``result["exact_optimum"]`` (exact), ratio 1.
    """
    t0 = time.perf_counter()
    _check_arguments(controllers, reference)
    cfg = _Protocol.checked(system, n_paths, T, dt, seed, batch_size, tol, device, divergence_bound)
    n_paths = cfg.n_paths
    x0_given = x0 is not None
    x0 = _initial_states(cfg.box, int(system.n), n_paths, cfg.seed, x0)
    ref = _solved_reference(system, reference)

    ref_name = EXACT_NAME if isinstance(ref, ExactReference) else REFERENCE_NAME
    runs: dict[str, Callable[[Tensor], Tensor]] = {}
    if ref is not None:
        runs[ref_name] = ref.controller().to(cfg.device)
    runs.update(controllers)
    sims = _simulate_all(system, runs, x0, cfg)

    ref_score = None
    c_ref = None
    if ref is not None:
        c_ref = sims.cost[ref_name]
        v0 = ref.value(x0)
        ref_score = ReferenceScore(
            J_star=float(c_ref.mean()),
            J_star_stderr=_stderr(c_ref, n_paths),
            value_mean=float(v0.mean()),
            value_stderr=_stderr(v0, n_paths),
            solver=ref.summary(),
            kind="exact" if isinstance(ref, ExactReference) else "grid_hjb",
        )
    scores = {name: _score(name, sims, c_ref, cfg.tol, n_paths, name == ref_name) for name in runs}
    return EvaluationResult(
        system=str(getattr(system, "name", type(system).__name__)),
        settings=cfg.settings(x0_given),
        scores=scores,
        reference=ref_score,
        runtime_s=time.perf_counter() - t0,
    )


# ---------------------------------------------------------------------------------------------------------------
# the steps of the protocol
# ---------------------------------------------------------------------------------------------------------------


def _check_arguments(controllers: Any, reference: Any) -> None:
    """The controllers (names, callables) and the reference choice, before anything is solved or simulated."""
    if not isinstance(reference, (HJBSolution, ExactReference, bool)):
        raise ValidationError("reference must be a solved HJBSolution, an ExactReference, True (the exact optimum "
                              "where the system declares one, else the default grid reference) or False (no "
                              f"reference), got {type(reference).__name__}")
    if not isinstance(controllers, Mapping):
        raise ValidationError(f"controllers must be a dict name -> callable, got {type(controllers).__name__}")
    for name, c in controllers.items():
        if not isinstance(name, str) or not name:
            raise ValidationError(f"controllers keys must be non-empty strings, got {name!r}")
        if name in (REFERENCE_NAME, EXACT_NAME):
            raise ValidationError(f"controllers: the name {name!r} is reserved for the reference policy")
        if not callable(c):
            raise ValidationError(f"controllers[{name!r}] must be callable (B, n) -> (B, m)")
    if not controllers and reference is False:
        raise ValidationError("controllers is empty and reference is False: nothing to evaluate")


@dataclass(frozen=True)
class _Protocol:
    """The checked settings of one :func:`evaluate_controllers` call."""

    n_paths: int
    T: float
    dt: float
    seed: int
    batch_size: int
    tol: float
    box: Tensor
    device: torch.device
    divergence_bound: float | None

    @staticmethod
    def checked(system: Any, n_paths: int, T: float, dt: float, seed: int, batch_size: int,
                tol: float | None, device: torch.device | str | None, divergence_bound: float | None) -> _Protocol:
        n_paths = check_int(n_paths, "n_paths")
        T = check_positive(T, "T")
        dt = check_positive(dt, "dt")
        if dt > T:
            raise ValidationError(f"dt must be <= T, got dt = {dt}, T = {T}")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ValidationError(f"seed must be an integer, got {seed!r}")
        batch_size = check_int(batch_size, "batch_size")
        box = system.box.to(torch.float64)
        half = 0.5 * (box[:, 1] - box[:, 0])
        if tol is None:
            # with noise that does not vanish at the origin no law holds the state there: "stabilised" then
            # means "did not diverge" (docs/JUDGING.md)
            vanishes = noise_vanishes_at_origin(system)
            tol = 0.05 * float(half.min()) if vanishes else math.inf
        else:
            tol = check_positive(tol, "tol")
        dev = torch.device("cpu") if device is None else torch.device(device)
        return _Protocol(n_paths, T, dt, seed, batch_size, tol, box, dev, divergence_bound)

    def settings(self, x0_given: bool) -> dict[str, Any]:
        """The settings as :attr:`EvaluationResult.settings` reports them."""
        return {
            "n_paths": self.n_paths,
            "T": self.T,
            "dt": self.dt,
            "seed": self.seed,
            "tol": self.tol,
            "batch_size": self.batch_size,
            "x0": "given" if x0_given else "uniform(D)",
            "box": self.box.tolist(),
            "divergence_bound": self.divergence_bound,
            "device": str(self.device),
        }


def _initial_states(box: Tensor, n: int, n_paths: int, seed: int, x0: Tensor | None) -> Tensor:
    """The given ``x0`` (checked) or ``n_paths`` states uniform in ``box`` from their own stream of ``seed``."""
    if x0 is None:
        gen = torch.Generator(device="cpu")
        gen.manual_seed(_derived_seed(seed, 0))
        return box[:, 0] + (box[:, 1] - box[:, 0]) * torch.rand(n_paths, n, generator=gen, dtype=torch.float64)
    x0 = as_states(x0, n, "x0", dtype=torch.float64)
    if x0.shape[0] != n_paths:
        raise ValidationError(f"x0 must have n_paths = {n_paths} rows, got {x0.shape[0]}")
    return x0


def _solved_reference(system: Any, reference: HJBSolution | ExactReference | bool
                      ) -> HJBSolution | ExactReference | None:
    """The reference to score against (checked by :func:`_check_arguments`): the given one; for True the exact
    optimum where the system declares one, else a fresh grid solve; none for False."""
    if isinstance(reference, (HJBSolution, ExactReference)):
        return reference
    if not reference:
        return None
    if bool(getattr(system, "analytic_exact", False)):
        return ExactReference(system)
    return solve_reference(system)  # Kushner's grid, or the wide stencil where cross-diffusion refuses Kushner's


@dataclass
class _Simulations:
    """Per controller name: costs ``(P,)``, final states ``(P, n)``, divergence flags ``(P,)`` (CPU) and the
    simulation wall time."""

    cost: dict[str, Tensor]
    final: dict[str, Tensor]
    diverged: dict[str, Tensor]
    times: dict[str, float]


def _simulate_all(system: Any, runs: Mapping[str, Callable[[Tensor], Tensor]], x0: Tensor, cfg: _Protocol
                  ) -> _Simulations:
    """Every controller on the same batches of ``x0`` and the same noise (one seed per batch)."""
    n_paths, batch_size, dev = x0.shape[0], cfg.batch_size, cfg.device
    costs: dict[str, list[Tensor]] = {k: [] for k in runs}
    finals: dict[str, list[Tensor]] = {k: [] for k in runs}
    divs: dict[str, list[Tensor]] = {k: [] for k in runs}
    times = dict.fromkeys(runs, 0.0)
    for b, start in enumerate(range(0, n_paths, batch_size)):
        xb = x0[start : start + batch_size].to(dev)
        sb = _derived_seed(cfg.seed, 1, b)
        for name, ctrl in runs.items():
            ts = time.perf_counter()
            res = simulate(system, ctrl, xb, cfg.T, cfg.dt, seed=sb, divergence_bound=cfg.divergence_bound)
            times[name] += time.perf_counter() - ts
            costs[name].append(res.cost.detach().to("cpu", torch.float64))
            finals[name].append(res.x_final.detach().to("cpu", torch.float64))
            divs[name].append(res.diverged.detach().to("cpu"))
    return _Simulations(
        cost={k: torch.cat(v) for k, v in costs.items()},
        final={k: torch.cat(v) for k, v in finals.items()},
        diverged={k: torch.cat(v) for k, v in divs.items()},
        times=times,
    )


def _stderr(t: Tensor, n_paths: int) -> float:
    """Standard error of the mean of ``t`` (``n_paths`` samples); NaN for a single sample."""
    return float(t.std(unbiased=True) / math.sqrt(n_paths)) if t.numel() > 1 else float("nan")


def _score(name: str, sims: _Simulations, c_ref: Tensor | None, tol: float, n_paths: int,
           is_reference: bool = False) -> ControllerScore:
    """The score of controller ``name``; ratios and differences are paired with the reference costs ``c_ref``."""
    c, dv, xf = sims.cost[name], sims.diverged[name], sims.final[name]
    norm = xf.norm(dim=1)
    stab = (~dv) & (norm < tol)
    J = float(c.mean())
    comparison = None
    if c_ref is not None:
        js = float(c_ref.mean())
        ratio = J / js
        comparison = ReferenceComparison(
            ratio=ratio,
            # paired delta method: Var(mean(c) / mean(c*)) ~ Var(c - ratio c*) / (N J*^2)
            ratio_stderr=_stderr(c - ratio * c_ref, n_paths) / js,
            diff=J - js,
            diff_stderr=_stderr(c - c_ref, n_paths),
        )
    nd = int(dv.sum())
    notes = []
    if nd:
        notes.append(
            f"{nd} of {n_paths} paths diverged (counted as not stabilised; their cost is counted until divergence, "
            "so J is a lower bound)"
        )
    if is_reference and nd:
        notes.append("the reference policy itself diverged on some paths: J* is not an optimum there")
    ok = ~dv
    return ControllerScore(
        name=name,
        J=J,
        J_stderr=_stderr(c, n_paths),
        comparison=comparison,
        stabilised=float(stab.double().mean()),
        n_diverged=nd,
        n_paths=n_paths,
        J_non_diverged=float(c[ok].mean()) if bool(ok.any()) else float("nan"),
        mean_final_norm=float(norm[ok].mean()) if bool(ok.any()) else float("nan"),
        runtime_s=sims.times[name],
        notes=notes,
    )
