"""The base of every method pipeline: the common evaluation stages, the plain runner, config-key migration.

A pipeline (:class:`~sdeoc_torch.pipelines.PFControl`, :class:`~sdeoc_torch.pipelines.KPIControl`, or a user's
subclass of :class:`Pipeline`) turns a system into a controller. It does no numerics itself: it calls the
library's recipe functions (:mod:`sdeoc_torch.methods`) and describes the work as stages that a runner drives
(:func:`run_pipeline` here; the Lightning runner in :mod:`sdeoc_torch.lightning` for ``train.py``). Stages are
produced lazily (``Pipeline.stages`` is a generator), so a stage can depend on the results of the previous ones.

Every ``__init__`` argument is type-hinted so that ``jsonargparse`` can build a pipeline from YAML
(``class_path`` / ``init_args``); options are nested dataclasses (:mod:`sdeoc_torch.options`).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from .. import interrupt
from .._validation import check_int, check_positive
from ..data import simulate
from ..diagnostics import pipeline_diagnostics
from ..errors import DivergenceError, ValidationError
from ..evaluation import BASELINES, baseline_controllers, evaluate_controllers
from ..exact import exact_law_errors
from ..plotting import plot_history, plot_policy, plot_trajectories, plot_value
from ..progress import ProgressOptions, StageProgress, advance, note
from ..progress import current as current_progress
from ..reference_wide import SCHEMES, solve_reference
from .logged import LogSource
from .stages import Reporter, Stage, StepStage, StreamStage, stage_progress

__all__ = ["EvaluationConfig", "Pipeline", "run_pipeline", "flat_options", "check_moved_keys", "jsonable"]


class EvaluationConfig:
    """How the controller is judged (docs/JUDGING.md): x0 ~ U(D), Monte Carlo on the true SDE with common random
    numbers, J/J* against the system's exact optimum where it declares one (any n), else the grid-HJB optimum
    (n <= 2), next to the baselines.

    Args:
        n_paths: Monte Carlo paths. T: horizon [s]. dt: Euler-Maruyama step [s]. seed: noise seed.
        reference: judge against a reference J*: the exact optimum (see ``exact``), else the grid HJB (only for
            n <= ``reference_max_dim``).
        exact: when the system's ``analytic_exact`` is true, its exact law is the reference (any n) instead of the
            grid. Whatever the reference, such a system also gets the relative L2 errors of the learned law and
            value on 1e4 states ~ U(D) (``metrics["exact_errors"]``, :func:`sdeoc_torch.exact.exact_law_errors`).
        hjb_num: grid nodes per dimension for the reference.
        hjb_scheme: the grid reference's scheme (:func:`sdeoc_torch.reference_wide.solve_reference`): "auto"
            (Kushner's, or the wide stencil where the diffusion's cross terms refuse it), "kushner" or "wide".
        baselines: which baselines to simulate next to the method (:data:`sdeoc_torch.evaluation.BASELINES`):
            "lqr_linearization" (the deterministic LQR of the linearisation at 0), "lqr_stochastic" (the model's
            stochastic LQR everywhere), "analytic" (where the system has one) and "hjb" (the grid reference).
        plot_paths: trajectories recorded (and drawn) per controller.
    """

    def __init__(
        self,
        n_paths: int = 1000,
        T: float = 20.0,
        dt: float = 0.005,
        seed: int = 12345,
        reference: bool = True,
        reference_max_dim: int = 2,
        hjb_num: int | list[int] = 201,
        # a tuple default (a list would be one mutable default shared by all configs) under the list[str] hint
        # that jsonargparse reads to build the argument from YAML
        baselines: list[str] = ("lqr_linearization", "analytic", "hjb"),  # type: ignore[assignment]
        plot_paths: int = 20,
        exact: bool = True,
        hjb_scheme: str = "auto",
    ) -> None:
        self.n_paths = check_int(n_paths, "evaluation.n_paths")
        self.T = check_positive(T, "evaluation.T")
        self.dt = check_positive(dt, "evaluation.dt")
        self.seed = check_int(seed, "evaluation.seed", minimum=0)
        self.reference = bool(reference)
        self.reference_max_dim = check_int(reference_max_dim, "evaluation.reference_max_dim", minimum=0)
        self.hjb_num = hjb_num
        bad = [b for b in baselines if b not in BASELINES]
        if bad:
            raise ValidationError(f"evaluation.baselines must be among {BASELINES}, got {bad}")
        self.baselines = list(baselines)
        self.plot_paths = check_int(plot_paths, "evaluation.plot_paths", minimum=0)
        self.exact = bool(exact)
        if hjb_scheme not in SCHEMES:
            raise ValidationError(f"evaluation.hjb_scheme must be one of {SCHEMES}, got {hjb_scheme!r}")
        self.hjb_scheme = hjb_scheme

    def judges_exact(self, system: Any) -> bool:
        """Whether the reference is the system's exact optimum."""
        return self.reference and self.exact and bool(getattr(system, "analytic_exact", False))

    def wants_reference(self, system: Any) -> bool:
        """Whether the grid HJB is solved for the reference."""
        return self.reference and system.n <= self.reference_max_dim and not self.judges_exact(system)


class Pipeline:
    """Base class of a method. Subclasses implement :meth:`method_stages`; the evaluation stages are common.

    After a run: :attr:`controller` (``nn.Module`` ``(B, n) -> (B, m)``), :attr:`value` (``(B, n) -> (B,)``
    or None), :attr:`metrics` (JSON-able dict), :attr:`timings` (wall seconds per stage).
    """

    name = "pipeline"

    def __init__(self) -> None:
        self.controller: nn.Module | None = None
        self.value: nn.Module | None = None
        self.metrics: dict[str, Any] = {}
        self.timings: dict[str, float] = {}
        self.reference: Any = None
        self.system: Any = None
        self.reporter: Reporter = Reporter()
        self.evaluation_result: Any = None
        self.source: LogSource | None = None

    def use_log(self, source: LogSource) -> Pipeline:
        """Estimate from a log instead of the simulator (:class:`~sdeoc_torch.pipelines.logged.LogSource`): the
        method stages then read only the task's cost, and the system a run is given (if any) judges the result.
        Returns self."""
        if not isinstance(source, LogSource):
            raise ValidationError(f"source must be a LogSource, got {type(source).__name__}")
        self.source = source
        return self

    # -- to implement
    def method_stages(self, system: Any, reporter: Reporter) -> Iterator[Stage]:
        raise NotImplementedError

    def use_model_generators(self) -> None:
        """Take the generators from the system's own fields from now on (a method without that choice refuses)."""
        raise ValidationError(f"{type(self).__name__} cannot take its generators from a model's fields, so it "
                              "cannot run on an SDE fitted to a log: use data.model = 'generators'")

    def hparams(self) -> dict[str, Any]:
        """Flat hyper-parameters for the HPARAMS view (numbers and strings)."""
        return {}

    # -- common
    def stages(self, system: Any, reporter: Reporter, evaluation: EvaluationConfig | None = None) -> Iterator[Stage]:
        """All stages: the method's, then (when ``evaluation`` is given) the closed-loop evaluation.

        With a log (:meth:`use_log`) the method stages get the task (:meth:`LogSource.task_for`: the cost view of
        ``system``, or the log's own task), never ``system`` itself; a ``validation`` stage follows them (held-out
        one-step prediction), and ``system`` -- None for a task alone -- is used for judging only."""
        self.system = system
        self.reporter = reporter
        task = system if self.source is None else self.source.task_for(system)
        source = self.source
        if source is not None and source.fits_sde:  # an SDE fitted to the log
            yield StepStage("data", 1, lambda _: source.load())
            yield StepStage("sde_fit", 1, lambda _: source.fit_model())
            self.metrics["log_model"] = source.model_record()
        if source is not None and source.fits_sde:  # the designed recipe on it ("auto": unless it misses the log)
            self.use_model_generators()  # the fitted fields are known: no one-step data are drawn from the model
            yield from self.method_stages(source.model, reporter)
        else:
            yield from self.method_stages(task, reporter)
        if self.controller is None:
            raise ValidationError(f"{type(self).__name__} finished its stages without producing a controller")
        # warns; records for metrics.json (the closed loop needs dynamics: a task alone is noted as unchecked)
        self.metrics["diagnostics"] = pipeline_diagnostics(self, task if system is None else system)
        if self.source is not None:
            yield StepStage("validation", 1, lambda _: self._validate(), finish=lambda: self._validation_figure())
        if evaluation is not None and system is not None:
            yield from self._evaluation_stages(system, evaluation)

    @property
    def regressed_log(self) -> LogSource | None:
        """The log whose generators the method regresses itself (``data.model = "generators"``, or "auto" after a
        fit that misses the log); None without a log, or when the method runs its designed recipe on the SDE fitted
        to the log (:attr:`LogSource.fits_sde`)."""
        return self.source if self.source is not None and not self.source.fits_sde else None

    def on_fitted_model(self, error: DivergenceError) -> DivergenceError:
        """``error`` with what to change when the method ran on the SDE fitted to a log, or on the regression after
        "auto" set that SDE aside for its lack of fit (else ``error`` itself): the checks of the first simulate the
        fitted model, which may be wrong where the fields are far from cubic."""
        source = self.source
        if source is None or source.model is None:
            return error
        if source.fits_sde:
            hint = ("on the SDE fitted to the log: if the plant's fields are far from cubic polynomials on the box, "
                    "raise data.sde.degree, add data.sde.rbf_per_dim, or regress the generators on the log itself "
                    "with data.model: generators")
        elif source.options.model == "auto":
            lof = source.model.meta.get("lack_of_fit", {})
            hint = (f"on the generators regressed on the log: the SDE fitted to it was set aside, as it misses the "
                    f"log by {100 * float(lof.get('share') or 0.0):.1f}% of a field (z = "
                    f"{float(lof.get('z') or 0.0):.1f}); raise data.sde.degree or add data.sde.rbf_per_dim until it "
                    "does not, or run on it anyway with data.model: sde")
        else:
            return error
        return DivergenceError(f"{error} ({hint})", diagnosis={**error.diagnosis, "on_fitted_model": True})

    def held_out_generators(self) -> tuple[Any, Any] | None:
        """``(generators, basis)`` that the held-out validation judges (a method run on a log returns them; the
        default None skips the validation)."""
        return None

    def _validate(self) -> dict[str, float]:
        if self.source is not None and self.source.fits_sde and self.source.model is not None:
            res = self.source.validate_model(self.source.model)
        else:
            fitted = self.held_out_generators()
            if fitted is None or self.source is None:
                return {}
            res = self.source.validate(*fitted)
        self.metrics["validation"] = res
        return {"validation/relative_median": res["relative_median"], "validation/relative_max": res["relative_max"],
                "validation/train_relative_median": res["train_relative_median"]}

    def _validation_figure(self) -> dict[str, float]:
        res = self.metrics.get("validation")
        if res:
            series = {"held out": res["relative"], "training rows": res["train_relative"]}
            self.reporter.figure("figures/validation", plot_history(
                series, xlabel="observable k", logy=False,
                title="one-step prediction error / persistence error, per observable"))
        return {}

    def _baselines(self, system: Any, cfg: EvaluationConfig, with_hjb: bool) -> dict[str, Callable[[Tensor], Tensor]]:
        names = [b for b in cfg.baselines if b != "hjb" or (with_hjb and self.reference is not None)]
        notes = self.metrics.setdefault("notes", [])
        out = baseline_controllers(system, names, reference=self.reference, notes=notes)
        if not notes:
            del self.metrics["notes"]
        return out

    def _solve_reference(self, system: Any, cfg: EvaluationConfig) -> dict[str, float]:
        if self.reference is None:
            note(grid=f"{cfg.hjb_num} nodes per dimension")
            self.reference = solve_reference(system, num=cfg.hjb_num, scheme=cfg.hjb_scheme)
        s = self.reference.summary()
        self.metrics["reference"] = s
        return {"reference/residual": float(s["residual"]), "reference/iterations": float(s["iterations"])}

    def _evaluate(self, system: Any, cfg: EvaluationConfig) -> dict[str, float]:
        # the ignore: the controller is not None here, stages() refused a None one before the evaluation stages
        ctrls: dict[str, Callable[[Tensor], Tensor]] = {"method": self.controller}  # type: ignore[dict-item]
        ctrls.update(self._baselines(system, cfg, with_hjb=False))  # the reference is scored by the judge itself
        counter = current_progress()
        if counter is not None:  # the counter of the evaluation: the controller calls, one per simulated step
            batches = math.ceil(cfg.n_paths / _EVALUATION_BATCH)
            calls = round(cfg.T / cfg.dt) + 1  # simulate also evaluates u at the final state
            counter.update(0, total=len(ctrls) * batches * calls, unit="controller steps")
            if self.reference is not None:  # simulated first, by the judge itself (not counted)
                counter.note(simulating="the grid reference's policy")
            ctrls = {label: _counted(label, c) for label, c in ctrls.items()}
        # True is the exact optimum here (judges_exact), never a grid solve: that is the reference stage's
        reference = cfg.judges_exact(system) if self.reference is None else self.reference
        res = evaluate_controllers(system, ctrls, n_paths=cfg.n_paths, T=cfg.T, dt=cfg.dt, seed=cfg.seed,
                                   reference=reference)
        self.evaluation_result = res
        self.metrics["evaluation"] = jsonable(res.to_dict())
        if getattr(system, "analytic_exact", False):
            errors = exact_law_errors(system, self.controller, self.value, seed=cfg.seed)  # type: ignore[arg-type]
            self.metrics["exact_errors"] = errors.to_dict()
        self.reporter.text("evaluation", "<pre>" + res.table() + "</pre>")
        out: dict[str, float] = {}
        for label, sc in res.scores.items():
            out[f"eval/{label}/J"] = sc.J
            out[f"eval/{label}/stabilised_share"] = sc.stabilised
            if sc.ratio is not None:
                out[f"eval/{label}/J_ratio"] = sc.ratio
        for key, err in self.metrics.get("exact_errors", {}).items():
            if key.endswith("_rel_l2") and err is not None:
                out[f"eval/method/{key}"] = err
        return out

    def _evaluation_stages(self, system: Any, cfg: EvaluationConfig) -> Iterator[Stage]:
        if cfg.wants_reference(system):
            yield StepStage("reference", 1, lambda _: self._solve_reference(system, cfg))
        yield StepStage("evaluate", 1, lambda _: self._evaluate(system, cfg),
                        finish=lambda: self._evaluation_figures(system, self.reporter, cfg))

    def _evaluation_figures(self, system: Any, reporter: Reporter, cfg: EvaluationConfig) -> dict[str, float]:
        # the ignore: the controller is not None here, stages() refused a None one before the evaluation stages
        ctrls: dict[str, Callable[[Tensor], Tensor]] = {"method": self.controller}  # type: ignore[dict-item]
        ctrls.update(self._baselines(system, cfg, with_hjb=True))
        reporter.figure("figures/controller", plot_policy(ctrls, system.box, title=f"{system.name}: feedback law u(x)"))
        if self.value is not None and self.reference is not None:
            values = {"method": self.value, "grid HJB reference": self.reference.value}
            title = f"{system.name}: value function V(x)"
            reporter.figure("figures/value", plot_value(values, system.box, title=title))
        if cfg.plot_paths > 0:
            self._trajectory_figure(system, reporter, cfg, ctrls)
        return {}

    @staticmethod
    def _trajectory_figure(system: Any, reporter: Reporter, cfg: EvaluationConfig,
                           ctrls: Mapping[str, Callable[[Tensor], Tensor]]) -> None:
        gen = torch.Generator().manual_seed(cfg.seed + 1)
        x0 = system.sample_box(cfg.plot_paths, generator=gen)
        horizon = min(cfg.T, 10.0)  # enough to see convergence, short enough to read
        every = max(1, round(horizon / cfg.dt / 200))
        paths: dict[str, Tensor] = {}
        for label, c in ctrls.items():
            recorded = simulate(system, c, x0, horizon, cfg.dt, seed=cfg.seed + 1, record_every=every).paths
            assert recorded is not None  # record_every is given
            paths[label] = recorded
        steps = next(iter(paths.values())).shape[0]
        t = torch.arange(steps, dtype=torch.float64) * (horizon / max(steps - 1, 1))
        reporter.figure("figures/trajectories", plot_trajectories(t, paths, box=system.box,
                                                                 title=f"{system.name}: closed loop"))


#: paths per simulate call of evaluate_controllers (its default, which the evaluation stage keeps)
_EVALUATION_BATCH = int(inspect.signature(evaluate_controllers).parameters["batch_size"].default)


class _CountedModule(nn.Module):
    """A controller module that counts its calls in the open stage's counter. A module around the module, so that
    ``simulate`` still casts the states to the wrapped module's dtype and device (it looks at the parameters and
    buffers, the wrapped ones here): same inputs, same outputs."""

    def __init__(self, label: str, inner: nn.Module) -> None:
        super().__init__()
        self.label = label
        self.inner = inner
        self._noted = False

    def forward(self, x: Tensor) -> Tensor:
        if not self._noted:
            note(simulating=self.label)
            self._noted = True
        advance()
        return self.inner(x)


def _counted(label: str, controller: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
    """``controller`` counting its calls (one per simulated time step) in the open stage's counter."""
    if isinstance(controller, nn.Module):
        return _CountedModule(label, controller)
    noted: list[bool] = []

    def counted(x: Tensor) -> Tensor:
        if not noted:
            note(simulating=label)
            noted.append(True)
        advance()
        return controller(x)

    return counted


def jsonable(v: Any) -> Any:
    """``v`` with tensors as numbers/lists, non-finite floats as strings, other objects as their repr."""
    if isinstance(v, Tensor):
        return v.item() if v.numel() == 1 else v.tolist()
    if isinstance(v, Mapping):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, (int, float, str, bool)) or v is None:
        return v
    return repr(v)


def flat_options(**groups: Any) -> dict[str, Any]:
    """``{"group.field": value}`` for the scalar fields of option dataclasses (the HPARAMS view)."""
    out: dict[str, Any] = {}
    for name, opts in groups.items():
        for f in dataclasses.fields(opts):
            v = getattr(opts, f.name)
            if isinstance(v, (int, float, str, bool)):
                out[f"{name}.{f.name}"] = v
    return out


def check_moved_keys(init_args: Mapping[str, Any], moved: Mapping[str, str], where: str) -> None:
    """Raise a ValidationError naming the new place of every old flat key in ``init_args`` (``moved``: old key ->
    new dotted key)."""
    # "solver: CLARABEL" (0.1) vs "solver: {name: ...}" (now): a key that is now its own group is old only when
    # its value is not a mapping
    old = [k for k in init_args if k in moved
           and not (moved[k].split(".")[0] == k and (init_args[k] is None or isinstance(init_args[k], Mapping)))]
    if old:
        hints = ", ".join(f"{k} -> {moved[k]}" for k in old)
        raise ValidationError(f"{where}: option(s) moved into nested groups: {hints} (e.g. "
                              f"'{old[0]}: ...' becomes '{moved[old[0]].split('.')[0]}: {{"
                              f"{moved[old[0]].split('.', 1)[1]}: ...}}')")


def _run_stage(stage: Stage, reporter: Reporter, progress: StageProgress | None = None) -> None:
    """One stage, stoppable between chunks and steps; a step and the finish run through :func:`interrupt.call`
    (a worker thread), so that a signal is seen within a second even inside a long native call. ``progress``
    (default: one that shows nothing) counts the chunks and steps."""
    if progress is None:
        progress = StageProgress(stage.name, options=ProgressOptions(enabled=False))
    if isinstance(stage, StreamStage):
        for mode, i in stage.items():
            interrupt.check()
            stage.update(mode, stage.chunk(mode, i))
            progress.advance()
    else:
        for i in range(stage.n_steps):
            interrupt.check()
            out = dict(interrupt.call(stage.step, i))
            done = bool(out.pop("done", False))
            for k, v in out.items():
                reporter.scalar(k, v, i)
            if stage.n_steps > 1:
                progress.advance()
            if done:
                break
    for k, v in dict(interrupt.call(stage.finish)).items():
        reporter.scalar(k, v, 0)


#: what an interrupted plain run tells about resuming
PLAIN_RESUME = ("the plain runner keeps no checkpoints, so a new run starts from the beginning (the Lightning "
                "runner checkpoints the data passes and resumes them: train.py --runner lightning, then "
                "--trainer.resume true)")


def run_pipeline(
    pipeline: Pipeline,
    system: Any,
    evaluation: EvaluationConfig | None = None,
    reporter: Reporter | None = None,
    out_dir: str | Path | None = None,
    progress: ProgressOptions | None = None,
) -> Pipeline:
    """Run all stages in a plain loop (no Lightning). Returns the pipeline (controller, value, metrics, timings).

    With ``out_dir``, figures are written there as PNG and ``metrics.json`` is written at the end. Each stage
    logs its start, its end and, every ``progress.every_s`` seconds, a counter (:mod:`sdeoc_torch.progress`).
    Called from the main thread, SIGINT and SIGTERM stop the run within seconds in any stage
    (:mod:`sdeoc_torch.interrupt`): :class:`~sdeoc_torch.interrupt.Interrupted` is raised, naming the stage;
    nothing is kept on disk but the figures already written.
    """
    reporter = reporter if reporter is not None else Reporter(out_dir)
    options = progress if progress is not None else ProgressOptions()
    name: str | None = None
    with interrupt.SignalScope():
        try:
            stages = pipeline.stages(system, reporter, evaluation)
            while (stage := interrupt.call(next, stages, None)) is not None:
                name = stage.name
                t0 = time.perf_counter()
                with stage_progress(stage, reporter, options) as counter:
                    _run_stage(stage, reporter, counter)
                pipeline.timings[stage.name] = time.perf_counter() - t0
                name = None
        except interrupt.Interrupted as e:
            e.stage, e.resume = name, PLAIN_RESUME
            raise
    pipeline.metrics["wall_time_s"] = dict(pipeline.timings)
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "metrics.json").write_text(json.dumps(jsonable(pipeline.metrics), indent=2))
    return pipeline
