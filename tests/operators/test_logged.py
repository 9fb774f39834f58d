"""Generators from logged transitions (one successor per state, arbitrary inputs): truths from closed forms (the
generator of a linear SDE on {1, x, x^2}, additive and multiplicative noise, 1-D and 2-D with two inputs; the
expected one-step increment of the exact and the Euler-Maruyama samplers), numpy least squares of the same design,
today's designed-data gEDMD estimate, today's P-F form and mass correction, streaming invariance and bad input."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from sdeoc_torch.bases import GaussianRBF, Monomials
from sdeoc_torch.errors import IllConditionedWarning, ValidationError
from sdeoc_torch.operators import (
    TransitionAccumulator,
    estimate_generators,
    generators_from_grams,
    generators_from_transitions,
)
from sdeoc_torch.options import DataDesign, EstimationOptions
from sdeoc_torch.systems import LinearSDE
from sdeoc_torch.transitions import TransitionData, uniformising_weights

F64 = torch.float64


@dataclass(frozen=True)
class Log:
    """The duck type of a transition log (x (N, n), u (N, m), y (N, n), dt): what the estimator reads of a
    TransitionData, without its checks (to reach the estimator's own)."""

    x: torch.Tensor
    u: torch.Tensor
    y: torch.Tensor
    dt: float


def koopman(**kw) -> EstimationOptions:
    return EstimationOptions(estimator=kw.pop("estimator", "edmd"), mass_correction=False, **kw)


def signs(N: int, m: int, amplitude: float, gen: torch.Generator) -> torch.Tensor:
    """Inputs +-amplitude: u_j^2 is constant, so the one-step expectation of a quadratic stays in [psi, u psi]."""
    return amplitude * (2.0 * torch.randint(0, 2, (N, m), generator=gen, dtype=F64) - 1.0)


def design_and_targets(x: np.ndarray, u: np.ndarray, y: np.ndarray, dt: float, basis) -> tuple[np.ndarray, ...]:
    """numpy: the stacked regressors Z = [psi, u_j psi] and targets (psi(y) - psi(x)) / dt."""
    P = basis(torch.as_tensor(x)).numpy()
    Py = basis(torch.as_tensor(y)).numpy()
    Z = np.concatenate([P] + [u[:, j : j + 1] * P for j in range(u.shape[1])], axis=1)
    return Z, (Py - P) / dt


def sandwich_se(Z: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """numpy least squares W of T on Z and its heteroscedasticity-robust standard errors (same shape)."""
    W = np.linalg.lstsq(Z, T, rcond=None)[0]
    E = T - Z @ W
    Ci = np.linalg.inv(Z.T @ Z)
    se = np.empty_like(W)
    for k in range(T.shape[1]):
        meat = (Z * E[:, k : k + 1] ** 2).T @ Z
        se[:, k] = np.sqrt(np.diag(Ci @ meat @ Ci))
    return W, se


def stack(g) -> np.ndarray:
    return torch.cat([g.M0.unsqueeze(0), g.Mg]).reshape(-1, g.K).numpy()


# ---------------------------------------------------------------------------------------------------------- 1-D


def ou_log(a: float, b: float, s: float, dt: float, N: int, seed: int) -> Log:
    """Exact-in-distribution one-step samples of dx = (a x + b u) dt + s dW with u = +-1."""
    gen = torch.Generator().manual_seed(seed)
    x = 3.0 * torch.rand(N, 1, generator=gen, dtype=F64) - 1.5
    u = signs(N, 1, 1.0, gen)
    al = math.exp(a * dt)
    be = b * (al - 1.0) / a
    v = s * s * (al * al - 1.0) / (2.0 * a)
    y = al * x + be * u + math.sqrt(v) * torch.randn(N, 1, generator=gen, dtype=F64)
    return TransitionData(x, u, y, dt)


@pytest.mark.parametrize(("dt", "N"), [(0.02, 200_000), (0.005, 800_000)])
def test_ou_generator_from_exact_one_step_samples(dt: float, N: int) -> None:
    """L x = a x + b u, L x^2 = 2 x (a x + b u) + s^2 on {1, x, x^2}; the estimate is the exact one-step
    expectation to Monte Carlo error, and the generator to that plus its closed-form O(dt) bias."""
    a, b, s = -1.0, 0.5, 0.4
    basis = Monomials(1, (0, 2))
    log = ou_log(a, b, s, dt, N, seed=1)
    g = generators_from_transitions(log, basis, kind="koopman", estimation=koopman())
    assert g.kind == "koopman" and g.L0.shape == (3, 3) and g.Lg.shape == (1, 3, 3)
    gen = np.zeros((6, 3))  # rows: [psi; u psi] coefficients, columns: the observables 1, x, x^2
    gen[1, 1], gen[3, 1] = a, b
    gen[0, 2], gen[2, 2], gen[4, 2] = s * s, 2 * a, 2 * b
    al = math.exp(a * dt)
    be = b * (al - 1.0) / a
    v = s * s * (al * al - 1.0) / (2.0 * a)
    one_step = np.zeros((6, 3))  # (E[psi(y) | x, u] - psi(x)) / dt, exactly in the span since u^2 = 1
    one_step[1, 1], one_step[3, 1] = (al - 1) / dt, be / dt
    one_step[0, 2], one_step[2, 2], one_step[4, 2] = (be * be + v) / dt, (al * al - 1) / dt, 2 * al * be / dt
    _, se = sandwich_se(*design_and_targets(log.x.numpy(), log.u.numpy(), log.y.numpy(), dt, basis))
    est = stack(g)
    assert np.all(np.abs(est - one_step) <= 5 * se + 1e-9)
    assert np.all(np.abs(est - gen) <= np.abs(one_step - gen) + 5 * se + 1e-9)
    assert np.abs(one_step - gen).max() < dt * (abs(a) + abs(b) + s) ** 2  # the O(dt) bias: dt/2 L^2 psi + ...
    np.testing.assert_allclose(est[:, 0], 0.0, atol=1e-9)  # the constant's generator is zero


#: (a, b, c, dt) of the multiplicative-noise SDE dx = (a x + b u) dt + c x dW of :func:`multiplicative_log`
MULT = (-0.8, 1.2, 0.5, 0.01)


def multiplicative_log(N: int, seed: int) -> tuple[TransitionData, torch.Generator]:
    """N Euler-Maruyama steps of the MULT SDE from x ~ U[-1, 1], u = +-1; the generator, to draw more from it."""
    a, b, c, dt = MULT
    gen = torch.Generator().manual_seed(seed)
    x = 2.0 * torch.rand(N, 1, generator=gen, dtype=F64) - 1.0
    u = signs(N, 1, 1.0, gen)
    y = x + (a * x + b * u) * dt + c * x * math.sqrt(dt) * torch.randn(N, 1, generator=gen, dtype=F64)
    return TransitionData(x, u, y, dt), gen


def test_multiplicative_noise_generator_and_numpy_lstsq() -> None:
    """dx = a x dt + b u dt + c x dW by Euler-Maruyama: L x^2 = 2 a x^2 + 2 b x u + c^2 x^2 (+ the EM step's
    a^2 x^2 dt, 2 a b x u dt, b^2 u^2 dt, all in the span); the estimate equals numpy lstsq to 1e-10 and the two
    regression targets ("edmd", "gedmd") agree exactly on quadratics ((x + e)^2 - x^2 = 2 x e + e^2)."""
    a, b, c, dt = MULT
    log, _ = multiplicative_log(400_000, seed=2)
    x, u, y = log.x, log.u, log.y
    basis = Monomials(1, (0, 2))
    g = generators_from_transitions(log, basis, kind="koopman", estimation=koopman(), chunk_size=50_000)
    Z, T = design_and_targets(x.numpy(), u.numpy(), y.numpy(), dt, basis)
    W, se = sandwich_se(Z, T)
    np.testing.assert_allclose(stack(g), W, rtol=1e-10, atol=1e-10)
    one_step = np.zeros((6, 3))
    one_step[1, 1], one_step[3, 1] = a, b
    one_step[0, 2], one_step[2, 2], one_step[4, 2] = b * b * dt, 2 * a + c * c + a * a * dt, 2 * b + 2 * a * b * dt
    assert np.all(np.abs(stack(g) - one_step) <= 5 * se + 1e-9)
    assert abs(float(g.L0[2, 2]) - (2 * a + c * c)) < a * a * dt + 5 * se[2, 2]  # c^2 x^2 is in L x^2
    g2 = generators_from_transitions(log, basis, kind="koopman", estimation=koopman(estimator="gedmd"))
    np.testing.assert_allclose(stack(g2), stack(g), rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------------------------------------------------- 2-D


def test_two_states_two_inputs_against_closed_form_generator() -> None:
    """dx = (A x + B u) dt + s dW in 2-D with m = 2 (Euler-Maruyama, u_j = +-1): on the six monomials of degree
    <= 2 the estimate is the one-step expectation's regression (numpy, closed form of E[y_i y_j | x, u]) to Monte
    Carlo error, and that is the generator (closed form) to O(dt)."""
    A = np.array([[-1.0, 0.5], [-0.3, -0.8]])
    B = np.array([[1.0, 0.0], [0.5, 1.0]])
    s, dt, N = 0.3, 0.005, 400_000
    gen = torch.Generator().manual_seed(3)
    x = 2.0 * torch.rand(N, 2, generator=gen, dtype=F64) - 1.0
    u = signs(N, 2, 1.0, gen)
    xn, un = x.numpy(), u.numpy()
    mu = xn + (xn @ A.T + un @ B.T) * dt
    y = torch.as_tensor(mu) + s * math.sqrt(dt) * torch.randn(N, 2, generator=gen, dtype=F64)
    basis = Monomials(2, (0, 2))  # 1, x1, x2, x1^2, x1 x2, x2^2
    g = generators_from_transitions(TransitionData(x, u, y, dt), basis, kind="koopman", estimation=koopman())
    assert g.m == 2 and g.K == 6
    Z, T = design_and_targets(xn, un, y.numpy(), dt, basis)
    W, se = sandwich_se(Z, T)
    np.testing.assert_allclose(stack(g), W, rtol=1e-10, atol=1e-10)

    def observables(mean: np.ndarray, cov: float) -> np.ndarray:  # E[psi(y)] for y ~ N(mean, cov I)
        m1, m2 = mean[:, 0], mean[:, 1]
        return np.stack([np.ones_like(m1), m1, m2, m1 * m1 + cov, m1 * m2, m2 * m2 + cov], axis=1)

    expected = (observables(mu, s * s * dt) - observables(xn, 0.0)) / dt
    one_step = np.linalg.lstsq(Z, expected, rcond=None)[0]
    assert np.all(np.abs(stack(g) - one_step) <= 5 * se + 1e-9)
    b = xn @ A.T + un @ B.T  # the generator: b . grad psi + s^2 / 2 Laplacian psi, a quadratic in the span
    x1, x2, b1, b2 = xn[:, 0], xn[:, 1], b[:, 0], b[:, 1]
    Lpsi = np.stack([0 * x1, b1, b2, 2 * x1 * b1 + s * s, x2 * b1 + x1 * b2, 2 * x2 * b2 + s * s], axis=1)
    closed = np.linalg.lstsq(Z, Lpsi, rcond=None)[0]
    assert np.abs(Z @ closed - Lpsi).max() < 1e-9  # exactly representable: a closed form, not a fit
    assert np.abs(one_step - closed).max() < 10 * dt  # the EM step's (A x + B u)_i (A x + B u)_j dt
    assert np.all(np.abs(stack(g) - closed) <= np.abs(one_step - closed) + 5 * se + 1e-9)


# ------------------------------------------------------------------------------------- against designed data


def test_agrees_with_designed_data_gedmd_on_the_same_system() -> None:
    """Random inputs u ~ U(-2, 2) in the log; today's gEDMD on designed data (states on a grid, R successors,
    u = 0 and u = 1) of the same linear SDE: the two Koopman estimates agree within their Monte Carlo errors plus
    the log's Euler-Maruyama term dt (a x + b u)^2 in the x^2 row (its projection computed with numpy)."""
    a, b, s, dt = -1.0, 0.7, 0.5, 0.002
    system = LinearSDE(A=a, B=b, Q=1.0, r=1.0, sigma=s, noise="additive", box=[[-1.0, 1.0]])
    basis = Monomials(1, (0, 2))
    designed = []
    for seed in range(4):
        design = DataDesign(dt=dt, n_states=400, n_realizations=500, states="uniform", margin=0.0,
                            common_noise=False, excitation="step", amplitude=1.0, seed=seed)
        designed.append(stack(estimate_generators(system, basis, design, koopman(estimator="gedmd"),
                                                  kind="koopman")))
    D = np.stack(designed)
    N = 400_000
    gen = torch.Generator().manual_seed(5)
    x = 2.0 * torch.rand(N, 1, generator=gen, dtype=F64) - 1.0
    u = 4.0 * torch.rand(N, 1, generator=gen, dtype=F64) - 2.0
    y = x + (a * x + b * u) * dt + s * math.sqrt(dt) * torch.randn(N, 1, generator=gen, dtype=F64)
    g = generators_from_transitions(Log(x, u, y, dt), basis, kind="koopman", estimation=koopman())
    Z, T = design_and_targets(x.numpy(), u.numpy(), y.numpy(), dt, basis)
    _, se = sandwich_se(Z, T)
    em_term = np.zeros((6, 3))
    em_term[:, 2] = np.linalg.lstsq(Z, dt * (a * x.numpy()[:, 0] + b * u.numpy()[:, 0]) ** 2, rcond=None)[0]
    err = np.sqrt(se**2 + D.var(axis=0, ddof=1) / len(D))
    diff = stack(g) - em_term - D.mean(axis=0)
    assert np.all(np.abs(diff) <= 5 * err + 1e-9), np.abs(diff) / (err + 1e-300)
    assert abs(float(g.Lg[0, 0, 1]) - b) < 5 * se[3, 1]  # the control generator g . grad x = b


# ------------------------------------------------------------------------------------------------ P-F form


def _rbf_log(N: int = 60_000, seed: int = 7) -> Log:
    gen = torch.Generator().manual_seed(seed)
    x = 4.0 * torch.rand(N, 1, generator=gen, dtype=F64) - 2.0
    u = 2.0 * torch.rand(N, 1, generator=gen, dtype=F64) - 1.0
    dt = 0.01
    y = x + (-x + x**3 / 3 + u) * dt + 0.5 * x * math.sqrt(dt) * torch.randn(N, 1, generator=gen, dtype=F64)
    return Log(x, u, y, dt)


def test_pf_form_is_todays_dual_and_mass_correction() -> None:
    """kind "pf" equals what today's estimator path (generators_from_grams, "gedmd" moments) makes of the same
    Koopman generators: Lam^-1 L' Lam with Lam = basis.gram(), then the mass correction with basis.integral();
    the corrected generators conserve mass s'M = 0."""
    basis = GaussianRBF.grid([[-2.0, 2.0]], 9)
    log = _rbf_log()
    gk = generators_from_transitions(log, basis, kind="koopman", estimation=koopman(reg=1e-10))
    Lam, mass = basis.gram().detach().to(F64), basis.integral().detach().to(F64)
    units = torch.cat([gk.L0.unsqueeze(0), gk.L0.unsqueeze(0) + gk.Lg])  # u = 0 and the unit step
    eye = torch.eye(basis.K, dtype=F64).expand(2, basis.K, basis.K)
    for correct in (False, True):
        est = EstimationOptions(estimator="edmd", reg=1e-10, mass_correction=correct)
        gp = generators_from_transitions(log, basis, kind="pf", estimation=est)
        M0, Mg, _ = generators_from_grams(eye, units, Lam, log.dt, "pf", "gedmd", 0.0, mass if correct else None)
        np.testing.assert_allclose(gp.M0.numpy(), M0.numpy(), rtol=1e-9, atol=1e-9 * float(M0.abs().max()))
        np.testing.assert_allclose(gp.Mg.numpy(), Mg.numpy(), rtol=1e-9, atol=1e-9 * float(Mg.abs().max()))
        assert gp.kind == "pf" and gp.metadata["n_transitions"] == log.x.shape[0]
        if correct:
            assert float((mass @ gp.M0).abs().max()) < 1e-10 * float(gp.M0.abs().max())
            assert float((mass @ gp.Mg[0]).abs().max()) < 1e-10 * float(gp.Mg.abs().max())
            assert gp.estimator.endswith("+mass")


def test_ito_taylor_target_on_rbfs_is_the_bases_own_derivatives() -> None:
    """estimator "gedmd" on Gaussian RBFs (a closed form without the Hessian tensor): E[z d'] equals numpy's
    sum of z (J e + 1/2 e'He)' / dt with J, H from the basis' own jacobian/hessian, for per-centre widths."""
    gen = torch.Generator().manual_seed(8)
    centers = 4.0 * torch.rand(12, 2, generator=gen, dtype=F64) - 2.0
    basis = GaussianRBF(centers, 0.4 + torch.rand(12, 2, generator=gen, dtype=F64))
    x = 4.0 * torch.rand(500, 2, generator=gen, dtype=F64) - 2.0
    u = torch.randn(500, 1, generator=gen, dtype=F64)
    y = x + 0.1 * torch.randn(500, 2, generator=gen, dtype=F64)
    acc = TransitionAccumulator(basis, 1, 0.01, estimator="gedmd")
    acc.update(x, u, y)
    P, J, H = (t.detach().numpy() for t in (basis(x), basis.jacobian(x), basis.hessian(x)))
    e = (y - x).numpy()
    d = (np.einsum("bkn,bn->bk", J, e) + 0.5 * np.einsum("bkij,bi,bj->bk", H, e, e)) / 0.01
    Z = np.concatenate([P, u.numpy() * P], axis=1)
    np.testing.assert_allclose(acc.D.numpy(), Z.T @ d / 500, rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------------------- streaming, bad input


def test_chunking_and_merge_do_not_change_the_sums() -> None:
    basis = GaussianRBF.grid([[-2.0, 2.0]], 7)
    log = _rbf_log(5000)
    one = TransitionAccumulator(basis, 1, log.dt)
    one.update(log.x, log.u, log.y)
    small = TransitionAccumulator(basis, 1, log.dt, max_elements=100)
    left, right = TransitionAccumulator(basis, 1, log.dt), TransitionAccumulator(basis, 1, log.dt)
    small.update(log.x, log.u, log.y)
    left.update(log.x[:1234], log.u[:1234], log.y[:1234])
    right.update(log.x[1234:], log.u[1234:], log.y[1234:])
    left.merge(right)
    for acc in (small, left):
        assert acc.n_pairs == 5000
        torch.testing.assert_close(acc.C, one.C, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(acc.D, one.D, rtol=1e-12, atol=1e-12)


def test_weighted_regression_is_numpy_weighted_least_squares() -> None:
    """Transition weights w: the estimate is numpy's least squares of sqrt(w) T on sqrt(w) Z (to 1e-10), whatever the
    chunking; equal weights give the unweighted estimate; bad weights are refused."""
    dt, N = MULT[3], 50_000
    log, gen = multiplicative_log(N, seed=7)
    x, u, y = log.x, log.u, log.y
    basis = Monomials(1, (0, 3))
    w = 0.2 + torch.rand(N, generator=gen, dtype=F64) * (1.0 + 3.0 * x[:, 0].abs())
    g = generators_from_transitions(log, basis, kind="koopman", estimation=koopman(), chunk_size=7_000, weights=w)
    Z, T = design_and_targets(x.numpy(), u.numpy(), y.numpy(), dt, basis)
    root = np.sqrt(w.numpy())[:, None]
    W = np.linalg.lstsq(Z * root, T * root, rcond=None)[0]
    np.testing.assert_allclose(stack(g), W, rtol=1e-10, atol=1e-10)
    plain = generators_from_transitions(log, basis, kind="koopman", estimation=koopman())
    same = generators_from_transitions(log, basis, kind="koopman", estimation=koopman(),
                                       weights=torch.full((N,), 3.0, dtype=F64))
    np.testing.assert_allclose(stack(same), stack(plain), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValidationError, match="one entry per transition"):
        generators_from_transitions(log, basis, kind="koopman", estimation=koopman(), weights=w[:10])
    with pytest.raises(ValidationError, match="finite values >= 0"):
        generators_from_transitions(log, basis, kind="koopman", estimation=koopman(), weights=-w)


def test_uniformising_weights() -> None:
    """States crowded at one end of the box: the weights equalise the mass per cell up to the cap, have mean 1, and
    are 1 for states that are already uniform."""
    gen = torch.Generator().manual_seed(8)
    uniform = 4.0 * torch.rand(40_000, 2, generator=gen, dtype=F64) - 2.0
    w = uniformising_weights(uniform, [[-2.0, 2.0], [-2.0, 2.0]])
    assert abs(float(w.mean()) - 1.0) < 1e-12 and float((w - 1.0).abs().max()) < 0.6
    corner = 0.5 * torch.rand(40_000, 2, generator=gen, dtype=F64) - 2.0  # extra mass in one cell
    crowded = torch.cat([uniform, corner])
    w = uniformising_weights(crowded, [[-2.0, 2.0], [-2.0, 2.0]], cells=64, cap=20.0)
    cell = ((crowded + 2.0) / 0.5).floor().clamp(0, 7).long()
    flat = cell[:, 0] * 8 + cell[:, 1]
    mass = torch.zeros(64, dtype=F64).index_add_(0, flat, w)
    assert float(mass.max() / mass.min()) < 1.2  # about equal weighted mass in every cell
    lonely = torch.cat([uniform[uniform[:, 0] > -1.5], torch.tensor([[-1.9, -1.9]], dtype=F64)])  # one state in a cell
    w = uniformising_weights(lonely, [[-2.0, 2.0], [-2.0, 2.0]], cells=64, cap=20.0)
    ordinary = w[(lonely[:, 0] > 0.0) & (lonely[:, 0] < 0.5) & (lonely[:, 1] > 0.0) & (lonely[:, 1] < 0.5)]
    assert float(w[-1] / ordinary.median()) == pytest.approx(20.0, rel=0.1)  # capped, not 600 x the others
    with pytest.raises(ValidationError, match="low < high"):
        uniformising_weights(uniform, [[2.0, -2.0], [-2.0, 2.0]])


def test_rank_deficient_regression_gets_the_smallest_ridge() -> None:
    """x in {-1, 1} makes x^2 the constant: the stacked Gram is singular. With no ridge asked for, the regression
    takes lambda_max / 1e10 (warned, recorded) and still fits the data; a ridge that is given is kept, and a
    singular matrix with it refused."""
    a, b, dt, N = -0.5, 1.0, 0.01, 4000
    gen = torch.Generator().manual_seed(5)
    x = torch.where(torch.rand(N, 1, generator=gen) < 0.5, -1.0, 1.0).to(F64)
    u = signs(N, 1, 1.0, gen)
    y = x + (a * x + b * u) * dt
    log = TransitionData(x, u, y, dt)
    basis = Monomials(1, (0, 2))
    with pytest.warns(IllConditionedWarning, match="uses the ridge"):
        g = generators_from_transitions(log, basis, kind="koopman", estimation=koopman())
    diag = g.metadata["diagnostics"]
    assert diag["reg_auto"] > 0 and diag["cond"] <= 1.0001e10
    P, Py = basis(x), basis(y)
    fit = P + dt * (P @ g.L0 + u * (P @ g.Lg[0]))
    assert float((fit - Py).abs().max()) < 1e-6 * float(Py.abs().max())  # still reproduces the steps
    with pytest.raises(ValidationError, match="rank deficient"):
        generators_from_transitions(log, basis, kind="koopman", estimation=koopman(reg=1e-30))


def test_bad_input_says_what_to_change() -> None:
    basis = Monomials(1, (0, 2))
    log = _rbf_log(1000)
    with pytest.raises(ValidationError, match=r"N = 5 transitions are too few.*\(m \+ 1\) K = 6"):
        generators_from_transitions(Log(log.x[:5], log.u[:5], log.y[:5], 0.01), basis, kind="koopman",
                                    estimation=koopman())
    zero_u = Log(log.x, torch.zeros_like(log.u), log.y, 0.01)  # u psi vanishes: the inputs carry nothing
    with pytest.raises(ValidationError, match=r"zero in every transition.*inputs vary"):
        generators_from_transitions(zero_u, basis, kind="koopman", estimation=koopman())
    with pytest.raises(ValidationError, match="NSDMD"):
        generators_from_transitions(log, basis, kind="koopman", estimation=koopman(estimator="nsdmd"))
    with pytest.raises(ValidationError, match=r"basis\.gram"):
        generators_from_transitions(log, basis, kind="pf", estimation=koopman())
    with pytest.raises(ValidationError, match="mass correction applies to P-F"):
        generators_from_transitions(log, basis, kind="koopman",
                                    estimation=EstimationOptions(estimator="edmd", mass_correction=True))
    no_step = type("NoStep", (), {"x": log.x, "u": log.u, "y": log.y})()
    with pytest.raises(ValidationError, match="missing 'dt'"):
        generators_from_transitions(no_step, basis, kind="koopman", estimation=koopman())
    bad = log.y.clone()
    bad[3, 0] = float("nan")
    with pytest.raises(ValidationError, match="y holds NaN"):
        generators_from_transitions(Log(log.x, log.u, bad, 0.01), basis, kind="koopman", estimation=koopman())
    with pytest.raises(ValidationError, match="must match"):
        TransitionAccumulator(basis, 1, 0.01).update(log.x, log.u[:10], log.y)
