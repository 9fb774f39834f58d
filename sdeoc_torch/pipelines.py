"""Method orchestration: one class per method, run as a sequence of stages.

A pipeline (:class:`PFControl`, :class:`KPIControl`, or a user's subclass of :class:`Pipeline`) turns a
system into a controller. It does no numerics itself: it wires the library's estimators, programs and
policy iteration together, and describes the work as **stages** that a runner drives:

* :class:`StreamStage` -- a pass over chunked one-step data reduced into Gram accumulators (memory bounded);
* :class:`StepStage` -- ``n_steps`` calls of a step function (an iteration, a solve, an evaluation).

Two runners exist: :func:`run_pipeline` here (a plain loop, no extra dependency) and the Lightning runner in
:mod:`sdeoc_torch.lightning` used by ``train.py`` (Trainer-managed devices, progress bars, checkpoints,
TensorBoard). Stages are produced lazily (``Pipeline.stages`` is a generator), so a stage can depend on the
results of the previous ones.

Everything a pipeline wants to show goes through a :class:`Reporter` (scalars with a step, figures, text);
the base class keeps scalars in memory and writes figures as PNG files; the Lightning layer's subclass also
writes TensorBoard events. This module imports neither Lightning nor TensorBoard.

Every ``__init__`` argument is type-hinted so that ``jsonargparse`` can build a pipeline from YAML
(``class_path`` / ``init_args``).
"""

from __future__ import annotations

import json
import math
import re
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ._validation import as_box, check_int, check_positive
from .errors import ValidationError

__all__ = [
    "Reporter",
    "StreamStage",
    "StepStage",
    "Stage",
    "BasisFactory",
    "RBFGrid",
    "MonomialBasis",
    "BASELINES",
    "EvaluationConfig",
    "Pipeline",
    "KPIControl",
    "PFControl",
    "run_pipeline",
]


# ---------------------------------------------------------------------------------------------------- reporting
class Reporter:
    """Collects what a run shows: scalars ``tag -> [(step, value)]``, figures (PNG in ``out_dir/figures``),
    hyper-parameters and final metrics. Subclasses forward to a logger (TensorBoard in the Lightning layer).

    Args:
        out_dir: folder for PNG figures (``out_dir/figures/<tag>.png``); None keeps nothing on disk.
    """

    def __init__(self, out_dir: str | Path | None = None) -> None:
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.scalars: dict[str, list[tuple[int, float]]] = {}
        self.figure_paths: dict[str, Path] = {}
        self.texts: dict[str, str] = {}

    def scalar(self, tag: str, value: float, step: int = 0) -> None:
        """Record ``value`` under ``tag`` at ``step`` (non-finite values are kept in memory, not logged)."""
        v = float(value)
        self.scalars.setdefault(tag, []).append((int(step), v))
        if math.isfinite(v):
            self._log_scalar(tag, v, int(step))

    def figure(self, tag: str, fig: Any, step: int = 0) -> None:
        """Save a matplotlib figure as PNG (``figures/<tag>.png``, a leading "figures/" dropped) and forward it."""
        if self.out_dir is not None:
            from .plotting import save_figure

            name = re.sub(r"[^A-Za-z0-9_.-]+", "_", tag.removeprefix("figures/"))
            path = save_figure(fig, self.out_dir / "figures" / f"{name}.png")
            self.figure_paths[tag] = path
        self._log_figure(tag, fig, int(step))

    def text(self, tag: str, text: str) -> None:
        self.texts[tag] = text
        self._log_text(tag, text)

    def hparams(self, params: Mapping[str, Any], metrics: Mapping[str, float]) -> None:
        """Record hyper-parameters with the final metrics (TensorBoard's HPARAMS tab in the Lightning layer)."""
        self._log_hparams(dict(params), dict(metrics))

    def flush(self) -> None:
        """Write out anything buffered."""

    # hooks for subclasses
    def _log_scalar(self, tag: str, value: float, step: int) -> None:
        pass

    def _log_figure(self, tag: str, fig: Any, step: int) -> None:
        pass

    def _log_text(self, tag: str, text: str) -> None:
        pass

    def _log_hparams(self, params: dict[str, Any], metrics: dict[str, float]) -> None:
        pass


# ---------------------------------------------------------------------------------------------------- stages
@dataclass
class StreamStage:
    """A pass over chunked one-step data, reduced into accumulators.

    Attributes:
        name: stage name (logs, checkpoints).
        sampler: an :class:`~sdeoc_torch.data.OneStepSampler`; chunk ``i`` of each mode is ``sampler.chunk(i, ...)``.
        modes: key -> input spec ("zero", ("step", j), a policy) for :meth:`OneStepSampler.chunk`.
        accumulators: key -> accumulator with ``update(chunk)``, ``state_dict()``, ``load_state_dict()``.
        common_noise: passed to the sampler (common random numbers across modes).
        finish: called once all chunks are in; returns scalars for the log.
    """

    name: str
    sampler: Any
    modes: dict[str, Any]
    accumulators: dict[str, Any]
    finish: Callable[[], Mapping[str, float]]
    common_noise: bool = True

    def items(self) -> list[tuple[str, int]]:
        """All ``(mode, chunk index)`` pairs, in processing order."""
        n = self.sampler.n_chunks()
        return [(k, i) for k in self.modes for i in range(n)]

    def chunk(self, mode: str, index: int) -> Any:
        return self.sampler.chunk(index, inputs=self.modes[mode], common_noise=self.common_noise)

    def update(self, mode: str, chunk: Any) -> None:
        self.accumulators[mode].update(chunk)


@dataclass
class StepStage:
    """``n_steps`` calls of ``step(i) -> scalars``; a step returning ``{"done": 1}`` ends the stage early.

    ``state``/``load_state`` (optional) let a checkpoint resume the stage mid-way.
    """

    name: str
    n_steps: int
    step: Callable[[int], Mapping[str, float]]
    finish: Callable[[], Mapping[str, float]] = field(default=lambda: {})
    state: Callable[[], dict[str, Any]] | None = None
    load_state: Callable[[dict[str, Any]], None] | None = None


Stage = StreamStage | StepStage


# ---------------------------------------------------------------------------------------------------- bases
class BasisFactory:
    """Builds a basis for a system (YAML-friendly: the arguments are numbers, not tensors)."""

    def build(self, system: Any) -> nn.Module:
        raise NotImplementedError


class RBFGrid(BasisFactory):
    """Gaussian RBFs on a regular grid (:meth:`sdeoc_torch.bases.GaussianRBF.grid`).

    Args:
        num_per_dim: centres per dimension (int or one per dimension).
        box: ``(n, 2)`` box of the centres; default the system's box.
        scale: the box (default or given) is scaled by this factor about its centre (e.g. 1.4: a basis
            box of +-14 around D = +-10).
        width: standard deviation ``s`` of the Gaussians; default = the grid spacing (``GaussianRBF.grid``).
        width_factor: if given, ``s = width_factor * spacing`` (ignored when ``width`` is given).
        trainable: centres and widths are trainable parameters (see the learned-basis stage).
    """

    def __init__(
        self,
        num_per_dim: int | list[int] = 25,
        box: list[list[float]] | None = None,
        scale: float = 1.0,
        width: float | None = None,
        width_factor: float | None = None,
        trainable: bool = False,
    ) -> None:
        self.num_per_dim = num_per_dim
        self.box = box
        self.scale = check_positive(scale, "scale")
        self.width = None if width is None else check_positive(width, "width")
        self.width_factor = None if width_factor is None else check_positive(width_factor, "width_factor")
        self.trainable = bool(trainable)

    def basis_box(self, system: Any) -> Tensor:
        b = as_box(system.box if self.box is None else self.box, system.n, "basis.box")
        mid, half = b.mean(1), 0.5 * (b[:, 1] - b[:, 0]) * self.scale
        return torch.stack([mid - half, mid + half], dim=1)

    def build(self, system: Any) -> nn.Module:
        from .bases import GaussianRBF

        box = self.basis_box(system)
        nums = [self.num_per_dim] * system.n if isinstance(self.num_per_dim, int) else list(self.num_per_dim)
        if len(nums) != system.n:
            raise ValidationError(f"basis.num_per_dim must be an int or have {system.n} entries, got {nums}")
        nums = [check_int(k, "basis.num_per_dim", minimum=2) for k in nums]
        width = self.width
        if width is None and self.width_factor is not None:
            spacing = (box[:, 1] - box[:, 0]) / torch.tensor([k - 1 for k in nums], dtype=torch.float64)
            width = spacing * self.width_factor  # per dimension
            width = width.reshape(1, -1)
        kw = {"trainable_centers": True, "trainable_widths": True} if self.trainable else {}
        return GaussianRBF.grid(box, nums if system.n > 1 else nums[0], width=width, **kw)


class MonomialBasis(BasisFactory):
    """Monomials ``x^a`` with total degree in ``degree`` (:class:`sdeoc_torch.bases.Monomials`)."""

    def __init__(self, degree: int | list[int] = (1, 4), include_constant: bool = False) -> None:  # type: ignore[assignment]
        self.degree = tuple(degree) if isinstance(degree, (list, tuple)) else degree
        self.include_constant = bool(include_constant)

    def build(self, system: Any) -> nn.Module:
        from .bases import Monomials

        return Monomials(system.n, degree=self.degree, include_constant=self.include_constant)


def _build_basis(spec: BasisFactory | nn.Module, system: Any, name: str) -> nn.Module:
    basis = spec.build(system) if isinstance(spec, BasisFactory) else spec
    if not isinstance(basis, nn.Module) or getattr(basis, "n", None) != system.n:
        raise ValidationError(f"{name} must be a basis on R^{system.n}, got {basis!r}")
    return basis


# ---------------------------------------------------------------------------------------------------- evaluation
BASELINES = ("lqr_linearization", "lqr_stochastic", "analytic", "hjb")


class EvaluationConfig:
    """How the controller is judged (SPEC): x0 ~ U(D), Monte Carlo on the true SDE with common random numbers,
    J/J* against the grid-HJB optimum (n <= 2), next to the LQR and analytic baselines.

    Args:
        n_paths: Monte Carlo paths. T: horizon [s]. dt: Euler-Maruyama step [s]. seed: noise seed.
        reference: solve the grid HJB for J* (only for n <= ``reference_max_dim``).
        hjb_num: grid nodes per dimension for the reference.
        baselines: which baselines to simulate next to the method: "lqr_linearization" (SPEC's baseline: the
            deterministic LQR of the linearisation at 0), "lqr_stochastic" (the model's stochastic LQR, i.e. the
            local law alone, everywhere), "analytic" (where the system has one) and "hjb" (the grid reference).
        plot_paths: trajectories recorded (and drawn) per controller.
    """

    def __init__(
        self,
        n_paths: int = 1000,
        T: float = 20.0,  # noqa: N803
        dt: float = 0.005,
        seed: int = 12345,
        reference: bool = True,
        reference_max_dim: int = 2,
        hjb_num: int | list[int] = 201,
        baselines: list[str] = ("lqr_linearization", "analytic", "hjb"),  # type: ignore[assignment]
        plot_paths: int = 20,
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


# ---------------------------------------------------------------------------------------------------- pipelines
class Pipeline:
    """Base class of a method. Subclasses implement :meth:`method_stages`; the evaluation stage is common.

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

    # -- to implement
    def method_stages(self, system: Any, reporter: Reporter) -> Iterator[Stage]:
        raise NotImplementedError

    def hparams(self) -> dict[str, Any]:
        """Flat hyper-parameters for the HPARAMS view (numbers and strings)."""
        return {}

    # -- common
    def stages(self, system: Any, reporter: Reporter, evaluation: EvaluationConfig | None = None) -> Iterator[Stage]:
        """All stages: the method's, then (when ``evaluation`` is given) the closed-loop evaluation."""
        self.system = system
        self.reporter = reporter
        yield from self.method_stages(system, reporter)
        if self.controller is None:
            raise ValidationError(f"{type(self).__name__} finished its stages without producing a controller")
        if evaluation is not None:
            yield from self._evaluation_stages(system, reporter, evaluation)

    def baselines(self, system: Any, names: Sequence[str]) -> dict[str, Callable[[Tensor], Tensor]]:
        out: dict[str, Callable[[Tensor], Tensor]] = {}
        if "lqr_linearization" in names:
            try:
                from .evaluation import lqr_of_linearization

                out["lqr_linearization"] = lqr_of_linearization(system)
            except Exception as e:  # noqa: BLE001 -- a baseline that cannot be built is reported, not fatal
                self.metrics.setdefault("notes", []).append(f"lqr_linearization baseline unavailable: {e}")
        if "lqr_stochastic" in names:
            try:
                from .control.lqr import LinearFeedback

                K, _ = system.stochastic_lqr()  # noqa: N806
                out["lqr_stochastic"] = LinearFeedback(K)
            except Exception as e:  # noqa: BLE001
                self.metrics.setdefault("notes", []).append(f"lqr_stochastic baseline unavailable: {e}")
        if "analytic" in names:
            try:
                system.analytic_policy(torch.zeros(1, system.n, dtype=torch.float64))
                out["analytic"] = system.analytic_policy
            except NotImplementedError:
                pass
        if "hjb" in names and self.reference is not None:
            out["hjb"] = self.reference.controller()
        return out

    def _reference(self, system: Any, cfg: EvaluationConfig) -> Any:
        if not cfg.reference or system.n > cfg.reference_max_dim:
            return None
        if self.reference is None:
            from .reference import solve_hjb_grid

            self.reference = solve_hjb_grid(system, num=cfg.hjb_num)
        return self.reference

    def _evaluation_stages(self, system: Any, reporter: Reporter, cfg: EvaluationConfig) -> Iterator[Stage]:
        def solve_reference(_: int) -> dict[str, float]:
            ref = self._reference(system, cfg)
            if ref is None:
                return {}
            s = ref.summary()
            self.metrics["reference"] = s
            return {"reference/residual": float(s["residual"]), "reference/iterations": float(s["iterations"])}

        if cfg.reference and system.n <= cfg.reference_max_dim:
            yield StepStage("reference", 1, solve_reference)

        def evaluate(_: int) -> dict[str, float]:
            from .evaluation import evaluate_controllers

            ctrls: dict[str, Callable[[Tensor], Tensor]] = {"method": self.controller}  # type: ignore[dict-item]
            ctrls.update({k: v for k, v in self.baselines(system, cfg.baselines).items() if k != "hjb"})
            res = evaluate_controllers(system, ctrls, n_paths=cfg.n_paths, T=cfg.T, dt=cfg.dt, seed=cfg.seed,
                                       reference=self.reference, with_reference=self.reference is not None)
            self.evaluation_result = res
            self.metrics["evaluation"] = _jsonable(res.to_dict())
            self.reporter.text("evaluation", "<pre>" + res.table() + "</pre>")
            print(res.table())
            out: dict[str, float] = {}
            for label, sc in res.scores.items():
                out[f"eval/{label}/J"] = sc.J
                out[f"eval/{label}/stabilised_share"] = sc.stabilised
                if sc.ratio is not None:
                    out[f"eval/{label}/J_ratio"] = sc.ratio
            return out

        yield StepStage("evaluate", 1, evaluate, finish=lambda: self._evaluation_figures(system, reporter, cfg))

    def _evaluation_figures(self, system: Any, reporter: Reporter, cfg: EvaluationConfig) -> dict[str, float]:
        from .data import simulate
        from .plotting import plot_policy, plot_trajectories

        ctrls: dict[str, Callable[[Tensor], Tensor]] = {"method": self.controller}  # type: ignore[dict-item]
        ctrls.update(self.baselines(system, cfg.baselines))
        reporter.figure("figures/controller", plot_policy(ctrls, system.box, title=f"{system.name}: feedback law u(x)"))
        if self.value is not None and self.reference is not None:
            from .plotting import plot_value

            values = {"method": self.value, "grid HJB reference": self.reference.value}
            title = f"{system.name}: value function V(x)"
            reporter.figure("figures/value", plot_value(values, system.box, title=title))
        if cfg.plot_paths > 0:
            gen = torch.Generator().manual_seed(cfg.seed + 1)
            x0 = system.sample_box(cfg.plot_paths, generator=gen)
            T = min(cfg.T, 10.0)  # noqa: N806 -- enough to see convergence, short enough to read
            every = max(1, int(round(T / cfg.dt / 200)))
            paths = {}
            for label, c in ctrls.items():
                sim = simulate(system, c, x0, T, cfg.dt, seed=cfg.seed + 1, record_every=every)
                paths[label] = sim.paths
            S = next(iter(paths.values())).shape[0]  # noqa: N806
            t = torch.arange(S, dtype=torch.float64) * (T / max(S - 1, 1))
            reporter.figure("figures/trajectories", plot_trajectories(t, paths, box=system.box,
                                                                     title=f"{system.name}: closed loop"))
        return {}


def _jsonable(v: Any) -> Any:
    if isinstance(v, Tensor):
        return v.item() if v.numel() == 1 else v.tolist()
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, (int, float, str, bool)) or v is None:
        return v
    return repr(v)


class KPIControl(Pipeline):
    """Koopman policy iteration (:class:`sdeoc_torch.control.KoopmanPolicyIteration`) as a pipeline.

    Args:
        basis: value basis (default: monomials of degree 0..3 in 1-D, 1..4 otherwise with a constant).
        policy_basis: basis of the policy (default: the value basis).
        k0: initial policy: "zero", "lqr" (LQR of the linearisation with its noise) or "analytic".
        dt, n_states, n_realizations: one-step data (SPEC: dt = 0.01).
        closed_loop, evaluation, discount, lambda0, discount_decay, max_iter, tol, reg, common_noise,
            series_terms, mc_paths, zero_gradient: passed to :class:`KoopmanPolicyIteration`.
        seed: data seed.
    """

    name = "kpi"

    def __init__(
        self,
        basis: BasisFactory | nn.Module | None = None,
        policy_basis: BasisFactory | nn.Module | None = None,
        k0: str = "zero",
        dt: float = 0.01,
        n_states: int = 500,
        n_realizations: int = 100,
        closed_loop: str = "data",
        evaluation: str = "lstsq",
        discount: str = "auto",
        lambda0: float | None = None,
        discount_decay: float = 0.6,
        max_iter: int = 30,
        tol: float = 1e-4,
        reg: float = 0.0,
        common_noise: bool = True,
        series_terms: int | None = None,
        mc_paths: int = 0,
        zero_gradient: bool = True,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if k0 not in ("zero", "lqr", "analytic"):
            raise ValidationError(f"k0 must be 'zero', 'lqr' or 'analytic', got {k0!r}")
        self.basis_spec = basis
        self.policy_basis_spec = policy_basis
        self.k0 = k0
        self.dt = check_positive(dt, "dt")
        self.n_states = check_int(n_states, "n_states")
        self.n_realizations = check_int(n_realizations, "n_realizations")
        self.kpi_kwargs = {
            "closed_loop": closed_loop,
            "evaluation": evaluation,
            "discount": discount,
            "lambda0": lambda0,
            "discount_decay": discount_decay,
            "max_iter": max_iter,
            "tol": tol,
            "reg": reg,
            "common_noise": common_noise,
            "series_terms": series_terms,
            "mc_paths": mc_paths,
            "zero_gradient": zero_gradient,
            "seed": seed,
        }
        self.result: Any = None

    def hparams(self) -> dict[str, Any]:
        h = {"method": "kpi", "k0": self.k0, "dt": self.dt, "n_states": self.n_states,
             "n_realizations": self.n_realizations}
        h.update({k: v for k, v in self.kpi_kwargs.items() if isinstance(v, (int, float, str, bool))})
        return h

    def _initial_policy(self, system: Any) -> Any:
        if self.k0 == "zero":
            return None
        if self.k0 == "lqr":
            from .control.lqr import LinearFeedback

            K, _ = system.stochastic_lqr()  # noqa: N806
            return LinearFeedback(K)
        return system.analytic_policy

    def method_stages(self, system: Any, reporter: Reporter) -> Iterator[Stage]:
        from .control.kpi import KoopmanPolicyIteration

        default = MonomialBasis(degree=(0, 3), include_constant=True) if system.n == 1 else MonomialBasis((1, 4))
        basis = _build_basis(self.basis_spec if self.basis_spec is not None else default, system, "basis")
        pbasis = None
        if self.policy_basis_spec is not None:
            pbasis = _build_basis(self.policy_basis_spec, system, "policy_basis")
        kpi = KoopmanPolicyIteration(system, basis, self.dt, self.n_states, self.n_realizations,
                                     policy_basis=pbasis, **self.kpi_kwargs)

        def log_iteration(info: Mapping[str, Any]) -> None:
            it = int(info["iteration"])
            for key in ("change", "spectral_abscissa", "lambda", "residual"):
                reporter.scalar(f"kpi/{key}", float(info[key]), it)
            reporter.scalar("kpi/stabilising", float(bool(info["stabilising"])), it)
            reporter.scalar("kpi/W_norm", float(torch.as_tensor(info["W"]).norm()), it)

        def identify(_: int) -> dict[str, float]:
            kpi.identify()
            return {"kpi/K": float(basis.K)}

        yield StepStage("identify", 1, identify)

        def iterate(_: int) -> dict[str, float]:
            self.result = kpi.fit(self._initial_policy(system), callback=log_iteration)
            return {"kpi/iterations": float(self.result.iterations), "kpi/converged": float(self.result.converged)}

        yield StepStage("policy_iteration", 1, iterate, finish=lambda: self._finish(system, reporter))

    def _evaluation_figures(self, system: Any, reporter: Reporter, cfg: EvaluationConfig) -> dict[str, float]:
        out = super()._evaluation_figures(system, reporter, cfg)
        if self.reference is not None and self.result is not None:
            # Redraw the iterates now that the grid reference exists (at sigma > 0 there is no analytic V*).
            from .plotting import plot_value_iterations

            iterates = [self.result.value_function(i) for i in range(self.result.iterations)]
            reporter.figure("figures/value_iterations", plot_value_iterations(
                iterates, system.box, reference=self.reference.value,
                title=f"{system.name}: KPI iterates W_i vs grid HJB"))
        return out

    def _finish(self, system: Any, reporter: Reporter) -> dict[str, float]:
        from .plotting import plot_history, plot_value_iterations

        res = self.result
        self.controller = res.policy()
        self.value = res.value_function()
        s = res.summary()
        self.metrics["kpi"] = _jsonable(s)
        ref = None
        try:
            system.analytic_value(torch.zeros(1, system.n, dtype=torch.float64))
            if getattr(system, "analytic_exact", False):
                ref = system.analytic_value
        except NotImplementedError:
            pass
        iterates = [res.value_function(i) for i in range(res.iterations)]
        reporter.figure(
            "figures/value_iterations",
            plot_value_iterations(iterates, system.box, reference=ref,
                                  title=f"{system.name}: KPI value W_i per iteration"
                                  + (" (red: analytic V*)" if ref is not None else "")),
        )
        ch = [c for c in s["changes"] if math.isfinite(c)]
        if ch:
            reporter.figure("figures/kpi_change", plot_history({"|W_i - W_i-1| / |W_i|": ch},
                                                                 title="KPI: relative change of W"))
        return {"kpi/final_spectral_abscissa": float(res.final_spectral_abscissa)}


class PFControl(Pipeline):
    """P-F convex method (dual, single shot) as a pipeline: generators -> density program -> blended law.

    Stages: ``data`` (streamed one-step Gram matrices for u = 0 and a unit step per input; skipped for
    ``generators="model"``), ``generators`` (EDMD -> P-F on coefficients, or NSDMD; mass correction),
    ``local_lqr`` (data-driven local linear model and LQR), ``program`` (:class:`DensityOCP` solve), then the
    common evaluation.

    Args:
        basis: the RBF basis (default ``RBFGrid(25, scale=1.4)`` per dimension).
        generators: "data" (estimated from one-step data, the paper's method) or "model" (Galerkin generators
            from the known model: separates estimation error from formulation error).
        estimator: one of :data:`sdeoc_torch.operators.ESTIMATORS` ("edmd": ``K = (G + reg I)^{-1} A``,
            ``P = Lambda^{-1} K' Lambda``; "nsdmd", "nsdmd_edmd": NSDMD weightings; "pinv").
        dt, n_states, n_realizations: one-step data (N initial states on the basis box, R successors).
        data_margin: the initial states cover the basis box widened by this many (largest) widths on every side
            (default 0). The fitted Galerkin projection is w.r.t. the sampled measure: with 0 the outermost bumps
            have about half their mass where no data are, and the estimate there is an extrapolation (on vdp3_pf,
            gEDMD with common noise: control generator error 11.8x |Mg| with 0, 2.3e-4 with 3 widths).
        x0: how the initial states cover the basis box: "grid" (product midpoint grid, N rounded to q^n; default:
            the estimator study measured Mg correlation 0.999 vs 0.727 for "uniform" on scalar_pf at paper size,
            benchmarks/ESTIMATORS.md), "sobol" (scrambled, seeded) or "uniform" (i.i.d.).
        common_noise: the same noise for every input mode (a simulator can, a plant cannot).
        excitation, step_amplitude: the input design of the data (:func:`~sdeoc_torch.operators.excitation_modes`):
            "step" (u = 0 and u = a e_j; the paper, a = 1) or "symmetric" (u = +-a e_j). With fresh noise the
            control generator's noise falls like 1/a (exact for gEDMD on a control-affine system). The P-F
            configs use ``estimator="gedmd"``, "symmetric", 10 and ``data_margin=3`` (measured:
            benchmarks/PF_CONTROL.md); the defaults stay the paper's design.
        mass_correction: make the generators mass conserving (reflecting basis box; SPEC).
        reg: Tikhonov term of EDMD.
        delta, constraint, control_cost, input_bound, drop_tol: passed to :class:`DensityOCP`
            h0_scale: ``h0 = h0_scale * Psi'1`` on the kept centres.
        lqr_radius: half-width of the box where the local linear model is fitted; lqr_states, lqr_realizations:
            its data. blend_radius: support of the local density ``{x'Px < blend_radius^2}``; blend_scale its scale.
        solver: cvxpy solver. residual_tol: accepted relative constraint residual of the solution.
        seed: data seed. max_chunk_elements: memory bound of a data chunk.
    """

    name = "pf"

    def __init__(
        self,
        basis: BasisFactory | nn.Module | None = None,
        generators: str = "data",
        estimator: str = "edmd",
        dt: float = 0.01,
        n_states: int = 5000,
        n_realizations: int = 200,
        x0: str = "grid",
        data_margin: float = 0.0,
        common_noise: bool = True,
        excitation: str = "step",
        step_amplitude: float = 1.0,
        mass_correction: bool = True,
        reg: float = 0.0,
        delta: float = 0.5,
        constraint: str = "equality",
        control_cost: str = "perspective",
        input_bound: float | None = None,
        drop_tol: float = 1e-14,
        h0_scale: float = 1.0,
        collocation: int | list[int] | None = None,
        lqr_radius: float = 0.5,
        lqr_states: int = 400,
        lqr_realizations: int = 200,
        lqr_method: str = "stochastic",
        blend_radius: float = 1.0,
        blend_scale: float = 1.0,
        solver: str = "CLARABEL",
        residual_tol: float = 1e-4,
        seed: int = 0,
        max_chunk_elements: int = 2**22,
    ) -> None:
        super().__init__()
        self.residual_tol = check_positive(residual_tol, "residual_tol")
        from .operators import ESTIMATORS, check_excitation

        choices = (("generators", generators, ("data", "model")), ("estimator", estimator, tuple(ESTIMATORS)))
        for nm, v, allowed in choices:
            if v not in allowed:
                raise ValidationError(f"{nm} must be one of {allowed}, got {v!r}")
        self.basis_spec = basis
        self.generators = generators
        self.estimator = estimator
        self.dt = check_positive(dt, "dt")
        self.n_states = check_int(n_states, "n_states")
        self.n_realizations = check_int(n_realizations, "n_realizations")
        if x0 not in ("grid", "sobol", "uniform"):
            raise ValidationError(f"x0 must be one of ('grid', 'sobol', 'uniform'), got {x0!r}")
        self.x0 = x0
        self.data_margin = check_positive(data_margin, "data_margin", allow_zero=True)
        self.common_noise = bool(common_noise)
        self.step_amplitude = check_excitation(estimator, excitation, step_amplitude)
        self.excitation = excitation
        self.mass_correction = bool(mass_correction)
        self.reg = check_positive(reg, "reg", allow_zero=True)
        self.ocp_kwargs: dict[str, Any] = {"delta": check_positive(delta, "delta", allow_zero=True),
                                           "constraint": constraint, "control_cost": control_cost,
                                           "input_bound": input_bound, "solver": solver, "drop_tol": drop_tol}
        if collocation is not None:
            self.ocp_kwargs["collocation"] = (check_int(collocation, "collocation", minimum=2)
                                              if isinstance(collocation, int) else
                                              [check_int(k, "collocation", minimum=2) for k in collocation])
        self.h0_scale = check_positive(h0_scale, "h0_scale")
        self.lqr_radius = check_positive(lqr_radius, "lqr_radius")
        self.lqr_states = check_int(lqr_states, "lqr_states")
        self.lqr_realizations = check_int(lqr_realizations, "lqr_realizations")
        self.lqr_method = lqr_method
        self.blend_radius = check_positive(blend_radius, "blend_radius")
        self.blend_scale = check_positive(blend_scale, "blend_scale")
        self.seed = check_int(seed, "seed", minimum=0)
        self.max_chunk_elements = check_int(max_chunk_elements, "max_chunk_elements")
        self.M0: Tensor | None = None
        self.Mg: Tensor | None = None
        self.solution: Any = None
        self.local: Any = None

    def hparams(self) -> dict[str, Any]:
        h: dict[str, Any] = {"method": "pf", "generators": self.generators, "estimator": self.estimator,
                             "dt": self.dt, "n_states": self.n_states, "n_realizations": self.n_realizations,
                             "x0": self.x0, "data_margin": self.data_margin, "common_noise": self.common_noise,
                             "mass_correction": self.mass_correction, "excitation": self.excitation,
                             "step_amplitude": self.step_amplitude}
        h.update({k: v for k, v in self.ocp_kwargs.items() if isinstance(v, (int, float, str, bool))})
        return h

    def _basis(self, system: Any) -> nn.Module:
        spec = self.basis_spec if self.basis_spec is not None else RBFGrid(25, scale=1.4)
        return _build_basis(spec, system, "basis")

    def method_stages(self, system: Any, reporter: Reporter) -> Iterator[Stage]:
        basis = self._basis(system)
        self.basis = basis
        reporter.scalar("pf/K", float(basis.K), 0)
        if self.generators == "model":
            def model_generators(_: int) -> dict[str, float]:
                from .control.model_based import galerkin_generators

                g = galerkin_generators(system, basis, mass_correction=self.mass_correction)
                self.M0, self.Mg = g.M0, g.Mg
                return {"pf/leak0_max": float(g.leak0.abs().max())}

            yield StepStage("generators", 1, model_generators)
        else:
            yield from self._data_stages(system, basis, reporter)
        yield StepStage("local_lqr", 1, lambda _: self._local_lqr(system))
        yield StepStage("program", 1, lambda _: self._program(system, basis), finish=lambda: self._figures(system,
                                                                                                           reporter))

    # -- data-driven generators
    def _data_stages(self, system: Any, basis: nn.Module, reporter: Reporter) -> Iterator[Stage]:
        from .data import OneStepSampler
        from .operators import GramAccumulator

        box = self.basis_spec.basis_box(system) if isinstance(self.basis_spec, RBFGrid) else None
        if box is None and self.basis_spec is None:
            box = RBFGrid(25, scale=1.4).basis_box(system)
        if self.data_margin > 0:
            if box is None:
                box = torch.stack([basis.centers.detach().min(0).values, basis.centers.detach().max(0).values], 1)
            pad = self.data_margin * float(basis.widths.detach().max())
            box = box.to(torch.float64) + torch.tensor([-pad, pad], dtype=torch.float64)
        sampler = OneStepSampler(system, self.dt, self.n_states, self.n_realizations, seed=self.seed,
                                 max_chunk_elements=self.max_chunk_elements, box=box, x0=self.x0)
        from .operators import excitation_modes

        modes = excitation_modes(system.m, self.excitation, self.step_amplitude)
        if self.estimator == "gedmd":
            from .operators import GeneratorAccumulator

            diffusion = "sample" if system.sigma > 0 and self.n_realizations > 1 else "none"
            accs = {k: GeneratorAccumulator(basis, self.dt, diffusion=diffusion) for k in modes}
        else:
            accs = {k: GramAccumulator(basis) for k in modes}
        yield StreamStage("data", sampler, modes, accs, finish=lambda: {}, common_noise=self.common_noise)

        def estimate(_: int) -> dict[str, float]:
            return self._estimate(system, basis, accs)

        yield StepStage("generators", 1, estimate)

    def _estimate(self, system: Any, basis: nn.Module, accs: Mapping[str, Any]) -> dict[str, float]:
        from .operators import design_moments, generators_from_grams

        keys = ["zero"] + [f"step{j}" for j in range(system.m)]  # the modes after design_moments
        # accs is in excitation_modes order; gEDMD: drift+diffusion moments, the diffusion part pooled over modes
        G, A, Ed = design_moments(list(accs.values()), self.excitation, self.step_amplitude)  # noqa: N806
        kw: dict[str, Any] = {} if Ed is None else {"diffusion_part": Ed}
        mass = basis.integral() if self.mass_correction else None
        if self.estimator in ("nsdmd", "nsdmd_edmd"):
            def log_nsdmd(info: Mapping[str, Any]) -> None:  # one scalar pair per input mode and check
                for i, (f, gap) in enumerate(zip(info["objective"], info["gap"], strict=True)):
                    name = keys[i] if i < len(keys) else str(i)
                    self.reporter.scalar(f"nsdmd_iter/{name}/objective", float(f), int(info["iteration"]))
                    self.reporter.scalar(f"nsdmd_iter/{name}/gap", float(gap), int(info["iteration"]))

            kw["callback"] = log_nsdmd
        M0, Mg, diag = generators_from_grams(G, A, basis.gram(), self.dt, kind="pf", estimator=self.estimator,  # noqa: N806
                                             reg=self.reg, mass=mass, **kw)
        self.M0, self.Mg = M0, Mg
        self.metrics["generators"] = _jsonable(diag)
        out: dict[str, float] = {}
        if self.estimator == "edmd":
            from .operators import edmd

            for i, k in enumerate(keys):  # relative EDMD residual |G K - A| / |A| per input mode
                Km = edmd(G[i], A[i], reg=self.reg)  # noqa: N806
                out[f"edmd/{k}/residual"] = float((G[i] @ Km - A[i]).norm() / A[i].norm())
        for key in ("objective", "gap"):
            if key in diag:
                for i, v in enumerate(diag[key] if isinstance(diag[key], list) else [diag[key]]):
                    out[f"nsdmd/{keys[i] if i < len(keys) else i}/{key}"] = float(v)
        if "mass_defect_before" in diag:
            out["pf/mass_defect_before"] = float(diag["mass_defect_before"])
        return out

    # -- local law and the program
    def _local_lqr(self, system: Any) -> dict[str, float]:
        from .control.lqr import design_local_lqr, fit_local_linear_model

        model = fit_local_linear_model(system, self.dt, self.lqr_radius, n_states=self.lqr_states,
                                       n_realizations=self.lqr_realizations, seed=self.seed + 1,
                                       common_noise=self.common_noise)
        Q = system.q_matrix if system.q_matrix is not None else torch.eye(system.n, dtype=torch.float64)  # noqa: N806
        self.local = design_local_lqr(model, Q, system.r, method=self.lqr_method)
        out = {"lqr/model_residual": float(model.residual)}
        for i, k in enumerate(self.local.K.reshape(-1).tolist()):
            out[f"lqr/K{i}"] = float(k)
        return out

    def _program(self, system: Any, basis: nn.Module) -> dict[str, float]:
        from .control.blending import BlendedController, LocalDensity
        from .control.density_ocp import DensityOCP

        ocp = DensityOCP((self.M0, self.Mg), basis, system, h0=self.h0_scale if self.h0_scale != 1.0 else None,
                         **self.ocp_kwargs)
        self.ocp = ocp
        sol = ocp.solve(residual_tol=self.residual_tol)
        self.solution = sol
        local_density = LocalDensity.from_radius(self.local.P, self.blend_radius, scale=self.blend_scale)
        self.controller = BlendedController(sol.controller, self.local.controller, local_density)
        self.metrics["program"] = {"objective": sol.objective, "state_cost": sol.state_cost,
                                   "control_cost": sol.control_cost, "status": sol.status, "solver": sol.solver,
                                   "residual": sol.residual, "min_density": sol.min_density,
                                   "solve_time_s": sol.solve_time, "K_kept": int(ocp.K_kept)}
        return {"program/objective": sol.objective, "program/state_cost": sol.state_cost,
                "program/control_cost": sol.control_cost, "program/solve_time_s": sol.solve_time,
                "program/optimal": float(sol.status == "optimal"), "program/residual": sol.residual,
                "program/min_density": sol.min_density}

    def _figures(self, system: Any, reporter: Reporter) -> dict[str, float]:
        from .plotting import plot_density

        sol = self.solution
        reporter.figure("figures/density", plot_density(sol.controller.density, system.box, log=True,
                                                         title=f"{system.name}: occupation density rho = Psi'v"))
        return {}


# ---------------------------------------------------------------------------------------------------- runner
def _run_stage(stage: Stage, reporter: Reporter) -> None:
    if isinstance(stage, StreamStage):
        for mode, i in stage.items():
            stage.update(mode, stage.chunk(mode, i))
    else:
        for i in range(stage.n_steps):
            out = dict(stage.step(i))
            done = bool(out.pop("done", False))
            for k, v in out.items():
                reporter.scalar(k, v, i)
            if done:
                break
    for k, v in dict(stage.finish()).items():
        reporter.scalar(k, v, 0)


def run_pipeline(
    pipeline: Pipeline,
    system: Any,
    evaluation: EvaluationConfig | None = None,
    reporter: Reporter | None = None,
    out_dir: str | Path | None = None,
) -> Pipeline:
    """Run all stages in a plain loop (no Lightning). Returns the pipeline (controller, value, metrics, timings).

    With ``out_dir``, figures are written there as PNG and ``metrics.json`` is written at the end.
    """
    reporter = reporter if reporter is not None else Reporter(out_dir)
    for stage in pipeline.stages(system, reporter, evaluation):
        t0 = time.perf_counter()
        _run_stage(stage, reporter)
        pipeline.timings[stage.name] = time.perf_counter() - t0
    pipeline.metrics["wall_time_s"] = dict(pipeline.timings)
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "metrics.json").write_text(json.dumps(_jsonable(pipeline.metrics), indent=2))
    return pipeline
