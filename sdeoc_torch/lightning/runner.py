"""Run a pipeline's stages under Lightning Trainers (one fit per stage), with checkpoints and TensorBoard."""

from __future__ import annotations

import logging
import time
import warnings
from pathlib import Path
from typing import Any

import lightning.pytorch as pl

from .._validation import check_int
from ..errors import ArtifactError, ValidationError
from ..pipelines import EvaluationConfig, Pipeline, Reporter, StepStage, StreamStage
from .callbacks import NonFiniteGuard, StageTimer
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
        enable_progress_bar: show a progress bar per stage.
        checkpoint_every_n_steps: save ``checkpoints/<stage>/last.ckpt`` every so many chunks/steps (0: only
            at the end of each stage).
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
    """Writes ``path`` (atomically, via ``trainer.save_checkpoint``) after every ``every``-th training batch.

    Why not Lightning's ``ModelCheckpoint(every_n_train_steps=...)``: it counts *optimizer* steps
    (``trainer.global_step``), and the stage modules run manual optimisation with no optimizer, so the global step
    stays 0 and it never fired: a run killed mid-pass had no checkpoint and restarted from scratch. This callback
    counts batches (chunks or steps). Every rank calls it at the same batch (equal step counts, padding included),
    as the modules' ``on_save_checkpoint`` collectives need; the strategy writes from rank 0.
    """

    def __init__(self, path: str | Path, every: int) -> None:
        self.path = Path(path)
        self.every = check_int(every, "checkpoint_every_n_steps")
        self._batches = 0

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        self._batches += 1
        if self._batches % self.every == 0:
            trainer.save_checkpoint(self.path)


def _trainer(opts: TrainerOptions, ckpt_dir: Path, timer: StageTimer) -> pl.Trainer:
    callbacks: list[pl.Callback] = [timer]
    if opts.detect_non_finite:
        callbacks.append(NonFiniteGuard(timer.stage_name))
    if opts.checkpoint_every_n_steps > 0:
        callbacks.append(PeriodicCheckpoint(ckpt_dir / "last.ckpt", opts.checkpoint_every_n_steps))
    return pl.Trainer(
        accelerator=opts.accelerator,
        devices=opts.devices,
        num_nodes=opts.num_nodes,
        strategy=opts.lightning_strategy(),
        max_epochs=1,
        logger=False,
        enable_checkpointing=False,  # PeriodicCheckpoint writes the checkpoints (see there why)
        enable_progress_bar=opts.enable_progress_bar,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        callbacks=callbacks,
        default_root_dir=str(ckpt_dir),
        # the datasets shard themselves (disjoint state ranges); a DistributedSampler would pad with duplicates
        use_distributed_sampler=False,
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
        # a step stage without state()/load_state() keeps its results in Python objects the checkpoint does not
        # hold: resuming would skip its steps and lose them, so such a stage is recomputed from its start
        restorable = isinstance(stage, StreamStage) or (stage.state is not None and stage.load_state is not None)
        ckpt = str(last) if (opts.resume and last.is_file() and restorable) else None
        if ckpt is not None:
            check_checkpoint(ckpt)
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
            trainer.fit(module, datamodule=dm, ckpt_path=ckpt, weights_only=True)
        if opts.checkpoint_every_n_steps > 0:
            trainer.save_checkpoint(last)  # partial (per-rank) sums: a resumed stage is reduced exactly once
        if isinstance(module, GramEstimationModule):
            for key, v in module.finalize().items():  # all-reduce across ranks, back to the CPU
                reporter.scalar(key, v, 0)
        t1 = time.perf_counter()
        for key, v in dict(stage.finish()).items():
            reporter.scalar(key, float(v), 0)
        pipeline.timings[stage.name] = t1 - t0 + (time.perf_counter() - t1)
        reporter.scalar(f"time/{stage.name}", pipeline.timings[stage.name], 0)
        reporter.flush()
    pipeline.metrics["wall_time_s"] = dict(pipeline.timings)
    return pipeline
