"""TensorBoard reporting and Trainer callbacks."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams as _hparams_summary

from ..pipelines import Reporter

__all__ = ["TensorBoardReporter", "StageTimer"]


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
