"""A control-affine SDE as a Gymnasium environment (the optional ``[gym]`` extra: ``pip install sdeoc_torch[gym]``).

This module imports ``gymnasium`` at its top on purpose: ``import sdeoc_torch`` does not import it, so the package
works without the extra and only ``import sdeoc_torch.envs`` needs it.

The environment is the judging protocol's plant, one path at a time (docs/JUDGING.md):

* observation ``x`` in ``Box(-inf, inf, (n,), float64)``; action ``u`` in a ``(m,)`` float64 Box
  (``[-action_bound, action_bound]``, else unbounded; a bounded action is clipped into the box before it is
  applied, and the reward is charged on the applied input);
* reward ``-(q(x) + r |u|^2) dt`` from ``system.running_cost`` at the state the action is taken in (the left-point
  rule of :func:`sdeoc_torch.data.simulate`, so an episode's rewards sum to minus simulate's cost);
* one Euler-Maruyama step ``x + (f(x) + g(x) u) dt + sigma noise(x) sqrt(dt) z``, ``z ~ N(0, I_p)``;
* ``terminated`` when the new state leaves ``max_i |x_i| <= divergence_bound`` or turns non-finite: the bound is
  the one ``simulate`` (and so :func:`~sdeoc_torch.evaluation.evaluate_controllers`) flags a path with, by default
  100 x the largest ``|box|`` coordinate; a non-finite state is not returned (the last finite one is);
* ``truncated`` after ``round(horizon / dt)`` steps (the step count ``simulate`` takes for ``T = horizon``);
* a system with a discount rate ``gamma`` (``system.discount``) keeps the undiscounted reward: its cost
  ``int e^{-gamma t} (q + r |u|^2) dt`` is minus the return discounted per step by
  ``env.discount_factor = e^{-gamma dt}`` (1 for ``gamma = 0``), the factor to give an agent.

Randomness: ``reset(seed=s)`` seeds Gymnasium's ``np_random``; every reset draws from it a 63-bit seed for a
``torch.Generator`` (returned as ``info["noise_seed"]``). From that generator, in this order, come
``x0 = system.sample_box(1, generator=G)`` (uniform on the box D; ``options={"x0": ...}`` replaces it after the
draw, so the noise does not depend on whether x0 was given) and then one ``randn(1, p)`` per step -- the draws
``simulate(system, controller, x0, T=horizon, dt=dt, generator=G)`` makes for one path, which the tests check.

Nothing is registered in Gymnasium's global registry: call :func:`make_env` (or wrap it in your own
``gymnasium.register`` call).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.utils import seeding
from numpy.typing import NDArray
from torch import Tensor

from ._validation import as_states, check_positive
from .data import _divergence_bound
from .errors import ValidationError
from .systems import ControlAffineSDE, get_system

__all__ = ["SDEEnv", "make_env"]

_SEED_BOUND = 2**63 - 1


class SDEEnv(gymnasium.Env[NDArray[np.float64], NDArray[np.float64]]):
    """One path of ``dx = (f + g u) dt + sigma noise(x) dW`` as a ``gymnasium.Env`` (the module docstring has the
    contract: spaces, reward, step, termination, randomness).

    Args:
        system: a :class:`~sdeoc_torch.systems.ControlAffineSDE`.
        dt: the Euler-Maruyama step (> 0).
        horizon: episode length in the system's time units (> 0); the episode is truncated after
            ``round(horizon / dt)`` (>= 1) steps.
        action_bound: None (unbounded actions), or a bound > 0 (inf allowed), one number or m numbers: the
            action box is ``[-bound, bound]`` and actions are clipped into it.
        seed: seeds ``np_random`` (and the action and observation spaces) at construction, so a first
            ``reset()`` without a seed is reproducible; None draws fresh entropy (Gymnasium's convention).
        divergence_bound: the termination bound on ``max_i |x_i|``, checked as ``simulate`` checks it (None:
            simulate's default).

    Attributes: ``max_steps``, ``divergence_bound``, ``discount_factor`` (``e^{-gamma dt}``); after :meth:`reset`
    ``state`` (``(n,)`` float64 copy of the current state) and ``steps`` (steps taken this episode).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 -- Gymnasium's class attribute, read only

    def __init__(self, system: ControlAffineSDE, dt: float, horizon: float, action_bound: float | Sequence[float]
                 | None = None, seed: int | None = None, divergence_bound: float | None = None) -> None:
        if not isinstance(system, ControlAffineSDE):
            raise ValidationError(
                f"system must be a ControlAffineSDE or a registered name, got {type(system).__name__}"
            )
        self.system = system
        self.dt = check_positive(dt, "dt")
        horizon = check_positive(horizon, "horizon")
        self.max_steps = round(horizon / self.dt)  # simulate's step count for T = horizon
        if self.max_steps < 1:
            raise ValidationError(f"horizon / dt must give at least one step, got horizon = {horizon}, dt = {dt}")
        self.horizon = horizon
        self.divergence_bound = _divergence_bound(system, divergence_bound)
        self.discount_factor = math.exp(-system.discount * self.dt)
        n, m = system.n, system.m
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float64)
        bound = _action_bound(action_bound, m)
        self.action_space = spaces.Box(-bound, bound, shape=(m,), dtype=np.float64)
        self._bound = bound
        self._bounded = bool(np.isfinite(bound).any())
        self._sqrt_dt = math.sqrt(self.dt)
        self._x: Tensor | None = None
        self._generator = torch.Generator()
        self._done = False
        self.steps = 0
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValidationError(f"seed must be a non-negative integer or None, got {seed!r}")
            self._np_random, self._np_random_seed = seeding.np_random(int(seed))
            self.action_space.seed(int(seed))
            self.observation_space.seed(int(seed))

    @property
    def state(self) -> NDArray[np.float64]:
        """The current state ``(n,)`` (a copy); raises before the first :meth:`reset`."""
        return self._require_state()[0].numpy().copy()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Start an episode: ``x0 ~ U(D)`` (or ``options["x0"]``, an ``(n,)`` array); returns ``(x0, info)`` with
        ``info = {"noise_seed": the torch seed of this episode}``."""
        super().reset(seed=seed)
        noise_seed = int(self.np_random.integers(0, _SEED_BOUND))
        self._generator.manual_seed(noise_seed)
        x = self.system.sample_box(1, generator=self._generator, dtype=torch.float64)
        if options and options.get("x0") is not None:
            x = self._given_state(options["x0"])
        self._x = x
        self._done = False
        self.steps = 0
        return self.state, {"noise_seed": noise_seed}

    def step(self, action: Any) -> tuple[NDArray[np.float64], SupportsFloat, bool, bool, dict[str, Any]]:
        """One Euler-Maruyama step under ``action`` ``(m,)``; returns ``(x, reward, terminated, truncated, info)``
        with ``info = {"diverged": terminated, "applied_action": the (clipped) input}``."""
        x = self._require_state()
        if self._done:
            raise ValidationError("the episode has ended (terminated or truncated): call reset() first")
        u = self._applied_action(action)
        system = self.system
        reward = -float(system.running_cost(x, u)) * self.dt
        # the arithmetic of simulate's Euler-Maruyama step, so an episode reproduces simulate's path
        x_new = x + (system.f(x) + torch.bmm(system.g(x), u.unsqueeze(-1)).squeeze(-1)) * self.dt
        if system.sigma > 0:
            z = torch.randn(1, system.p, generator=self._generator, dtype=x.dtype)
            x_new = x_new + system.sigma * torch.bmm(system.noise(x), (self._sqrt_dt * z).unsqueeze(-1)).squeeze(-1)
        self.steps += 1
        finite = bool(torch.isfinite(x_new).all())
        terminated = not finite or float(x_new.abs().max()) > self.divergence_bound
        truncated = self.steps >= self.max_steps
        if finite:
            self._x = x_new
        self._done = terminated or truncated
        info = {"diverged": terminated, "applied_action": u[0].numpy().copy()}
        return self.state, reward, terminated, truncated, info

    def _require_state(self) -> Tensor:
        if self._x is None:
            raise ValidationError("call reset() before step() or state")
        return self._x

    def _given_state(self, x0: Any) -> Tensor:
        try:
            x = torch.as_tensor(np.asarray(x0, dtype=np.float64))
        except (TypeError, ValueError):
            raise ValidationError(f"options['x0'] must be {self.system.n} numbers, got {x0!r}") from None
        if x.dim() > 1 or x.numel() != self.system.n:
            raise ValidationError(f"options['x0'] must have shape ({self.system.n},), got {tuple(x.shape)}")
        return as_states(x.reshape(1, self.system.n).clone(), self.system.n, "options['x0']")

    def _applied_action(self, action: Any) -> Tensor:
        m = self.system.m
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValidationError(f"action must be {m} numbers, got {action!r}") from None
        if a.shape != (m,) and not (m == 1 and a.size == 1 and a.ndim <= 1):
            raise ValidationError(f"action must have shape ({m},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValidationError(f"action contains NaN or inf: {a.tolist()}")
        if self._bounded:
            a = np.clip(a.reshape(m), -self._bound, self._bound)
        return torch.from_numpy(a.reshape(1, m).copy())


def _action_bound(action_bound: float | Sequence[float] | None, m: int) -> NDArray[np.float64]:
    """The checked ``(m,)`` bound of the action box (inf for None)."""
    if action_bound is None:
        return np.full(m, np.inf)
    try:
        b = np.asarray(action_bound, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValidationError(f"action_bound must be a number or {m} numbers, got {action_bound!r}") from None
    if b.size == 1:
        b = np.full(m, float(b[0]))
    if b.shape != (m,) or np.isnan(b).any() or not (b > 0).all():
        raise ValidationError(f"action_bound must be > 0 (inf allowed), one number or {m}; got {action_bound!r}")
    return b


def make_env(system: ControlAffineSDE | str, *, dt: float, horizon: float,
             action_bound: float | Sequence[float] | None = None, seed: int | None = None,
             divergence_bound: float | None = None) -> SDEEnv:
    """A :class:`SDEEnv` for ``system``: an instance, or a name of :func:`sdeoc_torch.systems.get_system`
    (``"scalar_pf"``, ...; for constructor overrides pass ``get_system(name, sigma=0.0)``).

    ``dt`` is the step, ``horizon`` the episode length in time (``round(horizon / dt)`` steps); the other
    arguments are :class:`SDEEnv`'s. Registers nothing in Gymnasium's global registry.
    """
    if isinstance(system, str):
        system = get_system(system)
    return SDEEnv(system, dt, horizon, action_bound=action_bound, seed=seed, divergence_bound=divergence_bound)
