"""Koopman policy iteration from a fixed dataset: generators estimated once from a log, then policy iteration on
the projected closed loop with no simulator call. Truth: the scalar stochastic Riccati equation (closed form)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from sdeoc_torch.bases import Monomials
from sdeoc_torch.control import KoopmanPolicyIteration
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.operators import generators_from_transitions
from sdeoc_torch.options import EstimationOptions, MonteCarloCheck, PolicyIterationOptions
from sdeoc_torch.systems import LinearSDE
from sdeoc_torch.transitions import TransitionData

F64 = torch.float64
A, B, S, R = -0.5, 1.0, 0.3, 4.0


def riccati_p(a: float, b: float, s: float, q: float, r: float) -> float:
    """Positive root of 2 a p + s^2 p + q - p^2 b^2 / r = 0 (scalar stochastic Riccati, multiplicative noise)."""
    c = 2 * a + s * s
    return r * (c + math.sqrt(c * c + 4 * q * b * b / r)) / (2 * b * b)


class NoDynamics(LinearSDE):
    """The LQ problem's cost and box, but any call of the dynamics fails: proves that nothing simulates."""

    def f(self, x):
        raise RuntimeError("f was called")

    def g(self, x):
        raise RuntimeError("g was called")

    def noise(self, x):
        raise RuntimeError("noise was called")


@pytest.fixture(scope="module")
def logged() -> tuple[torch.Tensor, object]:
    """States and Koopman generators of a log of dx = (a x + b u) dt + s x dW (Euler-Maruyama, dt = 0.01,
    2e6 transitions, x ~ U(-1, 1), u ~ U(-1, 1): inputs the plant chose, one successor each)."""
    N, dt = 2_000_000, 0.01
    gen = torch.Generator().manual_seed(11)
    x = 2.0 * torch.rand(N, 1, generator=gen, dtype=F64) - 1.0
    u = 2.0 * torch.rand(N, 1, generator=gen, dtype=F64) - 1.0
    y = x + (A * x + B * u) * dt + S * x * math.sqrt(dt) * torch.randn(N, 1, generator=gen, dtype=F64)
    log = TransitionData(x, u, y, dt)
    gens = generators_from_transitions(log, Monomials(1, (1, 2)), kind="koopman",
                                       estimation=EstimationOptions(estimator="edmd", mass_correction=False))
    return x[::20].contiguous(), gens


def test_policy_iteration_from_a_log_reaches_the_riccati_gain(logged) -> None:
    # Error budget: the x^2 generator from 2e6 one-step pairs at dt = 0.01 has 1 sd ~0.8% (Wiener term,
    # 2 s x^2 / sqrt(dt) per pair) plus the Euler-Maruyama terms a^2 dt, b^2 u^2 dt; seeds 0-5 of this log gave
    # +0.4% .. +1.6% on p. Tolerance 3%; the deterministic Riccati value (s = 0) is 6.3% off.
    states, gens = logged
    basis, pbasis = Monomials(1, (1, 2)), Monomials(1, (1, 1))
    system = NoDynamics(A=A, B=B, Q=1.0, r=R, sigma=S, box=[[-1.0, 1.0]])
    kpi = KoopmanPolicyIteration.from_generators(system, basis, gens, states, policy_basis=pbasis,
                                                 noise_free_origin=True)
    res = kpi.fit()  # k0 = 0 stabilises (a < 0)
    p = riccati_p(A, B, S, 1.0, R)
    assert res.converged and float(res.lambdas[-1]) == 0.0
    assert abs(float(res.W[basis.index_of((2,))]) - p) / p < 0.03
    assert abs(float(res.policy_coef[0, 0]) - (-B * p / R)) / (B * p / R) < 0.03
    assert res.meta["data"] == "given generators" and res.meta["n_states"] == states.shape[0]
    # the same from a task object (n, m, box, q, r, discount; no dynamics at all)
    task = SimpleNamespace(n=1, m=1, box=torch.tensor([[-1.0, 1.0]], dtype=F64), r=R, discount=0.0,
                           q=lambda x: (x * x).sum(dim=1))
    res2 = KoopmanPolicyIteration.from_generators(task, basis, gens, states, policy_basis=pbasis).fit()
    torch.testing.assert_close(res2.W, res.W, rtol=1e-10, atol=1e-12)


def test_discount_continuation_needs_no_new_samples(logged) -> None:
    """An unstable open loop (a > 0) is stabilised from k0 = 0 by the discount continuation on the same log's
    generators: the log of the stable system says nothing of a, so feed the generators of a > 0 by shifting L0
    by the closed form 2 (a' - a) on x^2 and (a' - a) on x."""
    states, gens = logged
    a2 = 0.5
    L0 = gens.L0.clone()
    basis, pbasis = Monomials(1, (1, 2)), Monomials(1, (1, 1))
    ix, ix2 = basis.index_of((1,)), basis.index_of((2,))
    L0[ix, ix] += a2 - A
    L0[ix2, ix2] += 2 * (a2 - A)
    shifted = type(gens)(M0=L0, Mg=gens.Mg, kind="koopman", dt=gens.dt, estimator=gens.estimator)
    system = NoDynamics(A=a2, B=B, Q=1.0, r=R, sigma=S, box=[[-1.0, 1.0]])
    res = KoopmanPolicyIteration.from_generators(
        system, basis, shifted, states, PolicyIterationOptions(closed_loop="projected", max_iter=60),
        policy_basis=pbasis, noise_free_origin=True).fit()
    p = riccati_p(a2, B, S, 1.0, R)
    assert float(res.spectral_abscissa[0]) > 0 and float(res.lambdas[0]) > 0  # it did start discounted
    assert res.converged and float(res.lambdas[-1]) == 0.0
    assert abs(float(res.W[ix2]) - p) / p < 0.03


def test_bad_arguments(logged) -> None:
    states, gens = logged
    basis = Monomials(1, (1, 2))
    task = SimpleNamespace(n=1, m=1, box=torch.tensor([[-1.0, 1.0]], dtype=F64), r=R,
                           q=lambda x: (x * x).sum(dim=1))
    with pytest.raises(ValidationError, match="closed_loop='projected'"):
        KoopmanPolicyIteration.from_generators(task, basis, gens, states, PolicyIterationOptions(closed_loop="data"))
    with pytest.raises(ValidationError, match="MonteCarloCheck"):
        KoopmanPolicyIteration.from_generators(task, basis, gens, states, check=MonteCarloCheck(paths=10))
    pf = type(gens)(M0=gens.M0, Mg=gens.Mg, kind="pf", dt=gens.dt, estimator=gens.estimator)
    with pytest.raises(ValidationError, match="kind 'koopman'"):
        KoopmanPolicyIteration.from_generators(task, basis, pf, states)
    with pytest.raises(ValidationError, match=r"L0 \(5, 5\)"):
        KoopmanPolicyIteration.from_generators(task, Monomials(1, (1, 5)), gens, states)
    with pytest.raises(ValidationError, match="states must have n = 1 columns"):
        KoopmanPolicyIteration.from_generators(task, basis, gens, states.repeat(1, 2))
