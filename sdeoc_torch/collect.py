"""Collecting logged transitions (:class:`~sdeoc_torch.transitions.TransitionData`) from a plant by exploration.

One function, :func:`collect`, logs a source into the format :func:`~sdeoc_torch.transitions.load_transitions` reads.
Sources (the registry :data:`COLLECTORS`, first match wins):

* ``system``: a :class:`~sdeoc_torch.systems.ControlAffineSDE`, stepped by Euler-Maruyama
  ``y = x + (f(x) + g(x) u) dt + sigma noise(x) sqrt(dt) z`` with fresh noise ``z ~ N(0, I_p)`` each step;
* ``env``: a Gymnasium-style environment with 1-D Box spaces (duck-typed: ``reset(seed=...)``, ``step(action)``,
  ``action_space``, ``observation_space``; gymnasium itself is not imported), one episode at a time;
* ``simulator``: any callable ``step(x (B, n), u (B, m), rng: torch.Generator) -> y (B, n)`` advancing states by
  one step of ``dt``, run batched over the episodes.

Exploration (:class:`ExplorationOptions`): each episode starts at a random state (uniform in a box: by default the
system's box; a simulator needs one); the input is ``clip(base_policy(x) + e, -amplitude, amplitude)`` with a
random excitation ``e ~ U[-amplitude, amplitude]^m`` drawn afresh every ``hold`` steps and held in between. An
episode ends after ``episode_length`` steps, or when it diverges: a step to a non-finite state, a non-finite input,
or a state with ``max_i |y_i|`` above the divergence bound is not logged and ends the episode, so no row of the log
lies past a divergence.

Randomness: one ``torch.Generator`` seeded with ``options.seed`` gives, round by round, the start states, then step
by step the excitation and the simulator's (or the system's noise) draws. Equal options give equal logs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ._validation import as_box, check_int, check_positive
from .data import _divergence_bound
from .errors import ValidationError
from .systems import ControlAffineSDE
from .transitions import TransitionData

__all__ = ["ExplorationOptions", "Collector", "COLLECTORS", "collect", "system_step", "register_collector"]

Policy = Callable[[Tensor], Tensor]
_SEED_BOUND = 2**31 - 1
_DEFAULT_TRANSITIONS = 10_000
_MAX_EMPTY = 10  # rounds (or env episodes) in a row that log nothing before giving up


@dataclass(frozen=True)
class ExplorationOptions:
    """How :func:`collect` explores.

    Args:
        amplitude: the input bound: every logged input has ``|u_j| <= amplitude``; the excitation is uniform on
            ``[-amplitude, amplitude]`` (> 0).
        hold: steps an excitation value is held (>= 1).
        episode_length: steps per episode (>= 1); episodes that diverge end earlier.
        n_transitions: the number of transitions to log: episodes are run until there are that many (the last
            one cut). With neither this nor ``n_episodes`` given: 10 000.
        n_episodes: that many episodes instead (then ``n_transitions`` must be None): up to
            ``n_episodes * episode_length`` transitions, fewer when episodes diverge.
        start_box: ``(n, 2)`` box of the uniform start states, held as a tuple of ``(low, high)`` pairs; None: the
            system's box (a simulator needs one; an environment starts where its ``reset`` puts it, and a given box
            is passed as ``options={"x0": ...}``, the convention of :class:`sdeoc_torch.envs.SDEEnv`).
        base_policy: ``(B, n) -> (B, m)`` added to the excitation (None: zero), e.g. a stabilising law.
        seed: seeds the collector's generator (>= 0).
        divergence_bound: a step to ``max_i |y_i|`` above it ends the episode unlogged; None: 100 x the largest
            ``|box|`` coordinate, as :func:`sdeoc_torch.data.simulate` (for an environment without a box: only
            non-finite states).
    """

    amplitude: float = 1.0
    hold: int = 1
    episode_length: int = 100
    n_transitions: int | None = None
    n_episodes: int | None = None
    start_box: Any = None
    base_policy: Policy | None = None
    seed: int = 0
    divergence_bound: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "amplitude", check_positive(self.amplitude, "exploration.amplitude"))
        object.__setattr__(self, "hold", check_int(self.hold, "exploration.hold"))
        object.__setattr__(self, "episode_length", check_int(self.episode_length, "exploration.episode_length"))
        if self.n_transitions is not None and self.n_episodes is not None:
            raise ValidationError("exploration takes one of n_transitions and n_episodes (leave the other None), got "
                                  f"n_transitions = {self.n_transitions}, n_episodes = {self.n_episodes}")
        if self.n_transitions is None and self.n_episodes is None:
            object.__setattr__(self, "n_transitions", _DEFAULT_TRANSITIONS)
        if self.n_transitions is not None:
            object.__setattr__(self, "n_transitions", check_int(self.n_transitions, "exploration.n_transitions"))
        if self.n_episodes is not None:
            object.__setattr__(self, "n_episodes", check_int(self.n_episodes, "exploration.n_episodes"))
        if self.start_box is not None:
            box = as_box(self.start_box, None, "exploration.start_box")
            # plain numbers, so that options compare and hash as values
            object.__setattr__(self, "start_box", tuple((float(lo), float(hi)) for lo, hi in box.tolist()))
        if self.base_policy is not None and not callable(self.base_policy):
            raise ValidationError("exploration.base_policy must be callable (B, n) -> (B, m) or None, got "
                                  f"{type(self.base_policy).__name__}")
        object.__setattr__(self, "seed", check_int(self.seed, "exploration.seed", minimum=0))
        if self.divergence_bound is not None:
            object.__setattr__(self, "divergence_bound",
                               check_positive(self.divergence_bound, "exploration.divergence_bound"))


# ------------------------------------------------------------------------------------------------- batched runs
def system_step(system: ControlAffineSDE, dt: float) -> Callable[[Tensor, Tensor, torch.Generator], Tensor]:
    """The Euler-Maruyama step of ``system`` as a simulator ``step(x, u, rng) -> y`` (the arithmetic of
    :func:`sdeoc_torch.data.simulate`; one ``randn(B, p)`` from ``rng`` per call when ``sigma > 0``)."""
    dt = check_positive(dt, "dt")
    sqrt_dt = math.sqrt(dt)

    def step(x: Tensor, u: Tensor, rng: torch.Generator) -> Tensor:
        y = x + (system.f(x) + torch.bmm(system.g(x), u.unsqueeze(-1)).squeeze(-1)) * dt
        if system.sigma > 0:
            z = torch.randn(x.shape[0], system.p, generator=rng, dtype=x.dtype, device=x.device)
            y = y + system.sigma * torch.bmm(system.noise(x), (sqrt_dt * z).unsqueeze(-1)).squeeze(-1)
        return y

    return step


def _policy_input(policy: Policy | None, x: Tensor, m: int) -> Tensor:
    if policy is None:
        return torch.zeros(x.shape[0], m, dtype=x.dtype, device=x.device)
    with torch.no_grad():
        u = torch.as_tensor(policy(x), dtype=x.dtype, device=x.device)
    if u.dim() == 1 and m == 1:
        u = u.unsqueeze(-1)
    if tuple(u.shape) != (x.shape[0], m):
        raise ValidationError(f"exploration.base_policy must return shape ({x.shape[0]}, {m}), got {tuple(u.shape)}")
    return u


def _excitation(B: int, m: int, a: float, gen: torch.Generator) -> Tensor:
    return (2.0 * torch.rand(B, m, generator=gen, dtype=torch.float64) - 1.0) * a


def _run_round(step: Callable, x: Tensor, m: int, opts: ExplorationOptions, bound: float,
               gen: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
    """E episodes from ``x (E, n)`` in lockstep: the path ``(T + 1, E, n)``, inputs ``(T, E, m)`` and the mask
    ``(T, E)`` of logged steps (a prefix of each episode)."""
    T, E, a = opts.episode_length, x.shape[0], opts.amplitude
    path = torch.empty(T + 1, E, x.shape[1], dtype=torch.float64)
    inputs = torch.empty(T, E, m, dtype=torch.float64)
    logged = torch.zeros(T, E, dtype=torch.bool)
    alive = torch.ones(E, dtype=torch.bool)
    path[0] = x
    e = _excitation(E, m, a, gen)
    for t in range(T):
        if t % opts.hold == 0 and t > 0:
            e = _excitation(E, m, a, gen)
        u = (_policy_input(opts.base_policy, x, m) + e).clamp(-a, a)
        y = torch.as_tensor(step(x, u, gen), dtype=torch.float64)
        if tuple(y.shape) != tuple(x.shape):
            raise ValidationError(f"the simulator's step must return shape {tuple(x.shape)}, got {tuple(y.shape)}")
        ok = alive & torch.isfinite(u).all(1) & torch.isfinite(y).all(1)
        ok &= y.abs().amax(1).nan_to_num(math.inf) <= bound
        logged[t], alive = ok, ok
        inputs[t] = u
        x = torch.where(ok.unsqueeze(1), y, x)  # a diverged path is frozen at its last logged state
        path[t + 1] = x
        if not bool(alive.any()):
            break
    return path, inputs, logged


def _flatten_round(path: Tensor, inputs: Tensor, logged: Tensor, first_episode: int) -> tuple[Tensor, ...]:
    """The logged steps of a round, episode by episode in time order: x, u, y, episode."""
    mask = logged.T
    x = path[:-1].transpose(0, 1)[mask]
    y = path[1:].transpose(0, 1)[mask]
    u = inputs.transpose(0, 1)[mask]
    ids = torch.arange(first_episode, first_episode + mask.shape[0]).unsqueeze(1).expand_as(mask)[mask]
    return x, u, y, ids


def _collect_batched(step: Callable, n: int, m: int, dt: float, box: Tensor, bound: float,
                     opts: ExplorationOptions) -> TransitionData:
    """Rounds of batched episodes until ``n_transitions`` are logged (or the ``n_episodes`` are run)."""
    gen = torch.Generator().manual_seed(opts.seed)
    T = opts.episode_length
    target = opts.n_transitions
    parts: list[tuple[Tensor, ...]] = []
    logged_total, episodes, empty_rounds = 0, 0, 0
    per_episode = float(T)  # the expected yield of an episode, updated from the rounds run
    while True:
        if target is None:
            E = int(opts.n_episodes)  # type: ignore[arg-type]
        else:
            need = target - logged_total
            E = max(1, min(math.ceil(need / per_episode), math.ceil(4 * need / T)))
        x0 = box[:, 0] + (box[:, 1] - box[:, 0]) * torch.rand(E, n, generator=gen, dtype=torch.float64)
        part = _flatten_round(*_run_round(step, x0, m, opts, bound, gen), episodes)
        parts.append(part)
        episodes += E
        logged_total += part[0].shape[0]
        empty_rounds = 0 if part[0].shape[0] else empty_rounds + 1
        if target is None or logged_total >= target:
            break
        if empty_rounds >= _MAX_EMPTY:
            raise ValidationError(f"every episode of {_MAX_EMPTY} rounds diverged on its first step: lower "
                                  "exploration.amplitude, shrink the start box or raise the divergence bound")
        per_episode = max(logged_total / episodes, 1.0)
    x, u, y, ep = parts[0] if len(parts) == 1 else (torch.cat(c) for c in zip(*parts, strict=True))
    if target is not None:
        x, u, y, ep = x[:target], u[:target], y[:target], ep[:target]
    if x.shape[0] == 0:
        raise ValidationError("every episode diverged on its first step: nothing was logged; lower "
                              "exploration.amplitude, shrink the start box or raise the divergence bound")
    return TransitionData(x, u, y, dt, ep)


# --------------------------------------------------------------------------------------------------- the sources
def _collect_system(system: ControlAffineSDE, opts: ExplorationOptions, dt: float | None,
                    m: int | None) -> TransitionData:
    if dt is None:
        raise ValidationError("collect from a system needs dt, the Euler-Maruyama step (a number > 0)")
    if m is not None and check_int(m, "m") != system.m:
        raise ValidationError(f"m = {m} disagrees with the system's m = {system.m}: leave m None")
    box = system.box if opts.start_box is None else opts.start_box
    box = as_box(box, system.n, "exploration.start_box")
    bound = _divergence_bound(system, opts.divergence_bound)
    return _collect_batched(system_step(system, dt), system.n, system.m, check_positive(dt, "dt"), box, bound, opts)


def _collect_simulator(step: Callable, opts: ExplorationOptions, dt: float | None, m: int | None) -> TransitionData:
    if dt is None or m is None:
        raise ValidationError("collect from a simulator step(x, u, rng) needs dt (its step) and m (its number of "
                              f"inputs), got dt = {dt}, m = {m}")
    if opts.start_box is None:
        raise ValidationError("collect from a simulator needs exploration.start_box, the (n, 2) box of the start "
                              "states (it also gives n)")
    box = as_box(opts.start_box, None, "exploration.start_box")
    bound = opts.divergence_bound if opts.divergence_bound is not None else 100.0 * float(box.abs().max())
    return _collect_batched(step, box.shape[0], check_int(m, "m"), check_positive(dt, "dt"), box, bound, opts)


def _is_env(source: Any) -> bool:
    return all(hasattr(source, k) for k in ("reset", "step", "action_space", "observation_space"))


def _box_space(space: Any, name: str) -> tuple[int, np.ndarray, np.ndarray]:
    shape = getattr(space, "shape", None)
    if shape is None or len(shape) != 1 or not hasattr(space, "low") or not hasattr(space, "high"):
        raise ValidationError(f"the environment's {name} must be a Box of shape (k,), got {space!r}")
    return int(shape[0]), np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)


def _env_dt(env: Any, dt: float | None) -> float:
    if dt is None:
        dt = getattr(env, "dt", None)
        dt = getattr(getattr(env, "unwrapped", None), "dt", None) if dt is None else dt
    if dt is None:
        raise ValidationError("the environment has no attribute dt: pass collect(..., dt=its time step)")
    return check_positive(dt, "dt")


class _EnvRun:
    """Episodes of one environment, one step at a time, logged as the batched runs are."""

    def __init__(self, env: Any, opts: ExplorationOptions) -> None:
        self.env, self.opts = env, opts
        self.n, _, _ = _box_space(env.observation_space, "observation_space")
        self.m, self.low, self.high = _box_space(env.action_space, "action_space")
        self.bound = math.inf if opts.divergence_bound is None else opts.divergence_bound
        self.start_box = None if opts.start_box is None else as_box(opts.start_box, self.n, "exploration.start_box")
        self.gen = torch.Generator().manual_seed(opts.seed)

    def episode(self, index: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        opts, a = self.opts, self.opts.amplitude
        seed = int(torch.randint(0, _SEED_BOUND, (1,), generator=self.gen))
        reset_opts = None
        if self.start_box is not None:
            b = self.start_box
            x0 = b[:, 0] + (b[:, 1] - b[:, 0]) * torch.rand(self.n, generator=self.gen, dtype=torch.float64)
            reset_opts = {"x0": x0.numpy()}
        obs, _ = self.env.reset(seed=seed, options=reset_opts) if reset_opts else self.env.reset(seed=seed)
        x = np.asarray(obs, dtype=np.float64).reshape(self.n)
        rows = []
        for t in range(opts.episode_length):
            if t % opts.hold == 0:
                e = _excitation(1, self.m, a, self.gen)
            xt = torch.from_numpy(x.copy()).unsqueeze(0)
            u = (_policy_input(opts.base_policy, xt, self.m) + e).clamp(-a, a)[0].numpy()
            u = np.clip(u, self.low, self.high)  # the input a Box environment applies
            obs, _, terminated, truncated, info = self.env.step(u)
            y = np.asarray(obs, dtype=np.float64).reshape(self.n)
            diverged = bool(info.get("diverged", False)) if isinstance(info, dict) else False
            if diverged or not np.isfinite(y).all() or not np.isfinite(u).all() or np.abs(y).max() > self.bound:
                break
            rows.append((x, u, y))
            x = y
            if terminated or truncated:
                break
        return rows


def _collect_env(env: Any, opts: ExplorationOptions, dt: float | None, m: int | None) -> TransitionData:
    dt = _env_dt(env, dt)
    run = _EnvRun(env, opts)
    if m is not None and check_int(m, "m") != run.m:
        raise ValidationError(f"m = {m} disagrees with the environment's action space of {run.m} inputs")
    rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    ids: list[int] = []
    index, empty = 0, 0
    while (opts.n_episodes is not None and index < opts.n_episodes) or \
            (opts.n_transitions is not None and len(rows) < opts.n_transitions):
        got = run.episode(index)
        rows += got
        ids += [index] * len(got)
        index += 1
        empty = 0 if got else empty + 1
        if empty >= _MAX_EMPTY and opts.n_transitions is not None:
            raise ValidationError(f"{_MAX_EMPTY} episodes in a row ended before their first logged step: lower "
                                  "exploration.amplitude or check the environment")
    if opts.n_transitions is not None:
        rows, ids = rows[:opts.n_transitions], ids[:opts.n_transitions]
    if not rows:
        raise ValidationError("no episode logged a step: lower exploration.amplitude or check the environment")
    x, u, y = (torch.from_numpy(np.stack(c)) for c in zip(*rows, strict=True))
    return TransitionData(x, u, y, dt, torch.tensor(ids, dtype=torch.int64))


# ------------------------------------------------------------------------------------------------------ registry
class Collector(NamedTuple):
    """A kind of source: ``matches(source)`` says whether it applies; ``run(source, options, dt, m)`` logs it."""

    matches: Callable[[Any], bool]
    run: Callable[[Any, ExplorationOptions, float | None, int | None], TransitionData]


COLLECTORS: dict[str, Collector] = {
    "system": Collector(lambda s: isinstance(s, ControlAffineSDE), _collect_system),
    "env": Collector(_is_env, _collect_env),
    "simulator": Collector(callable, _collect_simulator),
}


def register_collector(name: str, matches: Callable[[Any], bool],
                       run: Callable[[Any, ExplorationOptions, float | None, int | None], TransitionData]) -> None:
    """Add a kind of source, tried before the built-in ones (so a specific kind can claim sources that would
    otherwise match ``env`` or ``simulator``)."""
    if not isinstance(name, str) or not name or name in COLLECTORS:
        raise ValidationError(f"collector name must be a new non-empty string, got {name!r} (taken: "
                              f"{sorted(COLLECTORS)})")
    if not callable(matches) or not callable(run):
        raise ValidationError("register_collector needs callables matches(source) and run(source, options, dt, m)")
    items = list(COLLECTORS.items())
    COLLECTORS.clear()
    COLLECTORS.update([(name, Collector(matches, run)), *items])


def collect(source: Any, options: ExplorationOptions | None = None, *, dt: float | None = None,
            m: int | None = None) -> TransitionData:
    """Log ``source`` by exploration (the module docstring gives the sources and the exploration).

    Args:
        source: a ControlAffineSDE, a Gymnasium-style environment with Box spaces, or a simulator
            ``step(x, u, rng) -> y``; the first matching entry of :data:`COLLECTORS` logs it.
        options: :class:`ExplorationOptions` (default: its defaults, 10 000 transitions).
        dt: the time step: needed for a system and a simulator; an environment's ``dt`` attribute is used when
            not given.
        m: the number of inputs: needed for a simulator; checked against a system or an environment.

    Returns: :class:`~sdeoc_torch.transitions.TransitionData` with episode ids in the order the episodes ran.
    """
    opts = ExplorationOptions() if options is None else options
    if not isinstance(opts, ExplorationOptions):
        raise ValidationError(f"options must be an ExplorationOptions, got {type(opts).__name__}")
    for collector in COLLECTORS.values():
        if collector.matches(source):
            return collector.run(source, opts, dt, m)
    raise ValidationError(f"cannot collect from a {type(source).__name__}: give a ControlAffineSDE, a Gymnasium "
                          "environment with Box spaces, or a callable step(x (B, n), u (B, m), rng) -> y (B, n)")
