"""Run a pipeline's stages under Lightning Trainers (one fit per stage), with checkpoints and TensorBoard."""

from __future__ import annotations

import logging
import time
import warnings
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import ModelCheckpoint

from ..pipelines import EvaluationConfig, Pipeline, Reporter, StepStage, StreamStage
from .callbacks import StageTimer
from .datamodule import OneStepDataModule, StepDataModule
from .modules import GramEstimationModule, StepModule

__all__ = ["TrainerOptions", "run_with_trainer"]


class TrainerOptions:
    """What the Trainer of every stage gets.

    Args:
        accelerator, devices: Lightning's (single process: ``devices=1``; the data device is the pipeline's).
        enable_progress_bar: show a progress bar per stage.
        checkpoint_every_n_steps: save ``checkpoints/<stage>/last.ckpt`` every so many chunks/steps (0: only
            at the end of each stage).
        resume: continue from ``checkpoints/<stage>/last.ckpt`` where present (a finished stage is replayed
            from its final state, an unfinished one continues with the chunks/steps not yet done).
    """

    def __init__(
        self,
        accelerator: str = "cpu",
        devices: int | str = 1,
        enable_progress_bar: bool = True,
        checkpoint_every_n_steps: int = 50,
        resume: bool = False,
    ) -> None:
        self.accelerator = accelerator
        self.devices = devices
        self.enable_progress_bar = bool(enable_progress_bar)
        self.checkpoint_every_n_steps = int(checkpoint_every_n_steps)
        self.resume = bool(resume)


def _trainer(opts: TrainerOptions, ckpt_dir: Path, timer: StageTimer) -> pl.Trainer:
    callbacks: list[pl.Callback] = [timer]
    if opts.checkpoint_every_n_steps > 0:
        callbacks.append(
            ModelCheckpoint(dirpath=ckpt_dir, filename="step{step}", every_n_train_steps=opts.checkpoint_every_n_steps,
                            save_top_k=1, save_last=True, monitor=None)
        )
    return pl.Trainer(
        accelerator=opts.accelerator,
        devices=opts.devices,
        max_epochs=1,
        logger=False,
        enable_checkpointing=opts.checkpoint_every_n_steps > 0,
        enable_progress_bar=opts.enable_progress_bar,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        callbacks=callbacks,
        default_root_dir=str(ckpt_dir),
    )


def run_with_trainer(
    pipeline: Pipeline,
    system: Any,
    out_dir: str | Path,
    reporter: Reporter,
    evaluation: EvaluationConfig | None = None,
    options: TrainerOptions | None = None,
) -> Pipeline:
    """Drive every stage of ``pipeline`` with a Lightning Trainer. Returns the pipeline.

    Wall time per stage goes to ``pipeline.timings`` (and ``time/<stage>`` in the reporter).
    """
    opts = options or TrainerOptions()
    out = Path(out_dir)
    # one Trainer per stage: Lightning's per-fit banner (GPU/TPU availability, tips) would repeat every stage
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.pytorch.accelerators.cuda", "lightning.pytorch"):
        logging.getLogger(name).setLevel(logging.WARNING)
    for k, stage in enumerate(pipeline.stages(system, reporter, evaluation)):
        ckpt_dir = out / "checkpoints" / f"{k:02d}_{stage.name}"
        timer = StageTimer(stage.name, reporter, pipeline.timings)
        trainer = _trainer(opts, ckpt_dir, timer)
        if isinstance(stage, StreamStage):
            done: set[tuple[str, int]] = set()
            module: pl.LightningModule = GramEstimationModule(stage, done, reporter)
            dm: pl.LightningDataModule = OneStepDataModule(stage, done)
        elif isinstance(stage, StepStage):
            progress: dict[str, int] = {"next": 0}
            module = StepModule(stage, progress, reporter)
            dm = StepDataModule(stage, progress)
        else:
            raise TypeError(f"unknown stage type {type(stage).__name__}")
        last = ckpt_dir / "last.ckpt"
        ckpt = str(last) if (opts.resume and last.is_file()) else None
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            # expected for these parameter-free, optimiser-free modules; keep the console readable
            warnings.filterwarnings("ignore", message=".*configure_optimizers.*")
            warnings.filterwarnings("ignore", message=".*does not have many workers.*")
            warnings.filterwarnings("ignore", message=".*IterableDataset.*")
            warnings.filterwarnings("ignore", message=".*no parameters.*")
            warnings.filterwarnings("ignore", message=".*GPU available but not used.*")
            warnings.filterwarnings("ignore", message=".*LeafSpec.*")
            warnings.filterwarnings("ignore", message=".*Total length of .* across ranks is zero.*")
            warnings.filterwarnings("ignore", message=".*exists and is not empty.*")
            trainer.fit(module, datamodule=dm, ckpt_path=ckpt)
        if opts.checkpoint_every_n_steps > 0:
            trainer.save_checkpoint(last)
        t1 = time.perf_counter()
        for key, v in dict(stage.finish()).items():
            reporter.scalar(key, float(v), 0)
        pipeline.timings[stage.name] = t1 - t0 + (time.perf_counter() - t1)
        reporter.scalar(f"time/{stage.name}", pipeline.timings[stage.name], 0)
        reporter.flush()
    pipeline.metrics["wall_time_s"] = dict(pipeline.timings)
    return pipeline
