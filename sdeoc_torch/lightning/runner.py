"""Run a pipeline's stages under Lightning Trainers (one fit per stage), with checkpoints and TensorBoard."""

from __future__ import annotations

import dataclasses
import logging
import signal
import time
import warnings
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.utilities.exceptions import SIGTERMException

from .. import interrupt
from .._validation import check_int, check_positive
from ..distributed import env_is_rank_zero
from ..errors import ArtifactError, ValidationError
from ..pipelines import EvaluationConfig, Pipeline, Reporter, Stage, StepStage, StreamStage
from ..pipelines.stages import stage_progress
from ..progress import ProgressOptions, StageProgress
from .callbacks import InterruptCheck, NonFiniteGuard, StageTimer
from .datamodule import OneStepDataModule, StepDataModule
from .modules import _CKPT_KEY, GramEstimationModule, StepModule
from .strategy import AccumulationStrategy

__all__ = ["TrainerOptions", "run_with_trainer", "check_checkpoint", "PeriodicCheckpoint"]


_STRATEGIES = ("auto", "single", "ddp")


class TrainerOptions:
    """What the Trainer of every stage gets.

    Args:
        accelerator: Lightning's ("cpu", "gpu"/"cuda", "auto"). The streamed Gram pass runs on the Trainer's device
            (chunks drawn there, basis and sums moved there); everything after it (generator estimation, convex
            program, evaluation) gets float64 CPU tensors.
        devices: processes per node (an int, or "auto").
        num_nodes: machines (each running ``devices`` processes).
        strategy: "auto" (one process when ``devices == 1`` and ``num_nodes == 1``, else "ddp"), "single" (one
            process, ``devices`` must be 1), or "ddp": several processes with
            :class:`~sdeoc_torch.lightning.strategy.AccumulationStrategy` -- DDP's launching and process group
            without the gradient wrapper; each rank reduces a disjoint shard of the initial states, the sums and
            counts are all-reduced, later stages run replicated on every rank (rank 0 writes the outputs).
            Launch: ``python train.py ... --trainer.devices 2`` (Lightning starts the other processes itself), or
            ``torchrun --nproc_per_node 4 train.py ... --trainer.devices 4``, or under SLURM ``srun`` with
            ``--ntasks-per-node`` = ``devices`` and ``--nodes`` = ``num_nodes`` (Lightning reads the environment).
        process_group_backend: "gloo", "nccl", or None (NCCL on GPUs, gloo on CPUs).
        enable_progress_bar: draw each stage's counter as a bar when stderr is a terminal (the start and end lines,
            the periodic counter lines elsewhere and the TensorBoard counters are always on).
        progress_every_s: period of the counter (log line and ``progress/<stage>/...`` scalars), in seconds.
        checkpoint_every_n_steps: save ``checkpoints/<stage>/last.ckpt`` every so many chunks/steps, at the end of
            each stage and when a run is interrupted between chunks (0: no checkpoints).
        resume: continue from ``checkpoints/<stage>/last.ckpt`` where present (a finished stage is replayed
            from its final state, an unfinished one continues with the chunks/steps not yet done; the same
            number of processes as when it was written). Step stages that cannot save their state
            (no ``state``/``load_state``) are recomputed. The checkpoint is read with the safe loader
            (``weights_only=True``): a file that would run code is refused with ``ArtifactError``.
        detect_non_finite: stop a stage with ``NonFiniteError`` when a logged metric, a step's scalars or an
            accumulator sum becomes NaN/inf (:class:`~sdeoc_torch.lightning.callbacks.NonFiniteGuard`).
    """

    def __init__(
        self,
        accelerator: str = "cpu",
        devices: int | str = 1,
        enable_progress_bar: bool = True,
        checkpoint_every_n_steps: int = 50,
        resume: bool = False,
        strategy: str = "auto",
        num_nodes: int = 1,
        process_group_backend: str | None = None,
        detect_non_finite: bool = True,
        progress_every_s: float = 10.0,
    ) -> None:
        if not isinstance(accelerator, str) or not accelerator:
            raise ValidationError(f"trainer.accelerator must be a non-empty string, got {accelerator!r}")
        if isinstance(devices, bool) or not ((isinstance(devices, int) and devices >= 1) or devices == "auto"):
            raise ValidationError(f"trainer.devices must be an integer >= 1 or 'auto', got {devices!r}")
        if strategy not in _STRATEGIES:
            raise ValidationError(f"trainer.strategy must be one of {_STRATEGIES}, got {strategy!r}")
        if process_group_backend not in (None, "gloo", "nccl"):
            raise ValidationError(f"trainer.process_group_backend must be 'gloo', 'nccl' or None, "
                                  f"got {process_group_backend!r}")
        self.num_nodes = check_int(num_nodes, "trainer.num_nodes")
        if strategy == "single" and (devices != 1 or self.num_nodes != 1):
            raise ValidationError(f"trainer.strategy 'single' needs devices = 1 and num_nodes = 1, got devices = "
                                  f"{devices!r}, num_nodes = {self.num_nodes}")
        self.accelerator = accelerator
        self.devices = devices
        self.strategy = strategy
        self.process_group_backend = process_group_backend
        self.enable_progress_bar = bool(enable_progress_bar)
        self.checkpoint_every_n_steps = check_int(checkpoint_every_n_steps, "trainer.checkpoint_every_n_steps",
                                                  minimum=0)
        self.resume = bool(resume)
        self.detect_non_finite = bool(detect_non_finite)
        self.progress_every_s = check_positive(progress_every_s, "trainer.progress_every_s")

    def multi_process(self) -> bool:
        """Whether the Trainers run several processes (the "ddp" strategy)."""
        if self.strategy == "ddp":
            return True
        return self.strategy == "auto" and (self.devices != 1 or self.num_nodes != 1)

    def lightning_strategy(self) -> Any:
        """The ``strategy`` argument of the Trainers."""
        if self.multi_process():
            return AccumulationStrategy(process_group_backend=self.process_group_backend)
        return "auto"


def check_checkpoint(path: str | Path) -> None:
    """Refuse a checkpoint that the safe loader cannot read, before Lightning touches it.

    The file is opened with ``torch.load(weights_only=True)`` (tensors, numbers, strings and containers only), so
    a pickle that would import or run code is refused rather than executed; the Trainer then resumes with
    ``weights_only=True`` as well. Raises :class:`~sdeoc_torch.errors.ArtifactError` naming the file.
    """
    import torch

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 -- UnpicklingError, corrupt zip, truncated file: refuse, never execute
        raise ArtifactError(f"checkpoint {str(path)!r} was refused by the safe loader (corrupt, truncated, or it "
                            f"would run code when unpickled): {type(e).__name__}: {e}") from None
    if not isinstance(ckpt, dict) or _CKPT_KEY not in ckpt:
        raise ArtifactError(f"checkpoint {str(path)!r} is not an sdeoc_torch stage checkpoint")


class PeriodicCheckpoint(pl.Callback):
    """Writes ``path`` (atomically, via ``trainer.save_checkpoint``) after every ``every``-th training batch, and
    once more when the stage is interrupted between two batches.

    Why not Lightning's ``ModelCheckpoint(every_n_train_steps=...)``: it counts *optimizer* steps
    (``trainer.global_step``), and the stage modules run manual optimisation with no optimizer, so the global step
    stays 0 and it never fired: a run killed mid-pass had no checkpoint and restarted from scratch. This callback
    counts batches (chunks or steps). Every rank calls it at the same batch (equal step counts, padding included),
    as the modules' ``on_save_checkpoint`` collectives need; the strategy writes from rank 0.

    On :class:`~sdeoc_torch.interrupt.Interrupted` raised between batches (``safe``) -- or Lightning's own
    SIGTERM exit at the end of the pass -- the chunks and steps done so far are saved, in a single-process run
    only (the ranks of a multi-process run do not stop at the same batch, and the save is a collective).
    :attr:`saved_on_interrupt` says whether that happened.
    """

    def __init__(self, path: str | Path, every: int) -> None:
        self.path = Path(path)
        self.every = check_int(every, "checkpoint_every_n_steps")
        self._batches = 0
        self.saved_on_interrupt = False

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        self._batches += 1
        if self._batches % self.every == 0:
            trainer.save_checkpoint(self.path)

    def on_exception(self, trainer: pl.Trainer, pl_module: pl.LightningModule, exception: BaseException) -> None:
        stopped = isinstance(exception, SIGTERMException) or (
            isinstance(exception, interrupt.Interrupted) and exception.safe)
        if stopped and trainer.world_size == 1:
            trainer.save_checkpoint(self.path)
            self.saved_on_interrupt = True


def _trainer(opts: TrainerOptions, ckpt_dir: Path, timer: StageTimer) -> tuple[pl.Trainer, PeriodicCheckpoint | None]:
    callbacks: list[pl.Callback] = [timer, InterruptCheck()]
    if opts.detect_non_finite:
        callbacks.append(NonFiniteGuard(timer.stage_name))
    periodic = None
    if opts.checkpoint_every_n_steps > 0:
        periodic = PeriodicCheckpoint(ckpt_dir / "last.ckpt", opts.checkpoint_every_n_steps)
        callbacks.append(periodic)
    trainer = pl.Trainer(
        accelerator=opts.accelerator,
        devices=opts.devices,
        num_nodes=opts.num_nodes,
        strategy=opts.lightning_strategy(),
        max_epochs=1,
        logger=False,
        enable_checkpointing=False,  # PeriodicCheckpoint writes the checkpoints (see there why)
        # the runner's own counter (sdeoc_torch.progress) draws the bar: Lightning's counts Trainer steps, and a
        # stage of one long step (a solve, policy iteration) would show 0/1 until it ends
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        callbacks=callbacks,
        default_root_dir=str(ckpt_dir),
        # the datasets shard themselves (disjoint state ranges); a DistributedSampler would pad with duplicates
        use_distributed_sampler=False,
    )
    return trainer, periodic


def _fit(trainer: pl.Trainer, module: pl.LightningModule, dm: pl.LightningDataModule, ckpt: str | None) -> None:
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
        trainer.fit(module, datamodule=dm, ckpt_path=ckpt, weights_only=True)


class _StageRun:
    """One stage under one Trainer: the module and data module, the checkpoint to resume from, the counter."""

    def __init__(self, k: int, stage: Stage, out: Path, opts: TrainerOptions, reporter: Reporter,
                 pipeline: Pipeline) -> None:
        self.stage, self.opts, self.reporter, self.pipeline = stage, opts, reporter, pipeline
        self.ckpt_dir = out / "checkpoints" / f"{k:02d}_{stage.name}"
        self.timer = StageTimer(stage.name, reporter, pipeline.timings)
        self.trainer, self.periodic = _trainer(opts, self.ckpt_dir, self.timer)

    def run(self, counter: StageProgress) -> None:
        stage, reporter, opts = self.stage, self.reporter, self.opts
        if isinstance(stage, StreamStage):
            done: set[tuple[str, int]] = set()
            module: pl.LightningModule = GramEstimationModule(stage, done, reporter, counter)
            dm: pl.LightningDataModule = OneStepDataModule(stage, done)
        elif isinstance(stage, StepStage):
            progress: dict[str, int] = {"next": 0}
            module = StepModule(stage, progress, reporter, counter)
            dm = StepDataModule(stage, progress)
        else:
            raise TypeError(f"unknown stage type {type(stage).__name__}")
        last = self.ckpt_dir / "last.ckpt"
        # a step stage without state()/load_state() keeps its results in Python objects the checkpoint does not
        # hold: resuming would skip its steps and lose them, so such a stage is recomputed from its start
        restorable = isinstance(stage, StreamStage) or (stage.state is not None and stage.load_state is not None)
        ckpt = str(last) if (opts.resume and last.is_file() and restorable) else None
        if ckpt is not None:
            check_checkpoint(ckpt)
        t0 = time.perf_counter()
        _fit(self.trainer, module, dm, ckpt)
        if opts.checkpoint_every_n_steps > 0:
            self.trainer.save_checkpoint(last)  # partial (per-rank) sums: a resumed stage is reduced exactly once
        if isinstance(module, GramEstimationModule):
            for key, v in module.finalize().items():  # all-reduce across ranks, back to the CPU
                reporter.scalar(key, v, 0)
        for key, v in dict(interrupt.call(stage.finish)).items():
            reporter.scalar(key, float(v), 0)
        self.pipeline.timings[stage.name] = time.perf_counter() - t0
        reporter.scalar(f"time/{stage.name}", self.pipeline.timings[stage.name], 0)
        reporter.flush()

    def resume_hint(self, out: Path, counter: StageProgress | None) -> str:
        """How to resume after an interruption in this stage, in words."""
        if self.opts.checkpoint_every_n_steps == 0:
            return ("no checkpoints are written (checkpoint_every_n_steps = 0), so a new run starts from the "
                    "beginning")
        part = ""
        if isinstance(self.stage, StreamStage) and counter is not None and counter.total:
            kept = "saved" if self.periodic is not None and self.periodic.saved_on_interrupt else "not saved"
            part = f" (stage {self.stage.name!r}: {counter.done} of {counter.total} chunks done, {kept})"
        return (f"the data passes done so far are checkpointed under {out / 'checkpoints'}{part}; resume with "
                f"TrainerOptions(resume=True) (train.py: --trainer.resume true)")


def _progress_options(opts: TrainerOptions, progress: ProgressOptions | None) -> ProgressOptions:
    """The counters: the TrainerOptions' bar and period unless given; shown by the first process only."""
    if progress is None:
        progress = ProgressOptions(every_s=opts.progress_every_s, bar=None if opts.enable_progress_bar else False)
    return dataclasses.replace(progress, enabled=progress.enabled and env_is_rank_zero())


def run_with_trainer(
    pipeline: Pipeline,
    system: Any,
    out_dir: str | Path,
    reporter: Reporter,
    evaluation: EvaluationConfig | None = None,
    options: TrainerOptions | None = None,
    progress: ProgressOptions | None = None,
) -> Pipeline:
    """Drive every stage of ``pipeline`` with a Lightning Trainer. Returns the pipeline.

    Wall time per stage goes to ``pipeline.timings`` (and ``time/<stage>`` in the reporter). Each stage logs its
    start, its end and a counter every ``progress.every_s`` seconds (default: ``options.progress_every_s``; a bar
    on a terminal with ``options.enable_progress_bar``), also written as ``progress/<stage>/...`` scalars.

    Called from the main thread, SIGINT and SIGTERM stop the run within seconds in any stage
    (:mod:`sdeoc_torch.interrupt`): a data pass stops after the chunk at hand and saves the chunks done
    (single process), a step stage is abandoned mid-step. Raises :class:`~sdeoc_torch.interrupt.Interrupted`
    naming the stage and how to resume (``options.resume``).
    """
    opts = options or TrainerOptions()
    counters = _progress_options(opts, progress)
    out = Path(out_dir)
    # one Trainer per stage: Lightning's per-fit banner (GPU/TPU availability, tips) would repeat every stage
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.pytorch.accelerators.cuda", "lightning.pytorch"):
        logging.getLogger(name).setLevel(logging.WARNING)
    run: _StageRun | None = None
    counter: StageProgress | None = None
    with interrupt.SignalScope():
        try:
            stages = pipeline.stages(system, reporter, evaluation)
            k = 0
            while (stage := interrupt.call(next, stages, None)) is not None:
                run = _StageRun(k, stage, out, opts, reporter, pipeline)
                with stage_progress(stage, reporter, counters) as counter:
                    run.run(counter)
                run, counter, k = None, None, k + 1
        except SIGTERMException:  # Lightning's own stop at the end of a pass: the same request
            raise _interrupted(interrupt.Interrupted(signal.SIGTERM), run, counter, out, opts) from None
        except interrupt.Interrupted as e:
            raise _interrupted(e, run, counter, out, opts) from None
    pipeline.metrics["wall_time_s"] = dict(pipeline.timings)
    return pipeline


def _interrupted(e: interrupt.Interrupted, run: _StageRun | None, counter: StageProgress | None, out: Path,
                 opts: TrainerOptions) -> interrupt.Interrupted:
    """``e`` with the stage and the resume hint filled in."""
    e.stage = run.stage.name if run is not None else None
    e.resumable = opts.checkpoint_every_n_steps > 0
    if run is not None:
        e.resume = run.resume_hint(out, counter)
    elif e.resumable:
        e.resume = (f"the data passes done so far are checkpointed under {out / 'checkpoints'}; resume with "
                    f"TrainerOptions(resume=True) (train.py: --trainer.resume true)")
    return e
