"""The wide-stencil grid reference (any diffusion) against closed forms, Kushner's scheme and the judge.

Truth from outside the code: the discounted Riccati closed forms of linear SDEs with additive noise,
``V*(x) = x'Px + sigma^2 tr(G'PG) / gamma``, ``u* = -(1/r) B'Px``, with ``P`` from the Riccati equation with
``A - (gamma / 2) I`` (computed independently below for the 1-D case), and, on a diagonally dominant problem, the
Kushner scheme of :mod:`sdeoc_torch.reference`.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

import sdeoc_torch as sc
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.pipelines import EvaluationConfig, Pipeline
from sdeoc_torch.reference import CrossDiffusionError, HJBSolution, _grid_box, solve_hjb_grid
from sdeoc_torch.reference_wide import (
    WideHJBSolution,
    _corners,
    _WideChain,
    default_stencil,
    solve_hjb_wide,
    solve_reference,
)
from sdeoc_torch.systems import DoubleWellDiscounted, LinearSDE, get_system

F64 = torch.float64
# a constant diffusion a = G G' with a_12 > a_11: not diagonally dominant on any grid with h_1 = h_2
A_CROSS = np.array([[0.5, 0.6], [0.6, 1.0]])


def _linear_2d() -> LinearSDE:
    """Open-loop unstable in x1, input on x2 only, correlated additive noise; sigma = 0.5 keeps the closed-loop
    spread well inside the reflecting wall of the grid box [-4, 4]^2 (margin 1), so the wall's bias on D is small."""
    G = np.linalg.cholesky(A_CROSS)
    return LinearSDE(A=[[0.3, 1.0], [-0.5, -0.4]], B=[[0.0], [1.0]], r=1.0, sigma=0.5, noise="additive",
                     noise_matrix=G.tolist(), box=[[-2.0, 2.0], [-2.0, 2.0]], discount=1.0)


class _MildCrossDoubleWell(DoubleWellDiscounted):
    """double_well_discounted with a cross term small enough for Kushner's scheme on a square grid:
    noise ``[[0.7, 0.1 x1], [0, 0.5]]`` (``|a_12| = 0.05 |x1| <= 0.2 < a_22 = 0.25`` on the grid box)."""

    def noise(self, x: torch.Tensor) -> torch.Tensor:
        out = super().noise(x)
        out[:, 0, 1] = 0.1 * x[:, 0]
        return out


# ---------------------------------------------------------------------------------------------------------------
# the stencil
# ---------------------------------------------------------------------------------------------------------------


def test_corner_weights_reproduce_multilinear_functions() -> None:
    axes = [np.linspace(-1.0, 1.0, 5), np.linspace(-2.0, 2.0, 9)]
    shape = (5, 9)
    X = np.stack([m.reshape(-1) for m in np.meshgrid(*axes, indexing="ij")], axis=1)
    y = np.random.default_rng(0).uniform([-1, -2], [1, 2], size=(200, 2))
    corners = _corners(y, axes, shape)
    total = sum(w for _, w in corners)
    np.testing.assert_allclose(total, 1.0, rtol=0, atol=1e-14)
    assert all((w >= 0).all() for _, w in corners)
    for fn in (lambda z: 1 + 2 * z[:, 0] - z[:, 1], lambda z: z[:, 0] * z[:, 1]):
        vals = fn(X)
        np.testing.assert_allclose(sum(w * vals[i] for i, w in corners), fn(y), rtol=0, atol=1e-12)


def test_generator_is_exact_on_bilinear_and_linear_functions() -> None:
    """Away from the edge, the chain's generator applied to x1 x2 is b1 x2 + b2 x1 + a_12 exactly (bilinear
    interpolation is exact for it, the upwinded differences of a bilinear function are exact), and rows sum to 0."""
    s = _linear_2d()
    chain = _WideChain(s, [41, 41], _grid_box(s, None, 1.0), 10**6, None)
    U = -0.3 * chain.X[:, :1]
    off, out = chain.generator(U, absorbing=False)
    X = chain.X
    b = chain.drift(U)
    inner = (np.abs(X) <= 4.0 - chain.stencil - 2 * chain.hs.max()).all(axis=1)
    a12 = float((0.5**2) * A_CROSS[0, 1])
    for V, exact in ((X[:, 0] * X[:, 1], b[:, 0] * X[:, 1] + b[:, 1] * X[:, 0] + a12),
                     (2 * X[:, 0] - X[:, 1], 2 * b[:, 0] - b[:, 1])):
        LV = off @ V - out * V
        np.testing.assert_allclose(LV[inner], exact[inner], rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(off.sum(axis=1)).ravel(), out, rtol=1e-12, atol=1e-12)
    assert off.min() >= 0  # monotone: every rate non-negative
    assert chain.stencil == pytest.approx(default_stencil(chain.axes)) == pytest.approx(math.sqrt(0.2))


# ---------------------------------------------------------------------------------------------------------------
# closed forms
# ---------------------------------------------------------------------------------------------------------------


def test_1d_discounted_lq_converges_first_order() -> None:
    """dx = (0.5 x + u) dt + 0.4 dW, gamma = 0.8: V* = p x^2 + 0.16 p / 0.8, p from 2 (0.5 - 0.4) p + 1 - p^2 = 0."""
    s = LinearSDE(A=0.5, B=1.0, Q=1.0, r=1.0, sigma=0.4, noise="additive", box=[[-2.0, 2.0]], discount=0.8)
    p = 0.1 + math.sqrt(0.01 + 1.0)
    x = torch.linspace(-1.5, 1.5, 31, dtype=F64)[:, None]
    v_star, u_star = p * x[:, 0] ** 2 + 0.16 * p / 0.8, -p * x[:, 0]
    errs = []
    for num in (201, 401, 801):
        sol = solve_hjb_wide(s, num=num)
        assert isinstance(sol, WideHJBSolution) and sol.converged and sol.residual < 1e-7
        errs.append((float(((sol.value(x) - v_star).abs() / v_star).max()),
                     float((sol.policy(x)[:, 0] - u_star).abs().max() / u_star.abs().max())))
    for (ev0, eu0), (ev1, eu1) in itertools.pairwise(errs):
        assert 1.6 < ev0 / ev1 < 2.4 and 1.6 < eu0 / eu1 < 2.4, errs
    assert errs[-1][0] < 0.01 and errs[-1][1] < 0.005


@pytest.fixture(scope="module")
def linear_2d_solutions() -> dict[int, WideHJBSolution]:
    s = _linear_2d()
    return {num: solve_hjb_wide(s, num=num) for num in (41, 81, 161)}


def test_kushner_refuses_the_cross_diffusion_and_auto_falls_back() -> None:
    s = _linear_2d()
    with pytest.raises(CrossDiffusionError, match="cross terms"):
        solve_hjb_grid(s, num=41)
    with pytest.raises(CrossDiffusionError, match="scheme='wide'"):
        solve_reference(s, num=41, scheme="kushner")
    sol = solve_reference(s, num=41)
    assert isinstance(sol, WideHJBSolution) and sol.summary()["scheme"] == "wide_stencil"
    assert sol.summary()["stencil"] == pytest.approx(sol.stencil)


def test_2d_cross_diffusion_lq_value_and_law_converge(linear_2d_solutions: dict) -> None:
    s = _linear_2d()
    g = torch.linspace(-1.0, 1.0, 21, dtype=F64)
    X = torch.cartesian_prod(g, g)
    v_star, u_star = s.analytic_value(X), s.analytic_policy(X)[:, 0]
    # the closed form, independently of LinearSDE: P solves P A' + A' P + I - P B B' P = 0 with A' = A - I / 2
    P = s.riccati_P.numpy()
    A_d = np.array([[0.3, 1.0], [-0.5, -0.4]]) - 0.5 * np.eye(2)
    Bm = np.array([[0.0], [1.0]])
    np.testing.assert_allclose(P @ A_d + A_d.T @ P + np.eye(2) - P @ Bm @ Bm.T @ P, 0.0, atol=1e-10)
    assert s.average_cost_rate == pytest.approx(0.25 * float(np.trace(A_CROSS @ P)), rel=1e-12)
    errs = []
    for num in (41, 81, 161):
        sol = linear_2d_solutions[num]
        assert sol.converged and sol.residual < 1e-7
        errs.append((float(((sol.value(X) - v_star).abs() / v_star).max()),
                     float(torch.linalg.norm(sol.policy(X)[:, 0] - u_star) / torch.linalg.norm(u_star))))
    for (ev0, eu0), (ev1, eu1) in itertools.pairwise(errs):
        assert ev0 / ev1 > 1.6 and eu0 / eu1 > 1.6, errs  # first order in h
    assert errs[-1][0] < 0.1 and errs[-1][1] < 0.03


def test_3d_cross_diffusion_lq_converges() -> None:
    """Three states, a correlated additive noise in all three (``a = 0.25 C``, C not diagonally dominant)."""
    C = np.array([[0.5, 0.6, 0.0], [0.6, 1.0, 0.3], [0.0, 0.3, 0.5]])
    s = LinearSDE(A=[[0.3, 1.0, 0.0], [-0.5, -0.4, 0.2], [0.0, 0.0, -1.0]], B=[[0.0], [1.0], [1.0]], r=1.0,
                  sigma=0.5, noise="additive", noise_matrix=np.linalg.cholesky(C).tolist(), box=[[-2.0, 2.0]] * 3,
                  discount=1.0)
    g = torch.linspace(-1.0, 1.0, 9, dtype=F64)
    X = torch.cartesian_prod(g, g, g)
    v_star, u_star = s.analytic_value(X), s.analytic_policy(X)
    errs = []
    for num in (13, 25):  # h = 2/3 and 1/3
        sol = solve_hjb_wide(s, num=num)
        assert sol.converged
        errs.append((_rel(sol.value(X), v_star), _rel(sol.policy(X), u_star)))
    assert errs[0][0] / errs[1][0] > 1.6 and errs[0][1] / errs[1][1] > 1.5, errs


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.linalg.norm(a - b) / torch.linalg.norm(b))


# ---------------------------------------------------------------------------------------------------------------
# against Kushner's scheme, a nonlinear discounted problem
# ---------------------------------------------------------------------------------------------------------------


def test_agrees_with_kushner_on_a_diagonally_dominant_nonlinear_problem() -> None:
    s = _MildCrossDoubleWell()
    g = torch.linspace(-1.5, 1.5, 7, dtype=F64)
    X = torch.cartesian_prod(g, g)
    diffs = []
    for num in (41, 81, 161):
        kushner, wide = solve_hjb_grid(s, num=num), solve_hjb_wide(s, num=num)
        assert kushner.summary()["scheme"] == "kushner" and wide.summary()["scheme"] == "wide_stencil"
        dv = float(((wide.value(X) - kushner.value(X)).abs() / kushner.value(X)).max())
        du = float(torch.linalg.norm(wide.policy(X) - kushner.policy(X)) / torch.linalg.norm(kushner.policy(X)))
        diffs.append((dv, du))
    for (dv0, du0), (dv1, du1) in itertools.pairwise(diffs):  # both converge to one solution, at first order
        assert dv0 / dv1 > 1.6 and du0 / du1 > 1.4, diffs
    assert diffs[-1][0] < 0.015 and diffs[-1][1] < 0.04, diffs


# ---------------------------------------------------------------------------------------------------------------
# the judge and bad input
# ---------------------------------------------------------------------------------------------------------------


def test_judge_uses_the_wide_reference_for_double_well_discounted() -> None:
    s = get_system("double_well_discounted")
    ref = solve_reference(s, num=41)
    assert isinstance(ref, WideHJBSolution)
    res = sc.evaluate_controllers(s, {"zero": lambda x: torch.zeros(x.shape[0], 1, dtype=x.dtype)}, n_paths=64,
                                  T=2.0, dt=0.01, seed=0, reference=ref)
    assert res.reference is not None and res.reference.solver["scheme"] == "wide_stencil"
    assert res["hjb_grid"].ratio == pytest.approx(1.0) and res["zero"].ratio > 1.0  # u = 0 is not optimal


def test_pipeline_reference_stage_uses_the_scheme_asked_for() -> None:
    s = _MildCrossDoubleWell()  # Kushner's scheme accepts it: "auto" gives Kushner's, "wide" the wide stencil
    for scheme, kind in (("auto", HJBSolution), ("wide", WideHJBSolution)):
        pipe = Pipeline()
        pipe._solve_reference(s, EvaluationConfig(hjb_num=21, hjb_scheme=scheme))
        assert type(pipe.reference) is kind and pipe.metrics["reference"]["scheme"] == kind.scheme
    with pytest.raises(ValidationError, match="hjb_scheme"):
        EvaluationConfig(hjb_scheme="upwind")


def test_bad_input() -> None:
    s = _linear_2d()
    with pytest.raises(ValidationError, match="scheme"):
        solve_reference(s, scheme="upwind")
    with pytest.raises(ValidationError, match="stencil"):
        solve_hjb_wide(s, num=21, stencil=0.0)
    big = LinearSDE(A=-np.eye(4), B=np.eye(4)[:, :1], sigma=0.1, noise="additive", discount=1.0)
    with pytest.raises(ValidationError, match="1 to 3 dimensions"):
        solve_hjb_wide(big, num=5)
