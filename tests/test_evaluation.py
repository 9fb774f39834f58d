"""Judging protocol against closed-form costs of linear feedback on a stochastic LQ problem, divergence accounting,
baselines against hand-derived Riccati solutions, and every error path."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from sdeoc_torch.errors import SolverError, ValidationError
from sdeoc_torch.evaluation import (
    BASELINES,
    REFERENCE_NAME,
    LinearFeedback,
    analytic_controller,
    baseline_controllers,
    evaluate_controllers,
    lqr_of_linearization,
)
from sdeoc_torch.reference import solve_hjb_grid
from sdeoc_torch.systems import LinearSDE, ScalarCubic, get_system

# dx = (a x + b u) dt + s x dW on D = [-L, L], cost q x^2 + r u^2
A_, B_, S_, Q_, R_, L_ = 0.5, 1.0, 0.6, 1.0, 0.5, 2.0


def _p_opt() -> float:
    k = 2 * A_ + S_ * S_
    return R_ * (k + math.sqrt(k * k + 4 * B_ * B_ * Q_ / R_)) / (2 * B_ * B_)


def _cost_coeff(gain: float, dt: float = 0.0) -> float:
    """J(x0) / x0^2 for u = -gain x. Continuous time (dt = 0): E x_t^2 = x0^2 exp(rate t), rate = 2 (a - b gain) + s^2,
    so J = (q + r gain^2) / -rate. Euler-Maruyama with the left-point cost rule, exactly: E x_{k+1}^2 =
    ((1 + lam dt)^2 + s^2 dt) E x_k^2, lam = a - b gain, so J = (q + r gain^2) / (-rate - lam^2 dt) (T -> inf)."""
    lam = A_ - B_ * gain
    rate = 2 * lam + S_ * S_
    assert rate < 0
    return (Q_ + R_ * gain * gain) / (-rate - lam * lam * dt)


DT = 5e-3


@pytest.fixture(scope="module")
def lq_result():
    sys_ = LinearSDE(A=A_, B=B_, Q=Q_, r=R_, sigma=S_, box=[[-L_, L_]])
    k_opt = B_ * _p_opt() / R_
    ref = solve_hjb_grid(sys_, num=1601)
    ctrls = {"optimal": LinearFeedback(torch.tensor([[k_opt]])), "double": LinearFeedback(torch.tensor([[2 * k_opt]]))}
    # T = 5: the truncated tail is exp(rate T) < 1e-6 of the cost for both gains
    res = evaluate_controllers(sys_, ctrls, n_paths=2000, T=5.0, dt=DT, seed=3, reference=ref, batch_size=1000)
    return sys_, k_opt, ref, res


def test_lq_costs_match_closed_form(lq_result) -> None:
    _, k_opt, _, res = lq_result
    ex2 = L_**2 / 3  # E x0^2 for x0 ~ U[-L, L]
    assert abs(_cost_coeff(k_opt) - _p_opt()) < 1e-12  # the optimal gain's cost is the Riccati p
    for name, gain in (("optimal", k_opt), ("double", 2 * k_opt)):
        sc = res[name]
        exact = _cost_coeff(gain, DT) * ex2
        assert abs(sc.J - exact) < 3 * sc.J_stderr, (name, sc.J, sc.J_stderr, exact)
        assert sc.n_diverged == 0 and sc.stabilised == 1.0 and sc.notes == []
    # the ratio to J* with its paired (common-noise) standard error matches the closed-form ratio (the reference
    # policy is the optimal gain up to the grid error, 1e-5 here)
    ratio_exact = _cost_coeff(2 * k_opt, DT) / _cost_coeff(k_opt, DT)
    dbl = res["double"]
    assert abs(dbl.ratio - ratio_exact) < 3 * dbl.ratio_stderr + 1e-3, (dbl.ratio, dbl.ratio_stderr, ratio_exact)
    assert abs(res["optimal"].ratio - 1.0) < 3 * res["optimal"].ratio_stderr + 1e-3
    assert dbl.ratio_stderr < 0.02
    # common random numbers: the paired standard error is far below the unpaired one
    assert dbl.diff_stderr < 0.5 * dbl.J_stderr
    ref = res.reference
    assert ref is not None and ref.J_star == res[REFERENCE_NAME].J and res[REFERENCE_NAME].ratio == 1.0
    # the grid value vs x'Px on the same x0 sample: mean V_grid(x0) / p is the sample mean of x0^2
    assert abs(ref.value_mean / _p_opt() - ex2) < 4 * 0.024 * ex2  # sd(x0^2) / sqrt(2000) ~ 2.4% of E x0^2


def test_results_serialise_and_print(lq_result) -> None:
    _, _, _, res = lq_result
    d = json.loads(json.dumps(res.to_dict()))
    assert set(d["scores"]) == {REFERENCE_NAME, "optimal", "double"}
    assert d["settings"]["n_paths"] == 2000 and d["reference"]["solver"]["converged"]
    text = res.table()
    assert "J/J*" in text and "double" in text and str(res) == text
    assert "optimal" in res and "nope" not in res


def test_reproducible_and_common_noise() -> None:
    sys_ = LinearSDE(A=A_, B=B_, Q=Q_, r=R_, sigma=S_, box=[[-L_, L_]])
    K = LinearFeedback(torch.tensor([[2.0]]))
    kw = dict(n_paths=200, T=1.0, dt=1e-2, reference=False)
    r1 = evaluate_controllers(sys_, {"a": K, "b": LinearFeedback(torch.tensor([[2.0]]))}, seed=5, **kw)
    r2 = evaluate_controllers(sys_, {"a": K}, seed=5, **kw)
    r3 = evaluate_controllers(sys_, {"a": K}, seed=6, **kw)
    assert r1["a"].J == r1["b"].J == r2["a"].J  # same x0 and noise for every controller and every call
    assert r1["a"].J != r3["a"].J
    assert r1["a"].ratio is None and r1.reference is None
    # given x0: all at the same point -> J is the path average from that point
    x0 = torch.full((200, 1), 1.5, dtype=torch.float64)
    r4 = evaluate_controllers(sys_, {"a": K}, seed=5, x0=x0, **kw)
    assert r4.settings["x0"] == "given" and r4["a"].J != r1["a"].J


def test_divergence_is_counted_not_dropped() -> None:
    sys_ = get_system("scalar_pf", sigma=0.0)  # x' = 0.01 x^3: with u = 0 it escapes in finite time
    zero = LinearFeedback(torch.zeros(1, 1))
    weak = LinearFeedback(torch.tensor([[0.5]]))
    res = evaluate_controllers(sys_, {"zero": zero, "weak": weak}, n_paths=400, T=3.0, dt=1e-2, seed=0,
                               reference=False)
    z, w = res["zero"], res["weak"]
    # x0 ~ U[-10, 10], x' = 0.01 x^3 blows up before T = 3 exactly when 1 / (0.02 x0^2) < 3, i.e. |x0| > 4.08;
    # only paths that start inside tol = 0.5 (5%) are still near the origin at T
    assert abs(z.n_diverged / 400 - (10 - math.sqrt(50 / 3)) / 10) < 0.08
    assert z.stabilised <= 1 - z.n_diverged / 400 and z.stabilised < 0.1
    assert any("diverged" in note for note in z.notes)
    assert math.isfinite(z.J) and z.J > z.J_non_diverged
    # u = -0.5 x: x' = 0.01 x^3 - 0.5 x is stable for |x| < sqrt(50) = 7.07 only
    frac_unstable = (10 - math.sqrt(50)) / 10
    assert abs(w.n_diverged / 400 - frac_unstable) < 0.08
    assert w.stabilised <= 1 - w.n_diverged / 400


def test_stabilised_share_uses_tol() -> None:
    sys_ = LinearSDE(A=-1.0, B=1.0, sigma=0.1, box=[[-1.0, 1.0]])
    K = LinearFeedback(torch.tensor([[1.0]]))
    kw = dict(n_paths=300, T=4.0, dt=1e-2, seed=1, reference=False)
    assert evaluate_controllers(sys_, {"k": K}, **kw)["k"].stabilised == 1.0  # |x_T| ~ e^-8
    assert evaluate_controllers(sys_, {"k": K}, tol=1e-12, **kw)["k"].stabilised == 0.0
    assert evaluate_controllers(sys_, {"k": K}, **kw).settings["tol"] == pytest.approx(0.05)


def test_lqr_of_linearization_against_hand_solutions() -> None:
    # scalar_kpi: A = 0, B = 1, Q = 1, R = 0.1 -> P = sqrt(Q R), K = sqrt(Q / R)
    lqr = lqr_of_linearization(get_system("scalar_kpi"))
    assert abs(float(lqr.K) - math.sqrt(10.0)) < 1e-10 and abs(float(lqr.P) - math.sqrt(0.1)) < 1e-10
    # duffing_pf: A = [[0, 1], [1, -0.5]], B = e2; check the ARE residual and that A - BK is Hurwitz
    lqr = lqr_of_linearization(get_system("duffing_pf"))
    A = np.array([[0.0, 1.0], [1.0, -0.5]])
    B = np.array([[0.0], [1.0]])
    P, K = lqr.P.numpy(), lqr.K.numpy()
    assert np.abs(A.T @ P + P @ A + np.eye(2) - P @ B @ B.T @ P).max() < 1e-9
    assert np.allclose(K, B.T @ P) and np.linalg.eigvals(A - B @ K).real.max() < 0
    # luo2d_kpi: g(0) = 0 so B = 0; A is Hurwitz: K = 0, P the Lyapunov solution
    lqr = lqr_of_linearization(get_system("luo2d_kpi"))
    A = np.array([[-1.0, 1.0], [-0.5, -0.5]])
    assert float(lqr.K.abs().max()) == 0.0
    assert np.abs(A.T @ lqr.P.numpy() + lqr.P.numpy() @ A + np.eye(2)).max() < 1e-10
    # Q from the Hessian of a non-quadratic q: q = x^2 + x^4 has hess q(0) / 2 = 1
    class Quartic(ScalarCubic):
        def q(self, x: torch.Tensor) -> torch.Tensor:
            return x[:, 0] ** 2 + x[:, 0] ** 4

    assert abs(float(lqr_of_linearization(Quartic(a=0.0, r=1.0)).K) - 1.0) < 1e-10
    with pytest.raises(SolverError):
        lqr_of_linearization(LinearSDE(A=1.0, B=0.0))  # unstable and B = 0
    u = LinearFeedback(torch.tensor([[1.0, 2.0]]))(torch.tensor([[1.0, 1.0]], dtype=torch.float32))
    assert u.dtype == torch.float32 and float(u) == -3.0
    with pytest.raises(ValidationError, match="K"):
        LinearFeedback(torch.tensor([float("nan")]))


def test_baselines_exist_where_they_should() -> None:
    assert set(baseline_controllers(get_system("scalar_pf"))) == {"lqr_linearization", "analytic"}
    assert analytic_controller(get_system("duffing_pf")) is None
    assert set(baseline_controllers(get_system("duffing_pf"))) == {"lqr_linearization"}
    sys_ = get_system("luo2d_kpi")
    x = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
    assert float(analytic_controller(sys_)(x)) == -2.0  # u* = -x1 x2
    assert baseline_controllers(LinearSDE(A=1.0, B=0.0)) == {}  # neither LQR nor a Riccati law exists


def test_baseline_controllers_by_name() -> None:
    sys_ = get_system("scalar_pf")  # dx = ... + u dt + 0.5 x dW, linearisation A = 0, B = 1; q = x^2, r = 1
    ref = solve_hjb_grid(sys_, num=101)
    notes: list[str] = []
    out = baseline_controllers(sys_, BASELINES, reference=ref, notes=notes)
    assert list(out) == list(BASELINES) == ["lqr_linearization", "lqr_stochastic", "analytic", "hjb"]
    assert notes == []
    x = torch.tensor([[-1.5], [0.5], [2.0]], dtype=torch.float64)
    # deterministic CARE with A = 0, B = Q = R = 1: P = 1, K = 1
    torch.testing.assert_close(out["lqr_linearization"](x), -x, rtol=0, atol=1e-12)
    # stochastic Riccati with C = 0.5: 0.25 P + 1 - P^2 = 0, K = P (hand-solved root)
    p = (0.25 + math.sqrt(0.25**2 + 4.0)) / 2.0
    torch.testing.assert_close(out["lqr_stochastic"](x), -p * x, rtol=0, atol=1e-10)
    torch.testing.assert_close(out["analytic"](x), sys_.analytic_policy(x), rtol=0, atol=0)
    torch.testing.assert_close(out["hjb"](x), ref.controller()(x), rtol=0, atol=0)
    # the old call keeps its result
    assert list(baseline_controllers(sys_)) == ["lqr_linearization", "analytic"]


def test_baseline_controllers_notes_what_does_not_exist() -> None:
    notes: list[str] = []
    out = baseline_controllers(LinearSDE(A=1.0, B=0.0), ("lqr_linearization", "lqr_stochastic", "hjb"), notes=notes)
    assert out == {}
    assert [n.split(":")[0] for n in notes] == [
        "lqr_linearization baseline unavailable",
        "lqr_stochastic baseline unavailable",
        "hjb baseline unavailable",
    ]
    assert "not stabilisable" in notes[0] and "grid reference" in notes[2]
    assert baseline_controllers(get_system("duffing_pf"), ["analytic"]) == {}  # no note without a notes list
    with pytest.raises(ValidationError, match="unknown baseline"):
        baseline_controllers(get_system("scalar_pf"), ["lqr", "analytic"])
    with pytest.raises(ValidationError, match="reference"):
        baseline_controllers(get_system("scalar_pf"), ["hjb"], reference="grid")
    with pytest.raises(ValidationError, match="notes"):
        baseline_controllers(get_system("scalar_pf"), notes="x")


def test_argument_errors() -> None:
    sys_ = LinearSDE(A=-1.0, B=1.0, sigma=0.1, box=[[-1.0, 1.0]])
    K = LinearFeedback(torch.tensor([[1.0]]))
    ok = dict(n_paths=10, T=0.1, dt=1e-2, seed=0, reference=False)
    bad = [
        (dict(controllers=[K]), "controllers"),
        (dict(controllers={REFERENCE_NAME: K}), "reserved"),
        (dict(controllers={"": K}), "keys"),
        (dict(controllers={"k": 3}), "callable"),
        (dict(controllers={}), "nothing"),
        (dict(n_paths=0), "n_paths"),
        (dict(T=-1.0), "T"),
        (dict(dt=0.0), "dt"),
        (dict(dt=1.0), "dt"),
        (dict(seed=1.5), "seed"),
        (dict(seed=True), "seed"),
        (dict(tol=0.0), "tol"),
        (dict(batch_size=0), "batch_size"),
        (dict(x0=torch.zeros(5, 1, dtype=torch.float64)), "x0"),
        (dict(x0=torch.zeros(10, 2, dtype=torch.float64)), "x0"),
        (dict(x0=torch.full((10, 1), float("nan"), dtype=torch.float64)), "x0"),
        (dict(reference="grid"), "reference"),
        (dict(reference=None), "True .*or False"),
    ]
    for kw, word in bad:
        args = ok | {"controllers": {"k": K}} | kw
        with pytest.raises(ValidationError, match=word):
            evaluate_controllers(sys_, **args)
    # a solved reference (any grid settings) is scored as given, even with no other controller
    ref = solve_hjb_grid(sys_, num=41)
    only = evaluate_controllers(sys_, {}, **(ok | dict(reference=ref)))
    assert list(only.scores) == [REFERENCE_NAME] and only.reference is not None
    assert only.reference.solver == ref.summary() and only[REFERENCE_NAME].ratio == 1.0
