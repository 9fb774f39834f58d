"""The data-driven region left to the local LQR (methods.linear_region) against drifts whose nonlinearity is known,
where the origin is no target (a discounted cost with additive noise), and KPI's first policy: the local LQR with
the least raised gain that holds the box (methods.stabilising_local_lqr) against a closed-form stability region."""

from __future__ import annotations

import math

import numpy as np
import torch

from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.control import BlendedController, DensityController, galerkin_generators
from sdeoc_torch.control.coverage import CoveredController
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.methods import (
    GAIN_LADDER,
    REGION_LADDER,
    _nonlinearity,
    linear_region,
    local_lqr_from_data,
    origin_is_the_target,
    pf_controller,
    resolve_program,
    stabilising_local_lqr,
)
from sdeoc_torch.options import DataDesign, LocalLQROptions, MonteCarloCheck, ProgramOptions
from sdeoc_torch.systems import DuffingPF, LinearSDE, ScalarCubic

DESIGN = DataDesign(dt=0.01).filled()


def test_a_linear_drift_gets_the_largest_region_even_with_noise() -> None:
    # exactly linear drift: only the noise of the estimated drifts could read as curvature, and it is subtracted
    system = LinearSDE(A=[[0.0, 1.0], [1.0, -0.5]], B=[[0.0], [1.0]], sigma=0.5)
    assert linear_region(system, DESIGN, 0.3) == REGION_LADDER[-1] * 0.3


def test_noise_free_nonlinearity_matches_numpy_least_squares() -> None:
    # dx = (a x + c x^3) dt without noise: the drift is exact, so the estimate is the relative norm of the cubic
    # fit's excess over the linear fit on the same states, computed here with numpy
    a, c, radius = 1.0, -1.0, 0.6
    system = ScalarCubic(a=c, sigma=0.0, box=(-radius, radius))
    system.f = lambda x: a * x + c * x**3  # type: ignore[method-assign]
    est = _nonlinearity(system, DESIGN, radius, n_states=500, n_realizations=2)
    sampler = OneStepSampler(system, DESIGN.dt, 500, 2, states="sobol", seed=DESIGN.seed + 2, box=[[-radius, radius]])
    x = torch.cat([ch.x for ch in sampler.chunks(inputs="zero")]).numpy()  # the states the estimate saw
    d = a * x + c * x**3
    lin = x @ np.linalg.lstsq(x, d, rcond=None)[0]
    cub_x = np.hstack([x, x**2, x**3])
    cub = cub_x @ np.linalg.lstsq(cub_x, d, rcond=None)[0]
    want = np.linalg.norm(cub - lin) / np.linalg.norm(lin)
    assert want > 0.05 and abs(est - want) < 0.05 * want


def test_duffing_keeps_the_spacing_rule_and_an_explicit_delta_wins() -> None:
    system = DuffingPF()
    assert linear_region(system, DESIGN, 0.36) == REGION_LADDER[0] * 0.36  # x1 - x1^3 is 2% off linear at 0.43
    basis = GaussianRBF.grid([[-3.0, 3.0], [-3.0, 3.0]], 11)
    assert resolve_program(ProgramOptions(delta=0.7), basis, system, DESIGN).delta == 0.7
    assert abs(resolve_program(ProgramOptions(), basis).delta - 0.8 * 0.6) < 1e-12  # no simulator: the spacing rule


def test_a_discounted_cost_with_additive_noise_gets_no_b_delta_and_no_hand_over() -> None:
    # additive noise and a discount: the origin is not where the paths end, so neither B_delta nor the local LQR
    additive = LinearSDE(A=-0.5, B=1.0, sigma=0.3, noise="additive", box=[[-2.0, 2.0]], discount=1.0)
    multiplicative = LinearSDE(A=-0.5, B=1.0, sigma=0.3, box=[[-2.0, 2.0]], discount=1.0)
    assert not origin_is_the_target(additive)
    assert origin_is_the_target(multiplicative) and origin_is_the_target(LinearSDE(sigma=0.3, noise="additive"))
    basis = GaussianRBF.grid([[-3.0, 3.0]], 25, width=0.25)
    assert resolve_program(None, basis, additive, DESIGN).delta == 0.0
    assert resolve_program(ProgramOptions(delta=0.4), basis, additive, DESIGN).delta == 0.4  # given wins
    local = local_lqr_from_data(additive, DataDesign(dt=0.01, n_states=200, n_realizations=20).filled())
    law = pf_controller(galerkin_generators(additive, basis), basis, additive, local,
                        resolve_program(None, basis, additive, DESIGN))
    # the program's law inside its basis, the local LQR past the outermost bumps, no blend at the origin
    assert isinstance(law.controller, CoveredController) and isinstance(law.controller.inner, DensityController)
    x = torch.tensor([[0.0], [0.05], [1.0], [9.0]], dtype=torch.float64)
    with torch.no_grad():
        u, inner, fallback = law.controller(x), law.controller.inner(x), local.controller(x)
    assert torch.allclose(u[:3], inner[:3]) and torch.allclose(u[3:], fallback[3:])
    given = pf_controller(galerkin_generators(additive, basis), basis, additive, local,
                          resolve_program(None, basis, additive, DESIGN), blend=LocalLQROptions(blend_radius=0.5))
    assert isinstance(given.controller, CoveredController) and isinstance(given.controller.inner, BlendedController)


def test_every_law_is_handed_over_to_the_local_lqr_past_the_outermost_bumps_only() -> None:
    # noise vanishing at 0: B_delta and the blend at the origin; on the centres' box [-3, 3] the law is the blended
    # one exactly, past it the local LQR takes over with the bumps' Gaussian fall-off (width 0.25: c = exp(-8) one
    # unit beyond the last centre, exp(-32) two units beyond)
    system = LinearSDE(A=0.5, B=1.0, sigma=0.3, box=[[-2.0, 2.0]])
    basis = GaussianRBF.grid([[-3.0, 3.0]], 25, width=0.25)
    local = local_lqr_from_data(system, DataDesign(dt=0.01, n_states=200, n_realizations=20).filled())
    law = pf_controller(galerkin_generators(system, basis), basis, system, local,
                        resolve_program(None, basis, system, DESIGN)).controller
    assert isinstance(law, CoveredController) and isinstance(law.inner, BlendedController)
    inside = torch.linspace(-3.0, 3.0, 601, dtype=torch.float64)[:, None]
    far = torch.tensor([[-5.0], [5.0], [8.0]], dtype=torch.float64)
    with torch.no_grad():
        assert torch.equal(law(inside), law.inner(inside))
        torch.testing.assert_close(law.weight(torch.tensor([[4.0], [-4.0]], dtype=torch.float64)),
                                   torch.full((2,), math.exp(-8.0), dtype=torch.float64))
        torch.testing.assert_close(law(far), local.controller(far), rtol=1e-9, atol=1e-9)


def test_the_first_policy_is_the_local_lqr_with_the_least_raised_gain_that_holds_the_box() -> None:
    # dx = (x^3 + u) dt + 0.1 x dW on [-2, 2]: u = -k x holds x0 (noise aside) iff x0^2 < k, the whole box iff
    # k > 4. The local LQR's gain solves p^2 - 0.01 p - f = 0 (A = 0, B = 1, q = f, r = 1, noise 0.1 x): about
    # 1.0, 3.17, 10.0 for the factors 1, 10, 100, so the ladder must stop at 100, and the two before fail on the
    # paths from |x0| > sqrt(k) (half of them, then a tenth)
    system = ScalarCubic(a=1.0, sigma=0.1, box=(-2.0, 2.0))
    check = MonteCarloCheck(paths=256, T=5.0, min_near_origin=0.99)
    law, record = stabilising_local_lqr(system, DESIGN, check)
    assert GAIN_LADDER[:3] == (1.0, 10.0, 100.0)
    assert record["q_factor"] == 100.0 and record["passed"]
    tried = record["tried"]
    assert [t["q_factor"] for t in tried] == [1.0, 10.0, 100.0]
    assert tried[0]["diverged_share"] > 0.35 and 0.04 < tried[1]["diverged_share"] < 0.2
    assert tried[2]["diverged_share"] == 0.0
    gain = float(law.K.reshape(-1)[0])
    assert abs(gain - (0.005 + (0.005**2 + 100.0) ** 0.5)) < 0.05 * gain  # the Riccati gain of factor 100


def test_a_local_lqr_that_holds_the_box_is_kept_and_one_that_no_factor_fixes_too() -> None:
    system = ScalarCubic(a=1.0, sigma=0.1, box=(-0.5, 0.5))  # k = 1 > 0.25: the local LQR holds this box
    law, record = stabilising_local_lqr(system, DESIGN, MonteCarloCheck(paths=64, T=5.0, min_near_origin=0.99))
    plain = local_lqr_from_data(system, DESIGN).controller
    # the same computation (to rounding: BLAS may round differently with the memory layout)
    assert record["q_factor"] == 1.0 and len(record["tried"]) == 1
    torch.testing.assert_close(law.K, plain.K, rtol=1e-12, atol=0.0)
    # no path ends near the origin within 0.01 s: no factor passes, and the local LQR itself is kept
    law, record = stabilising_local_lqr(system, DESIGN, MonteCarloCheck(paths=16, T=0.01, min_near_origin=1.0))
    assert (record["q_factor"], record["passed"], len(record["tried"])) == (1.0, False, len(GAIN_LADDER))
    torch.testing.assert_close(law.K, plain.K, rtol=1e-12, atol=0.0)
