"""Koopman policy iteration as a pipeline (:class:`KPIControl`)."""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from typing import Any, cast

import torch
from torch import Tensor, nn

from ..bases import Basis
from ..basis_factories import BasisFactory, MonomialBasis, build_basis
from ..control.closed_loop import SELECTION_RULE, best_closed_loop, checked_closed_loop
from ..control.coverage import BoxWeight, CoveredController
from ..control.kpi import KoopmanPolicyIteration
from ..control.kpi_cost import Q_REPRESENTED
from ..errors import DivergenceError, ValidationError
from ..kpi_basis import KPIDictionary, with_cost_feature
from ..methods import INITIAL_POLICIES, initial_policy, local_lqr_from_transitions, stabilising_local_lqr
from ..options import (
    BasisSelection,
    DataDesign,
    DiscountOptions,
    EstimationOptions,
    LocalLQROptions,
    MonteCarloCheck,
    PolicyIterationOptions,
)
from ..plotting import plot_history, plot_value_iterations
from .base import EvaluationConfig, Pipeline, flat_options, jsonable
from .logged import LogSource
from .stages import Reporter, Stage, StepStage

__all__ = ["KPIControl", "KPI_MOVED_KEYS"]

#: the flat keys of version 0.1 and where they live now
KPI_MOVED_KEYS = {
    "dt": "design.dt", "n_states": "design.n_states", "n_realizations": "design.n_realizations",
    "common_noise": "design.common_noise", "seed": "design.seed", "closed_loop": "policy_iteration.closed_loop",
    "evaluation": "policy_iteration.evaluation", "series_terms": "policy_iteration.series_terms",
    "max_iter": "policy_iteration.max_iter", "tol": "policy_iteration.tol", "reg": "policy_iteration.reg",
    "zero_gradient": "policy_iteration.zero_gradient", "discount": "discount.mode", "lambda0": "discount.lambda0",
    "discount_decay": "discount.decay", "mc_paths": "check.paths",
}


#: past the box its value was fitted on (D, or the dictionary's larger box) the returned law is handed over to the
#: local LQR (``control.coverage.BoxWeight`` on that box, falling as a Gaussian of this share of each side): a
#: polynomial law can grow the wrong way outside it (benchmarks/RECIPES.md, "KPI's law past the box")
HANDOVER_SHARE = 0.1


def _default_basis(n: int) -> MonomialBasis:
    """The monomial value basis left out (n > 2, or a log): degree 1..4, 0..4 in 1-D (measured: 3 left a cubic
    system's law driving into its stable points, benchmarks/RECIPES.md)."""
    return MonomialBasis(degree=(0, 4), include_constant=True) if n == 1 else MonomialBasis((1, 4))


@dataclass(frozen=True)
class _Resolved:
    """What a KPIControl run uses, with every field the config left out filled (:meth:`KPIControl.resolve`)."""

    basis: BasisFactory | nn.Module
    k0: str
    options: PolicyIterationOptions
    discount: DiscountOptions
    check: MonteCarloCheck


#: the first discount of the recipe's fixed schedule retried once when no candidate passes its check (the schedule
#: starts at 3 by default, :mod:`sdeoc_torch.control.kpi_discount`): a heavily discounted first evaluation can give a
#: myopic first improvement that leaves the stabilising set for good (benchmarks/RECIPES.md, "Two systems written
#: after this session's changes")
RETRY_LAMBDA0 = 1.0

#: the dictionary recipe's check of the returned law on paths (the spectrum tests nothing there): how many, and the
#: share that must end near the origin when the noise vanishes there
DICTIONARY_CHECK_PATHS = 256
DICTIONARY_NEAR_ORIGIN = 0.99


class KPIControl(Pipeline):
    """Koopman policy iteration (:class:`sdeoc_torch.control.KoopmanPolicyIteration`) as a pipeline.

    Stages: ``identify`` (generators from the design's data), ``policy_iteration``, then the common evaluation.

    Args:
        basis: value basis (default: :class:`~sdeoc_torch.kpi_basis.KPIDictionary` for n <= 2, monomials of degree
            1..4 otherwise; with a log monomials of degree 0..4 in 1-D, 1..4 otherwise).
        policy_basis: basis of the policy (default: the value basis).
        k0: initial policy: "zero", "lqr" (the stochastic LQR of the linearisation), "local_lqr" (the local LQR
            fitted from data), "stabilising_lqr" (that LQR with its state weight raised until its closed loop
            passes the check on the simulator: :func:`~sdeoc_torch.methods.stabilising_local_lqr`) or "analytic".
        design: the one-step data (default: uniform states, the size of
            :data:`~sdeoc_torch.control.kpi.KPI_DESIGN_SIZE`, the rest from the recipe).
        policy_iteration, discount, check: :class:`~sdeoc_torch.options.PolicyIterationOptions`,
            :class:`~sdeoc_torch.options.DiscountOptions`, :class:`~sdeoc_torch.options.MonteCarloCheck`.

    Left out with the default basis (the dictionary recipe; designed data): ``k0 = "stabilising_lqr"``, the pointwise
    closed loop (:mod:`sdeoc_torch.control.kpi_pointwise`) on the design's u = +-a data, the fixed discount
    schedule (``mode = "fixed"``: the projected spectrum of an RBF dictionary is no stability test) and a Monte
    Carlo check of the returned law on :data:`DICTIONARY_CHECK_PATHS` paths (at most 1% diverged and, with noise
    that vanishes at 0, :data:`DICTIONARY_NEAR_ORIGIN` of them near the origin); where the default basis does not hold
    q, q itself is one more value function and the law is fitted in the default basis
    (:func:`~sdeoc_torch.kpi_basis.with_cost_feature`; the value is then not saved). A config naming its basis, or
    a log regressed directly (``data.model = "generators"``): ``k0 = "zero"`` and the option classes' defaults; a
    named basis that does not hold q within ``policy_iteration.q_tol`` (where KPI would refuse q) gets q itself as
    one more value function the same way (a cost that is not a polynomial: docs/BAD_INPUT.md). Every returned law
    is handed over past the box it was fitted on to the local LQR the run fits (:data:`HANDOVER_SHARE`).
        recipe: "plant" or "paper" (:data:`~sdeoc_torch.options.RECIPES`): fills every field of ``design`` the
            config leaves out (None: the design keeps its own ``recipe``, "plant" by default).
        estimation: the estimator of the generators from a log regressed directly (:meth:`use_log`; default EDMD,
            ``reg`` of ``policy_iteration``, no mass correction); with designed data ``generators: model`` takes
            the pointwise rows from the system's own fields, else the data's.
        selection: the default dictionary's monomial degrees, then its box (``value_scales``), chosen by the
            closed loop on the simulator (:class:`~sdeoc_torch.options.BasisSelection`; by default with designed
            data in 1-D and 2-D). Each candidate runs ``identify`` and ``policy_iteration``, the later ones prefixed
            ``degree<lo>-<hi>_`` (on D) and ``box<scale>_`` (the degree kept so far on ``scale x D``), then
            ``selection`` keeps the best.

    With a log (``data.model = "sde"``, or the default "auto" when the fit does not miss the log) the stages are
    ``data``, ``sde_fit`` and the designed ones above, run on the SDE fitted to the log with the model's own
    pointwise rows (:mod:`sdeoc_torch.fitted_sde`). With ``data.model = "generators"`` (or "auto" after a fit that
    misses the log, after ``data`` and ``sde_fit``) they are ``data``, ``identify``, ``policy_iteration``: L0, Lg
    are estimated once from the training split and every policy's closed loop is their projection
    (``policy_iteration.closed_loop`` is "projected"); ``k0: lqr`` is the local LQR fitted on the log.
    """

    name = "kpi"

    def __init__(
        self,
        basis: BasisFactory | nn.Module | None = None,
        policy_basis: BasisFactory | nn.Module | None = None,
        k0: str | None = None,
        design: DataDesign = DataDesign(states="uniform"),
        policy_iteration: PolicyIterationOptions | None = None,
        discount: DiscountOptions | None = None,
        check: MonteCarloCheck | None = None,
        recipe: str | None = None,
        estimation: EstimationOptions | None = None,
        selection: BasisSelection = BasisSelection(),
    ) -> None:
        super().__init__()
        if k0 is not None and k0 not in INITIAL_POLICIES:
            raise ValidationError(f"k0 must be one of {INITIAL_POLICIES}, got {k0!r}")
        self.basis_spec, self.policy_basis_spec, self.k0 = basis, policy_basis, k0
        design = design.with_recipe(recipe)
        self.design, self.options, self.discount, self.check = design, policy_iteration, discount, check
        self.estimation, self.selection = estimation, selection
        if estimation is not None and estimation.generators == "fitted":
            raise ValidationError("KPIControl takes estimation.generators 'data' or 'model'; for KPI on an SDE fitted "
                                  "to a simulator, log it (sdeoc_torch.collect) and pass the log with --data")
        if (selection.degrees or selection.value_scales) and basis is not None:
            raise ValidationError("selection.degrees and selection.value_scales choose the degrees and the box of "
                                  "the default dictionary, and the config names its basis: remove them or the basis")
        self._candidates: dict[tuple[tuple[int, int], float], dict[str, Any]] = {}
        self.resolved: _Resolved | None = None
        self._value_saved = True  # False when the value basis carries q itself
        self._k0: tuple[Any] | None = None  # the first policy, once made
        self._fallback: nn.Module | None = None  # the local LQR the law is handed over to past the value box
        self._value_box: Tensor | None = None  # the box the value was fitted on (None: D)
        self.generators: Any = None
        self.basis: Basis | None = None
        self.result: Any = None

    def resolve(self, n: int) -> _Resolved:
        """The run's basis, ``k0`` and options for an ``n``-dimensional system (see the class docstring)."""
        # a log regressed directly has no per-state realisations for the pointwise closed loop: monomial defaults
        dictionary = self.basis_spec is None and self.regressed_log is None
        return _Resolved(
            basis=self.basis_spec if self.basis_spec is not None else (
                KPIDictionary() if dictionary and n <= 2 else _default_basis(n)),
            k0=self.k0 if self.k0 is not None else ("stabilising_lqr" if dictionary else "zero"),
            options=self.options if self.options is not None else PolicyIterationOptions(
                closed_loop="pointwise" if dictionary else "data"),
            discount=self.discount if self.discount is not None else DiscountOptions(
                mode="fixed" if dictionary else "auto"),
            check=self.check if self.check is not None else (
                MonteCarloCheck(paths=DICTIONARY_CHECK_PATHS, min_near_origin=DICTIONARY_NEAR_ORIGIN)
                if dictionary else MonteCarloCheck()))

    def use_model_generators(self) -> None:
        self.estimation = replace(self.estimation or EstimationOptions(), generators="model")

    def hparams(self) -> dict[str, Any]:
        r = self.resolved
        opts = (PolicyIterationOptions(), DiscountOptions(), MonteCarloCheck()) if r is None else (
            r.options, r.discount, r.check)
        return {"method": "kpi", "k0": self.k0 if r is None else r.k0,
                **flat_options(design=self.design, policy_iteration=opts[0], discount=opts[1], check=opts[2])}

    def method_stages(self, system: Any, reporter: Reporter) -> Iterator[Stage]:
        self.resolved = res = self.resolve(int(system.n))
        if self.regressed_log is not None:  # a log: L0, Lg once from it, the projected closed loop, no simulator
            basis, pbasis, _ = self._bases(system, res.basis)
            yield from self._logged_stages(system, basis, pbasis, self.regressed_log, reporter, res)
            return
        default = self.basis_spec is None
        degrees = self.selection.degrees_for(int(system.n), default, simulator=True)
        scales = self.selection.value_scales_for(int(system.n), default, simulator=True)
        if len(degrees) < 2 and len(scales) < 2:
            spec = (KPIDictionary(degree=degrees[0] if degrees else KPIDictionary().degree,
                                  scale=scales[0] if scales else 1.0) if degrees or scales else res.basis)
            yield from self._designed_stages(system, spec, res, reporter, "", None)
            return
        degrees = degrees or (KPIDictionary().degree,)
        yield from self._candidate_stages(system, res, reporter, degrees, scales or (1.0,), "")
        if self._retries_discount(res):  # no candidate passed: once more with a gentler first discount
            res = self.resolved = replace(res, discount=replace(res.discount, lambda0=RETRY_LAMBDA0))
            yield from self._candidate_stages(system, res, reporter, degrees, scales or (1.0,), "retry_")
        yield StepStage("selection", 1, lambda _: self._select(), finish=lambda: self._finish(system, reporter))

    def _candidate_stages(self, system: Any, res: _Resolved, reporter: Reporter, degrees: tuple[tuple[int, int], ...],
                          scales: tuple[float, ...], tag: str) -> Iterator[Stage]:
        """The dictionary's candidates: every degree on the first box, then each other box with the degree kept so
        far (one more candidate per box, not one per box and degree); stage names prefixed with ``tag``."""
        first, *others = scales
        for i, degree in enumerate(degrees):
            prefix = tag + ("" if i == 0 else f"degree{degree[0]}-{degree[1]}_")
            yield from self._designed_stages(system, KPIDictionary(degree=degree, scale=first), res, reporter,
                                             prefix, (degree, first))
        for scale in others:
            degree = self._best_degree()
            yield from self._designed_stages(system, KPIDictionary(degree=degree, scale=scale), res, reporter,
                                             f"{tag}box{scale:g}_", (degree, scale))

    def _retries_discount(self, res: _Resolved) -> bool:
        """Whether every candidate failed under the recipe's fixed schedule from its default first discount; then
        the failures are noted and the candidates cleared for the retry."""
        d = res.discount
        if self.discount is not None or d.mode != "fixed" or d.lambda0 is not None or self._scores():
            return False
        self.metrics.setdefault("notes", []).append(
            f"no candidate passed with the fixed discount schedule from its default first discount; retried from "
            f"lambda0 = {RETRY_LAMBDA0:g}. First round: " + "; ".join(
                f"degree {list(d_)}, box {sc:g}: {c['error']}" for (d_, sc), c in self._candidates.items()))
        self._candidates = {}
        return True

    def _bases(self, system: Any, spec: Any, q_tol: float = Q_REPRESENTED, box: Tensor | None = None
               ) -> tuple[Basis, Basis | None, bool]:
        """``(value basis, policy basis, value saved)``: q joins the value basis where the basis does not hold it
        (on states of ``box``, default D), within rounding for the default basis and within ``q_tol``
        (``policy_iteration.q_tol``, where KPI would otherwise refuse q) for a basis the config names; never on a
        log regressed directly."""
        # build_basis guarantees an nn.Module on R^n; KoopmanPolicyIteration refuses one that is not a Basis
        basis = cast(Basis, build_basis(spec, system, design=self.design))
        pbasis = None if self.policy_basis_spec is None else cast(Basis, build_basis(
            self.policy_basis_spec, system, "policy_basis", self.design))
        if self.regressed_log is not None:
            return basis, pbasis, True
        tol = Q_REPRESENTED if self.basis_spec is None else q_tol
        basis, base = with_cost_feature(basis, system, self.design.seed, tol, box)
        if base is None:
            return basis, pbasis, True
        return basis, base if pbasis is None else pbasis, False

    def _designed_stages(self, system: Any, spec: Any, res: _Resolved, reporter: Reporter, prefix: str,
                         candidate: tuple[tuple[int, int], float] | None) -> Iterator[Stage]:
        """``identify`` and ``policy_iteration`` on data from the simulator (names prefixed); for a candidate of
        the selection the law is scored instead of finished, and a DivergenceError is recorded, not raised. The
        states are drawn on the dictionary's box (:meth:`KPIDictionary.box`), D for any other basis."""
        box = spec.box(system) if isinstance(spec, KPIDictionary) else None  # None: the sampler's own box rule
        basis, pbasis, value_saved = self._bases(system, spec, res.options.q_tol, box)
        self._value_saved = value_saved
        # a known model's fields give the pointwise rows exactly; other closed loops draw their data from it
        model = (self.estimation is not None and self.estimation.generators == "model"
                 and res.options.closed_loop == "pointwise")
        kpi = KoopmanPolicyIteration(system, basis, self.design, res.options, res.discount, res.check,
                                     policy_basis=pbasis, generators="model" if model else "data", box=box)
        log_iteration = self._iteration_logger(reporter)

        def identify(_: int) -> dict[str, float]:
            kpi.identify()
            self.metrics["identify"] = {"diagnostics": kpi.diagnostics}  # moved to metrics["diagnostics"]
            return {"kpi/K": float(basis.K)}

        def iterate(_: int) -> dict[str, float]:
            self._designed_fallback(system, res, kpi.design)
            self._value_box = None if box is None else box.to(torch.float64)
            try:
                self.result = kpi.fit(self._first_policy(system, res, kpi.design), callback=log_iteration)
            except DivergenceError as e:
                if candidate is None:
                    raise self.on_fitted_model(e) from e
                self._candidates[candidate] = {"error": e, "K": int(basis.K), "box": self._value_box}
                return {}
            if candidate is not None:
                self._score_candidate(system, candidate, int(basis.K), value_saved)
            return {"kpi/iterations": float(self.result.iterations), "kpi/converged": float(self.result.converged)}

        yield StepStage(f"{prefix}identify", 1, identify)
        yield StepStage(f"{prefix}policy_iteration", 1, iterate,
                        finish=(lambda: self._finish(system, reporter)) if candidate is None else lambda: {})

    def _first_policy(self, system: Any, res: _Resolved, design: DataDesign) -> Any:
        """``k0`` of :func:`~sdeoc_torch.methods.initial_policy`, made once for all candidates; the gain ladder of
        "stabilising_lqr" goes to ``metrics["initial_policy"]``."""
        if self._k0 is None:
            if res.k0 == "stabilising_lqr":
                law, self.metrics["initial_policy"] = stabilising_local_lqr(system, design, res.check)
                self._k0 = (law,)
            else:
                self._k0 = (initial_policy(system, res.k0, design),)
        return self._k0[0]

    def _designed_fallback(self, system: Any, res: _Resolved, design: DataDesign) -> None:
        """The local LQR past the value box: the first policy when it is the gain ladder's law, else the ladder run
        for it."""
        if self._fallback is None:
            if res.k0 == "stabilising_lqr":
                self._fallback = self._first_policy(system, res, design)
            else:
                self._fallback = stabilising_local_lqr(system, design, res.check)[0]

    def _handed_over(self, system: Any, law: nn.Module) -> nn.Module:
        """``law`` on the box its value was fitted on (D unless the dictionary's box is larger), the local LQR
        past it (:data:`HANDOVER_SHARE`); ``law`` itself when there is none."""
        if self._fallback is None:
            return law
        box = torch.as_tensor(system.box, dtype=torch.float64) if self._value_box is None else self._value_box
        return CoveredController(law, self._fallback, BoxWeight(box, HANDOVER_SHARE * (box[:, 1] - box[:, 0])))

    def _score_candidate(self, system: Any, candidate: tuple[tuple[int, int], float], K: int,
                         value_saved: bool) -> None:
        score = checked_closed_loop(system, self._handed_over(system, self.result.policy()), self.selection.check,
                                    float(self.design.dt), self.design.seed)
        self._candidates[candidate] = {"score": score, "K": K, "result": self.result, "value_saved": value_saved,
                                       "identify": self.metrics["identify"], "box": self._value_box}

    def _scores(self) -> dict[tuple[tuple[int, int], float], dict[str, Any]]:
        """The closed-loop scores of the candidates scored so far (one whose policy iteration raised has none)."""
        return {key: c["score"] for key, c in self._candidates.items() if "score" in c}

    def _best_degree(self) -> tuple[int, int]:
        """The degree of the best candidate scored so far (the first one's when none was scored)."""
        scored = self._scores()
        return (best_closed_loop(scored) if scored else next(iter(self._candidates)))[0]

    def _select(self) -> dict[str, float]:
        """Keep the candidate with the fewest diverged paths, then the lowest mean cost (one that raised is left
        out; if all raised, the first one's error); report every one."""
        scored = self._scores()
        if not scored:
            first = next(iter(self._candidates.values()))["error"]
            raise self.on_fitted_model(first) from first
        best = best_closed_loop(scored)
        chosen = self._candidates[best]
        self.result, self._value_saved = chosen["result"], chosen["value_saved"]
        self._value_box = chosen["box"]
        self.metrics["identify"] = chosen["identify"]
        self.metrics["basis_selection"] = {
            "rule": SELECTION_RULE + "; a candidate whose policy iteration raised is left out",
            "chosen_degree": list(best[0]), "chosen_scale": best[1], "paths": self.selection.check.paths,
            "T": self.selection.check.T,
            "candidates": [{"degree": list(d), "scale": sc, "K": c["K"], **(c["score"] if "score" in c else
                                                                             {"error": str(c["error"])})}
                           for (d, sc), c in self._candidates.items()]}
        return {"selection/chosen_degree_hi": float(best[0][1]), "selection/chosen_scale": float(best[1])}

    @staticmethod
    def _iteration_logger(reporter: Reporter) -> Any:
        def log_iteration(info: Mapping[str, Any]) -> None:
            it = int(info["iteration"])
            for key in ("change", "spectral_abscissa", "lambda", "residual"):
                reporter.scalar(f"kpi/{key}", float(info[key]), it)
            reporter.scalar("kpi/stabilising", float(bool(info["stabilising"])), it)
            reporter.scalar("kpi/W_norm", float(torch.as_tensor(info["W"]).norm()), it)

        return log_iteration

    def _logged_stages(self, task: Any, basis: Basis, pbasis: Basis | None, source: LogSource,
                       reporter: Reporter, res: _Resolved) -> Iterator[Stage]:
        """``data`` (read and split the log), ``identify`` (Koopman L0, Lg, once, of the training transitions that
        start in the task's box: the value is fitted there, and monomial moments would be ruled by far excursions),
        ``policy_iteration`` (:meth:`KoopmanPolicyIteration.from_generators` on those states)."""
        if res.k0 in ("analytic", "stabilising_lqr"):
            raise ValidationError(f"k0 = {res.k0!r} needs the system (its closed-form law, or a simulator to check "
                                  "the law on), which a log does not give: use k0: zero or k0: lqr (the local LQR "
                                  "fitted on the log)")
        options = replace(res.options, closed_loop="projected")  # no simulator for fresh closed-loop data
        if options != res.options:
            self.metrics["notes"] = ["policy_iteration.closed_loop = 'data' needs a simulator: the log is used "
                                     "with the projected closed loop"]
        estimation = self.estimation if self.estimation is not None else EstimationOptions(
            estimator="edmd", reg=options.reg, mass_correction=False)
        holder: dict[str, Any] = {}

        def identify(_: int) -> dict[str, float]:
            rows = source.in_box(task.box)  # the value is fitted on D; far excursions would rule polynomial moments
            gens = source.generators(basis, "koopman", estimation.filled("koopman"), rows)
            self.generators, self.basis = gens, basis
            self.metrics["generators"] = jsonable(gens.metadata)
            self.metrics["data"] = {**source.summary(), "N_in_box": rows.N}
            holder["kpi"] = KoopmanPolicyIteration.from_generators(
                task, basis, gens, rows.x, options, res.discount, res.check, policy_basis=pbasis)
            return {"kpi/K": float(basis.K), "kpi/N_in_box": float(rows.N),
                    "generators/cond": float(gens.metadata["diagnostics"]["cond"])}

        def iterate(_: int) -> dict[str, float]:
            # the local LQR of the log's transitions near the origin: k0 "lqr", and the law past D
            try:
                self._fallback = local_lqr_from_transitions(task, source.splits()[0], LocalLQROptions()).controller
            except ValidationError:
                if res.k0 in ("lqr", "local_lqr"):
                    raise
                self.metrics.setdefault("notes", []).append(
                    "too few logged transitions near the origin for a local LQR: the law is not handed over past D")
            k0 = self._fallback if res.k0 in ("lqr", "local_lqr") else None
            try:
                self.result = holder["kpi"].fit(k0, callback=self._iteration_logger(reporter))
            except DivergenceError as e:
                raise self.on_fitted_model(e) from e
            return {"kpi/iterations": float(self.result.iterations), "kpi/converged": float(self.result.converged)}

        yield from source.data_stages(int(basis.K))
        yield StepStage("identify", 1, identify)
        yield StepStage("policy_iteration", 1, iterate, finish=lambda: self._finish(task, reporter))

    def held_out_generators(self) -> tuple[Any, Any] | None:
        return None if self.regressed_log is None or self.generators is None else (self.generators, self.basis)

    def _evaluation_figures(self, system: Any, reporter: Reporter, cfg: EvaluationConfig) -> dict[str, float]:
        out = super()._evaluation_figures(system, reporter, cfg)
        if self.reference is not None and self.result is not None:
            # redraw the iterates now that the grid reference exists (at sigma > 0 there is no analytic V*)
            iterates = [self.result.value_function(i) for i in range(self.result.iterations)]
            reporter.figure("figures/value_iterations", plot_value_iterations(
                iterates, system.box, reference=self.reference.value,
                title=f"{system.name}: KPI iterates W_i vs grid HJB"))
        return out

    def _finish(self, system: Any, reporter: Reporter) -> dict[str, float]:
        res = self.result
        self.controller = self._handed_over(system, res.policy())
        self.value = res.value_function() if self._value_saved else None
        if not self._value_saved:
            self.metrics.setdefault("notes", []).append(
                "the value basis holds q itself (CostFeature), which an artifact cannot rebuild: the law is saved, "
                "the value is not")
        s = res.summary()
        self.metrics["kpi"] = jsonable(s)
        self.metrics["kpi"]["q_residual"] = res.meta.get("q_residual")  # > 0: KPI optimised q's projection
        ref = system.analytic_value if getattr(system, "analytic_exact", False) else None
        iterates = [res.value_function(i) for i in range(res.iterations)]
        title = f"{system.name}: KPI value W_i per iteration" + (" (red: analytic V*)" if ref is not None else "")
        reporter.figure("figures/value_iterations", plot_value_iterations(iterates, system.box, reference=ref,
                                                                          title=title))
        changes = [c for c in s["changes"] if math.isfinite(c)]
        if changes:
            reporter.figure("figures/kpi_change", plot_history({"|W_i - W_i-1| / |W_i|": changes},
                                                                 title="KPI: relative change of W"))
        return {"kpi/final_spectral_abscissa": float(res.final_spectral_abscissa)}
