"""Data: EM one-step law against exact transitions, chunking/sharding reproducibility, common noise, simulate."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import scipy.stats
import torch
from torch import nn

from sdeoc_torch.data import OneStepChunk, OneStepSampler, grid_counts, simulate
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.systems import DuffingPF, LinearSDE, OrnsteinUhlenbeck, ScalarCubic, get_system, solve_stochastic_care

F64 = torch.float64


def _t(v) -> torch.Tensor:
    return torch.tensor(v, dtype=F64)


def _full(sampler: OneStepSampler, **kw) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Assemble (x (N', n), y (N', R, n), u (N', R, m)) from the chunks by their absolute slices."""
    s0, s1 = kw.get("state_range") or (0, sampler.n_states)
    n, m, R = sampler.system.n, sampler.system.m, sampler.n_realizations
    x = torch.full((s1 - s0, n), float("nan"), dtype=F64)
    y = torch.full((s1 - s0, R, n), float("nan"), dtype=F64)
    u = torch.full((s1 - s0, R, m), float("nan"), dtype=F64)
    for c in sampler.chunks(**kw):
        (a, b), (r0, r1) = c.state_slice, c.realization_slice
        x[a - s0:b - s0] = c.x
        y[a - s0:b - s0, r0:r1] = c.y
        u[a - s0:b - s0, r0:r1] = c.u
    assert torch.isfinite(y).all() and torch.isfinite(x).all()
    return x, y, u


def _z(mean_hat: float, mean: float, var: float, n: int) -> float:
    return abs(mean_hat - mean) / math.sqrt(var / n)


# ---------------------------------------------------------------------------------------------------------------
# the one-step law
# ---------------------------------------------------------------------------------------------------------------


def test_em_one_step_vs_em_formula_and_exact_ou():
    # a coarse step so that EM and the exact OU transition differ by many standard errors
    theta, s, dt = 1.0, 1.0, 0.2
    o = OrnsteinUhlenbeck(theta=theta, sigma=s)
    x0 = torch.linspace(-2.0, 2.0, 41, dtype=F64).reshape(-1, 1)
    S = OneStepSampler(o, dt, None, 5000, states=x0, seed=3)
    x, y, _ = _full(S)
    res = (y[:, :, 0] - x)  # y - x
    n_tot = res.numel()
    # EM: y = (1 - theta dt) x + s sqrt(dt) xi
    e_em = (y[:, :, 0] - (1 - theta * dt) * x).reshape(-1)
    assert _z(float(e_em.mean()), 0.0, s * s * dt, n_tot) < 4.0
    v_hat = float(e_em.var())
    se_v = s * s * dt * math.sqrt(2.0 / (n_tot - 1))
    assert abs(v_hat - s * s * dt) < 4 * se_v
    # exact OU: mean e^{-theta dt} x, var s^2 (1 - e^{-2 theta dt}) / (2 theta) = 0.1648 vs EM 0.2
    mean_ex, var_ex = o.transition_moments(x, dt)
    e_ex = (y[:, :, 0] - mean_ex).reshape(-1)
    assert abs(float(e_ex.var()) - float(var_ex)) > 20 * se_v  # EM is not the exact law at this dt ...
    # ... and the gap is the predicted one
    assert abs((float(e_ex.var()) - float(var_ex)) - (s * s * dt - float(var_ex))) < 4 * se_v
    assert float(res.abs().max()) < 10.0


def test_em_one_step_fine_dt_matches_exact_ou_with_input():
    theta, s, dt = 2.0, 0.5, 0.01
    o = OrnsteinUhlenbeck(theta=theta, sigma=s)
    S = OneStepSampler(o, dt, 200, 1000, seed=11, box=(-1.0, 1.0))
    x, y, u = _full(S, inputs=("step", 0, 3.0))
    assert torch.all(u == 3.0)
    mean_ex, var_ex = o.transition_moments(x, dt, u=torch.full_like(x, 3.0))
    e = (y[:, :, 0] - mean_ex).reshape(-1)
    n_tot = e.numel()
    bias_mean = float((mean_ex - (x + (-theta * x + 3.0) * dt)).abs().max())  # |exact - EM| <= O(dt^2)
    assert abs(float(e.mean())) < 4 * math.sqrt(float(var_ex) / n_tot) + bias_mean
    se_v = float(var_ex) * math.sqrt(2.0 / (n_tot - 1))
    assert abs(float(e.var()) - float(var_ex)) < 4 * se_v + abs(s * s * dt - float(var_ex))


def test_scalar_pf_one_step_is_gaussian_with_state_dependent_variance():
    sysm = get_system("scalar_pf")
    dt = 0.01
    S = OneStepSampler(sysm, dt, 100, 400, seed=5)
    x, y, _ = _full(S)
    # standardise with the model written out independently: N(x + 0.01 x^3 dt, (0.5 x)^2 dt)
    z = (y[:, :, 0] - x - 0.01 * x**3 * dt) / (0.5 * x.abs() * math.sqrt(dt))
    z = z.reshape(-1).numpy()
    assert scipy.stats.kstest(z, "norm").pvalue > 1e-3
    assert abs(z.mean()) < 4 / math.sqrt(z.size) and abs(z.var() - 1) < 4 * math.sqrt(2 / z.size)


def test_vdp3_noise_enters_x3_only_and_scales_with_x1():
    sysm = get_system("vdp3_pf")
    dt = 0.01
    S = OneStepSampler(sysm, dt, 150, 300, seed=2)
    x, y, _ = _full(S)
    x1, x2, x3 = x[:, 0:1], x[:, 1:2], x[:, 2:3]
    assert torch.allclose(y[:, :, 0], x1 + x2 * dt, atol=1e-15)
    assert torch.allclose(y[:, :, 1], x2 + (-x1 + x2 - x3 - x1 * x1 * x2) * dt, atol=1e-15)
    z = ((y[:, :, 2] - x3 - (x3 - x3 * x3) * dt) / (0.5 * x1.abs() * math.sqrt(dt))).reshape(-1).numpy()
    assert scipy.stats.kstest(z, "norm").pvalue > 1e-3


def test_initial_states_uniform_in_box_and_custom_box():
    S = OneStepSampler(get_system("duffing_pf"), 0.01, 4000, 1, seed=0)
    x = S.initial_states()
    assert x.shape == (4000, 2) and x.dtype == F64
    for d in range(2):
        assert scipy.stats.kstest(x[:, d].numpy(), "uniform", args=(-2.0, 4.0)).pvalue > 1e-3
    S2 = OneStepSampler(get_system("duffing_pf"), 0.01, 500, 1, seed=0, box=[[-3, 3], [0, 1]])
    x2 = S2.initial_states()
    assert float(x2[:, 0].min()) >= -3 and float(x2[:, 0].max()) <= 3 and float(x2[:, 1].min()) >= 0
    assert float(x2[:, 0].abs().max()) > 2.5  # really uses the wider box


def test_random_inputs_uniform_in_bound():
    sysm = DuffingPF()
    S = OneStepSampler(sysm, 0.01, 64, 500, seed=4)
    _x, y, u = _full(S, inputs=("random", 2.5))
    uu = u.reshape(-1).numpy()
    assert uu.min() >= -2.5 and uu.max() <= 2.5
    assert scipy.stats.kstest(uu, "uniform", args=(-2.5, 5.0)).pvalue > 1e-3
    # common noise: the random-input data minus the zero-input data is exactly g(x) u dt
    _, y0, _ = _full(S, inputs="zero")
    assert torch.allclose(y - y0, torch.cat([torch.zeros_like(u), u], dim=-1) * 0.01, atol=1e-14)


# ---------------------------------------------------------------------------------------------------------------
# chunking, sharding, common noise
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("inputs", ["zero", ("step", 0), "random"])
def test_chunk_size_does_not_change_the_data(inputs):
    sysm = DuffingPF()
    # 130 states span three state blocks (64), 300 realisations two realisation blocks (256)
    ref = _full(OneStepSampler(sysm, 0.01, 130, 300, seed=9), inputs=inputs)
    for mce in (2**22, 5000, 500):  # 500 splits R (R n = 600) off the block boundary
        S = OneStepSampler(sysm, 0.01, 130, 300, seed=9, max_chunk_elements=mce)
        assert all(c.y.numel() <= mce for c in S.chunks(inputs=inputs))
        got = _full(S, inputs=inputs)
        for a, b in zip(ref, got, strict=True):
            assert torch.equal(a, b)
    # chunks of a few realisations of one state, across a state-block boundary (64)
    for mce in (61, 13):
        S = OneStepSampler(sysm, 0.01, 130, 300, seed=9, max_chunk_elements=mce)
        assert all(c.y.numel() <= mce for c in S.chunks(inputs=inputs, state_range=(62, 66)))
        tiny = _full(S, inputs=inputs, state_range=(62, 66))
        for a, b in zip(tiny, ref, strict=True):
            assert torch.equal(a, b[62:66])
    other = _full(OneStepSampler(sysm, 0.01, 130, 300, seed=10), inputs=inputs)
    assert not torch.equal(ref[1], other[1]) and not torch.equal(ref[0], other[0])


def test_state_range_slices_and_random_access():
    sysm = get_system("vdp3_pf")
    S = OneStepSampler(sysm, 0.01, 500, 40, seed=1, max_chunk_elements=3000)
    x, y, u = _full(S, inputs="random")
    for a, b in [(37, 211), (0, 1), (499, 500), (64, 128)]:
        xs, ys, us = _full(S, inputs="random", state_range=(a, b))
        assert torch.equal(xs, x[a:b]) and torch.equal(ys, y[a:b]) and torch.equal(us, u[a:b])
    # shards partition the states; chunk(i) is the i-th chunk regardless of order
    parts = [OneStepSampler.shard_range(500, r, 3) for r in range(3)]
    assert parts[0][0] == 0 and parts[-1][1] == 500
    assert all(p[1] == q[0] for p, q in itertools.pairwise(parts))
    it = list(S.chunks())
    for i in reversed(range(len(S))):
        c = S.chunk(i)
        assert torch.equal(c.y, it[i].y) and c.state_slice == it[i].state_slice
    assert len(S) == S.n_chunks() == len(it)
    assert sum(c.x.shape[0] for c in it if c.new_states) == 500


def test_realisation_split_marks_new_states():
    S = OneStepSampler(DuffingPF(), 0.01, 10, 600, seed=0, max_chunk_elements=520)  # 256 realisations per chunk
    cs = list(S.chunks())
    assert S.realizations_per_chunk == 256 and len(cs) == len(S) == 10 * 3
    assert [c.realization_slice for c in cs[:3]] == [(0, 256), (256, 512), (512, 600)]
    assert [c.new_states for c in cs[:3]] == [True, False, False]
    assert torch.equal(cs[0].x, cs[1].x)


def test_common_noise_on_and_off():
    sysm = DuffingPF()
    dt = 0.01
    S = OneStepSampler(sysm, dt, 128, 200, seed=6)
    x, y0, _ = _full(S, inputs="zero", common_noise=True)
    _, y1, _ = _full(S, inputs=("step", 0), common_noise=True)
    # same dW: the step response differs by exactly g e_1 dt = (0, dt)
    assert torch.allclose(y1 - y0, _t([0.0, dt]).expand_as(y1), atol=1e-14, rtol=0)
    x_f, y1f, _ = _full(S, inputs=("step", 0), common_noise=False)
    _, y0f, _ = _full(S, inputs="zero", common_noise=False)
    assert torch.equal(x_f, x)  # the initial states are the experimenter's choice: shared
    # fresh noise: the standardised x2 noise of the two modes is independent (sample correlation ~ N(0, 1/n))
    f2 = sysm.f(x)[:, 1:2]
    scale = 0.5 * x[:, 0:1].abs() * math.sqrt(dt)

    def z(y_, u_):
        return ((y_[:, :, 1] - x[:, 1:2] - (f2 + u_) * dt) / scale).reshape(-1)

    z0c, z0f, z1f = z(y0, 0.0), z(y0f, 0.0), z(y1f, 1.0)
    assert torch.allclose(z(y1, 1.0), z0c, atol=1e-9)
    nz = z0c.numel()
    for a, b in [(z0f, z1f), (z0c, z0f), (z0c, z1f)]:
        assert abs(float(torch.corrcoef(torch.stack([a, b]))[0, 1])) < 4 / math.sqrt(nz)
    assert abs(float(z0f.var()) - 1) < 4 * math.sqrt(2 / nz)
    # a named stream for policies
    pol = _t([[0.0]]).expand(128, 1)
    _, ya, _ = _full(S, inputs=lambda z: pol, common_noise=False, noise_stream="a")
    _, yb, _ = _full(S, inputs=lambda z: pol, common_noise=False, noise_stream="b")
    assert not torch.equal(ya, yb)


def test_policy_inputs_module_and_callable():
    sysm = DuffingPF()
    S = OneStepSampler(sysm, 0.01, 100, 20, seed=0)
    lin = nn.Linear(2, 1, bias=False).to(torch.float32)
    with torch.no_grad():
        lin.weight.copy_(torch.tensor([[-1.0, -2.0]]))
    x, y, u = _full(S, inputs=lin)
    assert torch.allclose(u[:, 0, 0], -(x[:, 0] + 2 * x[:, 1]), atol=1e-6)
    assert torch.equal(u[:, 0], u[:, -1]) and y.dtype == F64
    _, y0, _ = _full(S)
    assert torch.allclose(y - y0, torch.cat([torch.zeros_like(u), u], -1) * 0.01, atol=1e-14)


def test_sampler_errors():
    s = DuffingPF()
    with pytest.raises(ValidationError, match="states contains NaN or inf in 1 of 2 rows"):
        OneStepSampler(s, 0.01, None, 5, states=_t([[0.0, 0.0], [float("nan"), 1.0]]))
    with pytest.raises(ValidationError, match="states must have n = 2 columns"):
        OneStepSampler(s, 0.01, None, 5, states=torch.zeros(4, 3, dtype=F64))
    with pytest.raises(ValidationError, match="n_states = 3 does not match states with 4 rows"):
        OneStepSampler(s, 0.01, 3, 5, states=torch.zeros(4, 2, dtype=F64))
    with pytest.raises(ValidationError, match="n_states must be given"):
        OneStepSampler(s, 0.01, None, 5)
    with pytest.raises(ValidationError, match="n_states must be >= 1"):
        OneStepSampler(s, 0.01, 0, 5)
    with pytest.raises(ValidationError, match="n_realizations must be >= 1"):
        OneStepSampler(s, 0.01, 4, 0)
    with pytest.raises(ValidationError, match="n_realizations must be an integer"):
        OneStepSampler(s, 0.01, 4, 2.5)
    with pytest.raises(ValidationError, match="dt must be finite and > 0"):
        OneStepSampler(s, 0.0, 4, 5)
    with pytest.raises(ValidationError, match="dtype must be a floating"):
        OneStepSampler(s, 0.01, 4, 5, dtype=torch.int64)
    with pytest.raises(ValidationError, match="seed must be an integer"):
        OneStepSampler(s, 0.01, 4, 5, seed=1.5)
    with pytest.raises(ValidationError, match="system must be a ControlAffineSDE"):
        OneStepSampler("duffing_pf", 0.01, 4, 5)
    with pytest.raises(ValidationError, match="box must have low < high"):
        OneStepSampler(s, 0.01, 4, 5, box=[[1, -1], [0, 1]])
    with pytest.raises(ValidationError, match="max_chunk_elements must be >= 1"):
        OneStepSampler(s, 0.01, 4, 5, max_chunk_elements=0)
    S = OneStepSampler(s, 0.01, 40, 5)
    bad_inputs = [
        ("one", "inputs must be 'zero'"),
        ("step", "needs the input index"),
        (("step", 1), r"j must be an integer in \[0, 1\)"),
        (("step", 0, float("nan")), "amplitude must be finite"),
        (("random", -1.0), "bound must be finite and > 0"),
        (("random", [1.0, 2.0]), "bound must be finite and > 0, one number or 1"),
        (5, "inputs must be"),
        (("walk", 0), "inputs must be"),
    ]
    for spec, msg in bad_inputs:
        with pytest.raises(ValidationError, match=msg):
            next(S.chunks(inputs=spec))
    with pytest.raises(ValidationError, match="state_range must satisfy"):
        next(S.chunks(state_range=(10, 5)))
    with pytest.raises(ValidationError, match="state_range must satisfy"):
        next(S.chunks(state_range=(0, 41)))
    with pytest.raises(ValidationError, match="state_range must be"):
        next(S.chunks(state_range=5))
    with pytest.raises(ValidationError, match=r"index must be an integer in \[0, 1\)"):
        S.chunk(1)
    with pytest.raises(ValidationError, match="common_noise must be a bool"):
        S.chunk(0, common_noise="yes")
    with pytest.raises(ValidationError, match=r"must return shape \(40, 1\)"):
        S.chunk(0, inputs=lambda z: torch.zeros(40, 2, dtype=F64))
    with pytest.raises(ValidationError, match="returned NaN"):
        S.chunk(0, inputs=lambda z: torch.full((40, 1), float("nan"), dtype=F64))
    with pytest.raises(ValidationError, match="rank must be < world_size"):
        OneStepSampler.shard_range(10, 3, 3)
    assert isinstance(S.chunk(0), OneStepChunk)


# ---------------------------------------------------------------------------------------------------------------
# simulate
# ---------------------------------------------------------------------------------------------------------------


def test_simulate_ou_cost_vs_closed_form():
    # dx = -x dt + s dW, u = 0: E int_0^T x^2 dt = x0^2 (1 - e^{-2T})/2 + (s^2/2)(T - (1 - e^{-2T})/2)
    s, x0, T, dt, P = 1.0, 1.0, 2.0, 0.01, 8000
    o = OrnsteinUhlenbeck(theta=1.0, sigma=s)
    res = simulate(o, None, torch.full((P, 1), x0, dtype=F64), T=T, dt=dt, seed=0)
    assert not res.diverged.any() and res.n_steps == 200
    mean, se = float(res.cost.mean()), float(res.cost.std()) / math.sqrt(P)
    e = 1 - math.exp(-2 * T)
    cont = x0**2 * e / 2 + s * s / 2 * (T - e / 2)
    # the EM recursion's exact expectation: m_{k+1} = (1 - dt)^2 m_k + s^2 dt, cost = dt sum_{k<K} m_k
    m, disc = x0**2, 0.0
    for _ in range(res.n_steps):
        disc += m * dt
        m = (1 - dt) ** 2 * m + s * s * dt
    assert abs(mean - disc) < 4 * se
    assert abs(disc - cont) < 0.02 * cont  # EM bias is O(dt)


def test_simulate_stochastic_lqr_cost_matches_riccati_value():
    # unstable A, multiplicative noise; the Riccati law's expected cost from x0 is x0'Px0
    sysm = LinearSDE(A=[[0.0, 1.0], [-1.0, 0.5]], B=[[0.0], [1.0]], sigma=0.4, r=1.0)
    x0 = _t([[1.0, -0.5]])
    P = 4000
    res = simulate(sysm, sysm.analytic_policy, x0.expand(P, 2), T=6.0, dt=0.01, seed=1)
    V = float(sysm.analytic_value(x0))
    mean, se = float(res.cost.mean()), float(res.cost.std()) / math.sqrt(P)
    assert abs(mean - V) < 4 * se + 0.01 * V, (mean, se, V)
    assert float(res.x_final.abs().mean()) < 0.01
    # and the noise-blind gain costs more (same noise: paired comparison)
    Kd, _ = solve_stochastic_care(sysm.A, sysm.B, sysm.q_matrix, 1.0)
    res_d = simulate(sysm, lambda z: -z @ Kd.T, x0.expand(P, 2), T=6.0, dt=0.01, seed=1)
    diff = res_d.cost - res.cost
    assert float(diff.mean()) > 4 * float(diff.std()) / math.sqrt(P)


def test_simulate_matches_hand_written_em_with_explicit_noise():
    sysm = DuffingPF()
    P, dt, steps = 5, 0.01, 50
    x0 = _t([[1.0, 0.0], [-1.5, 0.5], [0.2, -0.2], [1.9, 1.9], [0.0, 0.0]])
    Z = torch.randn(steps, P, 1, generator=torch.Generator().manual_seed(3), dtype=F64)
    res = simulate(sysm, lambda z: -z[:, 1:2] - z[:, 0:1], x0, T=steps * dt, dt=dt, noise=Z, record_every=10)
    x, cost = x0.numpy().copy(), np.zeros(P)
    for k in range(steps):
        u = -x[:, 1] - x[:, 0]
        cost += ((x**2).sum(1) + u**2) * dt
        dw = math.sqrt(dt) * Z[k, :, 0].numpy()
        x = np.stack([x[:, 0] + x[:, 1] * dt,
                      x[:, 1] + (x[:, 0] - x[:, 0] ** 3 - 0.5 * x[:, 1] + u) * dt + 0.5 * x[:, 0] * dw], 1)
    np.testing.assert_allclose(res.x_final.numpy(), x, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(res.cost.numpy(), cost, rtol=1e-12)
    assert res.paths.shape == (6, P, 2) and torch.equal(res.paths[0], x0) and torch.equal(res.paths[-1], res.x_final)
    assert torch.allclose(res.times, _t([0.0, 0.1, 0.2, 0.3, 0.4, 0.5]))


def test_simulate_common_random_numbers_and_seeds():
    sysm = get_system("scalar_pf")
    x0 = torch.linspace(-3, 3, 50, dtype=F64).reshape(-1, 1)
    a = simulate(sysm, sysm.analytic_policy, x0, T=0.5, dt=0.01, seed=7)
    b = simulate(sysm, sysm.analytic_policy, x0, T=0.5, dt=0.01, seed=7)
    c = simulate(sysm, sysm.analytic_policy, x0, T=0.5, dt=0.01, seed=8)
    g = simulate(sysm, sysm.analytic_policy, x0, T=0.5, dt=0.01, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a.cost, b.cost) and torch.equal(a.cost, g.cost) and not torch.equal(a.cost, c.cost)
    # the draws do not depend on the controller: recover dW from two closed loops on the same seed
    o = OrnsteinUhlenbeck(theta=1.0, sigma=0.5)
    dt = 0.01
    ra = simulate(o, lambda z: -z, x0, T=0.5, dt=dt, seed=7, record_every=1)
    rb = simulate(o, lambda z: -3 * z, x0, T=0.5, dt=dt, seed=7, record_every=1)
    za = (ra.paths[1:] - (1 - 2 * dt) * ra.paths[:-1]) / (0.5 * math.sqrt(dt))
    zb = (rb.paths[1:] - (1 - 4 * dt) * rb.paths[:-1]) / (0.5 * math.sqrt(dt))
    assert torch.allclose(za, zb, atol=1e-9) and float(za.std()) > 0.5
    assert not torch.allclose(ra.paths, rb.paths)


def test_simulate_divergence_is_frozen_and_flagged():
    # x' = x^3 blows up at t = 1/(2 x0^2): x0 = 2 -> 0.125, 5 -> 0.02; x0 = 0.1 lives until 50
    sysm = ScalarCubic(a=1.0, sigma=0.0, box=(-1.0, 1.0))
    x0 = _t([[0.1], [2.0], [5.0], [-3.0]])
    res = simulate(sysm, None, x0, T=1.0, dt=0.001, record_every=100)
    assert res.diverged.tolist() == [False, True, True, True]
    assert torch.isfinite(res.cost).all() and torch.isfinite(res.x_final).all() and torch.isfinite(res.paths).all()
    assert float(res.x_final[1:].abs().max()) <= 100.0  # frozen at the last in-bound state
    assert 100 <= int(res.diverged_step[1]) <= 130 and int(res.diverged_step[2]) <= 25
    assert int(res.diverged_step[0]) == -1
    x_exact = 0.1 / math.sqrt(1 - 2 * 0.01 * 1.0)
    assert float(res.x_final[0]) == pytest.approx(x_exact, rel=1e-3)

    # a controller that returns NaN on some rows flags just those rows
    def nan_ctrl(z):
        u = -z.clone()
        u[z[:, 0] > 1.0] = float("nan")
        return u

    sysl = LinearSDE(A=0.0, B=1.0, sigma=0.1, box=(-2.0, 2.0))
    res = simulate(sysl, nan_ctrl, _t([[0.5], [1.5]]), T=0.2, dt=0.01, seed=0)
    assert res.diverged.tolist() == [False, True] and torch.isfinite(res.cost).all()
    assert int(res.diverged_step[1]) == 0 and float(res.cost[1]) == 0.0


def test_simulate_module_controller_and_record_controls():
    sysm = get_system("duffing_pf")
    lin = nn.Linear(2, 1).to(torch.float32)
    x0 = torch.zeros(7, 2, dtype=F64) + 0.3
    res = simulate(sysm, lin, x0, T=0.1, dt=0.01, seed=0, record_every=5, record_controls=True)
    assert res.controls.shape == (3, 7, 1) and res.controls.dtype == F64 and not res.controls.requires_grad
    with torch.no_grad():
        assert torch.allclose(res.controls[0], lin(x0.float()).double())


def test_simulate_errors():
    s = get_system("duffing_pf")
    x0 = torch.zeros(3, 2, dtype=F64)
    with pytest.raises(ValidationError, match="x0 contains NaN"):
        simulate(s, None, _t([[float("nan"), 0.0]]), T=1.0, dt=0.1)
    with pytest.raises(ValidationError, match="x0 must have n = 2 columns"):
        simulate(s, None, torch.zeros(3, 1, dtype=F64), T=1.0, dt=0.1)
    with pytest.raises(ValidationError, match="T must be finite and > 0"):
        simulate(s, None, x0, T=0.0, dt=0.1)
    with pytest.raises(ValidationError, match="dt must be finite and > 0"):
        simulate(s, None, x0, T=1.0, dt=-0.1)
    with pytest.raises(ValidationError, match="at least one step"):
        simulate(s, None, x0, T=0.01, dt=0.1)
    with pytest.raises(ValidationError, match="controller must be callable"):
        simulate(s, 3, x0, T=1.0, dt=0.1)
    with pytest.raises(ValidationError, match=r"controller must return shape \(3, 1\)"):
        simulate(s, lambda z: z, x0, T=1.0, dt=0.1)
    with pytest.raises(ValidationError, match=r"noise must have shape \(n_steps, P, p\) = \(10, 3, 1\)"):
        simulate(s, None, x0, T=1.0, dt=0.1, noise=torch.zeros(9, 3, 1, dtype=F64))
    with pytest.raises(ValidationError, match="noise contains NaN"):
        simulate(s, None, x0, T=1.0, dt=0.1, noise=torch.full((10, 3, 1), float("nan"), dtype=F64))
    with pytest.raises(ValidationError, match="divergence_bound must be > 0"):
        simulate(s, None, x0, T=1.0, dt=0.1, divergence_bound=0.0)
    with pytest.raises(ValidationError, match="record_every must be >= 1"):
        simulate(s, None, x0, T=1.0, dt=0.1, record_every=0)
    with pytest.raises(ValidationError, match="seed must be an integer"):
        simulate(s, None, x0, T=1.0, dt=0.1, seed=None)
    with pytest.raises(ValidationError, match=r"generator must be a torch.Generator"):
        simulate(s, None, x0, T=1.0, dt=0.1, generator=3)


# ---------------------------------------------------------------------------------------------------------------
# initial-state designs: x0 = "uniform" | "grid" | "sobol"
# ---------------------------------------------------------------------------------------------------------------


def test_grid_states_are_the_midpoint_grid_of_the_box():
    S = OneStepSampler(get_system("scalar_pf"), 0.01, 50, 2, states="grid")
    expect = -10.0 + 20.0 * (np.arange(50) + 0.5) / 50  # midpoints, spacing 0.4
    np.testing.assert_allclose(S.initial_states()[:, 0].numpy(), expect, rtol=0, atol=1e-12)
    assert S.state_design == "grid"
    # 2-D, anisotropic box; 103 rounds to 10 x 10 = 100 states
    sys2 = DuffingPF(box=[[-2.0, 2.0], [0.0, 1.0]])
    S2 = OneStepSampler(sys2, 0.01, 103, 2, states="grid")
    assert S2.n_states == 100
    x = S2.initial_states().numpy()
    for d, (lo, hi) in enumerate([(-2.0, 2.0), (0.0, 1.0)]):
        u = np.unique(np.round(x[:, d], 12))
        h = (hi - lo) / 10
        np.testing.assert_allclose(u, lo + h * (np.arange(10) + 0.5), atol=1e-12)
    # every grid cell holds exactly one state
    cells = np.floor((x - np.array([-2.0, 0.0])) / np.array([0.4, 0.1])).astype(int)
    assert len({tuple(c) for c in cells}) == 100
    # 125 = 5^3 exactly despite the floating cube root
    assert grid_counts(125, 3) == [5, 5, 5]


def test_sobol_states_are_seeded_in_the_box_and_stratified():
    sysm = get_system("scalar_pf")
    a = OneStepSampler(sysm, 0.01, 64, 2, states="sobol", seed=3).initial_states()
    b = OneStepSampler(sysm, 0.01, 64, 2, states="sobol", seed=3).initial_states()
    c = OneStepSampler(sysm, 0.01, 64, 2, states="sobol", seed=4).initial_states()
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert bool(((a >= -10) & (a <= 10)).all())
    # scrambled Sobol points keep the (0, m, 1)-net property: 2^6 points, one in each of 64 equal intervals
    bins = np.floor((a[:, 0].numpy() + 10) / 20 * 64).astype(int)
    assert sorted(bins.tolist()) == list(range(64))
    # 2-D: chi-square of a 4x4 cell count against uniform is far below the 1e-3 critical value (low discrepancy)
    x = OneStepSampler(DuffingPF(), 0.01, 1024, 2, states="sobol", seed=0).initial_states().numpy()
    assert ((x >= -2) & (x <= 2)).all()
    counts = np.histogram2d(x[:, 0], x[:, 1], bins=4, range=[[-2, 2], [-2, 2]])[0]
    assert ((counts - 64) ** 2 / 64).sum() < scipy.stats.chi2.ppf(1e-3, 15)


@pytest.mark.parametrize("states", ["grid", "sobol", "uniform"])
def test_state_designs_shards_and_chunking_equal_the_full_run(states):
    sysm = get_system("scalar_pf")
    full = OneStepSampler(sysm, 0.01, 300, 40, states=states, seed=7)
    small = OneStepSampler(sysm, 0.01, 300, 40, states=states, seed=7, max_chunk_elements=50)
    xf, yf, _ = _full(full)
    xs, ys, _ = _full(small)
    assert torch.equal(xf, xs) and torch.equal(yf, ys)
    for r in range(3):
        s0, s1 = OneStepSampler.shard_range(300, r, 3)
        xr, yr, _ = _full(small, state_range=(s0, s1))
        assert torch.equal(xr, xf[s0:s1]) and torch.equal(yr, yf[s0:s1])
    # the states are the same for every input mode and noise setting
    c = next(iter(full.chunks(inputs=("step", 0), common_noise=False)))
    assert torch.equal(c.x, xf[: c.x.shape[0]])
    assert c.n_realizations == 40


def test_state_design_errors():
    sysm = get_system("scalar_pf")
    with pytest.raises(ValidationError, match="states"):
        OneStepSampler(sysm, 0.01, 10, 2, states="halton")
    with pytest.raises(ValidationError, match="n_states"):
        OneStepSampler(sysm, 0.01, None, 2, states="grid")
    with pytest.raises(ValidationError, match="n_states"):
        OneStepSampler(sysm, 0.01, 0, 2, states="sobol")
    assert OneStepSampler(sysm, 0.01, 10, 2, states="uniform").x0 is None
