"""The P-F convex method as a pipeline: generators -> density program -> blended law (:class:`PFControl`)."""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, replace
from typing import Any, cast

import torch
from torch import nn

from ..bases import centres_box
from ..basis_factories import BasisFactory, RBFGrid, build_basis
from ..control.closed_loop import SELECTION_RULE, best_closed_loop, checked_closed_loop
from ..control.coverage import CoverageWeight
from ..control.model_based import galerkin_generators
from ..errors import ValidationError
from ..methods import (
    blends_by_default,
    fitted_model,
    local_lqr_from_data,
    local_lqr_from_transitions,
    pf_controller,
    pf_law,
    resolve_program,
)
from ..operators import check_contract, design_moments, edmd, generators_from_accumulators, make_accumulators
from ..options import BasisSelection, DataDesign, EstimationOptions, LocalLQROptions, ProgramOptions, SolverOptions
from ..plotting import plot_density
from ..sources import design_sampler, resolve_design
from .base import Pipeline, flat_options, jsonable
from .logged import LogSource
from .stages import Reporter, Stage, StepStage, StreamStage

__all__ = ["PFControl", "PF_MOVED_KEYS"]

#: the flat keys of version 0.1 and where they live now
PF_MOVED_KEYS = {
    "generators": "estimation.generators", "estimator": "estimation.estimator", "reg": "estimation.reg",
    "mass_correction": "estimation.mass_correction", "dt": "design.dt", "n_states": "design.n_states",
    "n_realizations": "design.n_realizations", "x0": "design.states", "data_margin": "design.margin",
    "common_noise": "design.common_noise", "excitation": "design.excitation", "step_amplitude": "design.amplitude",
    "seed": "design.seed", "max_chunk_elements": "design.max_chunk_elements", "delta": "program.delta",
    "constraint": "program.constraint", "control_cost": "program.control_cost", "input_bound": "program.input_bound",
    "h0_scale": "program.h0_scale", "collocation": "program.collocation", "drop_tol": "solver.drop_tol",
    "solver": "solver.name", "residual_tol": "solver.residual_tol", "lqr_radius": "local.radius",
    "lqr_states": "local.n_states", "lqr_realizations": "local.n_realizations", "lqr_method": "local.method",
    "blend_radius": "local.blend_radius", "blend_scale": "local.blend_scale",
}


def _default_basis() -> RBFGrid:
    return RBFGrid()


def _scaled(spec: Any, scales: tuple[float, ...]) -> Any:
    """``spec`` with its box scaled by the one scale given (a copy; ``spec`` itself when none is given)."""
    if not scales:
        return spec
    out = copy.copy(spec)
    out.scale = scales[0]
    return out


class PFControl(Pipeline):
    """P-F convex method (dual, single shot) as a pipeline.

    Stages: ``data`` (streamed one-step moments per input mode of the design; skipped for model generators),
    ``generators`` (the estimator, mass correction), ``local_lqr`` (local linear model and LQR from data),
    ``program`` (:class:`~sdeoc_torch.control.DensityOCP` solve and the blended law, :func:`~sdeoc_torch.methods.
    pf_controller`), then the common evaluation.

    Args:
        basis: the RBF basis or a factory (default ``RBFGrid()``: its per-dimension default size and box
            scale). With a factory the data cover its box (plus ``design.margin`` widths); with a basis, the
            system's box (or, with a margin, the centres' hull plus the margin).
        design: the one-step data (:class:`~sdeoc_torch.options.DataDesign`).
        estimation: estimator, ridge, mass correction, or model generators.
        program, solver: the density program and its solve.
        local: the local LQR and its blend region.
        recipe: "plant" or "paper" (:data:`~sdeoc_torch.options.RECIPES`): fills every field of ``design`` and
            ``estimation`` that the config leaves out (None: each keeps its own ``recipe``, "plant" by default).
        selection: the grid's box chosen among scales by the closed loop on the simulator
            (:class:`~sdeoc_torch.options.BasisSelection`; by default for the default grid in 1-D and 2-D with
            designed data). Each candidate runs the stages above, the later ones prefixed ``box<scale>_``, then
            ``box<scale>_closed_loop`` scores it (the first candidate's: ``closed_loop``); then, on the box kept so
            far, each of ``selection.generators`` (by default the SDE fitted to the simulator, ``estimation.generators
            = "fitted"``: stages ``fitted_sde_fit``, ``fitted_generators``, ...), where the origin is not the target
            the kept law blended with its local LQR (``selection.blend``: stage ``blended_closed_loop``, no new
            program), and ``selection`` keeps the best.

    With a log (:meth:`use_log`; ``data.model = "sde"``, or the default "auto" when the fit does not miss the log)
    the stages are ``data``, ``sde_fit`` and the designed ones above, run on the SDE fitted to the log with its
    Galerkin generators (:mod:`sdeoc_torch.fitted_sde`); with ``data.model = "generators"`` they are ``data``,
    ``generators`` (the regression on the log), ``local_lqr``, ``program`` (:meth:`_logged_stages`), and with "auto"
    after a fit that misses the log ``data``, ``sde_fit`` and those.
    """

    name = "pf"

    def __init__(
        self,
        basis: BasisFactory | nn.Module | None = None,
        design: DataDesign = DataDesign(),
        estimation: EstimationOptions = EstimationOptions(),
        program: ProgramOptions = ProgramOptions(),
        solver: SolverOptions = SolverOptions(),
        local: LocalLQROptions = LocalLQROptions(),
        recipe: str | None = None,
        selection: BasisSelection = BasisSelection(),
    ) -> None:
        super().__init__()
        self.basis_spec = basis
        design, estimation = design.with_recipe(recipe).filled(), estimation.with_recipe(recipe).filled()
        self.design, self.estimation, self.program = design, estimation, program
        self.solver, self.local_options, self.selection = solver, local, selection
        if estimation.generators == "data":
            check_contract(str(estimation.estimator), design)
        if selection.scales and basis is not None and not isinstance(basis, RBFGrid):
            raise ValidationError("selection.scales scale the box of an RBFGrid, and the basis is a "
                                  f"{type(basis).__name__}: remove selection.scales or use an RBFGrid basis")
        # each candidate of the selection resolves the design and program afresh from what was given
        self._given = (design, program)
        self._spec: Any = basis
        self._candidates: dict[tuple[float, str, bool], dict[str, Any]] = {}
        self.basis: nn.Module | None = None
        self.generators: Any = None
        self.result: Any = None
        self.local: Any = None
        self._fitted: Any = None  # the SDE fitted to the simulator's transitions (estimation.generators "fitted")

    def use_model_generators(self) -> None:
        self.estimation = replace(self.estimation, generators="model")

    def hparams(self) -> dict[str, Any]:
        return {"method": "pf", **flat_options(design=self.design, estimation=self.estimation, program=self.program,
                                               solver=self.solver, local=self.local_options)}

    def method_stages(self, system: Any, reporter: Reporter) -> Iterator[Stage]:
        if self.regressed_log is not None:  # a log: the data, generators and local LQR from it, no simulator call
            yield from self._logged_stages(system, self.regressed_log, reporter)
            return
        spec = self.basis_spec if self.basis_spec is not None else _default_basis()
        default = self.basis_spec is None
        scales = self.selection.scales_for(int(system.n), default, simulator=True)
        sources = self.selection.generators_for(int(system.n), default, True, self.estimation.generators)
        # the blended law is a candidate where the default law is not blended already
        blend = self.selection.blend_for(int(system.n), default, True) and not blends_by_default(system,
                                                                                                  self.local_options)
        if len(scales) < 2 and not sources and not blend:
            yield from self._designed_stages(system, _scaled(spec, scales), reporter, "", figures=True)
            return
        boxes = {s: _scaled(spec, (s,)) for s in scales} or {float(getattr(spec, "scale", 1.0)): spec}
        for i, (scale, box_spec) in enumerate(boxes.items()):
            yield from self._candidate(system, box_spec, reporter, "" if i == 0 else f"box{scale:g}_", scale)
        # the other generator sources on the box kept so far (the two choices are nearly independent: one more
        # candidate per source instead of one per source and box)
        given = self.estimation
        for source in sources:
            scale = self._best_key()[0]
            self.estimation = replace(given, generators=source)
            yield from self._candidate(system, boxes[scale], reporter, f"{source}_", scale)
        if blend:
            yield StepStage("blended_closed_loop", 1, lambda _: self._score_blended(system))
        yield StepStage("selection", 1, lambda _: self._select(), finish=lambda: self._figures(system, reporter))

    def _candidate(self, system: Any, spec: Any, reporter: Reporter, prefix: str, scale: float) -> Iterator[Stage]:
        """One candidate of the selection: the designed stages (names prefixed), then its closed-loop score."""
        yield from self._designed_stages(system, spec, reporter, prefix, figures=False)
        yield StepStage(f"{prefix}closed_loop", 1,
                        self._scorer(system, (scale, str(self.estimation.generators), False)))

    def _score_blended(self, system: Any) -> dict[str, float]:
        """The best candidate so far with its program's law blended with its local LQR (no new program): where the
        origin is not the target the optimum need not hold the state at 0, and where it does the local LQR's law
        is better than the ratio of bumps there (benchmarks/RECIPES.md)."""
        scale, source, _ = self._restore()
        res = self.result
        self.result = replace(res, controller=pf_law(res.solution, res.ocp, system, res.local, self.local_options,
                                                     blended=True))
        self.controller = self.result.controller
        return self._score_candidate(system, (scale, source, True))

    def _best_key(self) -> tuple[float, str, bool]:
        """The key of the candidate with the fewest diverged paths, then the lowest mean cost, so far."""
        return best_closed_loop({k: c["score"] for k, c in self._candidates.items()})

    def _restore(self) -> tuple[float, str, bool]:
        """Restore the best candidate so far (:meth:`_best_key`: its state and metrics); its key."""
        best = self._best_key()
        for k, v in self._candidates[best]["state"].items():
            setattr(self, k, v)
        for k, v in self._candidates[best]["metrics"].items():
            if v is None:
                self.metrics.pop(k, None)
            else:
                self.metrics[k] = v
        return best

    def _designed_stages(self, system: Any, spec: Any, reporter: Reporter, prefix: str, figures: bool
                         ) -> Iterator[Stage]:
        """One run of the method on data drawn from the simulator, with basis ``spec`` (stage names prefixed)."""
        self._spec = spec
        self.design, self.program = self._given
        basis = self._build_basis(system, spec, reporter)
        # the recipe's rules for this system and basis: the input amplitude, B_delta (and so the local LQR's regions)
        self.design = resolve_design(self.design, system, self._data_basis(system, basis))
        self.metrics["recipe"] = {"design": jsonable(asdict(self.design)), "delta": self.program.delta}
        if self.estimation.generators == "model":
            yield StepStage(f"{prefix}generators", 1, lambda _: self._model_generators(system, basis))
        elif self.estimation.generators == "fitted":
            yield StepStage(f"{prefix}sde_fit", 1, lambda _: self._fit_model(system, basis))
            yield StepStage(f"{prefix}generators", 1, lambda _: self._model_generators(self._fitted, basis))
        else:
            yield from self._data_stages(system, basis, prefix)
        yield StepStage(f"{prefix}local_lqr", 1, lambda _: self._local_lqr(system))
        yield StepStage(f"{prefix}program", 1, lambda _: self._program(system, basis),
                        finish=(lambda: self._figures(system, reporter)) if figures else lambda: {})

    #: what one candidate of the selection leaves behind (restored for the one kept)
    _CANDIDATE_STATE = ("_spec", "basis", "design", "estimation", "program", "generators", "local", "result",
                        "controller", "_fitted")
    _CANDIDATE_METRICS = ("recipe", "generators", "program", "sde_fit")

    def _scorer(self, system: Any, key: tuple[float, str, bool]) -> Callable[[int], dict[str, float]]:
        return lambda _: self._score_candidate(system, key)

    def _score_candidate(self, system: Any, key: tuple[float, str, bool]) -> dict[str, float]:
        assert self.controller is not None  # the candidate's program stage ran
        score = checked_closed_loop(system, self.controller, self.selection.check, float(self.design.dt),
                                    self.design.seed)
        self._candidates[key] = {"score": score, "state": {k: getattr(self, k) for k in self._CANDIDATE_STATE},
                                 "metrics": {k: self.metrics.get(k) for k in self._CANDIDATE_METRICS}}
        label = f"box{key[0]:g}" + ("" if key[1] == "data" else f"_{key[1]}") + ("_blended" if key[2] else "")
        return {f"selection/{label}/{k}": v for k, v in score.items() if k != "paths"}

    def _select(self) -> dict[str, float]:
        """Keep the candidate with the fewest diverged paths, then the lowest mean cost; report every one."""
        best = self._restore()
        self.metrics["basis_selection"] = {
            "rule": SELECTION_RULE, "chosen_scale": best[0], "chosen_generators": best[1], "chosen_blended": best[2],
            "paths": self.selection.check.paths, "T": self.selection.check.T,
            "candidates": [{"scale": s, "generators": g, "blended": b, "K": int(c["state"]["result"].ocp.K_kept),
                            "delta": c["state"]["program"].delta, **c["score"]}
                           for (s, g, b), c in self._candidates.items()]}
        return {"selection/chosen_scale": float(best[0]), "selection/fitted": float(best[1] == "fitted"),
                "selection/blended": float(best[2])}

    def _build_basis(self, system: Any, spec: Any, reporter: Reporter) -> nn.Module:
        basis = build_basis(spec, system, design=self.design)
        self.basis = basis
        # the region left to the local LQR from the simulator's data; a log has none: the spacing rule
        self.program = resolve_program(self.program, basis, system if self.regressed_log is None else None, self.design)
        reporter.scalar("pf/K", float(cast(int, basis.K)), 0)  # a GaussianRBF-like basis (DensityOCP checks K)
        return basis

    def _logged_stages(self, task: Any, source: LogSource, reporter: Reporter) -> Iterator[Stage]:
        """``data`` (read and split the log), ``generators`` (the regression on the training split),
        ``local_lqr`` (fitted on the logged transitions near the origin), ``program``. An :class:`RBFGrid` without
        its own box is laid on the box of the logged states (:meth:`LogSource.state_box`, scale 1), so that every
        bump sees data."""
        if self.estimation.generators != "data":
            raise ValidationError(f"estimation.generators = {self.estimation.generators!r} needs the model or a "
                                  "simulator, and a log regressed directly has neither: use estimation.generators = "
                                  "'data'")
        yield from source.data_stages()
        spec = self.basis_spec if self.basis_spec is not None else _default_basis()
        if isinstance(spec, RBFGrid) and spec.box is None:
            spec = copy.copy(spec)
            spec.box, spec.scale = source.basis_box(task.box).tolist(), 1.0
        basis, removed = source.covered_basis(self._build_basis(task, spec, reporter))
        self.basis = basis
        self.metrics["recipe"] = {"estimation": jsonable(asdict(self.estimation)), "delta": self.program.delta,
                                  "basis_box": jsonable(centres_box(basis)), "removed_without_data": removed}

        def estimate(_: int) -> dict[str, float]:
            self.generators = source.generators(basis, "pf", self.estimation)
            self.metrics["generators"] = jsonable(self.generators.metadata)
            self.metrics["data"] = source.summary()
            diag = self.generators.metadata.get("diagnostics", {})
            out = {"generators/cond": float(diag.get("cond", float("nan")))}
            if "mass_defect_before" in diag:
                out["pf/mass_defect_before"] = float(diag["mass_defect_before"])
            return out

        def local(_: int) -> dict[str, float]:
            train, _held = source.splits()
            self.local = local_lqr_from_transitions(task, train, self.local_options, float(self.program.delta or 0.0))
            return self._local_scalars()

        yield StepStage("generators", 1, estimate)
        yield StepStage("local_lqr", 1, local)
        yield StepStage("program", 1, lambda _: self._covered_program(task, basis, source),
                        finish=lambda: self._figures(task, reporter))

    def _covered_program(self, task: Any, basis: nn.Module, source: LogSource) -> dict[str, float]:
        """The program on a log's generators, its law handed over to the local LQR where the log's states do not
        reach (:class:`CoveredController`; ``local.coverage_share``; 0: only past the outermost bumps)."""
        share = self.local_options.coverage_for(logged=True)
        weight = CoverageWeight.from_states(basis, source.state_sample(), share) if share > 0 else None
        out = self._program(task, basis, weight)
        if weight is not None:
            covered = weight(task.sample_box(4096, torch.Generator().manual_seed(0))).mean()  # a summary's sample
            self.metrics["program"]["coverage"] = {"share": share, "floor": weight.floor,
                                                   "mean_weight_on_box": float(covered)}
            out["program/coverage_on_box"] = float(covered)
        return out

    def held_out_generators(self) -> tuple[Any, Any] | None:
        return None if self.regressed_log is None else (self.generators, self.basis)

    def _fit_model(self, system: Any, basis: nn.Module) -> dict[str, float]:
        box = self._spec.basis_box(system) if isinstance(self._spec, RBFGrid) else None
        self._fitted = fitted_model(system, self.design, self._data_basis(system, basis), box)
        self.metrics["sde_fit"] = jsonable(self._fitted.meta)
        return {"sde_fit/residual_share": float(self._fitted.meta["residual_share"])}

    def _model_generators(self, system: Any, basis: nn.Module) -> dict[str, float]:
        self.generators = galerkin_generators(system, basis, mass_correction=bool(self.estimation.mass_correction))
        return {"pf/leak0_max": float(self.generators.leak0.abs().max())}

    def _data_basis(self, system: Any, basis: nn.Module) -> nn.Module:
        """The basis the data are measured against: for a grid factory the grid (for a learned basis, the grid it
        starts from: the data are drawn before the learning); for a given basis, itself."""
        return self._spec.grid(system) if isinstance(self._spec, RBFGrid) else basis

    def _sampler(self, system: Any, basis: nn.Module) -> Any:
        """The data cover a grid factory's box widened by the margin in the grid's widths (:meth:`_data_basis`);
        for a given basis, the centres' hull widened by the margin in its own widths."""
        box = self._spec.basis_box(system) if isinstance(self._spec, RBFGrid) else None
        return design_sampler(system, self.design, self._data_basis(system, basis), box)

    def _data_stages(self, system: Any, basis: nn.Module, prefix: str = "") -> Iterator[Stage]:
        sampler = self._sampler(system, basis)
        modes = self.design.modes(system.m)
        est = check_contract(str(self.estimation.estimator), self.design)
        accs = make_accumulators(system, basis, self.design, est)
        yield StreamStage(f"{prefix}data", sampler, modes, accs, finish=lambda: {},
                          common_noise=bool(self.design.common_noise))
        yield StepStage(f"{prefix}generators", 1, lambda _: self._estimate(system, basis, accs))

    def _estimate(self, system: Any, basis: nn.Module, accs: Mapping[str, Any]) -> dict[str, float]:
        keys = ["zero"] + [f"step{j}" for j in range(system.m)]  # the modes after the design's recombination

        def log_nsdmd(info: Mapping[str, Any]) -> None:  # one scalar pair per input mode and check
            for i, (f, gap) in enumerate(zip(info["objective"], info["gap"], strict=True)):
                name = keys[i] if i < len(keys) else str(i)
                self.reporter.scalar(f"nsdmd_iter/{name}/objective", float(f), int(info["iteration"]))
                self.reporter.scalar(f"nsdmd_iter/{name}/gap", float(gap), int(info["iteration"]))

        callback = log_nsdmd if self.estimation.estimator in ("nsdmd", "nsdmd_edmd") else None
        M0, Mg, diag = generators_from_accumulators(dict(accs), basis, self.design, self.estimation,
                                                    callback=callback)
        self.generators = (M0, Mg)
        self.metrics["generators"] = jsonable(diag)
        out = self._edmd_residuals(accs, keys) if self.estimation.estimator == "edmd" else {}
        for key in ("objective", "gap"):
            if key in diag:
                for i, v in enumerate(diag[key] if isinstance(diag[key], list) else [diag[key]]):
                    out[f"nsdmd/{keys[i] if i < len(keys) else i}/{key}"] = float(v)
        if "mass_defect_before" in diag:
            out["pf/mass_defect_before"] = float(diag["mass_defect_before"])
        return out

    def _edmd_residuals(self, accs: Mapping[str, Any], keys: list[str]) -> dict[str, float]:
        """Relative EDMD residual ``|G K - A| / |A|`` per recombined input mode."""
        G, A, _ = design_moments(list(accs.values()), str(self.design.excitation),
                                  float(self.design.amplitude or 1.0))
        out: dict[str, float] = {}
        for i, k in enumerate(keys):
            koopman = edmd(G[i], A[i], reg=self.estimation.reg)
            out[f"edmd/{k}/residual"] = float((G[i] @ koopman - A[i]).norm() / A[i].norm())
        return out

    def _local_lqr(self, system: Any) -> dict[str, float]:
        self.local = local_lqr_from_data(system, self.design, self.local_options,
                                         float(self.program.delta or 0.0))
        return self._local_scalars()

    def _local_scalars(self) -> dict[str, float]:
        out = {"lqr/model_residual": float(self.local.model.residual)}
        for i, k in enumerate(self.local.K.reshape(-1).tolist()):
            out[f"lqr/K{i}"] = float(k)
        return out

    def _program(self, system: Any, basis: nn.Module, coverage: nn.Module | None = None) -> dict[str, float]:
        res = pf_controller(self.generators, basis, system, self.local, self.program, self.solver,
                            self.local_options, coverage=coverage)
        self.result, self.controller = res, res.controller
        sol = res.solution
        self.metrics["program"] = {"objective": sol.objective, "state_cost": sol.state_cost,
                                   "control_cost": sol.control_cost, "status": sol.status, "solver": sol.solver,
                                   "residual": sol.residual, "min_density": sol.min_density,
                                   "solve_time_s": sol.solve_time, "K_kept": int(res.ocp.K_kept)}
        return {"program/objective": sol.objective, "program/state_cost": sol.state_cost,
                "program/control_cost": sol.control_cost, "program/solve_time_s": sol.solve_time,
                "program/optimal": float(sol.status == "optimal"), "program/residual": sol.residual,
                "program/min_density": sol.min_density}

    def _figures(self, system: Any, reporter: Reporter) -> dict[str, float]:
        density = self.result.solution.controller.density
        reporter.figure("figures/density", plot_density(density, system.box, log=True,
                                                        title=f"{system.name}: occupation density rho = Psi'v"))
        return {}
