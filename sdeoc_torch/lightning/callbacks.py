"""TensorBoard reporting and Trainer callbacks."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams as _hparams_summary

from .. import interrupt
from .._validation import check_int
from ..errors import NonFiniteError
from ..pipelines import Reporter

__all__ = ["TensorBoardReporter", "StageTimer", "NonFiniteError", "NonFiniteGuard", "InterruptCheck"]


class TensorBoardReporter(Reporter):
    """A :class:`~sdeoc_torch.pipelines.Reporter` that also writes TensorBoard events to ``log_dir``.

    Scalars go to ``add_scalar`` with the pipeline's own step (iteration number), figures to ``add_image``
    (rendered with :func:`sdeoc_torch.plotting.figure_to_array`) and as PNG files, hyper-parameters to the
    HPARAMS plugin together with the final metrics.
    """

    def __init__(self, out_dir: str | Path, log_dir: str | Path | None = None) -> None:
        super().__init__(out_dir)
        self.log_dir = Path(log_dir) if log_dir is not None else Path(out_dir) / "tensorboard"
        self.writer = SummaryWriter(log_dir=str(self.log_dir))

    def _log_scalar(self, tag: str, value: float, step: int) -> None:
        self.writer.add_scalar(tag, value, step)

    def _log_figure(self, tag: str, fig: Any, step: int) -> None:
        from ..plotting import figure_to_array

        img = figure_to_array(fig)[..., :3]
        self.writer.add_image(tag, img, step, dataformats="HWC")

    def _log_text(self, tag: str, text: str) -> None:
        self.writer.add_text(tag, text)

    def _log_hparams(self, params: dict[str, Any], metrics: dict[str, float]) -> None:
        clean_p = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in params.items()}
        clean_m = {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float)) and math.isfinite(v)}
        exp, ssi, sei = _hparams_summary(clean_p, clean_m)
        fw = self.writer._get_file_writer()
        fw.add_summary(exp)
        fw.add_summary(ssi)
        fw.add_summary(sei)
        for k, v in clean_m.items():
            self.writer.add_scalar(k, v, 0)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.flush()
        self.writer.close()


class StageTimer(pl.Callback):
    """Measures the wall time of a Trainer fit (one stage) and reports it as ``time/<stage>``."""

    def __init__(self, stage_name: str, reporter: Reporter, timings: dict[str, float]) -> None:
        self.stage_name = stage_name
        self.reporter = reporter
        self.timings = timings
        self._t0 = 0.0

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._t0 = time.perf_counter()

    def on_fit_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        dt = time.perf_counter() - self._t0
        self.timings[self.stage_name] = self.timings.get(self.stage_name, 0.0) + dt


def _non_finite(value: Any) -> tuple[int, int] | None:
    """``(bad entries, entries)`` when ``value`` (a number or floating tensor) holds NaN/inf, else None."""
    if isinstance(value, torch.Tensor):
        if not value.is_floating_point() and not value.is_complex():
            return None
        bad = int((~torch.isfinite(value)).sum())
        return (bad, value.numel()) if bad else None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return None if math.isfinite(float(value)) else (1, 1)
    return None


def _watched(trainer: pl.Trainer, pl_module: pl.LightningModule) -> list[tuple[str, str, Any]]:
    """``(description, metric name or "", value)`` of what the guard checks: the Trainer's logged metrics, every
    tensor attribute of the stage's accumulators (the sums ``S_xx``, ``S_xy``, ...; read directly, since e.g. a
    gEDMD accumulator's ``state_dict()`` refuses while realisations are pending) and the scalars the last step
    returned (:attr:`StepModule.last_outputs`)."""
    out: list[tuple[str, str, Any]] = [(f"logged metric {k!r}", k, v) for k, v in trainer.callback_metrics.items()]
    stage = getattr(pl_module, "stage", None)
    for key, acc in (getattr(stage, "accumulators", None) or {}).items():
        for name, v in vars(acc).items():
            if isinstance(v, torch.Tensor):
                out.append((f"accumulator {key!r} tensor {name}", "", v))
    for name, v in (getattr(pl_module, "last_outputs", None) or {}).items():
        out.append((f"step output {name!r}", name, v))
    return out


class NonFiniteGuard(pl.Callback):
    """Stops a stage with :class:`NonFiniteError` as soon as a metric or accumulator is NaN/inf.

    Checked after every ``check_every_n_steps``-th training step and once more when the stage ends: the Trainer's
    logged metrics (``trainer.callback_metrics``), every floating tensor of the stage's accumulators
    (``state_dict()``: the Gram sums ``S_xx``, ``S_xy``, ...) and the scalars the last step returned. The error
    names the stage, the tensor and the step, so a silent NaN never reaches the estimator or the convex program.

    Args:
        stage_name: the stage (for the message).
        check_every_n_steps: check period (1: every chunk/step; a check is one ``isfinite`` pass over the sums).
        allow_prefixes: metric names starting with one of these may be non-finite: by default the evaluation's
            ``eval/`` scores, where a diverged controller's infinite cost is a measured result, not a fault.
    """

    def __init__(self, stage_name: str, check_every_n_steps: int = 1,
                 allow_prefixes: tuple[str, ...] = ("eval/",)) -> None:
        check_int(check_every_n_steps, "check_every_n_steps")
        self.stage_name = stage_name
        self.every = check_every_n_steps
        self.allow = tuple(allow_prefixes)

    def check(self, trainer: pl.Trainer, pl_module: pl.LightningModule, where: str) -> None:
        """Raise :class:`NonFiniteError` if anything watched is non-finite (``where``: for the message)."""
        for name, metric, value in _watched(trainer, pl_module):
            if metric and any(metric.startswith(p) for p in self.allow):
                continue
            bad = _non_finite(value)
            if bad is not None:
                raise NonFiniteError(f"stage {self.stage_name!r}: {name} became non-finite ({bad[0]} of {bad[1]} "
                                     f"entries NaN/inf) {where}; the data or the step that produced it is "
                                     f"numerically unsafe (diverging samples, overflowing features?)")

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        if (batch_idx + 1) % self.every == 0:
            self.check(trainer, pl_module, f"at step {trainer.global_step} (batch {batch_idx})")

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.check(trainer, pl_module, "at the end of the stage")


class InterruptCheck(pl.Callback):
    """Raises :class:`~sdeoc_torch.interrupt.Interrupted` (``safe=True``) before a batch when SIGINT or SIGTERM
    was received: between two chunks or steps, where the stage's state is consistent and may be checkpointed.

    Lightning's own SIGTERM handling only stops at the end of the epoch, i.e. of the whole stage (one epoch
    per stage here); this callback stops at the next batch.
    """

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        interrupt.check()
