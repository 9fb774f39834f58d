"""KPI's pointwise closed loop and fixed discount schedule: truth from closed forms (the generator of a linear SDE
on monomials, the scalar stochastic Riccati equation)."""

from __future__ import annotations

import math

import pytest
import torch

from sdeoc_torch.bases import Monomials
from sdeoc_torch.control import KoopmanPolicyIteration
from sdeoc_torch.control.kpi_discount import discount_for
from sdeoc_torch.options import DataDesign, DiscountOptions, PolicyIterationOptions
from sdeoc_torch.systems import LinearSDE

A, B, S, R = -0.5, 1.0, 0.3, 4.0


def lq() -> LinearSDE:
    return LinearSDE(A=A, B=B, Q=1.0, r=R, sigma=S, box=[[-1.0, 1.0]])


def riccati_p() -> float:
    """Positive root of 2 a p + s^2 p + 1 - p^2 b^2 / r = 0."""
    c = 2 * A + S * S
    return R * (c + math.sqrt(c * c + 4 * B * B / R)) / (2 * B * B)


def design(**kw) -> DataDesign:
    return DataDesign(dt=0.01, n_states=2000, n_realizations=500, states="uniform", common_noise=False, **kw)


def test_pointwise_generators_match_the_closed_form() -> None:
    # dx = (a x + b u) dt + s x dW: the generator takes x^2 to (2a + s^2) x^2 and the input's field g . grad takes
    # x^2 to 2 b x and x to b. Euler-Maruyama's mean increment and covariance are exact, so the only error is
    # noise: 1 sd ~0.8% of 2a + s^2 and < 0.1% of the control terms at N R = 1e6 (increments s|x| sqrt(dt));
    # tolerances 3 sd.
    basis = Monomials(1, (0, 2))
    kpi = KoopmanPolicyIteration(lq(), basis, design(excitation="symmetric", amplitude=2.0),
                                 PolicyIterationOptions(closed_loop="pointwise"))
    kpi.identify()
    i0, i1, i2 = (basis.index_of((d,)) for d in (0, 1, 2))
    assert float(kpi.L0[i2, i2]) == pytest.approx(2 * A + S * S, rel=0.025)
    assert float(kpi.L0[i1, i1]) == pytest.approx(A, rel=0.025)
    assert float(kpi.Lg[0, i1, i2]) == pytest.approx(2 * B, rel=0.005)
    assert float(kpi.Lg[0, i0, i1]) == pytest.approx(B, rel=0.005)
    assert abs(float(kpi.Lg[0, i2, i2])) < 0.01


@pytest.mark.parametrize("excitation", ["symmetric", "step"])
def test_pointwise_kpi_reaches_the_stochastic_riccati_value(excitation: str) -> None:
    # no one-step bias (the generator rows are exact in expectation): the value's x^2 coefficient within 3 sd of
    # the noise (~0.5% at N R = 1e6) of Riccati's p
    basis = Monomials(1, (1, 2))
    amp = 2.0 if excitation == "symmetric" else 1.0
    res = KoopmanPolicyIteration(lq(), basis, design(excitation=excitation, amplitude=amp),
                                 PolicyIterationOptions(closed_loop="pointwise")).fit()
    assert res.converged
    p = riccati_p()
    assert float(res.W[basis.index_of((2,))]) == pytest.approx(p, rel=0.02)
    assert float(res.policy_coef[basis.index_of((1,)), 0]) == pytest.approx(-B * p / R, rel=0.02)


def test_fixed_schedule_ignores_the_spectrum() -> None:
    d = DiscountOptions(mode="fixed", lambda0=2.0)
    assert discount_for(d, True, 0, 5.0, 0.0, None, torch.zeros(1)) == (2.0, 2.0)  # s = 5 would raise lambda
    assert discount_for(d, True, 3, 5.0, 0.5, None, torch.zeros(1)) == (0.5, 0.5)
    assert discount_for(DiscountOptions(mode="fixed"), True, 0, -1.0, 0.0, None, torch.zeros(1)) == (3.0, 3.0)


def test_the_check_refuses_a_law_whose_paths_do_not_reach_the_origin() -> None:
    # the LQ law stabilises, but in T = 0.05 s no path from U([-1, 1]) gets within 0.1 of the origin
    from sdeoc_torch.errors import DivergenceError
    from sdeoc_torch.options import MonteCarloCheck

    basis = Monomials(1, (1, 2))
    kpi = KoopmanPolicyIteration(lq(), basis, design(excitation="symmetric", amplitude=2.0),
                                 PolicyIterationOptions(closed_loop="pointwise"), None,
                                 MonteCarloCheck(paths=64, T=0.05, min_near_origin=0.99))
    with pytest.raises(DivergenceError, match="near the origin"):
        kpi.fit()
    ok = KoopmanPolicyIteration(lq(), basis, design(excitation="symmetric", amplitude=2.0),
                                PolicyIterationOptions(closed_loop="pointwise"), None,
                                MonteCarloCheck(paths=64, T=20.0, min_near_origin=0.99)).fit()
    assert ok.mc["near_origin_share"] >= 0.99
