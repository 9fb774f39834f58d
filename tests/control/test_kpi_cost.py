"""KPI with a running cost no polynomial basis holds: refused by default, carried as its projection (residual
stated, a warning) when the user opts in, and then close to the grid HJB optimum of the true cost."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from torch import Tensor

from sdeoc_torch.bases import Monomials
from sdeoc_torch.control import KoopmanPolicyIteration
from sdeoc_torch.errors import ConvergenceWarning, ValidationError
from sdeoc_torch.options import DataDesign, PolicyIterationOptions
from sdeoc_torch.reference import solve_hjb_grid
from sdeoc_torch.systems import ControlAffineSDE


class CosineCost(ControlAffineSDE):
    """``dx = (-0.5 x + u) dt + 0.3 x dW``, ``q = 1 - cos(2 x)`` (not a polynomial), r = 1."""

    def __init__(self) -> None:
        super().__init__(n=1, m=1, p=1, sigma=0.3, r=1.0, box=[[-1.5, 1.5]], name="cosine_cost")

    def f(self, x: Tensor) -> Tensor:
        return -0.5 * x

    def g(self, x: Tensor) -> Tensor:
        return torch.ones(x.shape[0], 1, 1, dtype=x.dtype, device=x.device)

    def noise(self, x: Tensor) -> Tensor:
        return x.unsqueeze(-1)

    def q(self, x: Tensor) -> Tensor:
        return 1.0 - torch.cos(2.0 * x[:, 0])


DESIGN = DataDesign(dt=0.01, n_states=2000, n_realizations=200, states="uniform", recipe="paper")


def _kpi(q_tol: float) -> KoopmanPolicyIteration:
    return KoopmanPolicyIteration(CosineCost(), Monomials(1, (1, 6)), DESIGN,
                                  PolicyIterationOptions(closed_loop="projected", q_tol=q_tol))


def test_non_polynomial_cost_is_refused_by_default():
    with pytest.raises(ValidationError, match=r"basis cannot represent q.*q_tol"):
        _kpi(1e-6).fit()


def test_projected_cost_states_its_residual_and_warns():
    kpi = _kpi(0.05)
    with pytest.warns(ConvergenceWarning, match="projection on the value basis"):
        res = kpi.fit()
    # the residual, recomputed with numpy least squares on KPI's own sample states
    X = kpi.X.numpy()
    phi = np.stack([X[:, 0] ** d for d in range(1, 7)], axis=1)
    qx = 1.0 - np.cos(2.0 * X[:, 0])
    coef = np.linalg.lstsq(phi, qx, rcond=None)[0]
    rel = np.linalg.norm(phi @ coef - qx) / np.linalg.norm(qx)
    assert 1e-6 < rel < 0.05
    assert res.meta["q_residual"] == pytest.approx(rel, rel=1e-6)
    # the law of the projected cost against the grid HJB optimum of the true cost (1-D, fine grid)
    ref = solve_hjb_grid(CosineCost(), num=2001)
    x = torch.linspace(-1.2, 1.2, 25, dtype=torch.float64)[:, None]
    v_kpi, v_ref = res.value_function()(x).detach(), ref.value(x)
    assert float((v_kpi - v_ref).abs().max() / v_ref.abs().max()) < 0.05


def test_a_cost_the_basis_holds_gives_no_warning():
    system = CosineCost()
    system.q = lambda x: x[:, 0] ** 2 + 0.1 * x[:, 0] ** 4  # type: ignore[method-assign]
    kpi = KoopmanPolicyIteration(system, Monomials(1, (1, 6)), DESIGN, PolicyIterationOptions(closed_loop="projected"))
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="q is carried")
        kpi.identify()
    assert kpi._data_meta["q_residual"] < 1e-10
