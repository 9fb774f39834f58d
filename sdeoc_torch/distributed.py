"""Multi-process Gram accumulation with plain ``torch.distributed`` (no Lightning): sharding and exact reduction.

A pass over one-step data is embarrassingly parallel: every rank reduces a disjoint, contiguous slice of the N
initial states (:meth:`~sdeoc_torch.data.OneStepSampler.shard_range`; a state's data depend on ``(seed, state
index, realisation index)`` only, so the shards together hold exactly the data of a one-process run), then one
``all_reduce`` adds the float64 sums and the int64 sample counts. Nothing is padded or duplicated: where ranks
have different numbers of chunks, the short ranks get *empty* work items (``None``) so that every rank takes the
same number of steps (collectives such as checkpoint gathers stay aligned) without counting any sample twice.
This differs from :class:`torch.utils.data.DistributedSampler`, which repeats samples to equalise the shards.

Reducible: :class:`~sdeoc_torch.operators.GramAccumulator` (EDMD/NSDMD sums) and
:class:`~sdeoc_torch.operators.GeneratorAccumulator` (gEDMD sums); other accumulators bring an
``all_reduce(group)`` method. The result equals the one-process sums up to float64 rounding of a different
summation order (tests require a relative difference <= 1e-12; measured: benchmarks/RESULTS.md), the counts exactly.

Works with any initialised process group: gloo (CPU tensors) or NCCL (CUDA tensors; the sums are reduced on the
current CUDA device). The Lightning layer (:mod:`sdeoc_torch.lightning.strategy`) uses the same functions
inside the Trainer's processes.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import torch
import torch.distributed as dist

from .errors import ValidationError
from .operators import GeneratorAccumulator, GramAccumulator

__all__ = [
    "process_info",
    "env_is_rank_zero",
    "shard_items",
    "all_reduce_gram",
    "all_reduce_accumulators",
    "sharded_gram_pass",
]

WorkItem = tuple[str, int] | None


def process_info(group: Any = None) -> tuple[int, int]:
    """``(rank, world_size)`` in ``group`` (default world) when a process group is initialised, else ``(0, 1)``."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(group), dist.get_world_size(group)
    return 0, 1


def env_is_rank_zero() -> bool:
    """Whether this process is global rank 0, from the launcher's environment (usable *before* the process group
    exists): ``RANK`` (torchrun), ``SLURM_PROCID`` (SLURM with several tasks), ``NODE_RANK``/``GROUP_RANK`` and
    ``LOCAL_RANK`` (Lightning's own launcher sets these in the processes it starts). An initialised process
    group wins."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank() == 0
    keys = ["RANK", "NODE_RANK", "GROUP_RANK", "LOCAL_RANK"]
    if int(os.environ.get("SLURM_NTASKS", "1") or 1) > 1:
        keys.append("SLURM_PROCID")
    for k in keys:
        v = os.environ.get(k)
        if v not in (None, "") and int(v) != 0:
            return False
    return True


def _check_rank(rank: int, world_size: int) -> None:
    if isinstance(world_size, bool) or not isinstance(world_size, int) or world_size < 1:
        raise ValidationError(f"world_size must be an integer >= 1, got {world_size!r}")
    if isinstance(rank, bool) or not isinstance(rank, int) or not 0 <= rank < world_size:
        raise ValidationError(f"rank must be an integer in [0, {world_size}), got {rank!r}")


def shard_items(sampler: Any, modes: Mapping[str, Any] | list[str], rank: int, world_size: int
                ) -> tuple[tuple[int, int] | None, list[WorkItem]]:
    """This rank's state slice and work list ``[(mode, chunk index within the slice) | None]``.

    sampler: an :class:`~sdeoc_torch.data.OneStepSampler` (needs ``n_states``, ``n_chunks(state_range)``);
    modes: the input-mode keys, processed in this order. With ``world_size == 1`` the slice is None (all states)
    and the list is every ``(mode, i)``. Otherwise the states are split by ``shard_range`` and the list is padded
    with ``None`` (no work) up to the longest rank's length, so all ranks take the same number of steps.
    """
    _check_rank(rank, world_size)
    keys = list(modes)
    if not keys:
        raise ValidationError("modes must name at least one input mode")
    if world_size == 1:
        return None, [(k, i) for k in keys for i in range(sampler.n_chunks())]
    if not hasattr(sampler, "shard_range") or not hasattr(sampler, "n_states"):
        raise ValidationError(f"sampler must support state sharding (OneStepSampler), got {type(sampler).__name__}")
    ranges = [sampler.shard_range(sampler.n_states, r, world_size) for r in range(world_size)]
    counts = [sampler.n_chunks(rg) for rg in ranges]
    mine = ranges[rank]
    # pad per mode so that step k does the same mode on every rank (equal-length mode blocks)
    items: list[WorkItem] = []
    for k in keys:
        items.extend((k, i) for i in range(counts[rank]))
        items.extend([None] * (max(counts) - counts[rank]))
    return mine, items


def _comm_device(group: Any) -> torch.device:
    if dist.get_backend(group) == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


#: accumulator class -> (sum tensors, int counts) in its state_dict: what an all-reduce adds
def _reducible() -> dict[type, tuple[tuple[str, ...], tuple[str, ...]]]:
    return {GramAccumulator: (("S_xx", "S_xy"), ("n_pairs", "n_states")),
            GeneratorAccumulator: (("S_xx", "S_b", "S_a"), ("n_states", "n_pairs"))}


@torch.no_grad()
def _all_reduce_sums(acc: Any, sums_keys: tuple[str, ...], count_keys: tuple[str, ...], group: Any,
                     extra_counts: tuple[str, ...] = ()) -> None:
    """Sum the tensors ``sums_keys`` and integer ``count_keys`` of ``acc.state_dict()`` over the ranks, in place.

    Collective even on failure: a rank whose state cannot be read (e.g. partial states pending) makes every rank
    raise, instead of leaving the others waiting in the all-reduce.
    """
    dev = _comm_device(group)
    try:
        st, err = acc.state_dict(), ""
    except ValidationError as e:
        st, err = None, str(e)
    first = None if st is None else st[sums_keys[0]]
    k_local = -1
    if st is not None:
        k_local = int(st["K"]) if st.get("K") is not None else (int(first.shape[0]) if first is not None else -1)
    # [failed, K, -K] reduced by MAX: any failure, and the largest and smallest K of the ranks that know it
    kk = torch.tensor([int(st is None), k_local, -k_local] if k_local >= 0 else [int(st is None), -1, -(2**62)],
                      dtype=torch.int64, device=dev)
    dist.all_reduce(kk, op=dist.ReduceOp.MAX, group=group)
    failed, K, K_min = int(kk[0]), int(kk[1]), -int(kk[2])
    if failed:
        raise ValidationError(f"cannot all-reduce {type(acc).__name__}: " + (err or "another rank's state failed"))
    if K < 0:
        raise ValidationError("no rank knows the number of features K (no data and a basis without .K)")
    if K_min != K:
        raise ValidationError(f"ranks disagree on the number of features K (between {K_min} and {K})")
    dtype = getattr(acc, "dtype", torch.float64)
    home = first.device if first is not None else dev
    if first is None:
        sums = torch.zeros(len(sums_keys), K, K, dtype=dtype, device=dev)
    else:
        sums = torch.stack([st[k] for k in sums_keys]).to(device=dev, dtype=dtype)
    counts = torch.tensor([int(st[k]) for k in count_keys] + [int(getattr(acc, k, 0)) for k in extra_counts],
                          dtype=torch.int64, device=dev)
    dist.all_reduce(sums, op=dist.ReduceOp.SUM, group=group)
    dist.all_reduce(counts, op=dist.ReduceOp.SUM, group=group)
    sums = sums.to(home)
    c = [int(v) for v in counts.tolist()]
    acc.load_state_dict({**st, **dict(zip(sums_keys, sums, strict=True)), **dict(zip(count_keys, c, strict=False)),
                         "K": K})
    for k, v in zip(extra_counts, c[len(count_keys):], strict=True):
        setattr(acc, k, v)


def all_reduce_gram(acc: GramAccumulator, group: Any = None) -> GramAccumulator:
    """Sum a :class:`~sdeoc_torch.operators.GramAccumulator`'s sums over the ranks of ``group``, in place.

    ``S_xx``, ``S_xy`` ``(K, K)`` are reduced in the accumulator's dtype (float64 by default), the counts
    ``n_pairs``, ``n_states`` (and the fast-path diagnostics ``evaluated``/``skipped``) as int64, so they stay
    exact. A rank that saw no data contributes zeros. Every rank ends with the same sums, on the device its
    sums were on (NCCL reduces on the current CUDA device, gloo on the CPU). No-op without a process group.
    Returns ``acc``.
    """
    if not isinstance(acc, GramAccumulator):
        raise ValidationError(f"acc must be a GramAccumulator, got {type(acc).__name__}")
    if not (dist.is_available() and dist.is_initialized()):
        return acc
    sums_keys, count_keys = _reducible()[GramAccumulator]
    _all_reduce_sums(acc, sums_keys, count_keys, group, extra_counts=("evaluated", "skipped"))
    return acc


def all_reduce_accumulators(accumulators: Mapping[str, Any], group: Any = None) -> None:
    """All-reduce every accumulator of a stream stage, in key order (the same on every rank).

    GramAccumulators go through :func:`all_reduce_gram`, GeneratorAccumulators (gEDMD) likewise (float64
    ``S_xx``, ``S_b``, ``S_a``; int64 counts; no partial states may be pending -- state shards keep every state's
    realisations on one rank); any other accumulator must have an ``all_reduce(group)`` method. No-op with one
    process (no process group, or world size 1).
    """
    if not isinstance(accumulators, Mapping):
        raise ValidationError(f"accumulators must be a mapping name -> accumulator, got {type(accumulators).__name__}")
    _, world = process_info(group)
    if world == 1:
        return
    for key in sorted(accumulators):
        acc = accumulators[key]
        if isinstance(acc, GramAccumulator):
            all_reduce_gram(acc, group)
        elif type(acc) in _reducible():
            _all_reduce_sums(acc, *_reducible()[type(acc)], group)
        elif callable(getattr(acc, "all_reduce", None)):
            acc.all_reduce(group)
        else:
            raise ValidationError(
                f"accumulator {key!r} ({type(acc).__name__}) cannot be reduced across processes: "
                "use a GramAccumulator or give it an all_reduce(group) method"
            )


def sharded_gram_pass(
    sampler: Any,
    accumulators: Mapping[str, Any],
    modes: Mapping[str, Any],
    common_noise: bool = True,
    group: Any = None,
    reduce: bool = True,
) -> tuple[int, int]:
    """Reduce this rank's shard of every input mode into ``accumulators`` and (``reduce``) all-reduce them.

    For scripts launched by ``torchrun``/``srun`` that call ``torch.distributed.init_process_group`` themselves;
    ``train.py`` gets the same through the Lightning strategy. sampler: :class:`~sdeoc_torch.data.OneStepSampler`;
    accumulators / modes: ``key -> accumulator`` / ``key -> input spec`` (same keys). Without a process group it is
    the plain one-process pass. Returns ``(states, chunks)`` reduced by this rank (before the reduction).
    """
    if set(accumulators) != set(modes):
        raise ValidationError(f"accumulators and modes must have the same keys, got {sorted(accumulators)} "
                              f"and {sorted(modes)}")
    rank, world = process_info(group)
    shard, items = shard_items(sampler, list(modes), rank, world)
    states = chunks = 0
    for item in items:
        if item is None:
            continue
        mode, i = item
        chunk = sampler.chunk(i, inputs=modes[mode], common_noise=common_noise, state_range=shard)
        accumulators[mode].update(chunk)
        chunks += 1
        if mode == next(iter(modes)) and getattr(chunk, "new_states", True):
            states += int(chunk.x.shape[0])
    if reduce:
        all_reduce_accumulators(accumulators, group)
    return states, chunks
