"""The default collocation of the P-F program in n >= 4 dimensions: scattered Sobol points, not a q^n grid;
their quadrature against a closed-form integral."""

from __future__ import annotations

import math

import torch

from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.control.density_data import (
    MAX_SCATTERED_POINTS,
    SCATTERED_POINTS_PER_FUNCTION,
    collocation_grid,
)

F64 = torch.float64


def test_default_collocation_in_4d_is_scattered_and_integrates() -> None:
    basis = GaussianRBF.grid(torch.tensor([[-1.0, 1.0]] * 4, dtype=F64), 4, width=0.5)  # K = 256
    X, box, omega = collocation_grid(None, None, basis)
    assert X.shape == (SCATTERED_POINTS_PER_FUNCTION * 256, 4)
    assert bool(((X >= box[:, 0]) & (X <= box[:, 1])).all())
    vol = float((box[:, 1] - box[:, 0]).prod())
    assert math.isclose(float(omega.sum()), vol, rel_tol=1e-12)
    # quasi-Monte Carlo quadrature of int_box |x|^2 dx = vol * sum_d (lo^2 + lo hi + hi^2) / 3
    exact = vol * float(((box[:, 0] ** 2 + box[:, 0] * box[:, 1] + box[:, 1] ** 2) / 3).sum())
    assert abs(float(omega @ (X * X).sum(1)) - exact) < 0.01 * exact


def test_scattered_collocation_is_capped() -> None:
    g = torch.Generator().manual_seed(0)
    basis = GaussianRBF(torch.rand(3000, 6, generator=g, dtype=F64), 0.4)
    X, _, _ = collocation_grid(None, None, basis)
    assert X.shape == (MAX_SCATTERED_POINTS, 6)
    # an explicit per-dimension count still means a grid
    X2, _, _ = collocation_grid(3, None, basis)
    assert X2.shape == (3**6, 6)
