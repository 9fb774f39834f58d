"""Collecting logs by exploration: reproducible shapes, a held and bounded excitation, the Euler-Maruyama step of a
linear system recovered by numpy least squares, episodes cut at divergence, Gymnasium environments in the same
format, and the log-writing script."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from sdeoc_torch.collect import COLLECTORS, ExplorationOptions, collect, register_collector, system_step
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.systems import LinearSDE, get_system
from sdeoc_torch.transitions import TransitionData, load_transitions

REPO = Path(__file__).resolve().parents[1]
A = [[0.0, 1.0], [-1.0, -0.5]]
B = [[0.0], [1.0]]


def _linear(sigma=0.1):
    return LinearSDE(A, B, sigma=sigma, noise="additive", box=[[-1.0, 1.0], [-1.0, 1.0]])


def _episodes(d: TransitionData):
    for e in d.episode.unique():
        yield d.episode == e


def test_counts_shapes_and_seeds():
    system = get_system("duffing_pf")
    opts = ExplorationOptions(amplitude=2.0, hold=3, episode_length=40, n_transitions=1000, seed=7)
    d = collect(system, opts, dt=0.01)
    assert (d.N, d.n, d.m, d.dt) == (1000, 2, 1, 0.01)
    assert d.episode.tolist() == sorted(d.episode.tolist())  # episodes in the order they ran
    again = collect(system, opts, dt=0.01)
    assert torch.equal(again.x, d.x) and torch.equal(again.u, d.u) and torch.equal(again.y, d.y)
    other = collect(system, ExplorationOptions(amplitude=2.0, hold=3, episode_length=40, n_transitions=1000, seed=8),
                    dt=0.01)
    assert not torch.equal(other.x, d.x)
    by_episodes = collect(system, ExplorationOptions(episode_length=10, n_episodes=4), dt=0.01)
    assert by_episodes.N == 40 and by_episodes.episode.unique().tolist() == [0, 1, 2, 3]


def test_episodes_are_successive_steps_from_states_in_the_box():
    system = get_system("duffing_pf")
    d = collect(system, ExplorationOptions(episode_length=25, n_transitions=500, seed=1), dt=0.01)
    box = system.box.numpy()
    for rows in _episodes(d):
        x, y = d.x[rows].numpy(), d.y[rows].numpy()
        np.testing.assert_array_equal(x[1:], y[:-1])  # each step starts where the last ended
        assert ((x[0] >= box[:, 0]) & (x[0] <= box[:, 1])).all()  # the start state lies in the box
    starts = d.x[torch.cat([torch.tensor([True]), d.episode[1:] != d.episode[:-1]])]
    assert starts.shape[0] == 20 and float(starts.std(0).min()) > 0.2  # random starts, not one point


def test_excitation_is_held_and_bounded():
    a, hold = 0.7, 4
    d = collect(_linear(), ExplorationOptions(amplitude=a, hold=hold, episode_length=20, n_transitions=2000), dt=0.01)
    u = d.u.numpy()[:, 0]
    assert np.abs(u).max() <= a and np.abs(u).max() > 0.95 * a  # uniform on [-a, a]: reaches near the bound
    per_episode = u.reshape(-1, 20)
    blocks = per_episode.reshape(per_episode.shape[0], 20 // hold, hold)
    assert (blocks == blocks[:, :, :1]).all()  # held for `hold` steps
    assert (np.diff(blocks[:, :, 0], axis=1) != 0).all()  # and redrawn after
    # a uniform excitation: mean 0, variance a^2 / 3 (500 draws: 4-sigma bounds)
    draws = blocks[:, :, 0].ravel()
    assert abs(draws.mean()) < 4 * a / math.sqrt(3 * draws.size)
    assert abs(draws.var() - a**2 / 3) < 4 * a**2 * math.sqrt(4 / 45 / draws.size)


def test_base_policy_is_added_then_clipped():
    a = 1.0
    big = ExplorationOptions(amplitude=a, episode_length=5, n_transitions=50, base_policy=lambda x: 10 + 0 * x[:, :1])
    assert (collect(_linear(), big, dt=0.01).u == a).all()
    # u = clip(-k x1 + e, -a, a): where not clipped, u + k x1 is the excitation, held over each block of 5 steps
    k = 0.3
    d = collect(_linear(), ExplorationOptions(amplitude=a, hold=5, episode_length=20, n_transitions=2000,
                                              base_policy=lambda x: -k * x[:, :1]), dt=0.01)
    u, x1 = d.u[:, 0].numpy().reshape(-1, 4, 5), d.x[:, 0].numpy().reshape(-1, 4, 5)
    e = u + k * x1
    free = (np.abs(u) < a).all(2)  # blocks never clipped
    assert free.mean() > 0.5 and (np.abs(u) == a).any()  # both kinds occur
    np.testing.assert_allclose((e - e[:, :, :1])[free], 0.0, atol=1e-12)
    assert np.abs(e[free]).max() <= a


def test_linear_system_log_recovers_the_euler_step_by_least_squares():
    sigma, dt = 0.1, 0.01
    d = collect(_linear(sigma), ExplorationOptions(amplitude=1.0, hold=5, episode_length=100, n_transitions=20000),
                dt=dt)
    X = np.hstack([d.x.numpy(), d.u.numpy()])
    coef, *_ = np.linalg.lstsq(X, d.y.numpy(), rcond=None)  # y = x (I + A dt)' + u (B dt)' + noise
    np.testing.assert_allclose(coef[:2].T, np.eye(2) + np.array(A) * dt, atol=2e-3)
    np.testing.assert_allclose(coef[2:].T, np.array(B) * dt, atol=2e-3)
    # the residual is the fresh noise sigma sqrt(dt) z: its per-axis std within 3% (chi-square of 20000 draws)
    resid = d.y.numpy() - X @ coef
    np.testing.assert_allclose(resid.std(0), sigma * math.sqrt(dt), rtol=0.03)
    assert abs(np.corrcoef(resid[1:, 1], resid[:-1, 1])[0, 1]) < 0.03  # fresh: uncorrelated step to step


def test_noise_free_log_is_the_euler_step_exactly():
    d = collect(_linear(0.0), ExplorationOptions(n_transitions=200, episode_length=50), dt=0.05)
    expect = d.x.numpy() + (d.x.numpy() @ np.array(A).T + d.u.numpy() @ np.array(B).T) * 0.05
    np.testing.assert_allclose(d.y.numpy(), expect, rtol=0, atol=1e-14)


def test_simulator_runs_batched_and_diverged_episodes_are_cut():
    calls = []

    def step(x, u, rng):
        calls.append(x.shape[0])
        return 2.0 * x + 0.01 * torch.randn(x.shape, generator=rng, dtype=x.dtype)  # doubles each step

    opts = ExplorationOptions(episode_length=30, n_episodes=8, start_box=[[-1.0, 1.0]], divergence_bound=50.0)
    d = collect(step, opts, dt=0.1, m=1)
    assert max(calls) == 8  # all episodes in one batch
    assert float(d.y.abs().max()) <= 50.0 and float(d.x.abs().max()) <= 50.0  # nothing logged past divergence
    for rows in _episodes(d):
        x, y = d.x[rows].numpy(), d.y[rows].numpy()
        np.testing.assert_array_equal(x[1:], y[:-1])
        assert rows.sum() < 30  # every episode reaches |x| > 50 within 30 doublings and is cut there
        assert abs(2.0 * y[-1]).max() > 50.0 - 1.0  # the next step would have left the bound
    # n_transitions with diverging episodes runs more rounds until it has the count
    many = collect(step, ExplorationOptions(episode_length=30, n_transitions=300, start_box=[[-1.0, 1.0]],
                                            divergence_bound=50.0), dt=0.1, m=1)
    assert many.N == 300


def test_nonfinite_steps_end_the_episode_unlogged():
    def step(x, u, rng):
        y = x + u
        y[0] = float("nan")  # the first path breaks at once
        return y

    d = collect(step, ExplorationOptions(episode_length=5, n_episodes=3, start_box=[[-1.0, 1.0]]), dt=0.1, m=1)
    assert d.episode.unique().tolist() == [1, 2] and d.N == 10


def test_system_step_is_the_euler_maruyama_step():
    system = _linear(0.2)
    x = torch.tensor([[0.5, -0.25]], dtype=torch.float64)
    u = torch.tensor([[0.3]], dtype=torch.float64)
    z = torch.randn(1, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    y = system_step(system, 0.04)(x, u, torch.Generator().manual_seed(3))
    expect = x.numpy() + (x.numpy() @ np.array(A).T + u.numpy() @ np.array(B).T) * 0.04 + 0.2 * 0.2 * z.numpy()
    np.testing.assert_allclose(y.numpy(), expect, atol=1e-15)


def test_bad_options_and_sources():
    with pytest.raises(ValidationError, match=r"exploration\.amplitude"):
        ExplorationOptions(amplitude=0.0)
    with pytest.raises(ValidationError, match=r"exploration\.hold"):
        ExplorationOptions(hold=0)
    with pytest.raises(ValidationError, match="one of n_transitions and n_episodes"):
        ExplorationOptions(n_transitions=10, n_episodes=2)
    with pytest.raises(ValidationError, match="start_box"):
        ExplorationOptions(start_box=[[1.0, -1.0]])
    with pytest.raises(ValidationError, match="base_policy"):
        ExplorationOptions(base_policy=3)
    assert ExplorationOptions().n_transitions == 10_000
    with pytest.raises(ValidationError, match="needs dt"):
        collect(_linear())
    with pytest.raises(ValidationError, match="start_box"):
        collect(lambda x, u, rng: x, dt=0.1, m=1)
    with pytest.raises(ValidationError, match=r"needs dt .* and m"):
        collect(lambda x, u, rng: x, ExplorationOptions(start_box=[[-1, 1]]), dt=0.1)
    with pytest.raises(ValidationError, match="cannot collect from a int"):
        collect(3)
    with pytest.raises(ValidationError, match="must return shape"):
        collect(lambda x, u, rng: x[:, :1], ExplorationOptions(start_box=[[-1, 1], [-1, 1]]), dt=0.1, m=1)
    with pytest.raises(ValidationError, match=r"base_policy must return shape \(\d+, 1\)"):
        collect(_linear(), ExplorationOptions(base_policy=lambda x: x), dt=0.1)
    with pytest.raises(ValidationError, match="m = 2 disagrees"):
        collect(_linear(), dt=0.1, m=2)


def test_a_registered_collector_is_tried_first():
    class Log:
        pass

    def run(source, options, dt, m):
        return TransitionData(torch.zeros(2, 1), torch.zeros(2, 1), torch.ones(2, 1), 0.5)

    register_collector("test_log", lambda s: isinstance(s, Log), run)
    try:
        assert collect(Log()).dt == 0.5
        with pytest.raises(ValidationError, match="new non-empty string"):
            register_collector("system", lambda s: True, run)
    finally:
        COLLECTORS.pop("test_log")
    assert list(COLLECTORS) == ["system", "env", "simulator"]


# ---------------------------------------------------------------------------------------------------- gymnasium
def test_an_sde_env_logs_the_same_format_as_its_system():
    pytest.importorskip("gymnasium")
    from sdeoc_torch.envs import make_env

    system = _linear(0.0)
    env = make_env(system, dt=0.02, horizon=0.4, action_bound=0.5)
    d = collect(env, ExplorationOptions(amplitude=2.0, hold=2, episode_length=50, n_transitions=100))
    assert isinstance(d, TransitionData) and (d.n, d.m, d.dt) == (2, 1, 0.02)  # dt read from the environment
    assert d.N == 100 and d.episode.unique().numel() == 5  # 20 steps per episode: the env truncates at 0.4 / 0.02
    assert float(d.u.abs().max()) <= 0.5  # clipped into the action space, as the environment applies it
    expect = d.x.numpy() + (d.x.numpy() @ np.array(A).T + d.u.numpy() @ np.array(B).T) * 0.02
    np.testing.assert_allclose(d.y.numpy(), expect, atol=1e-14)
    start = collect(env, ExplorationOptions(episode_length=3, n_episodes=4, start_box=[[0.2, 0.3], [0.2, 0.3]]))
    firsts = start.x.reshape(4, 3, 2)[:, 0].numpy()
    assert ((firsts >= 0.2) & (firsts <= 0.3)).all()  # the start box reaches reset(options={"x0": ...})


def test_a_gymnasium_env_logs_into_the_format(tmp_path):
    gymnasium = pytest.importorskip("gymnasium")
    from sdeoc_torch.transitions import save_transitions

    env = gymnasium.make("Pendulum-v1")
    opts = ExplorationOptions(amplitude=5.0, hold=3, episode_length=30, n_episodes=2, seed=1)
    d = collect(env, opts)
    assert (d.N, d.n, d.m, d.dt) == (60, 3, 1, env.unwrapped.dt)
    assert float(d.u.abs().max()) <= 2.0  # Pendulum's action box is [-2, 2]
    np.testing.assert_allclose((d.x[:, :2] ** 2).sum(1).numpy(), 1.0, atol=1e-6)  # (cos, sin, theta dot)
    assert torch.equal(collect(env, opts).y, d.y)
    save_transitions(tmp_path / "p.npz", d)
    assert load_transitions(tmp_path / "p.npz").N == 60


# --------------------------------------------------------------------------------------------------- the script
def test_make_logged_data_writes_a_loadable_log(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("make_logged_data", REPO / "benchmarks" / "make_logged_data.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "log.npz"
    summary = mod.main(["--system", "duffing_pf", "--n-transitions", "500", "--episode-length", "50",
                        "--amplitude", "3", "--hold", "4", "--base-policy", "lqr", "--dt", "0.01", "--seed", "2",
                        "--out", str(out), "--summary", str(tmp_path / "s.json")])
    d = load_transitions(out, m=1, box=get_system("duffing_pf").box)
    assert d.N == 500 and float(d.u.abs().max()) <= 3.0 and d.dt == 0.01
    assert json.loads((tmp_path / "s.json").read_text())["n_transitions"] == 500 == summary["n_transitions"]
    path = mod.main(["--class-path", "sdeoc_torch.systems:DuffingPF", "--n-transitions", "20",
                     "--out", str(tmp_path / "c.npz")])
    assert path["system"] == "duffing_pf" and load_transitions(tmp_path / "c.npz").N == 20


def test_options_compare_as_values():
    a = ExplorationOptions(start_box=torch.tensor([[-1.0, 1.0]]), seed=3)
    assert a == ExplorationOptions(start_box=[[-1, 1]], seed=3) and a.start_box == ((-1.0, 1.0),)
    assert a != ExplorationOptions(start_box=[[-1, 2]], seed=3)
    assert hash(a) == hash(ExplorationOptions(start_box=((-1.0, 1.0),), seed=3))
