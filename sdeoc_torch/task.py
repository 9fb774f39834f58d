"""A control task without dynamics: the state and input dimensions, the box and the cost, nothing else.

A log of a plant (:mod:`sdeoc_torch.transitions`) carries the dynamics; what the methods still need is the task:
``n``, ``m``, the box D, the running cost ``q(x) + r |u|^2`` and its discount. :class:`Task` holds exactly that and
refuses every call of ``f``, ``g`` or ``noise`` with :class:`NoDynamicsError`, so a method run on a task provably
estimates from the data alone. :meth:`Task.from_system` takes the cost view of a
:class:`~sdeoc_torch.systems.ControlAffineSDE` (its dynamics are left behind).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

from ._validation import as_box, check_int, check_positive
from .errors import SDEOCError, ValidationError

__all__ = ["NoDynamicsError", "Task", "check_task_agrees"]


class NoDynamicsError(SDEOCError, NotImplementedError):
    """A task without dynamics was asked for ``f``, ``g`` or ``noise``."""


def _matrix(value: Any, n: int) -> Tensor:
    try:
        Q = torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError) as e:
        raise ValidationError(f"task.q_matrix must be a numeric (n, n) matrix: {e}") from None
    if Q.shape != (n, n) or not bool(torch.isfinite(Q).all()):
        raise ValidationError(f"task.q_matrix must be a finite ({n}, {n}) matrix, got shape {tuple(Q.shape)}")
    Q = 0.5 * (Q + Q.T)
    if float(torch.linalg.eigvalsh(Q).min()) < -1e-12 * max(1.0, float(Q.abs().max())):
        raise ValidationError("task.q_matrix must be positive semidefinite (the state cost x'Qx >= 0)")
    return Q


def _cost_function(q: str | Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
    """``q`` itself, or the function named by ``"module:function"``."""
    if callable(q):
        return q
    if not isinstance(q, str) or q.count(":") != 1:
        raise ValidationError(f"task.q must be 'module:function' (a function (B, n) -> (B,)), got {q!r}")
    module, name = q.split(":")
    try:
        fn = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise ValidationError(f"task.q = {q!r} cannot be imported ({e}): give an importable 'module:function'"
                              ) from None
    if not callable(fn):
        raise ValidationError(f"task.q = {q!r} is not callable")
    return fn


class Task:
    """The task of a plant known only through data: ``n`` states, ``m`` inputs, the box D, the cost.

    Args:
        n, m: state and input dimensions.
        box: ``(n, 2)`` rows ``[low, high]``: the domain D (the basis box and the judging box).
        q_matrix: ``(n, n)`` positive semidefinite Q of the state cost ``q(x) = x'Qx``; or
        q: the state cost ``(B, n) -> (B,)``, a callable or ``"module:function"`` (exactly one of the two).
        r: control weight (> 0) of ``r |u|^2``.
        discount: the cost's discount rate (>= 0; 0: undiscounted).
        name: a label for figures and artifacts.

    ``f``, ``g``, ``noise`` raise :class:`NoDynamicsError`. :meth:`noise_vanishes_at_origin` is read from the cost:
    an undiscounted task has a finite optimal cost only when the noise vanishes at the origin (True), a discounted
    one is not assumed to (False).
    """

    analytic_exact = False
    sigma = None  # no noise model: the noise is in the data

    def __init__(self, n: int, m: int, box: Sequence | Tensor, q_matrix: Sequence | Tensor | None = None,
                 q: str | Callable[[Tensor], Tensor] | None = None, r: float = 1.0, discount: float = 0.0,
                 name: str = "task") -> None:
        self.n = check_int(n, "task.n")
        self.m = check_int(m, "task.m")
        self.box = as_box(box, self.n, "task.box")
        if (q_matrix is None) == (q is None):
            raise ValidationError("a task needs exactly one state cost: task.q_matrix (x'Qx) or task.q "
                                  "('module:function', (B, n) -> (B,))")
        self.q_matrix = None if q_matrix is None else _matrix(q_matrix, self.n)
        self._q = None if q is None else _cost_function(q)
        self.r = check_positive(r, "task.r")
        self.discount = check_positive(discount, "task.discount", allow_zero=True)
        self.name = str(name)

    @classmethod
    def from_system(cls, system: Any) -> Task:
        """The cost view of ``system`` (``n``, ``m``, ``box``, ``q_matrix`` or ``q``, ``r``, ``discount``,
        ``name``); its dynamics are not kept, so nothing run on the task can call them."""
        q_matrix = getattr(system, "q_matrix", None)
        return cls(system.n, system.m, system.box, q_matrix=q_matrix, q=system.q if q_matrix is None else None,
                   r=system.r, discount=float(getattr(system, "discount", 0.0)), name=getattr(system, "name", "task"))

    def q(self, x: Tensor) -> Tensor:
        """State cost ``(B, n) -> (B,)``."""
        if self._q is not None:
            return torch.as_tensor(self._q(x))
        Q = self.q_matrix.to(dtype=x.dtype, device=x.device)  # type: ignore[union-attr]
        return ((x @ Q) * x).sum(-1)

    def _no_dynamics(self, what: str) -> NoDynamicsError:
        return NoDynamicsError(f"{self.name} is a task without dynamics: {what} is not known (the data carry the "
                               "dynamics). Estimate from the log, or name a system (a ControlAffineSDE) to judge with")

    def f(self, x: Tensor) -> Tensor:
        raise self._no_dynamics("the drift f(x)")

    def g(self, x: Tensor) -> Tensor:
        raise self._no_dynamics("the input matrix g(x)")

    def noise(self, x: Tensor) -> Tensor:
        raise self._no_dynamics("the noise")

    def noise_vanishes_at_origin(self) -> bool:
        """True for an undiscounted task (its optimal cost is finite only then), False for a discounted one."""
        return self.discount == 0.0

    def sample_box(self, num: int, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float64,
                   device: torch.device | str | None = None) -> Tensor:
        """``num`` states uniform in the box: ``(num, n)``."""
        u = torch.rand(check_int(num, "num"), self.n, generator=generator, dtype=dtype, device=device)
        b = self.box.to(device=u.device, dtype=dtype)
        return b[:, 0] + (b[:, 1] - b[:, 0]) * u

    def __repr__(self) -> str:
        return f"Task(name={self.name!r}, n={self.n}, m={self.m}, box={self.box.tolist()})"


def check_task_agrees(task: Task, system: Any) -> None:
    """Raise ValidationError unless ``system`` (the judge) has the task's ``n``, ``m`` and box."""
    bad = [f"{k}: task {a}, system {b}" for k, a, b in (("n", task.n, system.n), ("m", task.m, system.m))
           if int(a) != int(b)]
    if not bad:
        box = as_box(system.box, system.n, "system.box")
        if not torch.allclose(task.box, box, rtol=1e-9, atol=1e-12):
            bad.append(f"box: task {task.box.tolist()}, system {box.tolist()}")
    if bad:
        raise ValidationError(f"the task and the system used for judging disagree ({'; '.join(bad)}): give the "
                              "system's n, m and box in the task, or drop one of the two")
