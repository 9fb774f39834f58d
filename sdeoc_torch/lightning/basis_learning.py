"""Basis learning under a Lightning Trainer: a thin wrapper of :func:`sdeoc_torch.learning.fit_basis`.

The numerics (objective, minibatch stream, optimiser, projection onto the feasible set) are the ones in
:mod:`sdeoc_torch.learning`; this module only lets a Trainer drive them (devices, checkpoints, progress bar) and logs
the objective to TensorBoard: ``basis/<objective name>`` per step (the minibatch score) and
``basis/<objective name>_validation`` every ``eval_every`` steps when held-out data is given. With the same seed the
trained basis equals what :func:`fit_basis` gives (tested).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.loggers import TensorBoardLogger
from torch import Tensor, nn
from torch.utils.data import DataLoader, IterableDataset

from .._validation import check_int, check_positive
from ..bases import GaussianRBF
from ..learning import (
    VAMP2,
    OneStepData,
    ParameterBounds,
    _check_basis,
    _check_objective,
    _evaluate,
    as_one_step_data,
    basis_optimizer,
    minibatches,
    project_basis_,
)

__all__ = ["MinibatchDataset", "BasisLearningModule", "train_basis"]


class MinibatchDataset(IterableDataset):
    """``steps`` seeded minibatches ``(x (B, n), y (B, Rb, n))`` of :func:`sdeoc_torch.learning.minibatches`."""

    def __init__(self, data: OneStepData, steps: int, seed: int, batch_states: int | None,
                 batch_realizations: int | None) -> None:
        super().__init__()
        self.data, self.steps, self.seed = data, steps, seed
        self.batch_states, self.batch_realizations = batch_states, batch_realizations

    def __iter__(self) -> Iterator[tuple[Tensor, Tensor]]:
        stream = minibatches(self.data, self.seed, self.batch_states, self.batch_realizations)
        for _ in range(self.steps):
            yield next(stream)

    def __len__(self) -> int:
        return self.steps


class BasisLearningModule(pl.LightningModule):
    """Maximises ``objective`` over the trainable centres/widths of ``basis`` (as :func:`fit_basis`).

    Args:
        basis: a trainable :class:`GaussianRBF` (trained in place; it is this module's only submodule).
        data: one-step pairs (anything :func:`sdeoc_torch.learning.as_one_step_data` takes).
        objective: score to maximise (default :class:`~sdeoc_torch.learning.VAMP2`).
        steps, lr, seed, batch_states, batch_realizations: as :func:`fit_basis`.
        validation, eval_every: held-out pairs scored every ``eval_every`` steps (logged, kept in ``history``).
        bounds: the feasible set (default :meth:`ParameterBounds.default` on ``data``).
    """

    def __init__(
        self,
        basis: GaussianRBF,
        data: Any,
        objective: Callable[[nn.Module, Tensor, Tensor], Tensor] | None = None,
        steps: int = 200,
        lr: float = 0.02,
        seed: int = 0,
        batch_states: int | None = 512,
        batch_realizations: int | None = 32,
        validation: Any = None,
        eval_every: int = 25,
        bounds: ParameterBounds | None = None,
    ) -> None:
        super().__init__()
        self.basis = _check_basis(basis)
        self.objective = _check_objective(VAMP2() if objective is None else objective)
        self.steps = check_int(steps, "steps")
        self.lr = check_positive(lr, "lr")
        self.seed = check_int(seed, "seed", minimum=0)
        self.batch_states = None if batch_states is None else check_int(batch_states, "batch_states", minimum=2)
        self.batch_realizations = (None if batch_realizations is None
                                   else check_int(batch_realizations, "batch_realizations"))
        self.eval_every = check_int(eval_every, "eval_every")
        self.data = as_one_step_data(data)
        self.held = None if validation is None else as_one_step_data(validation)
        self.bounds = bounds if bounds is not None else ParameterBounds.default(
            basis, self.data)
        self.tag = f"basis/{getattr(self.objective, 'name', 'objective')}"
        self.history: dict[str, list[tuple[int, float]]] = {"train": [], "validation": []}
        project_basis_(self.basis, self.bounds)

    def train_dataloader(self) -> DataLoader:
        ds = MinibatchDataset(self.data, self.steps, self.seed, self.batch_states, self.batch_realizations)
        return DataLoader(ds, batch_size=None, num_workers=0)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return basis_optimizer(self.basis, self.lr)

    def on_train_start(self) -> None:
        if self.held is not None and not self.history["validation"]:
            self._validate(0)

    def training_step(self, batch: tuple[Tensor, Tensor], batch_idx: int) -> Tensor:
        x, y = batch
        score = self.objective(self.basis, x, y)
        self.log(self.tag, score.detach().float(), prog_bar=True, on_step=True, on_epoch=False,
                 batch_size=int(x.shape[0]))
        self.history["train"].append((batch_idx + 1, float(score.detach())))
        return -score

    def on_train_batch_end(self, outputs: Any, batch: Any, batch_idx: int) -> None:
        project_basis_(self.basis, self.bounds)  # after the optimiser step, as fit_basis
        step = batch_idx + 1
        if self.held is not None and (step % self.eval_every == 0 or step == self.steps):
            self._validate(step)

    def _validate(self, step: int) -> None:
        assert self.held is not None
        val = _evaluate(self.objective, self.basis, self.held)
        self.history["validation"].append((step, val))
        if self.logger is not None:
            self.logger.log_metrics({f"{self.tag}_validation": val}, step=step)


def train_basis(module: BasisLearningModule, log_dir: str | Path | None = None,
                **trainer_kwargs: Any) -> BasisLearningModule:
    """Fit ``module`` with a Trainer (``max_steps = module.steps``, CPU by default) and TensorBoard events under
    ``log_dir`` (None: no logger). ``trainer_kwargs`` override the defaults. Returns the module (basis trained)."""
    kw: dict[str, Any] = {
        "max_steps": module.steps, "max_epochs": 1, "accelerator": "cpu", "devices": 1,
        "logger": TensorBoardLogger(str(log_dir), name="", version="") if log_dir is not None else False,
        "enable_checkpointing": False, "enable_progress_bar": False, "enable_model_summary": False,
        "log_every_n_steps": 1, "num_sanity_val_steps": 0,
    }
    kw.update(trainer_kwargs)
    pl.Trainer(**kw).fit(module)
    return module
