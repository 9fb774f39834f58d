"""The data-driven region left to the local LQR (methods.linear_region) against drifts whose nonlinearity is known."""

from __future__ import annotations

import numpy as np
import torch

from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.methods import REGION_LADDER, _nonlinearity, linear_region, resolve_program
from sdeoc_torch.options import DataDesign, ProgramOptions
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
