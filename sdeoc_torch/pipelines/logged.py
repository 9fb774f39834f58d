"""Logged transitions as the data source of a pipeline: the log, its held-out split, what is estimated from it.

A pipeline without a source draws designed one-step data from its simulator; one given a :class:`LogSource`
(:meth:`~sdeoc_torch.pipelines.Pipeline.use_log`, or ``train.py --data FILE``) estimates everything from the log
instead -- the generators (:func:`~sdeoc_torch.operators.generators_from_transitions` on the training split, streamed
in chunks), the local LQR (:func:`~sdeoc_torch.methods.local_lqr_from_transitions`) -- and reads only the cost of the
task (:class:`~sdeoc_torch.task.Task`), never the dynamics of a system. The held-out episodes judge the fitted
generators by their one-step prediction error (:meth:`LogSource.validate`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from .._validation import check_int
from ..bases import centres_box
from ..basis_factories import GRID_SCALE
from ..diagnostics import COVERAGE_MIN, relative_coverage
from ..errors import ValidationError
from ..fitted_sde import LACK_OF_FIT_SHARE, LACK_OF_FIT_Z, FittedSDE, SDEFitOptions, fit_rows, fit_sde, lack_of_fit
from ..operators import TransferGenerators, generators_from_transitions
from ..options import EstimationOptions
from ..progress import advance, note
from ..progress import current as current_progress
from ..task import Task, check_task_agrees
from ..transitions import (
    NONFINITE_MODES,
    LoggedDataWarning,
    TransitionData,
    check_box,
    check_enough,
    load_transitions,
    uniformising_weights,
)
from .stages import Stage, StepStage

__all__ = ["LOG_MODELS", "STATE_BOX_SHARE", "VALIDATION_ROWS", "LoggedData", "LogSource"]

#: how a method uses a log: "sde" fits a control-affine SDE to it (:func:`~sdeoc_torch.fitted_sde.fit_sde`) and runs
#: the method's designed-data recipe on that model; "generators" regresses the method's generators on the log itself;
#: "auto" fits the SDE and keeps it unless its lack of fit on the held-out episodes says the fields miss the log
#: (:func:`~sdeoc_torch.fitted_sde.lack_of_fit`), and then regresses the generators instead
LOG_MODELS = ("auto", "sde", "generators")

#: the share of the logged states (per coordinate) inside the box a basis on the data covers
STATE_BOX_SHARE = 0.99
#: at most this many held-out (and as many training) transitions are predicted by the validation: its error
#: estimates are then precise to a fraction of a percent, at a cost that does not grow with the log
VALIDATION_ROWS = 2**18


@dataclass(frozen=True)
class LoggedData:
    """Where a log is and how it is read (the top-level ``data:`` block of a config).

    Attributes:
        path: the ``.npz`` log (:func:`~sdeoc_torch.transitions.load_transitions`); None: no log.
        held_out: the share of the episodes held out for validation, in (0, 1)
            (:meth:`~sdeoc_torch.transitions.TransitionData.split`).
        split_seed: the seed of that split.
        nonfinite: "error" (refuse a row holding NaN or inf) or "drop" (drop such rows, with a warning).
        chunk_size: transitions per streamed chunk of the estimation (working memory).
        model: a key of :data:`LOG_MODELS`: "auto" (default: the fitted SDE, measured on logs whose state density is
            far from uniform, benchmarks/LOGGED.md, unless its lack of fit is flagged; then the regression), "sde"
            (the fitted SDE always, a flagged lack of fit only warns) or "generators" (the regression of the
            generators on the log).
        sde: the field regression of ``model`` "auto" and "sde" (:class:`~sdeoc_torch.fitted_sde.SDEFitOptions`).
    """

    path: str | None = None
    held_out: float = 0.2
    split_seed: int = 0
    nonfinite: str = "error"
    chunk_size: int = 65536
    model: str = "auto"
    sde: SDEFitOptions = field(default_factory=SDEFitOptions)

    def __post_init__(self) -> None:
        if self.path is not None and not isinstance(self.path, str):
            raise ValidationError(f"data.path must be a file name, got {self.path!r}")
        if not 0.0 < float(self.held_out) < 1.0:
            raise ValidationError(f"data.held_out must be a share in (0, 1), got {self.held_out!r}")
        if self.nonfinite not in NONFINITE_MODES:
            raise ValidationError(f"data.nonfinite must be one of {NONFINITE_MODES}, got {self.nonfinite!r}")
        object.__setattr__(self, "held_out", float(self.held_out))
        object.__setattr__(self, "split_seed", check_int(self.split_seed, "data.split_seed", minimum=0))
        object.__setattr__(self, "chunk_size", check_int(self.chunk_size, "data.chunk_size"))
        if self.model not in LOG_MODELS:
            raise ValidationError(f"data.model must be one of {LOG_MODELS}, got {self.model!r}")
        if not isinstance(self.sde, SDEFitOptions):
            raise ValidationError(f"data.sde must be SDEFitOptions, got {type(self.sde).__name__}")


class _CountedChunks:
    """A log whose ``chunks`` advance the open stage's counter by one per chunk (same rows, same order)."""

    def __init__(self, data: TransitionData) -> None:
        self.data = data
        self.x, self.u, self.y, self.dt = data.x, data.u, data.y, data.dt

    def chunks(self, size: int) -> Iterator[tuple[Tensor, Tensor, Tensor]]:
        counter = current_progress()
        if counter is not None:
            counter.update(0, total=math.ceil(self.data.N / size), unit="chunks")
        for chunk in self.data.chunks(size):
            yield chunk
            advance()


class LogSource:
    """A log as a pipeline's data source.

    Args:
        data: the log, read when the ``data`` stage runs (:class:`LoggedData`), or a
            :class:`~sdeoc_torch.transitions.TransitionData` already in memory (then ``options`` sets the split).
        task: the task (:class:`~sdeoc_torch.task.Task`); None: the cost view of the system the pipeline is run on
            (:meth:`Task.from_system`). With both, the system is for judging only and must agree with the task.
        options: the split and chunk size for in-memory ``data`` (default ``LoggedData()``).

    After the ``data`` stage: :attr:`train`, :attr:`held` (the split by episodes), :attr:`task`.
    """

    def __init__(self, data: LoggedData | TransitionData, task: Task | None = None,
                 options: LoggedData | None = None) -> None:
        if isinstance(data, LoggedData):
            if data.path is None:
                raise ValidationError("data.path is not set: give the log's file (train.py --data FILE)")
            self.options, self._data = data, None
        elif isinstance(data, TransitionData):
            self.options, self._data = options if options is not None else LoggedData(), data
        else:
            raise ValidationError(f"data must be LoggedData (a file) or TransitionData, got {type(data).__name__}")
        if task is not None and not isinstance(task, Task):
            raise ValidationError(f"task must be a sdeoc_torch.task.Task, got {type(task).__name__}")
        self.given_task = task
        self.task: Task | None = task
        self.train: TransitionData | None = None
        self.held: TransitionData | None = None
        self.model: FittedSDE | None = None
        self.route = self.options.model  # "auto" turns into "sde" or "generators" when the SDE is fitted

    @property
    def fits_sde(self) -> bool:
        """Whether the methods run their designed recipe on an SDE fitted to the log (``options.model``; for "auto"
        True until the fit's lack of fit turns the route to the regression)."""
        return self.route in ("auto", "sde")

    def model_record(self) -> dict[str, Any]:
        """What the run did with the log: the model asked for, the one used, and the fit's lack of fit."""
        lof = None if self.model is None else self.model.meta.get("lack_of_fit")
        return {"requested": self.options.model, "used": self.route, "lack_of_fit": lof}

    def data_stages(self, K: int | None = None) -> Iterator[Stage]:
        """The ``data`` stage of a regression route (:meth:`load`, checking K basis functions), or, when the log was
        read already (the "auto" route turned to the regression after the fit), only the check of K."""
        if self.train is None:
            yield StepStage("data", 1, lambda _: self.load(K))
        elif K is not None:
            check_enough(self.train, K)

    def fit_model(self) -> dict[str, float]:
        """The ``sde_fit`` stage: :attr:`model`, the SDE fitted to the training split (after :meth:`load`), and its
        lack of fit on the held-out split (:func:`~sdeoc_torch.fitted_sde.lack_of_fit`, in
        ``model.meta["lack_of_fit"]``). When the fields miss the log by more than
        :data:`~sdeoc_torch.fitted_sde.LACK_OF_FIT_SHARE` of a field, beyond noise (``z`` above
        :data:`~sdeoc_torch.fitted_sde.LACK_OF_FIT_Z`), a LoggedDataWarning says so, and the "auto" route turns to the
        regression of the generators (:attr:`route`); "sde" keeps the model and names what to change."""
        train, held = self.splits()
        self.model = fit_sde(train, self._task(), self.options.sde)
        lof = lack_of_fit(self.model, held)
        self.model.meta["lack_of_fit"] = lof
        out = {"sde/N_fit": float(self.model.meta["N_fit"]),
               "sde/residual_share": float(self.model.meta["residual_share"])}
        flagged = lof["share"] is not None and lof["share"] > LACK_OF_FIT_SHARE and lof["z"] > LACK_OF_FIT_Z
        if lof["share"] is not None:
            out["sde/lack_of_fit"] = float(lof["share"])
        if self.route == "auto":
            self.route = "generators" if flagged else "sde"
        if flagged:
            then = ("the methods regress the generators on the log instead (data.model: auto; data.model: sde keeps "
                    "the fitted SDE)" if self.route == "generators" else "a law designed on this model may fail on "
                    "the plant: raise data.sde.degree, add data.sde.rbf_per_dim, or regress the generators on the "
                    "log itself with data.model: generators")
            warnings.warn(f"the SDE fitted to the log misses the held-out transitions' local one-step means by "
                          f"{100 * lof['share']:.1f}% of a field (z = {lof['z']:.1f} over {lof['cells']} cells; "
                          f"noise {100 * lof['noise']:.1f}%): the plant's fields are far from degree-"
                          f"{self.options.sde.degree} polynomials on the box; {then}", LoggedDataWarning,
                          stacklevel=2)
        return out

    def task_for(self, system: Any) -> Task:
        """The task the method reads: the given one (checked against ``system`` when there is one), else the cost
        view of ``system``."""
        if self.given_task is None:
            if system is None:
                raise ValidationError("logged data need a task or a system: name a task (n, m, box, q_matrix or q, "
                                      "r) or a system whose cost to use")
            self.task = Task.from_system(system)
        else:
            if system is not None:
                check_task_agrees(self.given_task, system)
            self.task = self.given_task
        return self.task

    def load(self, K: int | None = None) -> dict[str, float]:
        """The ``data`` stage: read the log (checked against the task's m and box), split it by episodes, check
        that the training split has enough transitions for K basis functions (when given)."""
        task = self._task()
        if self._data is None:
            note(reading=str(self.options.path))
            data = load_transitions(str(self.options.path), nonfinite=self.options.nonfinite, m=task.m, box=task.box)
        else:
            data = self._data
            if data.m != task.m:
                raise ValidationError(f"the log's u has {data.m} columns, the task has m = {task.m} inputs")
            check_box(data, task.box)
        self.train, self.held = data.split(self.options.held_out, self.options.split_seed)
        if K is not None:
            check_enough(self.train, K)
        inside = ((data.x >= task.box[:, 0]) & (data.x <= task.box[:, 1])).all(1).double().mean()
        return {"data/N": float(data.N), "data/N_train": float(self.train.N), "data/N_held": float(self.held.N),
                "data/dt": float(data.dt), "data/share_in_box": float(inside),
                "data/max_abs_u": float(data.u.abs().max())}

    def state_box(self, share: float = STATE_BOX_SHARE) -> Tensor:
        """``(n, 2)``: per coordinate, the central ``share`` of the training states ``x`` (quantiles ``(1 - share)
        / 2`` and ``(1 + share) / 2``, so a few far excursions do not stretch it); the box a basis on the data
        covers."""
        train, _ = self.splits()
        step = max(1, train.N // 2**20)  # torch.quantile's input limit; an even subsample is plenty
        x = train.x[::step].to(torch.float64)
        lo, hi = (1.0 - share) / 2.0, (1.0 + share) / 2.0
        q = torch.quantile(x, torch.tensor([lo, hi], dtype=torch.float64, device=x.device), dim=0)  # (2, n)
        return q.T.contiguous().cpu()

    def basis_box(self, box: Any, scale: float = GRID_SCALE) -> Tensor:
        """``(n, 2)``: the box a basis on the log covers: :meth:`state_box` cut to ``scale`` times the task's ``box``
        about its centre (the designed recipe's basis box: a log that wanders far from the task's box does not thin
        the basis over it), then widened to hold ``box`` itself (where the law is wanted; functions there that the
        log misses are pruned, :meth:`covered_basis`, and the law hands over to the local one,
        :class:`~sdeoc_torch.control.coverage.CoveredController`)."""
        sb, tb = self.state_box(), torch.as_tensor(box, dtype=torch.float64).cpu()
        mid, half = tb.mean(dim=1), 0.5 * scale * (tb[:, 1] - tb[:, 0])
        lo = torch.minimum(torch.maximum(sb[:, 0], mid - half), tb[:, 0])
        hi = torch.maximum(torch.minimum(sb[:, 1], mid + half), tb[:, 1])
        return torch.stack([lo, hi], dim=1)

    def covered_basis(self, basis: Any, threshold: float = COVERAGE_MIN) -> tuple[Any, int]:
        """``(basis, removed)``: ``basis`` without the functions the training states (almost) miss -- data mass
        ``sum_i psi_k(x_i)^2`` over the function's own ``int psi_k^2`` below ``threshold`` times the largest --
        whose generator columns the regression cannot estimate (a rank-deficient Gram otherwise). Bases without
        ``remove`` and ``gram`` come back as they are."""
        if not (callable(getattr(basis, "remove", None)) and callable(getattr(basis, "gram", None))):
            return basis, 0
        mass = torch.zeros(int(basis.K), dtype=torch.float64)
        with torch.no_grad():
            for x in self.state_sample():
                mass += basis(x).to(torch.float64).square().sum(0).cpu()
            empty = relative_coverage(mass, basis.gram().diagonal()) < threshold
        if not bool(empty.any()) or bool(empty.all()):
            return basis, 0
        return basis.remove(empty), int(empty.sum())

    def state_sample(self, rows: int = VALIDATION_ROWS) -> Iterator[Tensor]:
        """About ``rows`` evenly spaced training states ``x``, in chunks (an even subsample sees every region the
        log covers, at a cost that does not grow with the log)."""
        train, _ = self.splits()
        step = max(1, train.N // check_int(rows, "rows"))
        for x, _u, _y in train.chunks(self.options.chunk_size * step):
            yield x[::step]

    def summary(self) -> dict[str, Any]:
        """What was read, for metrics.json."""
        train, held = self.splits()
        return {"path": self.options.path, "N_train": train.N, "N_held": held.N, "dt": train.dt,
                "held_out": self.options.held_out, "split_seed": self.options.split_seed,
                "state_range": torch.stack([train.x.amin(0), train.x.amax(0)], 1).tolist(),
                "input_range": torch.stack([train.u.amin(0), train.u.amax(0)], 1).tolist()}

    def in_box(self, box: Any) -> TransitionData:
        """The training transitions whose state ``x`` lies in ``box`` (``(n, 2)``); an error when none does."""
        train, _ = self.splits()
        b = torch.as_tensor(box, dtype=torch.float64).to(train.x.device)
        inside = ((train.x >= b[:, 0]) & (train.x <= b[:, 1])).all(1)
        if not bool(inside.any()):
            raise ValidationError(f"no logged state of the training split lies in the box {b.tolist()}: log states "
                                  "inside the task's box")
        return train.subset(inside)

    def generators(self, basis: Any, kind: str, estimation: EstimationOptions,
                   data: TransitionData | None = None) -> TransferGenerators:
        """The generators of ``data`` (default the training split; streamed, the stage's counter counts the
        chunks). P-F generators regress with :func:`~sdeoc_torch.transitions.uniformising_weights` on the box of
        the basis' centres (the duals ``Lam^-1 L' Lam`` assume the uniform measure there)."""
        train = self.splits()[0] if data is None else data
        weights = None
        if kind == "pf":
            box = centres_box(basis)
            weights = uniformising_weights(train.x, (self.state_box() if box is None else box).to(torch.float64))
        return generators_from_transitions(_CountedChunks(train), basis, kind=kind, estimation=estimation,
                                           chunk_size=self.options.chunk_size, weights=weights)

    def validate(self, generators: TransferGenerators, basis: Any) -> dict[str, Any]:
        """One-step prediction of the observables on the held-out episodes: ``psi(y) ~ psi(x) + dt (L0 + sum_j u_j
        L_j)' psi(x)`` with the Koopman form of ``generators`` (P-F forms are turned back, ``L = Lam^-1 M' Lam``).

        Per observable k: ``rmse`` of that prediction, ``rmse_persistence`` of ``psi(y) ~ psi(x)`` and their ratio
        ``relative`` (below 1: the generators explain part of the step; the noise of one step bounds what any
        model can explain), on the first :data:`VALIDATION_ROWS` held-out transitions at most. Also the same
        ratios on as many training rows (``train_relative``), to see over-fitting."""
        train, held = self.splits()
        L0, Lg = _koopman_forms(generators, basis)
        n_rows = min(held.N, train.N, VALIDATION_ROWS)
        held = held.subset(torch.arange(n_rows, device=held.x.device))
        out = {"held": _prediction_errors(held, basis, L0, Lg, self.options.chunk_size)}
        rows = torch.arange(n_rows, device=train.x.device)
        out["train"] = _prediction_errors(train.subset(rows), basis, L0, Lg, self.options.chunk_size)
        return _summary(out["held"], out["train"], held.N)

    def validate_model(self, model: FittedSDE) -> dict[str, Any]:
        """One-step prediction of the state by the fitted SDE on the held-out episodes, in the form of
        :meth:`validate` with the state's coordinates as the observables: ``y ~ x + dt (f(x) + g(x) u)`` against
        ``y ~ x``; also ``noise_calibration``, the held-out mean of ``|y - x - dt (f + g u)|^2`` over ``dt tr a(x)``
        (1 when the fitted noise has the log's size). Only transitions in the model's fit box count (beyond it the
        fields are an extrapolation)."""
        scale = float(model.meta["scale"])
        train, held = (fit_rows(part, self._task(), scale) for part in self.splits())
        n_rows = min(held.N, train.N, VALIDATION_ROWS)
        out = {}
        for name, part in (("held", held), ("train", train)):
            rows = part.subset(torch.arange(n_rows, device=part.x.device))
            with torch.no_grad():
                step = rows.dt * model.drift(rows.x, rows.u)
                res, base = rows.y - rows.x - step, rows.y - rows.x
                s = model.noise(rows.x)
                spread = rows.dt * s.square().sum((1, 2))
            rmse, rmse0 = res.square().mean(0).sqrt(), base.square().mean(0).sqrt()
            out[name] = {"rmse": rmse.tolist(), "rmse_persistence": rmse0.tolist(),
                         "relative": (rmse / rmse0.clamp_min(1e-300)).tolist(),
                         "calibration": float(res.square().sum(1).mean() / spread.mean().clamp_min(1e-300))}
        return {**_summary(out["held"], out["train"], n_rows), "noise_calibration": out["held"]["calibration"],
                "model": model.meta}

    def _task(self) -> Task:
        if self.task is None:
            raise ValidationError("the log's task is not known yet: call task_for(system) first")
        return self.task

    def splits(self) -> tuple[TransitionData, TransitionData]:
        """``(train, held)`` of the log (after the ``data`` stage)."""
        if self.train is None or self.held is None:
            raise ValidationError("the log is not read yet: run the data stage (LogSource.load) first")
        return self.train, self.held


def _summary(held: dict[str, Any], train: dict[str, Any], n_held: int) -> dict[str, Any]:
    """The validation record of :meth:`LogSource.validate` from the held-out and training rows' errors."""
    rel_h, rel_t = held["relative"], train["relative"]
    return {"n_held": n_held, "rmse": held["rmse"], "rmse_persistence": held["rmse_persistence"],
            "relative": rel_h, "train_relative": rel_t, "relative_median": float(torch.tensor(rel_h).median()),
            "relative_max": float(torch.tensor(rel_h).max()),
            "train_relative_median": float(torch.tensor(rel_t).median())}


def _koopman_forms(generators: TransferGenerators, basis: Any) -> tuple[Tensor, Tensor]:
    M0, Mg = generators.M0.to(torch.float64), generators.Mg.to(torch.float64)
    if generators.kind == "koopman":
        return M0, Mg
    Lam = basis.gram().detach().to(torch.float64)
    M = torch.cat([M0.unsqueeze(0), Mg])
    L = torch.linalg.solve(Lam, M.transpose(1, 2) @ Lam)  # the inverse of M = Lam^-1 L' Lam
    return L[0], L[1:]


@torch.no_grad()
def _prediction_errors(data: TransitionData, basis: Any, L0: Tensor, Lg: Tensor, size: int) -> dict[str, Any]:
    err = torch.zeros(L0.shape[0], dtype=torch.float64)
    base = torch.zeros_like(err)
    for x, u, y in data.chunks(size):
        P, Py = basis(x).to(torch.float64), basis(y).to(torch.float64)
        rate = P @ L0 + torch.einsum("bj,bk,jkl->bl", u.to(torch.float64), P, Lg)
        err += (P + data.dt * rate - Py).square().sum(0)
        base += (Py - P).square().sum(0)
    rmse, rmse0 = (err / data.N).sqrt(), (base / data.N).sqrt()
    rel = torch.where(rmse0 > 0, rmse / rmse0.clamp_min(1e-300), torch.zeros_like(rmse))
    return {"rmse": rmse.tolist(), "rmse_persistence": rmse0.tolist(), "relative": rel.tolist()}
