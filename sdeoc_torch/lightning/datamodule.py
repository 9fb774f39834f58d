"""Streaming one-step data for Lightning: an IterableDataset of chunks (batch size None)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import lightning.pytorch as pl
from torch.utils.data import DataLoader, IterableDataset

from ..pipelines import StepStage, StreamStage

__all__ = ["ChunkDataset", "OneStepDataModule", "StepDataset", "StepDataModule"]


class ChunkDataset(IterableDataset):
    """Yields ``{"mode": key, "index": i, "chunk": OneStepChunk}`` for every input mode and chunk of a
    :class:`~sdeoc_torch.pipelines.StreamStage`.

    Chunks are computed from ``(seed, index)`` alone (:meth:`OneStepSampler.chunk`), so ``done`` -- the
    ``(mode, index)`` pairs already reduced, restored from a checkpoint -- is skipped exactly on resume.
    ``done`` is read when iteration starts, i.e. after Lightning has restored the module.
    """

    def __init__(self, stage: StreamStage, done: set[tuple[str, int]] | None = None) -> None:
        super().__init__()
        self.stage = stage
        self.done = done if done is not None else set()

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for mode, i in self.stage.items():
            if (mode, i) in self.done:
                continue
            yield {"mode": mode, "index": i, "chunk": self.stage.chunk(mode, i)}

    def __len__(self) -> int:
        return len(self.stage.items()) - len(self.done)


class OneStepDataModule(pl.LightningDataModule):
    """DataModule of a stream stage. ``done`` is shared with the module that reduces the chunks."""

    def __init__(self, stage: StreamStage, done: set[tuple[str, int]]) -> None:
        super().__init__()
        self.stage = stage
        self.done = done

    def train_dataloader(self) -> DataLoader:
        # batch_size=None: each item already is a chunk; workers stay 0 (chunks are generated on the
        # module's device by the sampler, and generation is the cheap part next to the Gram update)
        return DataLoader(ChunkDataset(self.stage, self.done), batch_size=None, num_workers=0)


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
