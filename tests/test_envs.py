"""Gymnasium environments of the SDEs: Gymnasium's own checker on every registered system, the dynamics against
simulate with the same noise and against the Euler step by hand, the reward against running_cost, termination at
simulate's divergence flag, truncation at the horizon, seeding."""

from __future__ import annotations

import contextlib
import io
import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from sdeoc_torch.control.lqr import LinearFeedback
from sdeoc_torch.data import simulate
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.systems import SYSTEMS, DuffingPF, OrnsteinUhlenbeck, ScalarPF, get_system

gymnasium = pytest.importorskip("gymnasium")
envs = pytest.importorskip("sdeoc_torch.envs")
from gymnasium.utils.env_checker import check_env  # noqa: E402 -- only once gymnasium is known to be there

# What check_env says about spaces the environment has on purpose (unbounded observations and, without
# action_bound, actions; action boxes that are not [-1, 1]) and about an environment made without gymnasium.make.
_EXPECTED = ("infinity", "symmetric and normalized", "not having a spec")


def _check(env) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    unexpected = [str(w.message) for w in caught if not any(e in str(w.message) for e in _EXPECTED)]
    assert not unexpected, unexpected  # the passive checkers report real problems as warnings


@pytest.mark.parametrize("name", sorted(SYSTEMS))
@pytest.mark.parametrize("action_bound", [None, 2.0])
def test_check_env_every_registered_system(name: str, action_bound: float | None) -> None:
    env = envs.make_env(name, dt=0.01, horizon=1.0, action_bound=action_bound, seed=0)
    _check(env)
    system = get_system(name)
    assert env.observation_space == gymnasium.spaces.Box(-np.inf, np.inf, (system.n,), np.float64)
    bound = np.inf if action_bound is None else action_bound
    assert env.action_space == gymnasium.spaces.Box(-bound, bound, (system.m,), np.float64)


def test_check_env_additive_noise_and_instances() -> None:
    _check(envs.make_env(OrnsteinUhlenbeck(n=2), dt=0.05, horizon=1.0, action_bound=[1.0, 3.0]))


def _episode(env, controller, seed: int) -> tuple[np.ndarray, float, int, dict]:
    obs, info = env.reset(seed=seed)
    states, total, steps = [obs], 0.0, 0
    while True:
        u = controller(torch.from_numpy(obs)[None])[0].numpy()
        obs, reward, terminated, truncated, _ = env.step(u)
        states.append(obs)
        total += reward
        steps += 1
        if terminated or truncated:
            return np.stack(states), total, steps, {"noise_seed": info["noise_seed"], "terminated": terminated}


@pytest.mark.parametrize("system", [ScalarPF(), DuffingPF()], ids=["scalar_pf", "duffing_pf"])
def test_episode_equals_simulate_with_the_same_noise(system) -> None:
    K, _ = system.stochastic_lqr()
    law = LinearFeedback(K)
    dt, horizon = 0.01, 0.5
    env = envs.make_env(system, dt=dt, horizon=horizon)
    states, total, steps, info = _episode(env, law, seed=7)
    assert steps == round(horizon / dt) and not info["terminated"]
    g = torch.Generator().manual_seed(info["noise_seed"])  # the documented order: x0 first, then the increments
    x0 = system.sample_box(1, generator=g)
    res = simulate(system, law, x0, T=horizon, dt=dt, generator=g, record_every=1)
    assert res.paths is not None
    np.testing.assert_allclose(states, res.paths[:, 0].numpy(), rtol=1e-13, atol=1e-13)
    assert total == pytest.approx(-float(res.cost[0]), rel=1e-12)
    assert not bool(res.diverged[0])


def test_noise_free_step_is_the_euler_step() -> None:
    """scalar_pf at sigma = 0: x' = 0.01 x^3 + u, so one step is x + (0.01 x^3 + u) dt; reward -(x^2 + u^2) dt."""
    env = envs.make_env(get_system("scalar_pf", sigma=0.0), dt=0.05, horizon=1.0)
    x, u = 1.7, -0.4
    env.reset(seed=0, options={"x0": [x]})
    obs, reward, terminated, truncated, _ = env.step(np.array([u]))
    assert obs[0] == pytest.approx(x + (0.01 * x**3 + u) * 0.05, rel=1e-14)
    assert reward == pytest.approx(-(x * x + u * u) * 0.05, rel=1e-14)
    assert not terminated and not truncated


def test_reward_reads_running_cost_on_the_applied_input() -> None:
    system = DuffingPF(r=0.3)
    env = envs.make_env(system, dt=0.02, horizon=1.0, action_bound=1.5)
    obs, _ = env.reset(seed=4)
    _, reward, _, _, info = env.step(np.array([4.0]))  # clipped to the bound 1.5
    assert info["applied_action"].tolist() == [1.5]
    x = torch.from_numpy(obs)[None]
    expected = -float(system.running_cost(x, torch.tensor([[1.5]], dtype=torch.float64))) * 0.02
    assert reward == pytest.approx(expected, rel=1e-14)
    assert reward == pytest.approx(-(float((x * x).sum()) + 0.3 * 1.5**2) * 0.02, rel=1e-14)  # q = |x|^2


def test_noise_scale_matches_the_euler_maruyama_law() -> None:
    """Ornstein-Uhlenbeck (additive): one step from x with input u is N(x + (-theta x + u) dt, sigma^2 dt)."""
    theta, sigma, dt, x, u = 1.0, 0.8, 0.04, 0.3, 0.2
    env = envs.make_env(OrnsteinUhlenbeck(theta=theta, sigma=sigma), dt=dt, horizon=1.0, seed=11)
    ys = []
    for _ in range(4000):
        env.reset(options={"x0": [x]})
        ys.append(env.step(np.array([u]))[0][0])
    y = np.array(ys)
    mean, var = x + (-theta * x + u) * dt, sigma**2 * dt
    assert abs(y.mean() - mean) < 5 * math.sqrt(var / len(y))
    assert abs(y.var(ddof=1) / var - 1) < 5 * math.sqrt(2 / (len(y) - 1))


@pytest.mark.parametrize("divergence_bound", [None, 50.0])
def test_terminates_where_simulate_flags_divergence(divergence_bound: float | None) -> None:
    system = ScalarPF()
    push = 3000.0  # u = 3000 leaves any bound of a few box widths within a few steps of dt = 0.01

    def law(z: torch.Tensor) -> torch.Tensor:
        return torch.full_like(z, push)

    env = envs.make_env(system, dt=0.01, horizon=5.0, divergence_bound=divergence_bound)
    states, _, steps, info = _episode(env, law, seed=2)
    assert info["terminated"] and steps < env.max_steps
    g = torch.Generator().manual_seed(info["noise_seed"])
    x0 = system.sample_box(1, generator=g)
    res = simulate(system, law, x0, T=5.0, dt=0.01, generator=g, divergence_bound=divergence_bound)
    assert bool(res.diverged[0]) and int(res.diverged_step[0]) == steps
    if divergence_bound is not None:
        assert env.divergence_bound == divergence_bound
    assert abs(states[-1][0]) > env.divergence_bound >= np.abs(states[:-1]).max()
    with pytest.raises(ValidationError, match="reset"):
        env.step(np.array([0.0]))


def test_discount_factor_is_the_per_step_discount() -> None:
    """A discounted cost int e^{-gamma t} c dt by the left-point rule weighs step k by e^{-gamma k dt}."""
    assert envs.make_env(ScalarPF(), dt=0.01, horizon=1.0).discount_factor == 1.0
    env = envs.make_env(OrnsteinUhlenbeck(discount=0.5), dt=0.04, horizon=1.0)
    assert env.discount_factor**10 == pytest.approx(math.exp(-0.5 * 10 * 0.04), rel=1e-14)


def test_truncates_at_the_horizon() -> None:
    env = envs.make_env("scalar_kpi", dt=0.01, horizon=0.05, seed=0)
    env.reset()
    flags = [env.step(np.zeros(1))[3] for _ in range(5)]
    assert flags == [False, False, False, False, True]
    with pytest.raises(ValidationError, match="reset"):
        env.step(np.zeros(1))


def test_seeding_is_reproducible() -> None:
    def run(env, seed=None):
        obs, _ = env.reset(seed=seed)
        return [obs] + [env.step(np.array([0.5]))[0] for _ in range(5)]

    a = run(envs.make_env("scalar_pf", dt=0.01, horizon=1.0, seed=3))
    b = run(envs.make_env("scalar_pf", dt=0.01, horizon=1.0, seed=3))
    c = run(envs.make_env("scalar_pf", dt=0.01, horizon=1.0, seed=4))
    np.testing.assert_array_equal(np.stack(a), np.stack(b))
    assert not np.array_equal(np.stack(a), np.stack(c))
    env = envs.make_env("scalar_pf", dt=0.01, horizon=1.0)
    first, second = run(env, seed=9), run(env)
    np.testing.assert_array_equal(np.stack(run(env, seed=9)), np.stack(first))
    assert not np.array_equal(np.stack(first), np.stack(second))  # an unseeded reset starts a new episode


def test_initial_states_cover_the_box() -> None:
    env = envs.make_env("duffing_pf", dt=0.01, horizon=1.0, seed=0)
    x0 = np.stack([env.reset()[0] for _ in range(2000)])
    box = get_system("duffing_pf").box.numpy()
    assert (x0 >= box[:, 0]).all() and (x0 <= box[:, 1]).all()
    # U(D): mean at the centre, variance (width)^2 / 12, within 5 standard errors
    np.testing.assert_allclose(x0.mean(axis=0), box.mean(axis=1), atol=5 * 4 / math.sqrt(12 * 2000))
    np.testing.assert_allclose(x0.var(axis=0), (box[:, 1] - box[:, 0]) ** 2 / 12, rtol=0.1)


def test_registers_nothing_globally() -> None:
    before = set(gymnasium.envs.registry)
    envs.make_env("vdp3_pf", dt=0.01, horizon=1.0).reset(seed=0)
    assert set(gymnasium.envs.registry) == before


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda: envs.make_env("pendulum", dt=0.01, horizon=1.0), "name"),
        (lambda: envs.make_env("scalar_pf", dt=0.0, horizon=1.0), "dt"),
        (lambda: envs.make_env("scalar_pf", dt=0.01, horizon=0.001), "horizon"),
        (lambda: envs.make_env("scalar_pf", dt=0.01, horizon=1.0, action_bound=0.0), "action_bound"),
        (lambda: envs.make_env("duffing_pf", dt=0.01, horizon=1.0, action_bound=[1.0, 2.0]), "action_bound"),
        (lambda: envs.make_env("scalar_pf", dt=0.01, horizon=1.0, divergence_bound=-1.0), "divergence_bound"),
        (lambda: envs.make_env("scalar_pf", dt=0.01, horizon=1.0, seed=-1), "seed"),
        (lambda: envs.make_env("scalar_pf", dt=0.01, horizon=1.0).step(np.zeros(1)), "reset"),
    ],
    ids=["unknown-name", "dt", "horizon", "action_bound-zero", "action_bound-length", "divergence_bound", "seed",
         "step-before-reset"],
)
def test_bad_construction(call, name: str) -> None:
    with pytest.raises(ValidationError, match=name):
        call()


@pytest.mark.parametrize(
    ("action", "match"),
    [(np.zeros(2), "shape"), (np.array([np.nan]), "NaN"), ("left", "numbers")],
    ids=["action-shape", "action-nan", "action-type"],
)
def test_bad_action(action, match: str) -> None:
    env = envs.make_env("scalar_pf", dt=0.01, horizon=1.0)
    env.reset(seed=0)
    with pytest.raises(ValidationError, match=match):
        env.step(action)


def test_bad_initial_state() -> None:
    env = envs.make_env("duffing_pf", dt=0.01, horizon=1.0)
    with pytest.raises(ValidationError, match="x0"):
        env.reset(options={"x0": [1.0, 2.0, 3.0]})
    with pytest.raises(ValidationError, match="x0"):
        env.reset(options={"x0": [1.0, float("nan")]})



def test_readme_gymnasium_example_runs() -> None:
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    blocks = [b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "from sdeoc_torch.envs import" in b]
    assert len(blocks) == 1
    ns: dict = {}
    with contextlib.redirect_stdout(io.StringIO()):
        exec(compile(blocks[0], "README.md", "exec"), ns)
    env = ns["env"]
    assert ns["truncated"] and not ns["terminated"] and env.steps == env.max_steps  # the LQR keeps the path bounded
    # the README's claim: the return is minus the path's cost as simulate counts it with the same noise
    _, info = envs.make_env("duffing_pf", dt=0.01, horizon=10.0, seed=0).reset()  # the README's first episode
    g = torch.Generator().manual_seed(info["noise_seed"])
    x0 = env.system.sample_box(1, generator=g)

    def clipped(x: torch.Tensor) -> torch.Tensor:  # the environment clips to action_bound = 10
        return ns["law"](x).clamp(-10.0, 10.0)

    res = simulate(env.system, clipped, x0, T=10.0, dt=0.01, generator=g)
    assert ns["ret"] == pytest.approx(-float(res.cost[0]), rel=1e-10)
