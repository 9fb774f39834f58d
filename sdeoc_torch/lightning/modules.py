"""LightningModules that run pipeline stages under a Trainer.

* :class:`GramEstimationModule` -- reduces streamed one-step chunks into Gram accumulators (manual
  optimisation: nothing is optimised by gradient). The accumulators are non-parameter state, saved in the
  checkpoint (``on_save_checkpoint``) with the set of chunks already reduced, so a long run resumes where it
  stopped and never counts a chunk twice.
* :class:`StepModule` -- one Trainer step per stage step (a policy-iteration iteration, an NSDMD segment,
  a convex solve, an evaluation); the stage's own state (if it exposes one) is checkpointed too.

Both have no trainable parameters, which single-process training accepts; DDP's ``fit`` would reject them
(multi-process reduction of the Gram sums is a separate piece of work).
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch

from ..pipelines import Reporter, StepStage, StreamStage

__all__ = ["GramEstimationModule", "StepModule"]

_CKPT_KEY = "sdeoc_stage"


class GramEstimationModule(pl.LightningModule):
    """Streams the chunks of a :class:`StreamStage` into its accumulators.

    Args:
        stage: the stream stage (sampler, modes, accumulators).
        done: shared set of ``(mode, chunk index)`` already reduced (also read by the dataset).
        reporter: receives ``<stage>/states_seen`` per step.
    """

    def __init__(self, stage: StreamStage, done: set[tuple[str, int]], reporter: Reporter) -> None:
        super().__init__()
        self.automatic_optimization = False
        self.stage = stage
        self.done = done
        self.reporter = reporter
        self._states = 0

    def configure_optimizers(self) -> None:  # nothing is trained by gradient here
        return None

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        mode, index, chunk = batch["mode"], int(batch["index"]), batch["chunk"]
        with torch.no_grad():
            self.stage.update(mode, chunk)
        self.done.add((mode, index))
        if getattr(chunk, "new_states", True):
            self._states += int(chunk.x.shape[0])
        self.log("chunks", float(len(self.done)), prog_bar=True, logger=False, batch_size=1)
        self.reporter.scalar(f"{self.stage.name}/states_reduced", float(self._states), len(self.done))
        return None

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint[_CKPT_KEY] = {
            "name": self.stage.name,
            "done": sorted(self.done),
            "states": self._states,
            "accumulators": {k: acc.state_dict() for k, acc in self.stage.accumulators.items()},
        }

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        st = checkpoint.get(_CKPT_KEY)
        if st is None or st.get("name") != self.stage.name:
            raise RuntimeError(f"checkpoint does not belong to stage {self.stage.name!r}")
        for k, acc in self.stage.accumulators.items():
            acc.load_state_dict(st["accumulators"][k])
        self.done.clear()
        self.done.update((str(m), int(i)) for m, i in st["done"])
        self._states = int(st["states"])


class StepModule(pl.LightningModule):
    """Runs ``stage.step(i)`` once per Trainer step; logs what it returns through the reporter.

    A step returning ``{"done": 1}`` stops the Trainer (e.g. policy iteration converged).
    """

    def __init__(self, stage: StepStage, progress: dict[str, int], reporter: Reporter) -> None:
        super().__init__()
        self.automatic_optimization = False
        self.stage = stage
        self.progress = progress
        self.reporter = reporter

    def configure_optimizers(self) -> None:
        return None

    def training_step(self, batch: Any, batch_idx: int) -> None:
        i = int(batch)
        out = dict(self.stage.step(i))
        done = bool(out.pop("done", False))
        for k, v in out.items():
            self.reporter.scalar(k, float(v), i)
        self.progress["next"] = i + 1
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
        if st.get("state") is not None and self.stage.load_state is not None:
            self.stage.load_state(st["state"])
