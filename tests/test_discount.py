"""A discounted cost E int e^{-gamma t} (q + r|u|^2) dt, read from the system by every method, the grid reference
and the judge. Truth: the discounted Riccati closed form of a linear SDE with additive noise (noise that does not
vanish at the origin: the undiscounted cost is infinite),

    V*(x) = p x^2 + sigma^2 p / gamma,   2 (a - gamma/2) p + q - b^2 p^2 / r = 0,   u* = -(b p / r) x.
"""

from __future__ import annotations

import math

import pytest
import torch

import sdeoc_torch as sc
from sdeoc_torch.bases import GaussianRBF, Monomials
from sdeoc_torch.control.lqr import LocalLinearModel, design_local_lqr
from sdeoc_torch.data import simulate
from sdeoc_torch.options import DataDesign, EstimationOptions, LocalLQROptions, ProgramOptions
from sdeoc_torch.reference import solve_hjb_grid
from sdeoc_torch.systems import LinearSDE, get_system

A, B, SIGMA, GAMMA = 0.5, 1.0, 0.4, 0.8  # open loop unstable, additive noise
F64 = torch.float64


def _system() -> LinearSDE:
    return LinearSDE(A=A, B=B, Q=1.0, r=1.0, sigma=SIGMA, noise="additive", box=[[-2.0, 2.0]], discount=GAMMA)


def _p() -> float:
    a = A - GAMMA / 2  # discounting is damping by gamma / 2
    return (a + math.sqrt(a * a + B * B)) / (B * B)  # root of 2 a p + 1 - b^2 p^2 = 0


def test_closed_form_and_the_system_agree() -> None:
    s = _system()
    x = torch.linspace(-1.5, 1.5, 7, dtype=F64)[:, None]
    p = _p()
    assert float(s.riccati_P) == pytest.approx(p, rel=1e-12)
    torch.testing.assert_close(s.analytic_value(x), p * x[:, 0] ** 2 + SIGMA**2 * p / GAMMA, rtol=1e-12, atol=0)
    assert not s.noise_vanishes_at_origin() and s.discount == GAMMA
    K, _ = s.stochastic_lqr()
    assert float(K) == pytest.approx(B * p, rel=1e-10)


def test_discounted_grid_hjb_matches_the_closed_form() -> None:
    """The reference reads the system's discount; the origin is an ordinary node (V(0) = sigma^2 p / gamma > 0)."""
    s = _system()
    ref = solve_hjb_grid(s, num=2001)
    assert ref.discount == GAMMA
    x = torch.linspace(-1.5, 1.5, 7, dtype=F64)[:, None]
    rel = (ref.value(x) - s.analytic_value(x)).abs() / s.analytic_value(x)
    assert float(rel.max()) < 0.01  # first-order upwind scheme, h = 0.004


def test_monte_carlo_cost_is_discounted() -> None:
    s = _system()
    x0 = torch.ones(3000, 1, dtype=F64)
    sim = simulate(s, s.analytic_policy, x0, T=15.0, dt=0.002, seed=1)  # e^{-12}: the truncated tail is ~1e-5
    se = float(sim.cost.std()) / math.sqrt(3000)
    v1 = float(s.analytic_value(x0[:1]))
    assert abs(float(sim.cost.mean()) - v1) < 4 * se + 2e-3 * v1


def test_judge_counts_not_diverged_as_stabilised_with_additive_noise() -> None:
    s = _system()
    res = sc.evaluate_controllers(s, {"lqr": s.analytic_policy}, n_paths=200, T=5.0, dt=0.01, seed=0,
                                  reference=False)
    assert math.isinf(res.settings["tol"]) and res["lqr"].stabilised == 1.0


def test_local_lqr_design_with_discount_equals_the_closed_form() -> None:
    dt = 1e-3  # an exact Euler model: A_d = 1 + a dt, B_d = b dt
    model = LocalLinearModel(A=torch.tensor([[1 + A * dt]], dtype=F64), B=torch.tensor([[B * dt]], dtype=F64), dt=dt,
                             noise_operator=torch.zeros(1, 1, dtype=F64), additive_noise=None, residual=0.0,
                             n_samples=0)
    for method in ("continuous", "stochastic"):
        local = design_local_lqr(model, 1.0, 1.0, method=method, discount=GAMMA)
        assert float(local.K) == pytest.approx(B * _p(), rel=1e-9)
    discrete = design_local_lqr(model, 1.0, 1.0, method="discrete", discount=GAMMA)
    assert float(discrete.K) == pytest.approx(B * _p(), rel=2e-3)  # first order in dt


def test_kpi_with_discount_recovers_the_gain_and_the_value() -> None:
    s = _system()
    res = sc.kpi_controller(s, Monomials(1, degree=(0, 2), include_constant=True),
                            # common noise: this checks the discounted equation, not the noise design
                            DataDesign(dt=0.0025, n_states=4000, n_realizations=400, states="grid", recipe="paper"),
                            k0="zero")
    x = torch.tensor([[-1.5], [-0.75], [0.75], [1.5]], dtype=F64)
    torch.testing.assert_close(res.policy()(x), s.analytic_policy(x), rtol=0.02, atol=0)
    rel = (res.value_function()(x) - s.analytic_value(x)).abs() / s.analytic_value(x)
    assert float(rel.max()) < 0.1  # the constant sigma^2 p / gamma carries the one-step estimate's O(dt) bias


@pytest.mark.parametrize("generators", ["model", "data"])
def test_pf_with_discount_is_near_optimal(generators: str) -> None:
    """The density constraint -(M0 v + Mg W) + gamma v = h: judged against the exact optimum (the LQR law)."""
    s = _system()
    basis = GaussianRBF.grid([[-4.0, 4.0]], 41, width=0.75 * 8 / 40)
    design = DataDesign(dt=0.01, n_states=2000, n_realizations=200, margin=3.0, common_noise=False,
                        excitation="symmetric", amplitude=10.0)
    res = sc.pf_control(s, basis, design, EstimationOptions(generators=generators, estimator="gedmd",
                                                            mass_correction=True),
                        ProgramOptions(delta=0.15), local=LocalLQROptions(radius=0.3, blend_radius=0.5))
    ev = sc.evaluate_controllers(s, {"pf": res.controller, "optimum": s.analytic_policy}, n_paths=600, T=12.0,
                                 dt=0.005, seed=0, reference=False)
    ratio = ev["pf"].J / ev["optimum"].J  # common random numbers: the paired ratio is tight
    assert 1.0 - 1e-3 < ratio < 1.03 and ev["pf"].n_diverged == 0


def test_double_well_benchmark() -> None:
    s = get_system("double_well_discounted")
    assert s.discount == 1.0 and not s.noise_vanishes_at_origin()
    x = torch.tensor([[1.0, -1.0]], dtype=F64)
    torch.testing.assert_close(s.f(x), torch.tensor([[0.0, 2.0]], dtype=F64))
    torch.testing.assert_close(s.diffusion(x)[0], torch.tensor([[0.7, 1.0], [0.0, 0.5]], dtype=F64))
