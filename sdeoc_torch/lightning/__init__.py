"""Lightning and TensorBoard layer: the only part of sdeoc_torch (with ``train.py``) that imports them.

* :mod:`.datamodule` -- streaming one-step chunks (IterableDataset, batch size None) and step indices;
* :mod:`.modules` -- Gram-accumulator estimation module (checkpointed accumulators) and the step module
  (policy-iteration iterations, NSDMD segments, convex solves, evaluation);
* :mod:`.callbacks` -- TensorBoard reporter (scalars, figures, hparams) and stage timing;
* :mod:`.basis_learning` -- trainable RBF centres/widths fitted under a Trainer (objective logged);
* :mod:`.strategy` -- :class:`AccumulationStrategy`: several processes (DDP launching, process group, NCCL/gloo)
  without the gradient wrapper; Gram sums reduced by an explicit all-reduce (:mod:`sdeoc_torch.distributed`);
* :mod:`.runner` -- :func:`run_with_trainer`: one Trainer fit per pipeline stage.
"""

from .basis_learning import BasisLearningModule, train_basis
from .callbacks import NonFiniteError, NonFiniteGuard, StageTimer, TensorBoardReporter
from .datamodule import ChunkDataset, OneStepDataModule, StepDataModule, StepDataset
from .modules import GramEstimationModule, StepModule
from .runner import TrainerOptions, run_with_trainer
from .strategy import AccumulationStrategy

__all__ = [
    "BasisLearningModule",
    "train_basis",
    "ChunkDataset",
    "OneStepDataModule",
    "StepDataset",
    "StepDataModule",
    "GramEstimationModule",
    "StepModule",
    "TensorBoardReporter",
    "StageTimer",
    "NonFiniteGuard",
    "NonFiniteError",
    "TrainerOptions",
    "run_with_trainer",
    "AccumulationStrategy",
]
