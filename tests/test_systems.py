"""Systems: the benchmark definitions (docs/BENCHMARKS.md) re-derived by hand, closed forms against quadrature and
the HJB equation, Riccati."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import torch

from sdeoc_torch.errors import SolverError, ValidationError
from sdeoc_torch.systems import (
    SYSTEMS,
    ControlAffineSDE,
    DoubleWellDiscounted,
    DuffingPF,
    LinearSDE,
    Luo2dKPI,
    OrnsteinUhlenbeck,
    Rotor4D,
    Rotor6D,
    ScalarCubic,
    ScalarKPI,
    ScalarPF,
    VanDerPol3PF,
    get_system,
    solve_stochastic_care,
)

GEN = torch.Generator().manual_seed(1234)


@pytest.fixture(autouse=True)
def _float64_default():
    # literals in this file are float64; restore the global default so other test files are unaffected
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def _points(system: ControlAffineSDE, k: int = 64) -> torch.Tensor:
    return system.sample_box(k, generator=GEN)


# ---------------------------------------------------------------------------------------------------------------
# definitions: an independent numpy transcription of the table in docs/BENCHMARKS.md
# ---------------------------------------------------------------------------------------------------------------

BENCHMARK_TABLE = {
    # name: (f, g, noise column, sigma, r, box)
    "scalar_pf": (lambda x: [0.01 * x[0] ** 3], lambda x: [1.0], lambda x: [x[0]], 0.5, 1.0, [[-10, 10]]),
    "duffing_pf": (
        lambda x: [x[1], x[0] - x[0] ** 3 - 0.5 * x[1]], lambda x: [0.0, 1.0], lambda x: [0.0, x[0]], 0.5, 1.0,
        [[-2, 2], [-2, 2]],
    ),
    "vdp3_pf": (
        lambda x: [x[1], -x[0] + x[1] - x[2] - x[0] ** 2 * x[1], x[2] - x[2] ** 2],
        lambda x: [0.0, 0.0, 0.5], lambda x: [0.0, 0.0, x[0]], 0.5, 1.0, [[-1, 1]] * 3,
    ),
    "scalar_kpi": (lambda x: [0.01 * x[0] ** 3], lambda x: [1.0], lambda x: [x[0]], 0.1, 0.1, [[-5, 5]]),
    "luo2d_kpi": (
        lambda x: [-x[0] + x[1], -0.5 * (x[0] + x[1]) + 0.5 * x[0] ** 2 * x[1]], lambda x: [0.0, x[0]],
        lambda x: [0.0, x[0]], 0.1, 1.0, [[-2, 2], [-2, 2]],
    ),
}


@pytest.mark.parametrize("name", sorted(BENCHMARK_TABLE))
def test_benchmark_table_definitions(name):
    f, g, nz, sigma, r, box = BENCHMARK_TABLE[name]
    s = get_system(name)
    assert s.name == name and s.sigma == sigma and s.r == r and s.m == 1 and s.p == 1
    assert s.box.tolist() == [[float(a), float(b)] for a, b in box]
    x = _points(s, 50)
    xs = x.numpy()
    np.testing.assert_allclose(s.f(x).numpy(), np.array([f(v) for v in xs]), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(s.g(x)[:, :, 0].numpy(), np.array([g(v) for v in xs]), rtol=0, atol=0)
    np.testing.assert_allclose(s.noise(x)[:, :, 0].numpy(), np.array([nz(v) for v in xs]), rtol=0, atol=0)
    np.testing.assert_allclose(s.diffusion(x)[:, :, 0].numpy(), sigma * np.array([nz(v) for v in xs]))
    np.testing.assert_allclose(s.q(x).numpy(), (xs**2).sum(1), rtol=1e-14)
    u = torch.randn(50, 1, generator=GEN)
    np.testing.assert_allclose(s.running_cost(x, u).numpy(), (xs**2).sum(1) + r * u[:, 0].numpy() ** 2, rtol=1e-14)
    drift = np.array([np.array(f(v)) + np.array(g(v)) * uu for v, uu in zip(xs, u[:, 0].numpy(), strict=True)])
    np.testing.assert_allclose(s.drift(x, u).numpy(), drift, rtol=1e-13, atol=1e-14)
    assert s.q_matrix is not None and torch.equal(s.q_matrix, torch.eye(s.n))
    assert float(s.q(torch.zeros(1, s.n))) == 0.0


def test_classes_match_registry_and_overrides():
    assert {k: type(get_system(k)) for k in SYSTEMS} == {
        "scalar_pf": ScalarPF, "duffing_pf": DuffingPF, "vdp3_pf": VanDerPol3PF, "scalar_kpi": ScalarKPI,
        "luo2d_kpi": Luo2dKPI, "double_well_discounted": DoubleWellDiscounted, "rotor4d": Rotor4D,
        "rotor6d": Rotor6D,
    }
    s = get_system("scalar_pf", sigma=0, r=2.0)
    assert s.sigma == 0.0 and s.r == 2.0 and s.analytic_exact
    assert not get_system("scalar_pf").analytic_exact
    with pytest.raises(ValidationError, match="name must be one of"):
        get_system("duffing")
    with pytest.raises(ValidationError, match="overrides for 'vdp3_pf'"):
        get_system("vdp3_pf", a=1.0)


def test_linearization_by_hand():
    A, B = get_system("duffing_pf").linearization()
    assert torch.allclose(A, torch.tensor([[0.0, 1.0], [1.0, -0.5]])) and torch.equal(B, torch.tensor([[0.0], [1.0]]))
    A, B = get_system("vdp3_pf").linearization()
    assert torch.allclose(A, torch.tensor([[0.0, 1, 0], [-1, 1, -1], [0, 0, 1]]))
    assert torch.equal(B, torch.tensor([[0.0], [0.0], [0.5]]))
    A, B = get_system("luo2d_kpi").linearization()
    assert torch.allclose(A, torch.tensor([[-1.0, 1.0], [-0.5, -0.5]])) and torch.equal(B, torch.zeros(2, 1))
    A, B = get_system("scalar_pf").linearization()
    assert A.item() == 0.0 and B.item() == 1.0
    C = get_system("duffing_pf").noise_linearization()
    assert torch.allclose(C, torch.tensor([[[0.0, 0.0], [0.5, 0.0]]]))
    A, B = LinearSDE(A=[[0.3, 2.0], [-1.0, 0.0]], B=[[1.0, 0.0], [0.5, 2.0]]).linearization()
    assert torch.allclose(A, torch.tensor([[0.3, 2.0], [-1.0, 0.0]]))
    assert torch.allclose(B, torch.tensor([[1, 0], [0.5, 2]]))


# ---------------------------------------------------------------------------------------------------------------
# closed forms: scalar cubic
# ---------------------------------------------------------------------------------------------------------------


def test_scalar_value_spec_numbers():
    s = get_system("scalar_pf", sigma=0.0)
    v = s.analytic_value(torch.tensor([[1.0], [2.0], [3.0], [-2.0]]))
    np.testing.assert_allclose(v.numpy(), [1.00502, 4.08107, 9.41714, 4.08107], atol=6e-6)


@pytest.mark.parametrize("a, r", [(0.01, 1.0), (0.01, 0.1), (0.5, 2.0), (-0.05, 1.0), (0.0, 0.3)])
def test_scalar_value_matches_quadrature(a, r):
    s = ScalarCubic(a=a, sigma=0.0, r=r)
    xs = [-7.0, -2.5, -0.3, 0.4, 1.0, 3.0, 9.0]

    def dv(z):  # V' = 2 r (a z^3 + z sqrt(a^2 z^4 + 1/r)), written independently
        return 2 * r * (a * z**3 + z * math.sqrt(a * a * z**4 + 1 / r))

    ref = [scipy.integrate.quad(dv, 0.0, z, epsabs=1e-13, epsrel=1e-13)[0] for z in xs]
    got = s.analytic_value(torch.tensor(xs).reshape(-1, 1)).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-10)


@pytest.mark.parametrize("system", [ScalarPF(sigma=0.0), ScalarKPI(sigma=0.0), ScalarCubic(a=-0.05, sigma=0.0, r=0.7)])
def test_scalar_closed_form_solves_hjb(system):
    x = _points(system, 100).requires_grad_(True)
    V = system.analytic_value(x)
    (grad_v,) = torch.autograd.grad(V.sum(), x)
    x = x.detach()
    u = system.analytic_policy(x)
    g = system.g(x)
    # u* = -(1/2r) g' V'
    u_hjb = -torch.einsum("bnm,bn->bm", g, grad_v) / (2 * system.r)
    assert torch.allclose(u, u_hjb, rtol=1e-10, atol=1e-10)
    res = system.q(x) + (grad_v * system.drift(x, u)).sum(1) + system.r * (u**2).sum(1)
    scale = 1.0 + system.q(x)
    assert (res.abs() / scale).max() < 1e-9
    # the paper's printed sign (u = -a x^3 + x sqrt(...)) does not solve the HJB: the check can fail
    a = system.a
    u_paper = -a * x**3 + x * torch.sqrt(a * a * x**4 + 1 / system.r)
    res_paper = system.q(x) + (grad_v * system.drift(x, u_paper)).sum(1) + system.r * (u_paper**2).sum(1)
    assert (res_paper.abs() / scale).max() > 1.0


def test_scalar_policy_sign_and_large_x_stability():
    s = ScalarCubic(a=-0.2, sigma=0.0, r=1.0)
    x = torch.tensor([[1e3], [-1e3]])
    # a < 0: u* = -x c / (sqrt(a^2 x^4 + c) - a x^2) ~ -x / (2 |a| x^2): no cancellation to zero
    u = s.analytic_policy(x)[:, 0]
    ref = -x[:, 0] * 1.0 / (math.sqrt(0.04 * 1e12 + 1) + 0.2 * 1e6)
    assert torch.allclose(u, ref, rtol=1e-12)


# ---------------------------------------------------------------------------------------------------------------
# closed forms: luo2d
# ---------------------------------------------------------------------------------------------------------------


def test_luo2d_closed_form_solves_hjb_and_g_matters():
    s = Luo2dKPI(sigma=0.0)
    assert s.analytic_exact and not Luo2dKPI().analytic_exact
    x = _points(s, 200).requires_grad_(True)
    V = s.analytic_value(x)
    (grad_v,) = torch.autograd.grad(V.sum(), x)
    x = x.detach()
    assert torch.allclose(V.detach(), 0.5 * x[:, 0] ** 2 + x[:, 1] ** 2)
    u = s.analytic_policy(x)
    assert torch.allclose(u[:, 0], -x[:, 0] * x[:, 1])
    assert torch.allclose(u, -torch.einsum("bnm,bn->bm", s.g(x), grad_v) / (2 * s.r), atol=1e-14)
    res = s.q(x) + (grad_v * s.drift(x, u)).sum(1) + s.r * (u**2).sum(1)
    assert res.abs().max() < 1e-12
    # with g = (0, 1) (the paper) V* is not the value: q + V'f = x1^2 x2^2 is no longer cancelled by
    # -(1/4r)|g'V'|^2 = -x1^2 x2^2; the minimised residual is x1^2 x2^2 - x2^2
    # (paper correction 2, docs/THEORY.md#correction-2)
    f = s.f(x)
    assert torch.allclose(s.q(x) + (grad_v * f).sum(1), x[:, 0] ** 2 * x[:, 1] ** 2, atol=1e-12)
    u1 = -x[:, 1]  # -(1/2r) g'V' with g = (0, 1)
    res1 = s.q(x) + (grad_v * f).sum(1) + grad_v[:, 1] * u1 + u1**2
    assert torch.allclose(res1, x[:, 0] ** 2 * x[:, 1] ** 2 - x[:, 1] ** 2, atol=1e-12)


def test_luo2d_and_nonlinear_without_closed_form_raise():
    with pytest.raises(NotImplementedError, match="r = 1"):
        Luo2dKPI(r=2.0).analytic_value(torch.zeros(1, 2))
    with pytest.raises(NotImplementedError, match="r = 1"):
        Luo2dKPI(r=2.0).analytic_policy(torch.zeros(1, 2))
    for name in ("duffing_pf", "vdp3_pf"):
        s = get_system(name)
        with pytest.raises(NotImplementedError):
            s.analytic_policy(torch.zeros(1, s.n))
        with pytest.raises(NotImplementedError):
            s.analytic_value(torch.zeros(1, s.n))


# ---------------------------------------------------------------------------------------------------------------
# stochastic Riccati
# ---------------------------------------------------------------------------------------------------------------


# the last case: the deterministic gain (K = 1 + sqrt 2) is not mean-square stabilising (2 (1 - K) + 4 > 0),
# so the solver's fixed-point phase has to run before Newton
@pytest.mark.parametrize(
    "a, b, s, q, r",
    [(0.0, 1.0, 0.5, 1.0, 1.0), (0.7, 2.0, 0.9, 3.0, 0.4), (-1.0, 0.5, 0.2, 1, 2), (1.0, 1.0, 2.0, 1.0, 1.0)],
)
def test_scalar_stochastic_riccati_closed_form(a, b, s, q, r):
    # 2 a P + s^2 P + q - b^2 P^2 / r = 0, positive root
    h = r * (2 * a + s * s) / (2 * b * b)
    P_ref = h + math.sqrt(h * h + q * r / (b * b))
    sys = LinearSDE(A=a, B=b, Q=q, r=r, sigma=s, noise="multiplicative")
    assert sys.riccati_P.item() == pytest.approx(P_ref, rel=1e-11)
    assert sys.lqr_gain.item() == pytest.approx(b * P_ref / r, rel=1e-11)


def test_scalar_pf_stochastic_lqr():
    K, P = get_system("scalar_pf").stochastic_lqr()
    ref = 0.125 + math.sqrt(0.125**2 + 1.0)  # P^2 - 0.25 P - 1 = 0
    assert P.item() == pytest.approx(ref, rel=1e-12) and K.item() == pytest.approx(ref, rel=1e-12)


def test_multivariate_stochastic_riccati_solves_stochastic_hjb():
    # unstable open loop, multiplicative noise strong enough to move P well away from the deterministic one
    A = [[0.0, 1.0], [-1.0, 0.5]]
    sys = LinearSDE(A=A, B=[[0.0], [1.0]], Q=[[2.0, 0.3], [0.3, 1.0]], r=0.5, sigma=0.8,
                    noise_matrix=[[1.0, 0.0], [0.5, 1.0]])
    _, P_det = solve_stochastic_care(torch.tensor(A), torch.tensor([[0.0], [1.0]]), sys.q_matrix, 0.5)
    assert (sys.riccati_P - P_det).abs().max() > 0.5
    x = _points(sys, 40).requires_grad_(True)
    V = sys.analytic_value(x)
    (grad_v,) = torch.autograd.grad(V.sum(), x, create_graph=True)
    H = torch.stack([torch.autograd.grad(grad_v[:, i].sum(), x, retain_graph=True)[0] for i in range(2)], dim=1)
    x, grad_v, H = x.detach(), grad_v.detach(), H.detach()
    u = sys.analytic_policy(x)
    assert torch.allclose(u, -torch.einsum("bnm,bn->bm", sys.g(x), grad_v) / (2 * sys.r), atol=1e-12)
    D = sys.diffusion(x)  # (B, n, p)
    gen = 0.5 * torch.einsum("bij,bik,bjk->b", H, D, D)  # (1/2) tr(D D' Hess V)
    res = sys.q(x) + (grad_v * sys.drift(x, u)).sum(1) + sys.r * (u**2).sum(1) + gen
    assert res.abs().max() < 1e-9 * (1 + sys.q(x).max())


def test_riccati_not_stabilisable_raises():
    with pytest.raises(SolverError, match="stabilis"):
        _ = LinearSDE(A=[[1.0, 0.0], [0.0, 1.0]], B=[[1.0], [0.0]]).riccati_P
    # stabilisable without noise, but the uncontrolled x2 (drift -0.1 x2, noise 2 x2 dW) has
    # d E x2^2 / dt = (2 (-0.1) + 4) E x2^2: not mean-square stabilisable
    with pytest.raises(SolverError, match="mean-square"):
        _ = LinearSDE(A=[[0.0, 0.0], [0.0, -0.1]], B=[[1.0], [0.0]], sigma=2.0, noise_matrix=[[0, 0], [0, 1.0]],
                  ).riccati_P


def test_ornstein_uhlenbeck_closed_forms():
    o = OrnsteinUhlenbeck(theta=2.0, sigma=0.7)
    # -2 theta P + 1 - P^2 = 0
    P = -2.0 + math.sqrt(5.0)
    assert o.riccati_P.item() == pytest.approx(P, rel=1e-12)
    assert o.average_cost_rate == pytest.approx(0.49 * P, rel=1e-12)
    mean, var = o.transition_moments(torch.tensor([[1.5]]), 0.1, u=torch.tensor([[2.0]]))
    e = math.exp(-0.2)
    assert mean.item() == pytest.approx(e * 1.5 + (1 - e) / 2.0 * 2.0, rel=1e-14)
    assert var.item() == pytest.approx(0.49 * (1 - e * e) / 4.0, rel=1e-14)
    assert OrnsteinUhlenbeck(n=3).p == 3 and OrnsteinUhlenbeck(n=3).noise(torch.zeros(2, 3)).shape == (2, 3, 3)


# ---------------------------------------------------------------------------------------------------------------
# user systems and error paths
# ---------------------------------------------------------------------------------------------------------------


class _Pendulum(ControlAffineSDE):
    def __init__(self) -> None:
        super().__init__(n=2, m=2, p=1, sigma=0.1, r=1.0, box=[[-3, 3], [-3, 3]], name="pend", q_matrix=None)

    def f(self, x):
        return torch.stack((x[:, 1], -torch.sin(x[:, 0])), dim=-1)

    def g(self, x):
        return torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2)

    def noise(self, x):
        return torch.ones(x.shape[0], 2, 1, dtype=x.dtype)

    def q(self, x):
        return 1 - torch.cos(x[:, 0]) + 0.5 * x[:, 1] ** 2


def test_user_system_multi_input():
    s = _Pendulum()
    x = torch.tensor([[0.5, -1.0]])
    u = torch.tensor([[1.0, 2.0]])
    assert torch.allclose(s.drift(x, u), torch.tensor([[-1.0 + 1.0, -math.sin(0.5) + 2.0]]))
    assert s.running_cost(x, u).item() == pytest.approx(1 - math.cos(0.5) + 0.5 + 5.0)
    A, B = s.linearization()
    assert torch.allclose(A, torch.tensor([[0.0, 1.0], [-1.0, 0.0]])) and torch.equal(B, torch.eye(2))
    _, P = s.stochastic_lqr()  # Q from the Hessian of q: diag(0.5, 0.5)
    _, P_ref = solve_stochastic_care(A, B, 0.5 * torch.eye(2), 1.0)
    assert torch.allclose(P, P_ref)


@pytest.mark.parametrize(
    "make, msg",
    [
        (lambda: ScalarPF(r=0.0), "r must be finite and > 0"),
        (lambda: ScalarPF(r=-1.0), "r must be finite and > 0"),
        (lambda: ScalarPF(sigma=-0.1), "sigma must be finite and >= 0"),
        (lambda: ScalarPF(sigma=float("nan")), "sigma must be finite"),
        (lambda: ScalarPF(box=(3.0, -3.0)), "box must have low < high"),
        (lambda: DuffingPF(box=[[-2, 2]]), "box must have n = 2 rows"),
        (lambda: ScalarCubic(a=float("inf")), "a must be finite"),
        (lambda: ScalarCubic(a="x"), "a must be a real number"),
        (lambda: DuffingPF(damping=float("nan")), "damping must be finite"),
        (lambda: VanDerPol3PF(input_gain=None), "input_gain must be a real number"),
        (lambda: DuffingPF(Q=[[1.0, 0.0], [0.0, -1.0]]), "Q must be positive semidefinite"),
        (lambda: DuffingPF(Q=[[1.0, 1.0], [0.0, 1.0]]), "Q must be symmetric"),
        (lambda: LinearSDE(A=[[1.0, 2.0]]), "A must be square"),
        (lambda: LinearSDE(A=[[1.0, 0], [0, 1]], B=[[1.0, 0, 0]]), "B must have shape"),
        (lambda: LinearSDE(noise="colored"), "noise must be 'multiplicative' or 'additive'"),
        (lambda: LinearSDE(A=[[0.0, 1], [0, 0]], B=[1.0, 1.0], noise_matrix=[[1.0]]), "noise_matrix must have"),
        (lambda: LinearSDE(A=float("nan")), "A must be finite"),
        (lambda: OrnsteinUhlenbeck(theta=0.0), "theta must be finite and > 0"),
        (lambda: OrnsteinUhlenbeck(n=0), "n must be >= 1"),
        (lambda: ControlAffineSDE(n=1, m=0, p=1, sigma=0, r=1, box=(0, 1)), "m must be >= 1"),
    ],
)
def test_constructor_errors(make, msg):
    with pytest.raises(ValidationError, match=msg):
        make()


def test_evaluation_errors():
    s = get_system("duffing_pf")
    good = torch.zeros(3, 2)
    with pytest.raises(ValidationError, match="x contains NaN or inf in 1 of 3 rows"):
        s.drift(torch.tensor([[0.0, 0.0], [float("nan"), 0.0], [0.0, 0.0]]), torch.zeros(3, 1))
    with pytest.raises(ValidationError, match="x must have n = 2 columns"):
        s.diffusion(torch.zeros(3, 3))
    with pytest.raises(ValidationError, match=r"x must be a floating tensor of shape \(B, 2\)"):
        s.f(torch.zeros(3, 3))
    with pytest.raises(ValidationError, match="x must be a floating tensor"):
        s.running_cost(torch.zeros(3, 2, dtype=torch.long), torch.zeros(3, 1))
    with pytest.raises(ValidationError, match=r"u must have shape \(3, 1\)"):
        s.drift(good, torch.zeros(3, 2))
    with pytest.raises(ValidationError, match="u contains NaN"):
        s.running_cost(good, torch.full((3, 1), float("inf")))
    with pytest.raises(ValidationError, match="x contains NaN"):
        ScalarPF().analytic_value(torch.tensor([[float("nan")]]))
    with pytest.raises(ValidationError, match="x must have shape"):
        ScalarPF().analytic_policy(torch.zeros(4))
    with pytest.raises(ValidationError, match="R must be a positive definite"):
        solve_stochastic_care(torch.zeros(1, 1), torch.ones(1, 1), torch.ones(1, 1), 0.0)
    with pytest.raises(ValidationError, match="C must have shape"):
        solve_stochastic_care(torch.zeros(2, 2), torch.ones(2, 1), torch.eye(2), 1.0, C=torch.zeros(1, 3, 3))
    with pytest.raises(NotImplementedError, match="must implement f"):
        ControlAffineSDE(n=1, m=1, p=1, sigma=0, r=1, box=(0, 1)).f(torch.zeros(1, 1))
    with pytest.raises(NotImplementedError, match="must implement q"):
        ControlAffineSDE(n=1, m=1, p=1, sigma=0, r=1, box=(0, 1)).q(torch.zeros(1, 1))
