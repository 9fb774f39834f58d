"""Judging against a system's exact optimum, in any dimension (docs/JUDGING.md).

A system whose ``analytic_exact`` is true declares its optimal law ``analytic_policy`` and value ``analytic_value``
for its current parameters. :class:`ExactReference` makes them the reference of
:func:`~sdeoc_torch.evaluation.evaluate_controllers` (in place of the grid HJB, which stops at n <= 2), and
:func:`exact_law_errors` measures how far a learned law and value are from them on states drawn from the box.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ._validation import check_int
from .data import _call_controller
from .errors import ValidationError

__all__ = ["AnalyticController", "ExactReference", "ExactErrors", "exact_law_errors"]


class AnalyticController(nn.Module):
    """Wraps ``system.analytic_policy`` as an ``nn.Module`` ``(B, n) -> (B, m)``."""

    def __init__(self, system: Any) -> None:
        super().__init__()
        self.system = system

    def forward(self, x: Tensor) -> Tensor:
        return self.system.analytic_policy(x)


def _require_exact(system: Any, what: str) -> None:
    if not bool(getattr(system, "analytic_exact", False)):
        name = getattr(system, "name", type(system).__name__)
        raise ValidationError(
            f"{what}: {name} has no exact optimum for these parameters (analytic_exact is False); judge it against "
            "the grid reference (n <= 2) or the baselines instead"
        )


class ExactReference:
    """A system's exact optimum as the reference of :func:`~sdeoc_torch.evaluation.evaluate_controllers`.

    The judge simulates :meth:`controller` on the same initial states and noise as the controllers, so ``J*`` is
    the Monte Carlo cost of the optimal law with the same horizon truncation and time-step bias as theirs (the
    paired ratio cancels both), and reports the mean of ``V*(x0)`` (:meth:`value`) beside it as the cross-check.

    Raises: :class:`ValidationError` when ``system.analytic_exact`` is false.
    """

    kind = "exact"

    def __init__(self, system: Any) -> None:
        _require_exact(system, "ExactReference")
        self.system = system

    def controller(self) -> AnalyticController:
        """The exact optimal law ``(B, n) -> (B, m)``."""
        return AnalyticController(self.system)

    def value(self, x: Tensor) -> Tensor:
        """The exact optimal value ``V*(x)``. x: ``(B, n)`` -> ``(B,)``."""
        return self.system.analytic_value(x)

    def summary(self) -> dict[str, Any]:
        """JSON-able description (what the reference is; there is no solve to summarise)."""
        return {"kind": self.kind, "system": str(getattr(self.system, "name", type(self.system).__name__)),
                "policy": "analytic_policy", "value": "analytic_value"}


@dataclass(frozen=True)
class ExactErrors:
    """Relative L2 errors of a learned law (and value) against the exact optimum on ``n_states`` states ~ U(D).

    Attributes:
        u_rel_l2: ``||u - u*|| / ||u*||`` over all states and inputs.
        V_rel_l2: ``||V - V*|| / ||V*||`` over the states; None when no value function was given.
        n_states, seed: the sample (``system.sample_box`` from ``torch.Generator().manual_seed(seed)``).
    """

    u_rel_l2: float
    V_rel_l2: float | None
    n_states: int
    seed: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _rel_l2(approx: Tensor, exact: Tensor) -> float:
    den = float(torch.linalg.vector_norm(exact))
    num = float(torch.linalg.vector_norm(approx - exact))
    return num / den if den > 0.0 else (0.0 if num == 0.0 else float("inf"))


def exact_law_errors(
    system: Any,
    controller: Callable[[Tensor], Tensor],
    value: Callable[[Tensor], Tensor] | None = None,
    n_states: int = 10_000,
    seed: int = 0,
) -> ExactErrors:
    """Relative L2 errors of ``controller`` against ``analytic_policy`` and of ``value`` against ``analytic_value``.

    The states are ``n_states`` draws uniform in ``system.box`` from ``seed`` (float64); an ``nn.Module`` gets them
    in its own dtype and device, and both are evaluated without gradients. A value is compared as it is (no
    constant is removed: a value function of the undiscounted problem vanishes at the origin, as V* does).

    Raises: :class:`ValidationError` when ``system.analytic_exact`` is false, or when ``controller`` / ``value``
    return the wrong shape.
    """
    _require_exact(system, "exact_law_errors")
    n_states = check_int(n_states, "n_states")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValidationError(f"seed must be an integer, got {seed!r}")
    x = system.sample_box(n_states, generator=torch.Generator().manual_seed(seed))
    u = _call_controller(controller, x, int(system.m), "controller")
    u_err = _rel_l2(u, system.analytic_policy(x))
    v_err = None
    if value is not None:
        with torch.no_grad():
            v = _call_value(value, x)
        v_err = _rel_l2(v, system.analytic_value(x))
    return ExactErrors(u_rel_l2=u_err, V_rel_l2=v_err, n_states=n_states, seed=seed)


def _call_value(value: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    """``value(x)`` as ``(B,)`` float64 on x's device (an ``nn.Module`` gets x in its own dtype and device)."""
    xin = x
    if isinstance(value, nn.Module):
        ref = next((t for t in list(value.parameters()) + list(value.buffers()) if t.is_floating_point()), None)
        if ref is not None:
            xin = x.to(device=ref.device, dtype=ref.dtype)
    v = value(xin)
    if not isinstance(v, Tensor) or v.numel() != x.shape[0] or (v.dim() == 2 and v.shape[1] != 1) or v.dim() > 2:
        shape = tuple(v.shape) if isinstance(v, Tensor) else type(v).__name__
        raise ValidationError(f"value must return shape ({x.shape[0]},), got {shape}")
    return v.reshape(-1).to(device=x.device, dtype=x.dtype)
