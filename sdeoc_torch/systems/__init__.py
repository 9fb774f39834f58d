"""Control-affine SDEs: the base class, the benchmark problems, linear and Ornstein-Uhlenbeck systems.

Every system is

    dx = (f(x) + g(x) u) dt + sigma * noise(x) dW,      running cost  q(x) + r |u|^2,

with state ``x`` in R^n, input ``u`` in R^m and a p-dimensional Wiener process ``W``; ``box`` is the domain D
(``(n, 2)`` rows ``[low, high]``). The benchmark problems follow the table in docs/BENCHMARKS.md exactly (which
corrects the paper; e.g. luo2d uses g = (0, x1)).

Shapes: batches of states are ``(B, n)``, inputs ``(B, m)``. ``f(x)`` is ``(B, n)``, ``g(x)`` is ``(B, n, m)``,
``noise(x)`` is ``(B, n, p)`` and ``q(x)`` is ``(B,)``. Evaluation follows the dtype and device of ``x``.

User-defined systems subclass :class:`ControlAffineSDE`, call ``super().__init__(n=..., m=..., p=..., sigma=...,
r=..., box=...)`` and implement ``f``, ``g``, ``noise`` and (unless ``q_matrix`` is given) ``q``. The hooks ``f``,
``g``, ``noise`` and ``q`` are the raw model and do not check for NaN (they run in hot loops); the composite methods
``drift``, ``diffusion``, ``running_cost``, ``analytic_policy`` and ``analytic_value`` validate their inputs.
"""

from ..riccati import solve_stochastic_care
from .base import ControlAffineSDE, discount_of, noise_vanishes_at_origin
from .benchmarks import (
    SYSTEMS,
    DoubleWellDiscounted,
    DuffingPF,
    Luo2dKPI,
    ScalarCubic,
    ScalarKPI,
    ScalarPF,
    VanDerPol3PF,
    get_system,
    scalar_cubic_policy,
    scalar_cubic_value,
)
from .linear import LinearSDE, OrnsteinUhlenbeck
from .rotor import Rotor4D, Rotor6D, RotorSystem

__all__ = [
    "ControlAffineSDE",
    "discount_of",
    "noise_vanishes_at_origin",
    "ScalarCubic",
    "ScalarPF",
    "ScalarKPI",
    "DuffingPF",
    "VanDerPol3PF",
    "Luo2dKPI",
    "DoubleWellDiscounted",
    "RotorSystem",
    "Rotor4D",
    "Rotor6D",
    "LinearSDE",
    "OrnsteinUhlenbeck",
    "SYSTEMS",
    "get_system",
    "solve_stochastic_care",
    "scalar_cubic_policy",
    "scalar_cubic_value",
]
