"""fit_sde against the fields of a known SDE, its refusals, and KPI's pointwise rows of a known model."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from sdeoc_torch.bases import Monomials
from sdeoc_torch.basis_factories import RBFGrid, build_basis
from sdeoc_torch.control import KoopmanPolicyIteration
from sdeoc_torch.control.kpi_pointwise import PointwiseGenerators
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.fitted_sde import (
    LACK_OF_FIT_SHARE,
    LACK_OF_FIT_Z,
    FittedSDE,
    SDEFitOptions,
    fit_rows,
    fit_sde,
    lack_of_fit,
)
from sdeoc_torch.methods import fitted_model, pf_generators
from sdeoc_torch.options import DataDesign, EstimationOptions, PolicyIterationOptions
from sdeoc_torch.sources import FIT_TRANSITIONS, design_transitions, resolve_design, sampling_box
from sdeoc_torch.systems import ControlAffineSDE, DuffingPF
from sdeoc_torch.task import Task
from sdeoc_torch.transitions import TransitionData


class _Cubic(ControlAffineSDE):
    """x1' = x2, x2' = x1 - x1^3 - 0.5 x2 + (1 + 0.5 x1^2) u; noise (0.4 x1, 0.3 x2) on x2 (two Wiener
    processes): every field a polynomial of degree <= 3 (a = s s' of degree 2), so degree 3 holds them exactly."""

    def __init__(self, discount: float = 0.0, additive: float = 0.0) -> None:
        super().__init__(n=2, m=1, p=2, sigma=1.0, r=1.0, box=((-2.0, 2.0), (-2.0, 2.0)), name="cubic",
                         q_matrix=torch.eye(2, dtype=torch.float64), discount=discount)
        self.additive = additive

    def f(self, x):
        return torch.stack((x[:, 1], x[:, 0] - x[:, 0] ** 3 - 0.5 * x[:, 1]), dim=-1)

    def g(self, x):
        gx = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype)
        gx[:, 1, 0] = 1.0 + 0.5 * x[:, 0] ** 2
        return gx

    def noise(self, x):
        s = torch.zeros(x.shape[0], 2, 2, dtype=x.dtype)
        s[:, 1, 0], s[:, 1, 1] = 0.4 * x[:, 0], 0.3 * x[:, 1]
        s[:, 0, 0] = self.additive
        return s


def _transitions(system: ControlAffineSDE, N: int, seed: int = 0, dt: float = 0.01) -> TransitionData:
    """One Euler-Maruyama step from N uniform states of 1.2 x D with inputs uniform in [-3, 3]: the increment's
    conditional mean and covariance are exactly (f + g u) dt and s s' dt."""
    gen = torch.Generator().manual_seed(seed)
    x = 4.8 * torch.rand(N, 2, generator=gen, dtype=torch.float64) - 2.4
    u = 6.0 * torch.rand(N, 1, generator=gen, dtype=torch.float64) - 3.0
    dw = dt**0.5 * torch.randn(N, system.p, generator=gen, dtype=torch.float64)
    y = x + system.drift(x, u) * dt + torch.einsum("bnp,bp->bn", system.diffusion(x), dw)
    return TransitionData(x, u, y, dt)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


@pytest.fixture(scope="module")
def cubic_fit() -> tuple[_Cubic, FittedSDE]:
    system = _Cubic()
    return system, fit_sde(_transitions(system, 400_000), Task.from_system(system))


def test_fit_recovers_the_fields_of_a_polynomial_sde(cubic_fit) -> None:
    system, model = cubic_fit
    x = system.sample_box(5000, generator=torch.Generator().manual_seed(1))
    # 3.2e5 increments in D, each with noise of RMS ~ 5 around (f + g u): the least squares' standard error is
    # about 1% of each field; the bounds are a few times that
    errors = (_rel(model.f(x), system.f(x)), _rel(model.g(x), system.g(x)))
    assert max(errors) < 0.05
    a, a_hat = (s @ s.transpose(1, 2) for s in (system.diffusion(x), model.diffusion(x)))
    assert _rel(a_hat, a) < 0.05
    # consistency: a quarter of the data, about twice the error (the fields are in the span: no bias floor)
    small = fit_sde(_transitions(system, 100_000, seed=5), Task.from_system(system))
    small_errors = (_rel(small.f(x), system.f(x)), _rel(small.g(x), system.g(x)))
    assert all(e < 0.75 * e_small for e, e_small in zip(errors, small_errors, strict=True))
    in_box = fit_rows(_transitions(system, 400_000), system, 1.0)  # the same seeded log
    assert model.meta["N_fit"] == in_box.N < 400_000  # only the states in D count (1.2 x D was sampled)
    assert 0.0 < model.meta["residual_share"] < 1.0


def test_an_undiscounted_fit_keeps_the_origin_an_equilibrium(cubic_fit) -> None:
    """Without a discount the cost is finite only if f(0) = 0 and the noise vanishes there: both hold exactly."""
    _, model = cubic_fit
    zero = torch.zeros(1, 2, dtype=torch.float64)
    assert model.meta["noise_free_origin"] is True
    assert torch.equal(model.f(zero), torch.zeros(1, 2, dtype=torch.float64))
    assert torch.equal(model.noise(zero), torch.zeros(1, 2, 2, dtype=torch.float64))
    assert model.noise_vanishes_at_origin()


def test_a_discounted_fit_estimates_additive_noise() -> None:
    system = _Cubic(discount=1.0, additive=0.5)
    model = fit_sde(_transitions(system, 200_000, seed=2), Task.from_system(system))
    assert model.meta["noise_free_origin"] is False and model.discount == 1.0
    a0 = model.diffusion(torch.zeros(1, 2, dtype=torch.float64))
    assert float((a0 @ a0.transpose(1, 2))[0, 0, 0]) == pytest.approx(0.25, rel=0.05)  # 0.5^2


def test_the_cost_is_the_tasks() -> None:
    system = _Cubic()
    data = _transitions(system, 50_000)
    x = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
    model = fit_sde(data, Task(2, 1, system.box, q_matrix=[[2.0, 0.0], [0.0, 1.0]], r=0.3, discount=0.2))
    assert model.q(x).item() == pytest.approx(6.0) and model.r == 0.3 and model.discount == 0.2
    by_function = fit_sde(data, Task(2, 1, system.box, q=lambda z: z.abs().sum(-1)))
    assert by_function.q(x).item() == pytest.approx(3.0)


def test_refusals() -> None:
    system = _Cubic()
    data = _transitions(system, 300)
    # 9 drift and 10 input-field monomials per coordinate, 20 transitions each
    with pytest.raises(ValidationError, match=r"transitions start in 1\.0 x the task.s box, 380 are needed"):
        fit_sde(data, Task.from_system(system))
    with pytest.raises(ValidationError, match="the task has n = 2, m = 2"):
        fit_sde(data, Task(2, 2, system.box, q_matrix=torch.eye(2)))
    with pytest.raises(ValidationError, match=r"sde\.degree"):
        SDEFitOptions(degree=0)
    with pytest.raises(ValidationError, match="TransitionData"):
        fit_sde(data.x, Task.from_system(system))  # type: ignore[arg-type]


def test_pointwise_rows_of_a_known_model_are_its_generator() -> None:
    """A0 = J f + 1/2 H : s s' and Ag = J g of the basis at the states, against autograd of psi along the fields."""
    system, basis = DuffingPF(), Monomials(2, (1, 3))
    x = system.sample_box(7, generator=torch.Generator().manual_seed(3))
    rows = PointwiseGenerators.from_model(basis, system, x)
    s = system.diffusion(x)
    a = s @ s.transpose(1, 2)
    for i in range(x.shape[0]):
        xi = x[i].clone()
        J = torch.autograd.functional.jacobian(lambda z: basis(z[None])[0], xi)  # (K, n)
        H = torch.autograd.functional.jacobian(
            lambda z: torch.autograd.functional.jacobian(lambda w: basis(w[None])[0], z, create_graph=True), xi)
        expected0 = J @ system.f(x[i:i + 1])[0] + 0.5 * torch.einsum("kij,ij->k", H, a[i])
        torch.testing.assert_close(rows.A0[i], expected0, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(rows.Ag[0, i], J @ system.g(x[i:i + 1])[0, :, 0], rtol=1e-12, atol=1e-12)


def test_model_rows_need_the_pointwise_closed_loop() -> None:
    system = DuffingPF()
    with pytest.raises(ValidationError, match="closed_loop='pointwise'"):
        KoopmanPolicyIteration(system, Monomials(2, (1, 4)), options=PolicyIterationOptions(closed_loop="projected"),
                               generators="model")
    with pytest.raises(ValidationError, match="'data' or 'model'"):
        KoopmanPolicyIteration(system, Monomials(2, (1, 4)), generators="exact")


def test_the_noise_linearisation_carries_the_quadratic_part_of_a(cubic_fit) -> None:
    """The fitted factor a^(1/2) is |.|-like at 0 (not differentiable); the linearisation is taken from a's quadratic
    part instead: the stochastic LQR's noise term sum_k C_k' P C_k matches the true system's, and so does its gain."""
    system, model = cubic_fit
    C, C_true = model.noise_linearization(), system.noise_linearization()
    assert bool(torch.isfinite(C).all())
    gen = torch.Generator().manual_seed(4)
    for _ in range(3):
        L = torch.randn(2, 2, generator=gen, dtype=torch.float64)
        P = L @ L.T + 0.1 * torch.eye(2, dtype=torch.float64)
        term = torch.einsum("kai,ab,kbj->ij", C, P, C)
        term_true = torch.einsum("kai,ab,kbj->ij", C_true, P, C_true)
        assert _rel(term, term_true) < 0.05
    assert _rel(model.stochastic_lqr()[0], system.stochastic_lqr()[0]) < 0.05


def test_the_data_block_names_the_model() -> None:
    from sdeoc_torch.pipelines import LoggedData

    assert LoggedData().model == "auto" and LoggedData().sde == SDEFitOptions()
    assert LoggedData(model="sde").model == "sde"
    assert LoggedData(model="generators", sde=SDEFitOptions(degree=2)).sde.degree == 2
    with pytest.raises(ValidationError, match=r"data\.model must be one of"):
        LoggedData(model="fields")
    with pytest.raises(ValidationError, match=r"data\.sde must be SDEFitOptions"):
        LoggedData(sde={"degree": 2})  # type: ignore[arg-type]


class _Tanh(ControlAffineSDE):
    """dx = (-tanh(2 x) + u / (1 + x^2)) dt + 0.3 x dW on [-2, 2]: fields far from cubic."""

    def __init__(self) -> None:
        super().__init__(n=1, m=1, p=1, sigma=0.3, r=1.0, box=((-2.0, 2.0),), q_matrix=[[1.0]])

    def f(self, x):
        return -torch.tanh(2.0 * x)

    def g(self, x):
        return (1.0 / (1.0 + x**2)).unsqueeze(-1)

    def noise(self, x):
        return x.unsqueeze(-1)


def _tanh_transitions(system: _Tanh, N: int, seed: int) -> TransitionData:
    gen = torch.Generator().manual_seed(seed)
    dt = 0.01
    x = 4.0 * torch.rand(N, 1, generator=gen, dtype=torch.float64) - 2.0
    u = 6.0 * torch.rand(N, 1, generator=gen, dtype=torch.float64) - 3.0
    y = x + system.drift(x, u) * dt + 0.3 * x * dt**0.5 * torch.randn(N, 1, generator=gen, dtype=torch.float64)
    return TransitionData(x, u, y, dt)


def test_rbf_features_fit_a_field_that_is_not_polynomial() -> None:
    """On _Tanh cubic monomials miss tanh's slope at 0, the same with a 9-point RBF grid hold the drift far better;
    the drift and the noise still vanish at 0 exactly."""
    system = _Tanh()
    data, task = _tanh_transitions(system, 200_000, 7), Task.from_system(system)
    grid = torch.linspace(-2.0, 2.0, 401, dtype=torch.float64)[:, None]
    plain = fit_sde(data, task)
    rich = fit_sde(data, task, SDEFitOptions(rbf_per_dim=9))
    err_plain, err_rich = (_rel(m.f(grid), system.f(grid)) for m in (plain, rich))
    assert err_rich < 0.5 * err_plain, (err_plain, err_rich)
    zero = torch.zeros(1, 1, dtype=torch.float64)
    assert float(rich.f(zero).abs().max()) < 1e-12 and float(rich.noise(zero).abs().max()) < 1e-12
    with pytest.raises(ValidationError, match=r"sde\.rbf_per_dim"):
        SDEFitOptions(rbf_per_dim=1)


def test_design_transitions_are_one_euler_step_on_the_designs_box() -> None:
    system = _Cubic()
    system.sigma = 0.0  # noiseless: the step is exactly x + (f + g u) dt
    basis = build_basis(RBFGrid(7), system)
    design = resolve_design(DataDesign(), system, basis)
    data = design_transitions(system, design, basis, n_transitions=5000)
    assert data.N == 5000 and data.dt == design.dt
    torch.testing.assert_close(data.y, data.x + system.drift(data.x, data.u) * design.dt, rtol=0, atol=1e-14)
    box = sampling_box(system, design, basis)
    assert bool(((data.x >= box[:, 0]) & (data.x <= box[:, 1])).all())
    assert float(data.u.abs().max()) <= design.amplitude and float(data.u.abs().max()) > 0.9 * design.amplitude
    again = design_transitions(system, design, basis, n_transitions=5000)
    other = design_transitions(system, replace(design, seed=design.seed + 1), basis, n_transitions=5000)
    assert torch.equal(again.x, data.x) and not torch.equal(other.x, data.x)


def test_fitted_model_of_a_simulator_has_the_models_galerkin_generators() -> None:
    """The P-F generators of the SDE fitted to 1e6 transitions of a simulator whose fields are cubic polynomials
    against the Galerkin generators of the simulator itself, on the same basis."""
    system = _Cubic()
    basis = build_basis(RBFGrid(9), system)
    design = DataDesign()
    model = fitted_model(system, design, basis)
    assert model.meta["N_fit"] == model.meta["N"] == FIT_TRANSITIONS  # every drawn row enters the fit
    fitted = pf_generators(system, basis, design, EstimationOptions(generators="fitted"))
    exact = pf_generators(system, basis, design, EstimationOptions(generators="model"))
    # the fields are in the fit's span, so only the least squares' noise is left: 0.07% (M0) and 0.13% (Mg) over
    # two design seeds; the bound is several times that
    assert _rel(fitted.M0, exact.M0) < 0.01 and _rel(fitted.Mg, exact.Mg) < 0.01


def test_lack_of_fit_tells_fields_far_from_cubic_from_noise() -> None:
    """lack_of_fit on held-out transitions (independent draws): the cubic fit of _Tanh misses its input field by
    much more than the noise of the cells' means; the fit of a polynomial SDE (_Cubic, every field in the span)
    shows no significant excess, and neither do _Tanh's true fields themselves."""
    system = _Tanh()
    task = Task.from_system(system)
    model, held = fit_sde(_tanh_transitions(system, 200_000, 7), task), _tanh_transitions(system, 200_000, 8)
    bad = lack_of_fit(model, held)
    assert bad["cells"] == 40 and bad["rows"] == 200_000
    assert bad["share"] > 2 * LACK_OF_FIT_SHARE and bad["z"] > 3 * LACK_OF_FIT_Z, bad
    exact = fit_sde(_tanh_transitions(system, 200_000, 7), task)
    exact.f, exact.g = system.f, system.g  # the true drift and input field in the same record
    assert lack_of_fit(exact, held)["z"] < LACK_OF_FIT_Z
    cubic = _Cubic()
    good = lack_of_fit(fit_sde(_transitions(cubic, 400_000), Task.from_system(cubic)),
                       _transitions(cubic, 200_000, seed=3))
    assert good["z"] < LACK_OF_FIT_Z and good["share"] < LACK_OF_FIT_SHARE, good
