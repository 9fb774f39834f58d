"""What a run shows and how its work is described: the :class:`Reporter` and the two kinds of stage.

* :class:`StreamStage` -- a pass over chunked one-step data reduced into accumulators (memory bounded);
* :class:`StepStage` -- ``n_steps`` calls of a step function (an iteration, a solve, an evaluation).

The base :class:`Reporter` keeps scalars in memory and writes figures as PNG files; the Lightning layer's subclass
also writes TensorBoard events. This module imports neither Lightning nor TensorBoard.

Both runners show a stage's progress through :func:`stage_progress` (:mod:`sdeoc_torch.progress`): every scalar a
stage reports also appears in its counter, and the counter itself is written as ``progress/<stage>/...`` scalars.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..interrupt import stop_if_cancelled
from ..plotting import save_figure
from ..progress import ProgressOptions, StageProgress, current

__all__ = ["Reporter", "StreamStage", "StepStage", "Stage", "stage_progress"]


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
        """Record ``value`` under ``tag`` at ``step`` (non-finite values are kept in memory, not logged).

        The value also shows in the counter of the open stage (:func:`sdeoc_torch.progress.current`). Called from
        the worker of an interrupted step (:func:`sdeoc_torch.interrupt.call`), it raises
        :class:`~sdeoc_torch.interrupt.Interrupted`, so that the abandoned computation stops at its next report.
        """
        stop_if_cancelled()
        v = float(value)
        self.scalars.setdefault(tag, []).append((int(step), v))
        if math.isfinite(v):
            self._log_scalar(tag, v, int(step))
        stage = current()
        if stage is not None and not tag.startswith("progress/"):
            stage.scalar(tag, v, int(step))

    def progress(self, stage: StageProgress) -> None:
        """Record a stage's counter: ``progress/<stage>/elapsed_s`` and, when counted, ``progress/<stage>/done``
        (and ``/fraction`` with a known total), at step = the number of counter periods so far."""
        name = stage.name
        self.scalar(f"progress/{name}/elapsed_s", stage.elapsed(), stage.ticks)
        if stage.done or stage.total:
            self.scalar(f"progress/{name}/done", float(stage.done), stage.ticks)
        frac = stage.fraction()
        if frac is not None:
            self.scalar(f"progress/{name}/fraction", frac, stage.ticks)

    def figure(self, tag: str, fig: Any, step: int = 0) -> None:
        """Save a matplotlib figure as PNG (``figures/<tag>.png``, a leading "figures/" dropped) and forward it."""
        if self.out_dir is not None:
            name = re.sub(r"[^A-Za-z0-9_.-]+", "_", tag.removeprefix("figures/"))
            path = save_figure(fig, self.out_dir / "figures" / f"{name}.png")
            self.figure_paths[tag] = path
        self._log_figure(tag, fig, int(step))

    def text(self, tag: str, text: str) -> None:
        """Record a text (an HTML ``<pre>`` table, an error message) under ``tag``."""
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


def stage_progress(stage: Stage, reporter: Reporter, options: ProgressOptions | None = None,
                   total: int | None = None) -> StageProgress:
    """The (unopened) progress of ``stage``: chunks of a stream stage, steps of a step stage with several steps
    (``total`` overrides, e.g. one rank's share); each counter period is recorded by ``reporter.progress``."""
    count: int | None = total
    if isinstance(stage, StreamStage):
        unit = "chunks"
        if count is None:
            count = len(stage.items())
    else:
        unit = "steps"
        if count is None and stage.n_steps > 1:
            count = stage.n_steps
    return StageProgress(stage.name, count, unit, options, on_tick=reporter.progress)
