"""Grid HJB reference solver against closed forms, quadrature, Riccati equations and Monte Carlo on the true SDE."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy.integrate import quad

from sdeoc_torch.data import simulate
from sdeoc_torch.errors import DivergenceError, ValidationError
from sdeoc_torch.reference import GridInterpolant, grid_generator, solve_hjb_grid
from sdeoc_torch.systems import ControlAffineSDE, LinearSDE, ScalarCubic, get_system, solve_stochastic_care


def _x(*rows: float | tuple[float, ...]) -> torch.Tensor:
    return torch.tensor([r if isinstance(r, tuple) else (r,) for r in rows], dtype=torch.float64)


# ---------------------------------------------------------------------------------------------------------------
# 1-D closed forms
# ---------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cubic_det() -> dict[int, object]:
    sys_ = ScalarCubic(a=0.01, sigma=0.0, r=1.0, box=(-5.0, 5.0))
    return {num: solve_hjb_grid(sys_, num=num) for num in (401, 801, 1601)}


def _cubic_value(x: float, a: float = 0.01, r: float = 1.0) -> float:
    # V' = -2 r u*, u* = -a x^3 - x sqrt(a^2 x^4 + 1/r) (paper correction 1 (docs/THEORY.md#correction-1)), by
    # quadrature (independent of the code)
    return quad(lambda s: 2 * r * (a * s**3 + s * math.sqrt(a * a * s**4 + 1 / r)), 0.0, x)[0]


def test_cubic_quadrature_matches_correction_1_numbers() -> None:
    for x, v in ((1, 1.00502), (2, 4.08107), (3, 9.41714)):
        assert abs(_cubic_value(x) - v) < 1e-5


def test_scalar_deterministic_policy_and_value(cubic_det: dict) -> None:
    x = _x(1.0, 2.0, 3.0, -2.0)
    exact_v = torch.tensor([_cubic_value(abs(float(t))) for t in x[:, 0]], dtype=torch.float64)
    exact_u = -0.01 * x[:, 0] ** 3 - x[:, 0] * torch.sqrt(1e-4 * x[:, 0] ** 4 + 1.0)
    errs = []
    for num in (401, 801, 1601):
        sol = cubic_det[num]
        assert sol.converged and sol.residual < 1e-8
        u = sol.policy(x)[:, 0]
        # the policy is far more accurate than the value (the O(h) value error is nearly a constant shift)
        assert torch.allclose(u, exact_u, rtol=2e-4, atol=0)
        errs.append((sol.value(x) - exact_v).abs())
    # first-order upwind scheme: halving h halves the error
    for e_coarse, e_fine in itertools.pairwise(errs):
        ratio = e_coarse / e_fine
        assert bool(((ratio > 1.7) & (ratio < 2.3)).all()), ratio
    # Richardson extrapolation of the two finest grids removes the leading term
    v_rich = 2 * cubic_det[1601].value(x) - cubic_det[801].value(x)
    assert torch.allclose(v_rich, exact_v, rtol=1e-3)


def test_scalar_lq_multiplicative_noise_riccati() -> None:
    a, b, s, q, r = 0.5, 1.0, 0.6, 1.0, 0.5
    # V = p x^2 in q x^2 + min_u [r u^2 + (a x + b u) V'] + s^2 x^2 V'' / 2 = 0:
    # u = -b p x / r, and 2 a p + s^2 p + q - p^2 b^2 / r = 0 (positive root)
    k = 2 * a + s * s
    p = r * (k + math.sqrt(k * k + 4 * b * b * q / r)) / (2 * b * b)
    assert abs(2 * a * p + s * s * p + q - p * p * b * b / r) < 1e-12
    sys_ = LinearSDE(A=a, B=b, Q=q, r=r, sigma=s, box=[[-4.0, 4.0]])
    assert abs(float(sys_.riccati_P) - p) < 1e-10  # the systems module's Riccati solver agrees
    x = _x(1.0, 2.0, -1.5)
    sols = {num: solve_hjb_grid(sys_, num=num) for num in (801, 1601)}
    for sol in sols.values():
        gain = sol.policy(x)[:, 0] / x[:, 0]
        assert torch.allclose(gain, torch.full_like(gain, -b * p / r), rtol=1e-3)
    e_coarse = (sols[801].value(x) / x[:, 0] ** 2 - p).abs()
    e_fine = (sols[1601].value(x) / x[:, 0] ** 2 - p).abs()
    assert bool((e_fine < e_coarse).all())
    p_rich = (2 * sols[1601].value(x) - sols[801].value(x)) / x[:, 0] ** 2
    assert torch.allclose(p_rich, torch.full_like(p_rich, p), rtol=3e-3)


def test_input_bounds_closed_form() -> None:
    # x' = u, |u| <= 1, cost x^2 + u^2: u = -x for |x| <= 1, else -sign(x), and V = x^2 inside,
    # V(x) = 1 + int_1^|x| (s^2 + 1) ds outside (from x^2 + 1 - |V'| = 0)
    sys_ = ScalarCubic(a=0.0, sigma=0.0, r=1.0, box=(-3.0, 3.0))
    sols = {num: solve_hjb_grid(sys_, num=num, u_bounds=(-1.0, 1.0)) for num in (801, 1601)}
    x = _x(0.5, -0.8, 1.5, 2.0, -2.5)
    xs = x[:, 0].abs()
    v_exact = torch.where(xs <= 1, xs**2, 1 + (xs**3 - 1) / 3 + (xs - 1))
    u_exact = torch.where(xs <= 1, -x[:, 0], -torch.sign(x[:, 0]))
    for sol in sols.values():
        assert float(sol.U.abs().max()) <= 1.0 + 1e-12
        assert torch.allclose(sol.policy(x)[:, 0], u_exact, atol=2e-3)
    v_rich = 2 * sols[1601].value(x) - sols[801].value(x)
    assert torch.allclose(v_rich, v_exact, rtol=2e-3)


# ---------------------------------------------------------------------------------------------------------------
# the stochastic optimum of scalar_pf (benchmarks/REFERENCE.md), checked by Monte Carlo on the true SDE
# ---------------------------------------------------------------------------------------------------------------


def test_scalar_pf_stochastic_optimum_at_2() -> None:
    sys_ = get_system("scalar_pf")
    fine, coarse = solve_hjb_grid(sys_, num=1601), solve_hjb_grid(sys_, num=801)
    x = _x(2.0)
    v_rich = float(2 * fine.value(x) - coarse.value(x))
    u2 = float(fine.policy(x))
    # the prototype's V(2) ~ 4.66, u(2) ~ -2.39 (vs the deterministic 4.08 / -2.08; benchmarks/REFERENCE.md)
    assert abs(v_rich - 4.66) < 0.03 and abs(u2 + 2.39) < 0.01
    # Independent check: Monte Carlo cost of the grid policy from x0 = 2, and of the deterministic law on the same
    # noise. The grid policy must cost ~V(2), and less than the deterministic law.
    P, T, dt = 2000, 6.0, 5e-3
    x0 = x.expand(P, 1).clone()
    mc = simulate(sys_, fine.controller(), x0, T, dt, seed=11)
    det = simulate(sys_, sys_.analytic_policy, x0, T, dt, seed=11)
    assert not bool(mc.diverged.any()) and not bool(det.diverged.any())
    j, se = float(mc.cost.mean()), float(mc.cost.std() / math.sqrt(P))
    # EM bias at dt = 5e-3 and the truncation at T are below the MC standard error here
    assert abs(j - v_rich) < 4 * se + 0.02, (j, se, v_rich)
    d = det.cost - mc.cost
    assert float(d.mean()) > 3 * float(d.std() / math.sqrt(P)), (float(d.mean()), float(d.std()))


# ---------------------------------------------------------------------------------------------------------------
# 2-D
# ---------------------------------------------------------------------------------------------------------------


def test_luo2d_deterministic_closed_form() -> None:
    sys_ = get_system("luo2d_kpi", sigma=0.0)
    sols = {num: solve_hjb_grid(sys_, num=num, margin=0.5) for num in (41, 81)}
    x = torch.tensor([[1.0, 0.5], [0.5, -1.0], [-1.0, 1.0], [-0.7, -0.3]], dtype=torch.float64)
    v_exact = 0.5 * x[:, 0] ** 2 + x[:, 1] ** 2
    u_exact = -x[:, 0] * x[:, 1]
    errs = {num: (s.value(x) - v_exact).abs() for num, s in sols.items()}
    assert bool((errs[81] < 0.6 * errs[41]).all()), errs  # first order: ~halved
    v_rich = 2 * sols[81].value(x) - sols[41].value(x)
    assert torch.allclose(v_rich, v_exact, rtol=0.05)
    assert torch.allclose(sols[81].policy(x)[:, 0], u_exact, atol=0.03)
    assert float(sols[81].U.reshape(-1)[sols[81].V.reshape(-1).argmin()]) == 0.0  # origin: V = 0, u = 0


class _CorrelatedLinear(ControlAffineSDE):
    """dx = (A x + B u) dt + s sum_k C_k x dW_k with a(x) = s^2 [[|x|^2, c x1 x2], [c x1 x2, |x|^2]]: off-diagonal
    diffusion that is diagonally dominant everywhere (|c x1 x2| <= |x|^2 / 2), so the monotone cross scheme applies."""

    def __init__(self, A: np.ndarray, B: np.ndarray, s: float, c: float, box: float = 2.0) -> None:
        super().__init__(n=2, m=1, p=5, sigma=1.0, r=1.0, box=[[-box, box]] * 2, q_matrix=torch.eye(2))
        self.A_, self.B_ = torch.as_tensor(A), torch.as_tensor(B)
        e = np.eye(2)
        self.C = s * np.stack([math.sqrt(c) * e, [[0, 1], [0, 0]], [[0, 0], [1, 0]],
                               math.sqrt(1 - c) * np.diag([1.0, 0]), math.sqrt(1 - c) * np.diag([0, 1.0])])

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return x @ self.A_.T

    def g(self, x: torch.Tensor) -> torch.Tensor:
        return self.B_.expand(x.shape[0], 2, 1)

    def noise(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("kij,bj->bik", torch.as_tensor(self.C), x)


def test_generator_exact_on_quadratics_with_cross_diffusion() -> None:
    A = np.array([[-0.5, 1.0], [-1.0, -0.5]])
    B = np.array([[0.0], [1.0]])
    sys_ = _CorrelatedLinear(A, B, s=0.5, c=0.6)
    K, P = solve_stochastic_care(A, B, np.eye(2), 1.0, sys_.C)
    Kt = K.clone()
    X, L = grid_generator(sys_, num=(21, 17), margin=0.0, policy=lambda x: -x @ Kt.T)
    Pn = P.numpy()
    V = np.einsum("bi,ij,bj->b", X.numpy(), Pn, X.numpy())
    LV = L @ V
    Xn = X.numpy()
    b = Xn @ (A - B @ K.numpy()).T
    a = np.einsum("kij,bj,klm,bm->bil", sys_.C, Xn, sys_.C, Xn)  # sum_k (C_k x)(C_k x)'
    exact = np.einsum("bi,ij,bj->b", b, 2 * Pn, Xn) + 0.5 * np.einsum("bij,ji->b", a, 2 * Pn)
    h = np.array([4.0 / 20, 4.0 / 16])
    numerical_diffusion = np.sum(np.abs(b) * h * np.diag(Pn), axis=1)  # upwind: |b_d| h_d V_dd / 2
    interior = (np.abs(Xn[:, 0]) < 2 - 1e-9) & (np.abs(Xn[:, 1]) < 2 - 1e-9)
    assert interior.sum() == 19 * 15
    assert np.allclose(LV[interior], (exact + numerical_diffusion)[interior], rtol=1e-10, atol=1e-10)
    # generator of a reflecting chain: rows sum to zero, off-diagonals non-negative (monotone)
    assert np.allclose(np.asarray(L.sum(axis=1)).ravel(), 0.0, atol=1e-10)
    off = L - np.diag(L.diagonal())
    assert off.min() >= 0.0
    # and the HJB fixed point of the Riccati closed form: with HJB solved, V/(x'Px) close to 1 in the interior
    # and converging is in the benchmarks (first-order 2-D convergence needs grids too fine for the test suite)


def test_cross_diffusion_not_dominant_is_refused() -> None:
    class Skewed(ControlAffineSDE):
        def __init__(self) -> None:
            super().__init__(n=2, m=1, p=1, sigma=0.3, r=1.0, box=[[-1, 1], [-1, 1]], q_matrix=torch.eye(2))

        def f(self, x: torch.Tensor) -> torch.Tensor:
            return -x

        def g(self, x: torch.Tensor) -> torch.Tensor:
            return torch.ones(x.shape[0], 2, 1, dtype=x.dtype)

        def noise(self, x: torch.Tensor) -> torch.Tensor:
            return torch.stack([x[:, 0], 2 * x[:, 0]], dim=-1).unsqueeze(-1)  # a = s^2 x1^2 [[1, 2], [2, 4]]

    with pytest.raises(ValidationError, match="cross terms"):
        solve_hjb_grid(Skewed(), num=21)


# ---------------------------------------------------------------------------------------------------------------
# interpolation, controller use, errors
# ---------------------------------------------------------------------------------------------------------------


def test_interpolation_and_controller() -> None:
    sys_ = get_system("luo2d_kpi")
    sol = solve_hjb_grid(sys_, num=(21, 25), margin=0.0)
    g0, g1 = sol.grid
    assert g0.numel() == 21 and g1.numel() == 25 and float(g0[10]) == 0.0 and float(g1[12]) == 0.0
    X = torch.cartesian_prod(g0, g1)
    assert torch.allclose(sol.value(X), sol.V.reshape(-1), atol=1e-12)
    assert torch.allclose(sol.policy(X), sol.U.reshape(-1, 1), atol=1e-12)
    # bilinear between nodes: the midpoint of a cell is the mean of its four corners
    mid = torch.tensor([[(g0[3] + g0[4]) / 2, (g1[7] + g1[8]) / 2]], dtype=torch.float64)
    corners = sol.V[3:5, 7:9].mean()
    assert torch.allclose(sol.value(mid), corners.reshape(1))
    # outside the grid box: clamped to the edge
    far = torch.tensor([[10.0, 0.0]], dtype=torch.float64)
    edge = torch.tensor([[float(g0[-1]), 0.0]], dtype=torch.float64)
    assert torch.allclose(sol.value(far), sol.value(edge))
    ctrl = sol.controller()
    assert isinstance(ctrl, torch.nn.Module)
    assert ctrl(X[:5].float()).dtype == torch.float32 and ctrl(X[:5]).shape == (5, 1)
    with pytest.raises(ValidationError, match="x"):
        sol.value(torch.zeros(3, 3, dtype=torch.float64))
    with pytest.raises(ValidationError, match="values"):
        GridInterpolant(torch.zeros(1), torch.ones(1), (5,), torch.zeros(4, 1))
    s = sol.summary()
    assert s["shape"] == [21, 25] and s["converged"]


def test_argument_errors() -> None:
    sys_ = ScalarCubic(a=0.01, sigma=0.1, r=1.0, box=(-2.0, 2.0))
    bad = [
        (dict(num=3), "num"),
        (dict(num=(11, 11)), "num"),
        (dict(num=2.5), "num"),
        (dict(margin=-0.1), "margin"),
        (dict(box=(1.0, 2.0)), "origin"),
        (dict(box=(2.0, -2.0)), "box"),
        (dict(box=(-1.0, float("nan"))), "box"),
        (dict(u_bounds=(1.0, 2.0)), "u_bounds"),
        (dict(u_bounds=(1.0, -1.0)), "u_bounds"),
        (dict(u_bounds=(float("nan"), 1.0)), "u_bounds"),
        (dict(u_bounds=(-1.0,)), "u_bounds"),
        (dict(discount=-1.0), "discount"),
        (dict(continuation=(0.0, 1.0)), "continuation"),
        (dict(max_iter=0), "max_iter"),
        (dict(tol=0.0), "tol"),
        (dict(num=101, max_nodes=50), "max_nodes"),
        (dict(initial_policy=lambda x: torch.full((x.shape[0], 1), float("nan"))), "initial_policy"),
    ]
    for kw, word in bad:
        with pytest.raises(ValidationError, match=word):
            solve_hjb_grid(sys_, **({"num": 21} | kw))

    class NoQ:
        n, m, r, sigma, box = 1, 1, 1.0, 0.0, torch.tensor([[-1.0, 1.0]])

        def f(self, x: torch.Tensor) -> torch.Tensor:
            return x

        g = noise = f

    with pytest.raises(ValidationError, match="'q'"):
        solve_hjb_grid(NoQ(), num=21)

    class Inf(ScalarCubic):
        def f(self, x: torch.Tensor) -> torch.Tensor:
            return x / x.abs().amin()  # inf at the origin node

    with pytest.raises(ValidationError, match=r"system.f"):
        solve_hjb_grid(Inf(sigma=0.0, box=(-1.0, 1.0)), num=21)


def test_uncontrollable_unstable_system_raises_divergence() -> None:
    # x' = x with g = 0: no policy reaches the origin, the undiscounted evaluation is singular
    sys_ = LinearSDE(A=1.0, B=0.0, Q=1.0, r=1.0, sigma=0.0, box=[[-1.0, 1.0]])
    with pytest.raises(DivergenceError):
        solve_hjb_grid(sys_, num=21)
    # a positive final discount makes it well posed: V = int e^{-lam t} x(t)^2 dt with a reflecting wall
    sol = solve_hjb_grid(sys_, num=21, discount=1.0)
    assert sol.converged and float(sol.V.max()) > 0
