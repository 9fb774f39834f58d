"""Streaming one-step data for Lightning: an IterableDataset of chunks (batch size None), sharded by rank."""

from __future__ import annotations

import copy
from collections.abc import Iterator
from typing import Any

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader, IterableDataset

from ..distributed import shard_items
from ..pipelines import StepStage, StreamStage

__all__ = ["PAD_MODE", "sampler_on", "ChunkDataset", "OneStepDataModule", "StepDataset", "StepDataModule"]


PAD_MODE = "__pad__"  # work-item key of an empty step (ranks with fewer chunks): reduces nothing


def sampler_on(sampler: Any, device: torch.device) -> Any:
    """``sampler`` generating on ``device``: the sampler itself when it already does, else a shallow copy with the
    device (and explicit initial states) moved. Draws come from generators on that device, so a CUDA run's data
    differ from a CPU run's with the same seed (same distribution; see :mod:`sdeoc_torch.data`)."""
    cur = getattr(sampler, "device", None)
    if cur is None or torch.device(cur) == torch.device(device):
        return sampler
    out = copy.copy(sampler)
    out.device = torch.device(device)
    if getattr(out, "x0", None) is not None:
        out.x0 = out.x0.to(device)
    if hasattr(out, "_cache"):  # cached random blocks belong to the other device's generators
        out._cache = {}
    return out


class ChunkDataset(IterableDataset):
    """Yields ``{"mode": key, "index": i, "chunk": OneStepChunk}`` for this rank's chunks of a
    :class:`~sdeoc_torch.pipelines.StreamStage`.

    With ``world_size > 1`` the chunks are those of this rank's contiguous state shard
    (:func:`sdeoc_torch.distributed.shard_items`: disjoint shards, no duplicated states); a rank with fewer chunks
    than the longest one yields ``{"mode": PAD_MODE, "index": k, "chunk": None}`` items that reduce nothing, so every
    rank takes the same number of steps (checkpoint collectives stay aligned).

    Chunks are computed from ``(seed, index)`` alone (:meth:`OneStepSampler.chunk`), so ``done`` -- the
    ``(mode, index)`` pairs already reduced (padding included), restored from a checkpoint -- is skipped exactly on
    resume. ``done`` is read when iteration starts, i.e. after Lightning has restored the module.

    Args: stage; done (shared with the module); rank, world_size: this process and the number of processes;
    sampler: the sampler to draw from (default ``stage.sampler``; e.g. a copy on the Trainer's device).
    """

    def __init__(self, stage: StreamStage, done: set[tuple[str, int]] | None = None, rank: int = 0,
                 world_size: int = 1, sampler: Any = None) -> None:
        super().__init__()
        self.stage = stage
        self.done = done if done is not None else set()
        self.sampler = stage.sampler if sampler is None else sampler
        self.rank, self.world_size = int(rank), int(world_size)
        if self.world_size == 1:
            self.shard: tuple[int, int] | None = None
            self.items: list[tuple[str, int]] = list(stage.items())
        else:
            self.shard, raw = shard_items(self.sampler, list(stage.modes), self.rank, self.world_size)
            self.items = [(PAD_MODE, k) if it is None else it for k, it in enumerate(raw)]

    def chunk(self, mode: str, index: int) -> Any:
        """Chunk ``index`` of ``mode`` within this rank's shard."""
        if self.shard is None and self.sampler is self.stage.sampler:
            return self.stage.chunk(mode, index)
        return self.sampler.chunk(index, inputs=self.stage.modes[mode], common_noise=self.stage.common_noise,
                                  state_range=self.shard)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for mode, i in self.items:
            if (mode, i) in self.done:
                continue
            chunk = None if mode == PAD_MODE else self.chunk(mode, i)
            yield {"mode": mode, "index": i, "chunk": chunk}

    def __len__(self) -> int:
        return sum(1 for it in self.items if it not in self.done)


class OneStepDataModule(pl.LightningDataModule):
    """DataModule of a stream stage. ``done`` is shared with the module that reduces the chunks.

    Under a Trainer the dataset takes the Trainer's rank, world size and device (chunks are generated on the
    device of this process: ``cuda:<local rank>`` with ``accelerator="gpu"``).
    """

    def __init__(self, stage: StreamStage, done: set[tuple[str, int]]) -> None:
        super().__init__()
        self.stage = stage
        self.done = done

    def dataset(self) -> ChunkDataset:
        """This process's :class:`ChunkDataset` (rank/world/device from the attached Trainer, if any)."""
        tr = self.trainer
        if tr is None:
            return ChunkDataset(self.stage, self.done)
        sampler = sampler_on(self.stage.sampler, tr.strategy.root_device)
        return ChunkDataset(self.stage, self.done, rank=tr.global_rank, world_size=tr.world_size, sampler=sampler)

    def train_dataloader(self) -> DataLoader:
        # batch_size=None: each item already is a chunk; workers stay 0 (chunks are generated on the
        # module's device by the sampler, and generation is the cheap part next to the Gram update)
        return DataLoader(self.dataset(), batch_size=None, num_workers=0)


class StepDataset(IterableDataset):
    """Step indices ``start .. n_steps - 1`` of a :class:`~sdeoc_torch.pipelines.StepStage`."""

    def __init__(self, stage: StepStage, progress: dict[str, int]) -> None:
        super().__init__()
        self.stage = stage
        self.progress = progress

    def __iter__(self) -> Iterator[int]:
        yield from range(self.progress.get("next", 0), self.stage.n_steps)

    def __len__(self) -> int:
        return self.stage.n_steps - self.progress.get("next", 0)


class StepDataModule(pl.LightningDataModule):
    """DataModule feeding step indices to a :class:`~sdeoc_torch.lightning.modules.StepModule`."""

    def __init__(self, stage: StepStage, progress: dict[str, int]) -> None:
        super().__init__()
        self.stage = stage
        self.progress = progress

    def train_dataloader(self) -> DataLoader:
        return DataLoader(StepDataset(self.stage, self.progress), batch_size=None, num_workers=0)
