"""LightningModules that run pipeline stages under a Trainer.

* :class:`GramEstimationModule` -- reduces streamed one-step chunks into Gram accumulators (manual
  optimisation: nothing is optimised by gradient). The accumulators are non-parameter state, saved in the
  checkpoint (``on_save_checkpoint``) with the set of chunks already reduced, so a long run resumes where it
  stopped and never counts a chunk twice.
* :class:`StepModule` -- one Trainer step per stage step (a policy-iteration iteration, an NSDMD segment,
  a convex solve, an evaluation); the stage's own state (if it exposes one) is checkpointed too.

Both have no trainable parameters, which single-process training accepts and DDP's wrapper rejects: several
processes run under :class:`~sdeoc_torch.lightning.strategy.AccumulationStrategy` (DDP's launching and process
group, no wrapper), the Gram sums are reduced with an explicit all-reduce (see :class:`GramEstimationModule`), and
step stages run replicated on every rank (deterministic, identical inputs after the reduction; rank 0 writes).
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch
from torch import nn

from .. import interrupt
from ..distributed import all_reduce_accumulators
from ..operators import GeneratorAccumulator, GramAccumulator
from ..pipelines import Reporter, StepStage, StreamStage
from ..progress import StageProgress
from .datamodule import PAD_MODE, OneStepDataModule

__all__ = ["GramEstimationModule", "StepModule"]

_CKPT_KEY = "sdeoc_stage"
#: feature-block cap (entries) of a GramAccumulator while it runs on a CUDA device (128 MiB of float64)
GPU_BLOCK = 2**24
_SUM_KEYS = ("S_xx", "S_xy", "S_b", "S_a")


def _cpu(obj: Any) -> Any:
    """Tensors in nested dicts/lists moved to the CPU (checkpoint payloads gathered across ranks)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_cpu(v) for v in obj)
    return obj


def _move_accumulator(acc: Any, device: torch.device) -> None:
    """Move an accumulator's basis and sums to ``device`` (Gram/Generator accumulators; others only if they have
    ``.to``)."""
    if isinstance(acc, (GramAccumulator, GeneratorAccumulator)):
        if isinstance(acc.basis, nn.Module):
            acc.basis.to(device)
        st = acc.state_dict()
        moved = {k: st[k].to(device) for k in _SUM_KEYS if isinstance(st.get(k), torch.Tensor)
                 and st[k].device != device}
        if moved:
            acc.load_state_dict({**st, **moved})
    elif callable(getattr(acc, "to", None)):
        acc.to(device)


def _accumulator_device(acc: Any) -> torch.device | None:
    basis = getattr(acc, "basis", None)
    if isinstance(basis, nn.Module):
        t = next(iter(list(basis.parameters()) + list(basis.buffers())), None)
        if t is not None:
            return t.device
    return None


def _drop_loop_state(checkpoint: dict[str, Any]) -> None:
    """Remove Lightning's loop progress from a checkpoint being restored (this hook runs before the loops are).

    The datasets resume by themselves (the done-set / next step restored here), and their length is what is
    *left*; Lightning's restored batch counter would count the batches already done a second time against that
    length and end the resumed epoch early -- a run resumed after 21 of 120 chunks reduced only 78 of the
    remaining 99 (measured), silently dropping states. Without the loop state the epoch runs the remaining items.
    """
    checkpoint.pop("loops", None)


class GramEstimationModule(pl.LightningModule):
    """Streams the chunks of a :class:`StreamStage` into its accumulators, on the Trainer's device and ranks.

    Device: at ``on_fit_start`` the accumulators' bases (and any restored sums) move to the Trainer's device
    (``self.device``; the datamodule draws the chunks there too); :meth:`finalize` moves them back to where the
    basis was (the CPU for ``train.py``), so the estimation and the convex program downstream see float64 CPU
    tensors whatever the accelerator. On CUDA the accumulators' block cap ``max_elements`` is raised to
    :data:`GPU_BLOCK` for the pass (same sums, fewer and larger kernels) and restored after.

    Several processes (:class:`~sdeoc_torch.lightning.strategy.AccumulationStrategy`): every rank reduces its own
    state shard into its own accumulators -- plain attributes, not buffers or parameters, so no DDP broadcast or
    state-dict sync touches them. A checkpoint holds every rank's partial sums and reduced-chunk set (gathered to
    rank 0 with ``all_gather_object``), so resuming needs the same number of processes. The reduction across ranks
    (:func:`sdeoc_torch.distributed.all_reduce_accumulators`: float64 sums, int64 counts) happens once, in
    :meth:`finalize`, which the runner calls after the final checkpoint: checkpoints never contain reduced sums, so
    a finished stage resumed from its checkpoint is reduced exactly once.

    Args:
        stage: the stream stage (sampler, modes, accumulators).
        done: shared set of ``(mode, chunk index)`` already reduced (also read by the dataset).
        reporter: receives ``<stage>/states_reduced`` per step.
        progress: the stage's counter: this rank's chunks done of its share (resumed ones included).
    """

    def __init__(self, stage: StreamStage, done: set[tuple[str, int]], reporter: Reporter,
                 progress: StageProgress | None = None) -> None:
        super().__init__()
        self.automatic_optimization = False
        self.stage = stage
        self.done = done
        self.reporter = reporter
        self.progress = progress
        self._states = 0
        self._home: dict[str, torch.device | None] = {}
        self._block: dict[str, int] = {}

    def configure_optimizers(self) -> None:  # nothing is trained by gradient here
        return None

    def _world(self) -> tuple[int, int]:
        tr = self._trainer
        return (tr.global_rank, tr.world_size) if tr is not None else (0, 1)

    def on_fit_start(self) -> None:
        for k, acc in self.stage.accumulators.items():
            self._home.setdefault(k, _accumulator_device(acc))
            _move_accumulator(acc, self.device)
            if self.device.type == "cuda" and isinstance(acc, GramAccumulator) and acc.max_elements < GPU_BLOCK:
                # the CPU default block (2**17, cache sized) means thousands of tiny kernels per chunk on a GPU
                self._block.setdefault(k, acc.max_elements)
                acc.max_elements = GPU_BLOCK

    def on_train_start(self) -> None:
        # after a checkpoint was restored: the chunks already done count, the total is this rank's share
        dm = getattr(self._trainer, "datamodule", None)
        if self.progress is not None and isinstance(dm, OneStepDataModule):
            self.progress.update(len(self.done), total=len(dm.dataset().items))

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        mode, index, chunk = batch["mode"], int(batch["index"]), batch["chunk"]
        if mode == PAD_MODE:  # an empty step of a rank with fewer chunks
            self.done.add((mode, index))
            return None
        with torch.no_grad():
            self.stage.update(mode, chunk)
        self.done.add((mode, index))
        if getattr(chunk, "new_states", True) and mode == next(iter(self.stage.modes)):
            self._states += int(chunk.x.shape[0])
        self.log("chunks", float(len(self.done)), prog_bar=True, logger=False, batch_size=1)
        if self.progress is not None:
            self.progress.update(len(self.done))
        self.reporter.scalar(f"{self.stage.name}/states_reduced", float(self._states), len(self.done))
        return None

    def finalize(self) -> dict[str, float]:
        """After the pass: all-reduce the accumulators over the ranks, then move them back to their home device.

        Returns ``{"<stage>/states_reduced_rank": this rank's states, "<stage>/processes": world size}``.
        """
        _rank, world = self._world()
        if world > 1:
            all_reduce_accumulators(self.stage.accumulators)
        for k, acc in self.stage.accumulators.items():
            home = self._home.get(k)
            if home is not None:
                _move_accumulator(acc, home)
            if k in self._block:
                acc.max_elements = self._block.pop(k)
        return {f"{self.stage.name}/states_reduced_rank": float(self._states), f"{self.stage.name}/processes":
                float(world)}

    def _local_state(self) -> dict[str, Any]:
        return _cpu({"done": sorted(self.done), "states": self._states,
                     "accumulators": {k: acc.state_dict() for k, acc in self.stage.accumulators.items()}})

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        _rank, world = self._world()
        local = self._local_state()
        if world > 1:
            ranks: list[Any] = [None] * world
            torch.distributed.all_gather_object(ranks, local)
        else:
            ranks = [local]
        checkpoint[_CKPT_KEY] = {"name": self.stage.name, "world_size": world, "ranks": ranks}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        st = checkpoint.get(_CKPT_KEY)
        if st is None or st.get("name") != self.stage.name:
            raise RuntimeError(f"checkpoint does not belong to stage {self.stage.name!r}")
        rank, world = self._world()
        if int(st.get("world_size", 1)) != world:
            raise RuntimeError(f"checkpoint of stage {self.stage.name!r} was written by {st.get('world_size')} "
                               f"processes; resume it with the same number (now {world})")
        mine = st["ranks"][rank]
        _drop_loop_state(checkpoint)
        for k, acc in self.stage.accumulators.items():
            acc.load_state_dict(mine["accumulators"][k])
        self.done.clear()
        self.done.update((str(m), int(i)) for m, i in mine["done"])
        self._states = int(mine["states"])


class StepModule(pl.LightningModule):
    """Runs ``stage.step(i)`` once per Trainer step; logs what it returns through the reporter.

    A step returning ``{"done": 1}`` stops the Trainer (e.g. policy iteration converged). The step runs through
    :func:`sdeoc_torch.interrupt.call` (a worker thread while a signal scope is open), so that SIGINT/SIGTERM stop
    the run within a second even while the step sits in a native solver for minutes.

    Args:
        stage: the step stage.
        progress: shared ``{"next": first step not done}`` (also read by the dataset; checkpointed).
        reporter: receives the scalars each step returns.
        counter: the stage's progress counter (steps done, for stages of several steps).
    """

    def __init__(self, stage: StepStage, progress: dict[str, int], reporter: Reporter,
                 counter: StageProgress | None = None) -> None:
        super().__init__()
        self.automatic_optimization = False
        self.stage = stage
        self.progress = progress
        self.reporter = reporter
        self.counter = counter
        #: scalars the last step returned (watched by :class:`~sdeoc_torch.lightning.callbacks.NonFiniteGuard`)
        self.last_outputs: dict[str, Any] = {}

    def configure_optimizers(self) -> None:
        return None

    def training_step(self, batch: Any, batch_idx: int) -> None:
        i = int(batch)
        out = dict(interrupt.call(self.stage.step, i))
        done = bool(out.pop("done", False))
        self.last_outputs = dict(out)
        for k, v in out.items():
            self.reporter.scalar(k, float(v), i)
        self.progress["next"] = i + 1
        if self.counter is not None and self.stage.n_steps > 1:
            self.counter.update(i + 1)
        self.log("step", float(i), prog_bar=True, logger=False, batch_size=1)
        if done:
            self.trainer.should_stop = True
            self.progress["next"] = self.stage.n_steps
        return None

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint[_CKPT_KEY] = {
            "name": self.stage.name,
            "next": self.progress.get("next", 0),
            "state": self.stage.state() if self.stage.state is not None else None,
        }

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        st = checkpoint.get(_CKPT_KEY)
        if st is None or st.get("name") != self.stage.name:
            raise RuntimeError(f"checkpoint does not belong to stage {self.stage.name!r}")
        self.progress["next"] = int(st["next"])
        _drop_loop_state(checkpoint)
        if st.get("state") is not None and self.stage.load_state is not None:
            self.stage.load_state(st["state"])
