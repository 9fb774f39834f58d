"""Rotor systems: the definition re-transcribed pair by pair, the exact optimum against the HJB equation (autograd),
the cost's sign, the refused parameters, and the library's system contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from benchmarks import dimension_systems
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.systems import Rotor4D, Rotor6D, RotorSystem, get_system
from sdeoc_torch.testing import SystemContract

F64 = torch.float64


def _states(system, num: int, seed: int) -> torch.Tensor:
    return system.sample_box(num, generator=torch.Generator().manual_seed(seed))


def _numpy_model(x: np.ndarray, sigma: float, r: float):
    """A loop-per-pair transcription of the definition (one state ``x`` (n,)): f, g, noise, q."""
    n = x.shape[0]
    k = n // 2
    f, g, nz, q = np.zeros(n), np.zeros((n, k)), np.zeros((n, k)), 0.0
    for p in range(k):
        a, b = x[2 * p], x[2 * p + 1]
        a_next = x[2 * ((p + 1) % k)]
        f[2 * p] = -0.5 * a + (1 + a_next**2) * b
        f[2 * p + 1] = -(1 + a_next**2) * a + 0.2 * b
        g[2 * p + 1, p] = 1 + a**2
        nz[2 * p + 1, p] = a
        q += 0.25 / r * (1 + a**2) ** 2 * b**2 + (0.5 - sigma**2 / 2) * a**2 - 0.2 * b**2
    return f, g, nz, q


@pytest.mark.parametrize("name, k", [("rotor4d", 2), ("rotor6d", 3)])
def test_definition_matches_a_per_pair_transcription(name, k):
    s = get_system(name)
    assert (s.n, s.m, s.p, s.sigma, s.r, s.discount, s.name) == (2 * k, k, k, 0.5, 1.0, 0.0, name)
    assert s.box.tolist() == [[-1.5, 1.5]] * (2 * k)
    x = _states(s, 40, seed=0)
    for xi, fi, gi, ni, qi in zip(x.numpy(), s.f(x), s.g(x), s.noise(x), s.q(x), strict=True):
        f, g, nz, q = _numpy_model(xi, 0.5, 1.0)
        np.testing.assert_allclose(fi.numpy(), f, rtol=1e-14, atol=1e-15)
        np.testing.assert_array_equal(gi.numpy(), g)
        np.testing.assert_array_equal(ni.numpy(), nz)
        np.testing.assert_allclose(float(qi), q, rtol=1e-13)
    assert s.noise_vanishes_at_origin() and s.analytic_exact and s.q_matrix is None


@pytest.mark.parametrize("k, sigma, r", [(2, 0.5, 1.0), (3, 0.5, 1.0), (1, 0.0, 0.4), (4, 0.9, 1.2)])
def test_exact_optimum_solves_the_hjb(k, sigma, r):
    # q + grad V . f - (1/4r) |g' grad V|^2 + 0.5 tr(D D' hess V) = 0 with V = 0.5 |x|^2, derivatives by autograd
    s = RotorSystem(k, sigma=sigma, r=r)
    x = _states(s, 200, seed=1).requires_grad_(True)
    V = 0.5 * (x * x).sum(1)
    (grad,) = torch.autograd.grad(V.sum(), x, create_graph=True)
    hess = torch.stack([torch.autograd.grad(grad[:, i].sum(), x, retain_graph=True)[0] for i in range(s.n)], 1)
    x, grad, hess = x.detach(), grad.detach(), hess.detach()
    gtv = torch.einsum("bnm,bn->bm", s.g(x), grad)
    D = s.diffusion(x)
    residual = (s.q(x) + (grad * s.f(x)).sum(1) - (gtv * gtv).sum(1) / (4 * r)
                + 0.5 * torch.einsum("bij,bik,bjk->b", hess, D, D))
    assert float(residual.abs().max()) <= 1e-10
    torch.testing.assert_close(s.analytic_policy(x), -gtv / (2 * r), rtol=0, atol=1e-14)
    torch.testing.assert_close(s.analytic_value(x), 0.5 * (x * x).sum(1), rtol=0, atol=0)


@pytest.mark.parametrize("k, sigma, r", [(2, 0.5, 1.0), (3, 0.99, 1.24)])
def test_cost_is_positive_definite(k, sigma, r):
    s = RotorSystem(k, sigma=sigma, r=r)
    x = _states(s, 5000, seed=2) * 3.0  # past the box too: the bound holds on all of R^n
    c = min(0.5 * (1 - sigma**2), 0.25 / r - 0.2)
    assert bool((s.q(x) >= c * (x * x).sum(1) * (1 - 1e-12)).all())
    assert float(s.q(torch.zeros(1, s.n, dtype=F64))[0]) == 0.0


def test_refuses_parameters_that_break_the_exact_optimum():
    with pytest.raises(ValidationError, match="sigma must be in"):
        Rotor4D(sigma=1.0)
    with pytest.raises(ValidationError, match="r must be in"):
        Rotor6D(r=1.25)
    with pytest.raises(ValidationError, match="k must be"):
        RotorSystem(0)
    with pytest.raises(ValidationError, match="overrides for 'rotor4d'"):
        get_system("rotor4d", k=3)


def test_exact_law_pays_the_exact_value_by_monte_carlo():
    # Ito: E V*(x_T) + E int_0^T (q + r |u*|^2) dt = E V*(x_0) under u*, checked on the true SDE (Euler-Maruyama)
    s = Rotor4D()
    g = torch.Generator().manual_seed(3)
    x = _states(s, 4000, seed=4)
    v0 = s.analytic_value(x)
    dt, cost = 2e-3, torch.zeros(x.shape[0], dtype=F64)
    for _ in range(1500):
        u = s.analytic_policy(x)
        cost += s.running_cost(x, u) * dt
        dw = torch.randn(x.shape[0], s.p, generator=g, dtype=F64) * dt**0.5
        x = x + s.drift(x, u) * dt + torch.einsum("bnp,bp->bn", s.diffusion(x), dw)
    gap = cost + s.analytic_value(x) - v0
    stderr = float(gap.std()) / gap.shape[0] ** 0.5
    assert abs(float(gap.mean())) <= 4 * stderr + 0.01 * float(v0.mean())
    assert float(s.analytic_value(x).mean()) < 0.2 * float(v0.mean())  # and the law stabilises


class TestRotor4DContract(SystemContract):
    def make_system(self) -> Rotor4D:
        return Rotor4D()


class TestRotor6DContract(SystemContract):
    def make_system(self) -> Rotor6D:
        return Rotor6D()


@pytest.mark.parametrize("name", ["Coupled4D", "LogCoupled4D"])
def test_the_other_exact_4d_systems_of_the_benchmarks_solve_their_hjb(name):
    """benchmarks/dimension_systems.py: the converse-HJB constructions (quartic and non-polynomial values) solve their
    HJB to rounding on random states of D, with a positive definite cost."""
    system = getattr(dimension_systems, name)()
    assert dimension_systems.hjb_residual(system, num=2000, seed=3) < 1e-10
    x = system.sample_box(20000, generator=torch.Generator().manual_seed(4))
    assert float((system.q(x) / (x * x).sum(1)).min()) > 0.04  # q >= 0.05 |x|^2 by the construction
