"""The data-driven region left to the local LQR (methods.linear_region) against drifts whose nonlinearity is known,
and where the origin is no target (a discounted cost with additive noise)."""

from __future__ import annotations

import numpy as np
import torch

from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.control import BlendedController, DensityController, galerkin_generators
from sdeoc_torch.control.coverage import CoveredController
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.methods import (
    REGION_LADDER,
    _nonlinearity,
    linear_region,
    local_lqr_from_data,
    origin_is_the_target,
    pf_controller,
    resolve_program,
)
from sdeoc_torch.options import DataDesign, LocalLQROptions, ProgramOptions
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
    assert isinstance(given.controller, BlendedController)
