"""The closed loop of a law on the simulator, scored the same way wherever a method checks or compares laws: KPI's
Monte Carlo check of its returned policy and the P-F method's choice among basis boxes
(:class:`~sdeoc_torch.options.BasisSelection`).

Paths start at ``x0 ~ U(box)`` drawn from a seeded generator, and the noise is seeded the same way, so that two laws
scored with the same arguments meet the same initial states and the same noise (common random numbers: their cost
difference has far less variance than either cost).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Mapping
from typing import TypeVar

import torch
from torch import Tensor

from ..data import simulate
from ..options import MonteCarloCheck

__all__ = ["closed_loop_score", "checked_closed_loop", "check_passed", "best_closed_loop", "check_seed",
           "SELECTION_RULE"]

_Key = TypeVar("_Key", bound=Hashable)


def closed_loop_score(system: object, policy: Callable[[Tensor], Tensor], paths: int, T: float, dt: float, seed: int,
                      dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu") -> dict[str, float]:
    """Simulate ``paths`` closed-loop paths of ``policy`` on ``system`` from ``x0 ~ U(system.box)`` (horizon ``T``,
    Euler-Maruyama step ``dt``; x0 and the noise from ``seed``): the share of diverged paths, the share ending within
    5% of the box's largest side of the origin, and the mean cost of the paths that did not diverge (inf if none)."""
    gen = torch.Generator(device="cpu").manual_seed(seed)
    box = torch.as_tensor(system.box, dtype=dtype)  # type: ignore[attr-defined]
    u = torch.rand(paths, box.shape[0], generator=gen, dtype=dtype)
    x0 = (box[:, 0] + u * (box[:, 1] - box[:, 0])).to(device)
    with torch.no_grad():
        sim = simulate(system, policy, x0, T, dt, seed=seed)  # type: ignore[arg-type]
    diverged = sim.diverged.to(torch.bool)
    radius = 0.05 * float((box[:, 1] - box[:, 0]).max())
    xf = torch.nan_to_num(sim.x_final, nan=math.inf)
    near = (xf.norm(dim=1) < radius) & ~diverged
    cost = sim.cost[~diverged]
    return {
        "paths": float(paths),
        "diverged_share": float(diverged.double().mean()),
        "near_origin_share": float(near.double().mean()),
        "mean_cost": float(cost.mean()) if cost.numel() else math.inf,
    }


def check_seed(design_seed: int) -> int:
    """The seed of a method's closed-loop checks from its data design's seed (a stream apart from the data's)."""
    return int(design_seed) + 7919


def checked_closed_loop(system: object, policy: Callable[[Tensor], Tensor], check: MonteCarloCheck, data_dt: float,
                        design_seed: int, dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"
                        ) -> dict[str, float]:
    """:func:`closed_loop_score` with ``check``'s paths and horizon, its step or else ``data_dt``, on the check seed
    of the data design (:func:`check_seed`): how a method checks its law and how the selection scores one."""
    return closed_loop_score(system, policy, check.paths, check.T, check.dt or float(data_dt), check_seed(design_seed),
                             dtype=dtype, device=device)


def check_passed(score: Mapping[str, float], check: MonteCarloCheck, origin_fixed: bool) -> bool:
    """Whether a :func:`closed_loop_score` passes ``check``: at most ``check.max_diverged`` of the paths diverged
    and, when the origin is fixed (noise vanishing there), at least ``check.min_near_origin`` end near it."""
    return score["diverged_share"] <= check.max_diverged and (
        not origin_fixed or score["near_origin_share"] >= check.min_near_origin)


#: how :func:`best_closed_loop` ranks (written to a run's metrics with the candidates)
SELECTION_RULE = "fewest diverged paths, then lowest mean cost, of each law's closed loop on the simulator"


def best_closed_loop(scores: Mapping[_Key, Mapping[str, float]]) -> _Key:
    """The key of the best score (:func:`closed_loop_score` on the same draws): the fewest diverged paths (a
    diverged path costs infinitely much), then the lowest mean cost."""
    return min(scores, key=lambda k: (scores[k]["diverged_share"], scores[k]["mean_cost"]))
