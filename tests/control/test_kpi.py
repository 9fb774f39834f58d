"""Koopman policy iteration: truth from closed forms (scalar stochastic Riccati, luo2d's V* at sigma = 0, the
generator spectrum of a linear SDE on monomials, the finite-horizon value of a linear closed loop)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from sdeoc_torch.artifacts import load_controller, load_value
from sdeoc_torch.bases import Monomials
from sdeoc_torch.control import KoopmanPolicyIteration, PolynomialPolicy, ValueFunction
from sdeoc_torch.errors import DivergenceError, ValidationError
from sdeoc_torch.operators import GramAccumulator, edmd, koopman_generator, unit_step_moments
from sdeoc_torch.options import DataDesign, DiscountOptions, MonteCarloCheck, PolicyIterationOptions
from sdeoc_torch.reference import solve_hjb_grid
from sdeoc_torch.systems import LinearSDE, get_system


def riccati_p(a: float, b: float, s: float, q: float, r: float) -> float:
    """Positive root of 2 a p + s^2 p + q - p^2 b^2 / r = 0 (scalar stochastic Riccati, multiplicative noise)."""
    c = 2 * a + s * s
    return r * (c + math.sqrt(c * c + 4 * q * b * b / r)) / (2 * b * b)


def lq(a: float = -0.5, b: float = 1.0, s: float = 0.3, r: float = 4.0) -> LinearSDE:
    return LinearSDE(A=a, B=b, Q=1.0, r=r, sigma=s, box=[[-1.0, 1.0]])


def value_and_policy_bases() -> tuple[Monomials, Monomials]:
    return Monomials(1, (1, 2)), Monomials(1, (1, 1))


def uniform(n_states: int, n_realizations: int, dt: float = 0.01, **kw) -> DataDesign:
    """The paper's design (i.i.d. uniform states, u = 0 and u = e_j, common noise) at the given sizes."""
    return DataDesign(dt=dt, n_states=n_states, n_realizations=n_realizations, states="uniform", recipe="paper", **kw)


def pi(**kw) -> PolicyIterationOptions:
    return PolicyIterationOptions(**kw)


def test_lq_converges_to_stochastic_riccati() -> None:
    # Error budget at N R = 4e6 pairs, dt = 0.01: the Wiener term's error in the x^2 generator is 0.37% (1 sd,
    # measured spread over seeds agrees) and the Euler-Maruyama one-step bias dt a_c^2 / |2 a_c + s^2| is +0.38%;
    # tolerance = bias + 3 sd = 1.5%. (benchmarks/KPI.md: mean over seeds ~0.4%, so 1% holds on average.)
    a, b, s, r = -0.5, 1.0, 0.3, 4.0
    p = riccati_p(a, b, s, 1.0, r)
    assert abs(riccati_p(a, b, 0.0, 1.0, r) - p) / p > 0.05  # the test tells stochastic from deterministic
    basis, pbasis = value_and_policy_bases()
    infos: list[dict] = []
    kpi = KoopmanPolicyIteration(
        lq(a, b, s, r), basis, uniform(4000, 1000), pi(closed_loop="projected"), policy_basis=pbasis,
        callbacks=[infos.append],
    )
    res = kpi.fit()  # k0 = 0 stabilises (a < 0): no discount needed
    assert res.converged
    assert float(res.lambdas.max()) == 0.0
    w = res.W
    assert abs(float(w[basis.index_of((2,))]) - p) / p < 0.015
    assert abs(float(w[basis.index_of((1,))])) < 1e-12  # grad V(0) = 0 enforced
    gain = float(res.policy_coef[0, 0])
    assert abs(gain - (-b * p / r)) / (b * p / r) < 0.015
    # callback contract, one call per iteration
    assert [i["iteration"] for i in infos] == list(range(res.iterations))
    for key in ("W", "k", "change", "spectral_abscissa", "lambda", "stabilising", "residual"):
        assert key in infos[-1]
    assert res.values.shape == (res.iterations, basis.K)
    assert res.policies.shape == (res.iterations + 1, pbasis.K, 1)


def test_lq_closed_loop_from_fresh_data() -> None:
    # the paper's variant: Lc re-identified from data under each policy. N R = 1e6: 1 sd 0.75% + bias 0.38% ->
    # tolerance 3% (bias + 3 sd)
    a, b, s, r = -0.5, 1.0, 0.3, 4.0
    p = riccati_p(a, b, s, 1.0, r)
    basis, pbasis = value_and_policy_bases()
    res = KoopmanPolicyIteration(
        lq(a, b, s, r), basis, uniform(2000, 500), pi(closed_loop="data"), policy_basis=pbasis
    ).fit()
    assert res.converged
    assert abs(float(res.W[basis.index_of((2,))]) - p) / p < 0.03


def test_continuation_from_non_stabilising_k0_reaches_riccati() -> None:
    # open loop unstable (a > 0): k0 = 0 has closed-loop eigenvalues a and 2a + s^2 > 0
    a, b, s, r = 0.5, 1.0, 0.3, 4.0
    p = riccati_p(a, b, s, 1.0, r)
    basis, pbasis = value_and_policy_bases()
    res = KoopmanPolicyIteration(
        lq(a, b, s, r), basis, uniform(2000, 500), pi(closed_loop="projected", max_iter=60), policy_basis=pbasis
    ).fit()
    assert res.converged
    assert float(res.spectral_abscissa[0]) > 0 and float(res.lambdas[0]) > float(res.spectral_abscissa[0])
    assert float(res.lambdas[-1]) == 0.0
    # N R = 1e6; smaller gain error here: |e| = 2.3, 1 sd 0.4%, bias 0.6%
    assert abs(float(res.W[basis.index_of((2,))]) - p) / p < 0.02


@pytest.mark.parametrize("closed_loop", ["projected", "data"])
def test_luo2d_sigma0_from_zero_policy(closed_loop: str) -> None:
    # V* = 0.5 x1^2 + x2^2 (exact for sigma = 0); k0 = 0 does not stabilise the box (paper correction 9,
    # docs/THEORY.md#correction-9)
    system = get_system("luo2d_kpi", sigma=0.0)
    basis = Monomials(2, (1, 4))
    res = KoopmanPolicyIteration(system, basis, uniform(3000, 1), pi(closed_loop=closed_loop, max_iter=40)).fit()
    assert res.converged
    assert float(res.spectral_abscissa[0]) > 0  # the paper's k0 = 0 is flagged as non-stabilising
    target = torch.zeros(basis.K, dtype=torch.float64)
    target[basis.index_of((2, 0))] = 0.5
    target[basis.index_of((0, 2))] = 1.0
    assert float((res.W - target).abs().max()) < 0.02
    # policy ~ -x1 x2 on the box
    x = torch.rand(500, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 4 - 2
    err = res.policy()(x)[:, 0] + x[:, 0] * x[:, 1]
    # |u*| reaches 4 at the corners; measured max error 0.05 (projected) / 0.11 (data), RMS 0.01 / 0.02
    assert float(err.abs().max()) < 0.15
    assert float(err.pow(2).mean().sqrt()) < 0.04


def test_luo2d_monte_carlo_check_and_exports(tmp_path) -> None:
    system = get_system("luo2d_kpi", sigma=0.0)
    basis = Monomials(2, (1, 4))
    res = KoopmanPolicyIteration(
        system, basis, uniform(2000, 1), pi(closed_loop="projected"), check=MonteCarloCheck(paths=200, T=6.0)
    ).fit()
    assert res.mc is not None and res.mc["diverged_share"] == 0.0 and res.mc["near_origin_share"] > 0.99
    pol, val = res.policy(), res.value_function()
    assert isinstance(pol, PolynomialPolicy) and isinstance(val, ValueFunction)
    x = torch.tensor([[1.0, -0.5], [0.3, 2.0], [-2.0, -2.0]], dtype=torch.float64)
    assert pol(x).shape == (3, 1) and val(x).shape == (3,)
    pol.save(tmp_path / "k.pt")
    val.save(tmp_path / "v.pt")
    pol2, val2 = load_controller(tmp_path / "k.pt"), load_value(tmp_path / "v.pt")
    assert torch.equal(pol2(x), pol(x)) and torch.equal(val2(x), val(x))
    # per-iteration history for plotting
    V, U = res.history_on(x)
    assert V.shape == (res.iterations, 3) and U.shape == (res.iterations + 1, 3, 1)
    assert torch.allclose(V[-1], val(x))


def test_scalar_kpi_value_within_2pct_of_grid_reference() -> None:
    # Truth: the grid HJB solver, Richardson-extrapolated over h = 0.02 / 0.01 on [-10, 10] (first order in h: the
    # raw h = 0.01 grid is 2% high). Measured: this pair matches the h = 0.01 / 0.005 pair to 0.03% on these points,
    # which matches h = 0.005 / 0.0025 to 1e-4 and, at sigma = 0, the closed form V* to 1e-4 (benchmarks/KPI.md).
    # The design of configs/scalar_kpi_paper.yaml (x^0..x^4, N = 5000, dt = 0.0025) measured a worst
    # case of 1.1% over 9 seeds; the paper's basis x^0..x^3 at N = 500, dt = 0.01 is 7.1-7.9% off.
    system = get_system("scalar_kpi")
    coarse, fine = solve_hjb_grid(system, num=1001, margin=1.0), solve_hjb_grid(system, num=2001, margin=1.0)
    x = torch.linspace(-5, 5, 201, dtype=torch.float64)[:, None]
    x = x[x[:, 0].abs() >= 0.5]
    v_ref = 2 * fine.value(x) - coarse.value(x)

    def k0(z: torch.Tensor) -> torch.Tensor:
        return -math.sqrt(10.0) * z  # LQR(Q = 1, R = 0.1) of x' = u

    def max_rel(degree: tuple[int, int], n: int, dt: float) -> float:
        res = KoopmanPolicyIteration(system, Monomials(1, degree), uniform(n, 100, dt), pi(max_iter=40)).fit(k0)
        assert res.converged and res.final_spectral_abscissa < 0
        return float(((res.value_function()(x) - v_ref).abs() / v_ref).max())

    assert max_rel((0, 4), 5000, 0.0025) < 0.02
    assert max_rel((0, 3), 500, 0.01) > 0.05  # the paper's basis misses: the test can tell

def test_spectrum_of_uncontrollable_unstable_system_and_divergence_diagnosis() -> None:
    # B = 0: the policy cannot change, the closed loop stays unstable; generator on {x, x^2} has eigenvalues a and
    # 2a + s^2 (Ito), so continuation can never reach lambda = 0 -> DivergenceError with that spectrum
    a, s = 0.4, 0.3
    system = LinearSDE(A=a, B=0.0, Q=1.0, r=1.0, sigma=s, box=[[-1.0, 1.0]])
    kpi = KoopmanPolicyIteration(system, Monomials(1, (1, 2)), uniform(2000, 200), pi(zero_gradient=False, max_iter=8))
    with pytest.raises(DivergenceError) as ei:
        kpi.fit()
    d = ei.value.diagnosis
    assert d["lambda"] > 0
    eig = np.sort(d["spectrum"].real.numpy())
    # EM one-step bias is O(dt): 2a + s^2 + dt a^2
    assert np.allclose(eig, np.sort([a, 2 * a + s * s]), rtol=0.05, atol=0.02)


def test_plain_policy_iteration_refuses_non_stabilising_policy() -> None:
    kpi = KoopmanPolicyIteration(lq(a=0.5), value_and_policy_bases()[0], uniform(200, 20),
                                 discount=DiscountOptions(mode="none"))
    with pytest.raises(DivergenceError, match="not stabilising") as ei:
        kpi.fit()
    assert ei.value.diagnosis["iteration"] == 0
    assert ei.value.diagnosis["spectral_abscissa"] > 0


def test_series_evaluation_is_a_finite_horizon_value() -> None:
    # paper correction 8 (docs/THEORY.md#correction-8): W = dt sum_{l<=M} Kc^l b is the value over a horizon
    # (M+1) dt, not an infinite horizon.
    # Closed loop u = -c x: V_T(x) = x^2 (1 + r c^2) (1 - e^{e T}) / (-e), e = 2(a - b c) + s^2.
    a, b, s, r, c = -0.5, 1.0, 0.3, 1.0, 1.0
    basis = Monomials(1, (2, 2))
    # closed-loop data (the projected generator cannot see u = -c x through an x^2-only basis: g.grad x^2 = 2 b x
    # has no x^2 component)
    kpi = KoopmanPolicyIteration(
        lq(a, b, s, r), basis, uniform(2000, 500), pi(closed_loop="data", evaluation="series", zero_gradient=False),
        policy_basis=Monomials(1, (1, 1)),
    )
    kpi.identify()
    coef = torch.tensor([[-c]], dtype=torch.float64)
    Lc = kpi.closed_loop_generator(coef, 0)
    b_ = kpi.cost_coefficients(coef)
    w_series, _ = kpi.evaluate(Lc, b_)
    e = 2 * (a - b * c) + s * s
    T = (kpi.series_terms + 1) * kpi.dt
    truth = (1 + r * c * c) * (1 - math.exp(e * T)) / (-e)
    # tolerances: EM one-step bias dt (a - b c)^2 / |e| ~ 0.8%, Wiener-term noise ~0.4%, left-point sum ~1%
    assert kpi.series_terms == 15
    assert abs(float(w_series[0]) - truth) / truth < 0.03
    kpi.options = replace(kpi.options, evaluation="solve")
    w_inf, _ = kpi.evaluate(Lc, b_)
    assert abs(float(w_inf[0]) - (1 + r * c * c) / (-e)) / ((1 + r * c * c) / (-e)) < 0.02
    assert float(w_series[0]) < 0.4 * float(w_inf[0])


def test_default_design_is_uniform_unit_step_data_with_fresh_noise() -> None:
    # the plant recipe: a plant cannot replay noise; KPI keeps u = 0 and the unit steps (its EDMD's bias under +-a)
    kpi = KoopmanPolicyIteration(lq(), Monomials(1, (1, 2)))
    assert kpi.design == DataDesign(n_states=5000, n_realizations=100, states="uniform", margin=0.0,
                                    common_noise=False, excitation="step", amplitude=1.0)
    paper = KoopmanPolicyIteration(lq(), Monomials(1, (1, 2)), DataDesign(states="uniform", recipe="paper"))
    assert paper.design.common_noise is True and paper.design.margin == 0.0
    assert kpi.sampler.state_design == "uniform" and kpi.sampler.n_states == kpi.design.n_states
    assert list(kpi.design.modes(1).values()) == ["zero", ("step", 0, 1.0)]
    assert kpi.options == PolicyIterationOptions() and kpi.discount == DiscountOptions()
    assert kpi.check == MonteCarloCheck() and kpi.series_terms == 15 and kpi.dt == 0.01


@pytest.mark.parametrize("design", [{"excitation": "symmetric", "amplitude": 0.5}, {"amplitude": 2.0}])
def test_recombined_generators_are_those_of_the_combined_moments(design: dict) -> None:
    # EDMD generators on common states are affine in A with weights summing to 1, so combining the per-mode
    # generators (what KPI does) equals estimating from the combined moments (unit_step_moments of the A's)
    basis = Monomials(1, (1, 2))
    kpi = KoopmanPolicyIteration(lq(), basis, uniform(300, 20, **design))
    kpi.identify()
    accs = []
    for inputs in kpi.design.modes(1).values():
        acc = GramAccumulator(basis, dtype=torch.float64)
        for chunk in kpi.sampler.chunks(inputs=inputs):
            acc.update(chunk)
        accs.append(acc)
    A = unit_step_moments(torch.stack([acc.A for acc in accs]), kpi.design.excitation, kpi.design.amplitude)
    L = koopman_generator(edmd(accs[0].G, A), 0.01)
    scale = float(L.abs().max())
    assert float((kpi.L0 - L[0]).abs().max()) < 1e-12 * scale
    assert float((kpi.Lg[0] - (L[1] - L[0])).abs().max()) < 1e-12 * scale


def test_step_design_just_off_amplitude_one_matches_the_direct_path() -> None:
    # a = 1 takes the direct path (Lg = L_e - L0); a = 1 + eps the recombination: the same generators to rounding
    direct = KoopmanPolicyIteration(lq(), Monomials(1, (1, 2)), uniform(300, 20))
    just_off = uniform(300, 20, amplitude=float(np.nextafter(1.0, 2.0)))
    recombined = KoopmanPolicyIteration(lq(), Monomials(1, (1, 2)), just_off)
    direct.identify()
    recombined.identify()
    assert torch.equal(direct.L0, recombined.L0) and torch.equal(direct.X, recombined.X)
    assert float((direct.Lg - recombined.Lg).abs().max()) < 1e-12 * float(direct.Lg.abs().max())


@pytest.mark.parametrize("design", [{"amplitude": 2.0}, {"excitation": "symmetric", "amplitude": 0.5},
                                    {"states": "grid"}, {"states": "sobol"}])
def test_other_data_designs_reach_the_stochastic_riccati_value(design: dict) -> None:
    # N R = 1e6: 1 sd 0.75% + EM bias 0.38%; the symmetric design's M0 = mean of the +-a modes adds the constant
    # a^2 dt to the x^2 feature's drift, projected onto x^2 (+0.5% at a = 0.5) -> tolerance 3%
    a, b, s, r = -0.5, 1.0, 0.3, 4.0
    p = riccati_p(a, b, s, 1.0, r)
    basis, pbasis = value_and_policy_bases()
    dd = DataDesign(**{"states": "uniform", "n_states": 2000, "n_realizations": 500, **design})
    res = KoopmanPolicyIteration(lq(a, b, s, r), basis, dd, pi(closed_loop="projected"), policy_basis=pbasis).fit()
    assert res.converged and res.meta["n_states"] == 2000
    assert {k: res.meta[k] for k in ("states", "excitation", "amplitude")} == {
        "states": dd.states, "excitation": dd.excitation or "step", "amplitude": dd.amplitude or 1.0}
    assert abs(float(res.W[basis.index_of((2,))]) - p) / p < 0.03


# ------------------------------------------------------------------------------------------------ error paths
def test_basis_that_cannot_represent_q() -> None:
    kpi = KoopmanPolicyIteration(get_system("luo2d_kpi"), Monomials(2, (3, 4)), uniform(100, 1))
    with pytest.raises(ValidationError, match="cannot represent q"):
        kpi.fit()


def test_bad_arguments() -> None:
    system = lq()
    basis = Monomials(1, (1, 2))
    design = uniform(10, 10)
    with pytest.raises(ValidationError, match=r"design.dt"):
        KoopmanPolicyIteration(system, basis, uniform(10, 10, dt=0.0))
    with pytest.raises(ValidationError, match=r"design.n_states"):
        KoopmanPolicyIteration(system, basis, uniform(0, 10))
    with pytest.raises(ValidationError, match=r"basis.n"):
        KoopmanPolicyIteration(system, Monomials(2, (1, 2)), design)
    with pytest.raises(ValidationError, match=r"policy_basis.n"):
        KoopmanPolicyIteration(system, basis, design, policy_basis=Monomials(2, (1, 1)))
    with pytest.raises(ValidationError, match="evaluation"):
        KoopmanPolicyIteration(system, basis, design, pi(evaluation="exact"))
    with pytest.raises(ValidationError, match="closed_loop"):
        KoopmanPolicyIteration(system, basis, design, pi(closed_loop="model"))
    with pytest.raises(ValidationError, match=r"discount.mode"):
        KoopmanPolicyIteration(system, basis, design, discount=DiscountOptions(mode="yes"))
    with pytest.raises(ValidationError, match=r"discount.decay"):
        KoopmanPolicyIteration(system, basis, design, discount=DiscountOptions(decay=1.5))
    with pytest.raises(ValidationError, match=r"check.paths"):
        KoopmanPolicyIteration(system, basis, design, check=MonteCarloCheck(paths=-1))
    with pytest.raises(ValidationError, match="callbacks"):
        KoopmanPolicyIteration(system, basis, design, callbacks=[3])
    # the option groups are typed: a mapping or a positional mix-up is refused, naming the argument
    with pytest.raises(ValidationError, match="design must be"):
        KoopmanPolicyIteration(system, basis, {"dt": 0.01})  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="options must be"):
        KoopmanPolicyIteration(system, basis, design, DiscountOptions())  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="discount must be"):
        KoopmanPolicyIteration(system, basis, design, discount="none")  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="check must be"):
        KoopmanPolicyIteration(system, basis, design, check=200)  # type: ignore[arg-type]
    # a margin is measured in basis widths: monomials have none
    with pytest.raises(ValidationError, match=r"design.margin"):
        KoopmanPolicyIteration(system, basis, uniform(10, 10, margin=1.0))
    with pytest.raises(ValidationError, match="r"):
        LinearSDE(A=-1.0, B=1.0, r=0.0)
    system.r = -1.0  # a system mutated after construction is still refused
    with pytest.raises(ValidationError, match=r"system.r"):
        KoopmanPolicyIteration(system, basis, design)


def test_bad_initial_policies() -> None:
    kpi = KoopmanPolicyIteration(lq(), Monomials(1, (1, 2)), uniform(50, 5))
    with pytest.raises(ValidationError, match="NaN"):
        kpi.fit(lambda x: torch.full_like(x, float("nan")))
    with pytest.raises(ValidationError, match="k0"):
        kpi.fit(lambda x: torch.zeros(x.shape[0], 3, dtype=x.dtype))
    with pytest.raises(ValidationError, match="k0 coefficients"):
        kpi.fit(torch.zeros(5, 1, dtype=torch.float64))
    with pytest.raises(ValidationError, match="k0 coefficients"):
        kpi.fit(torch.tensor([[float("inf")], [0.0]], dtype=torch.float64))
    with pytest.raises(ValidationError, match="k0"):
        kpi.fit("lqr")  # type: ignore[arg-type]


def test_modules_reject_bad_coefficients() -> None:
    basis = Monomials(1, (1, 2))
    with pytest.raises(ValidationError, match="coef"):
        PolynomialPolicy(basis, torch.zeros(3, 1, dtype=torch.float64))
    with pytest.raises(ValidationError, match="NaN"):
        PolynomialPolicy(basis, torch.tensor([[float("nan")], [0.0]], dtype=torch.float64))
    with pytest.raises(ValidationError, match="W"):
        ValueFunction(basis, torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValidationError, match="W"):
        ValueFunction(basis, torch.tensor([0.0, float("inf")], dtype=torch.float64))
