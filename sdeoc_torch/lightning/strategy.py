"""Multi-process (DDP-style) Trainer strategy for modules that reduce data instead of training parameters.

Design (why not plain ``strategy="ddp"``):

* Lightning's :class:`~lightning.pytorch.strategies.DDPStrategy` wraps the module in
  :class:`torch.nn.parallel.DistributedDataParallel`, which exists to all-reduce *gradients* and to broadcast
  *buffers* from rank 0. Our stage modules have no trainable parameter, and DDP refuses them ("DistributedDataParallel
  is not needed when a module doesn't have any parameter that requires a gradient"). Adding a dummy parameter would
  make DDP accept the module but buys nothing: gradient hooks for a parameter no one trains, and a buffer broadcast
  that would *overwrite* each rank's partial Gram sums with rank 0's had they been registered as buffers.
* :class:`AccumulationStrategy` keeps everything else of DDP -- process launching (Lightning's own subprocess
  launcher for ``devices > 1``, or processes started by ``torchrun`` / SLURM ``srun`` detected from the
  environment, ``num_nodes``), the process group (gloo on CPU, NCCL on GPUs), one device per process, rank-0
  checkpoint writing, ``barrier``/``broadcast`` -- and simply does not wrap the module.
* The reduction is explicit: each rank reduces a disjoint state shard (:func:`sdeoc_torch.distributed.shard_items`,
  no duplicate padding), and after the pass the runner calls
  :func:`sdeoc_torch.distributed.all_reduce_accumulators` (float64 sums, int64 counts) -- one collective per
  accumulator, on the Trainer's process group. The accumulators are plain attributes, never module buffers, so
  no broadcast can touch them; they travel in checkpoints through ``on_save_checkpoint`` (every rank's partial
  sums, gathered to rank 0).
* Lightning Fabric would give the same process group but not the Trainer's checkpointing, callbacks and
  progress bars the runner already builds on; a strategy keeps one code path for 1 and many processes.

``ddp_spawn``/``ddp_fork`` are not offered: spawn pickles the module (the stages hold closures) and fork
breaks CUDA; the popen launcher re-runs the script, which is what ``train.py`` expects.
"""

from __future__ import annotations

from typing import Any

from lightning.pytorch.strategies import DDPStrategy

__all__ = ["AccumulationStrategy"]


class AccumulationStrategy(DDPStrategy):
    """DDP process management without the ``DistributedDataParallel`` wrapper (see the module docstring).

    Args: as :class:`~lightning.pytorch.strategies.DDPStrategy` (``process_group_backend``: "gloo" / "nccl";
    default from the device). Every rank runs ``training_step`` on its own data; nothing is synchronised
    implicitly: the modules reduce their state with explicit collectives.
    """

    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault("start_method", "popen")
        if kwargs["start_method"] != "popen":
            raise ValueError("AccumulationStrategy supports start_method='popen' only (the stages are not picklable)")
        super().__init__(**kwargs)

    def configure_ddp(self) -> None:
        # no DistributedDataParallel wrapper: no gradients to reduce, no buffers to broadcast
        return None
