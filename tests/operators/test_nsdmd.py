"""Simplex projection and NSDMD against cvxpy/Clarabel, certificates, warnings, bad input."""

import warnings

import cvxpy as cp
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sdeoc_torch import ConvergenceWarning, ValidationError
from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.operators import GramAccumulator, nsdmd, nsdmd_objective, project_simplex
from sdeoc_torch.operators.active_set import _active_set_paper, _column_face_solve
from sdeoc_torch.operators.interior_point import _ColumnBlocks, _DenseBlock
from sdeoc_torch.operators.simplex import _project_simplex_michelot
from sdeoc_torch.options import NSDMDOptions
from sdeoc_torch.systems import get_system

_TIGHT = dict(tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)  # Clarabel defaults are ~1e-8


def _cvx_projection(V: np.ndarray) -> np.ndarray:
    P = cp.Variable(V.shape)
    cp.Problem(cp.Minimize(cp.sum_squares(P - V)), [P >= 0, cp.sum(P, axis=1) == 1]).solve(solver="CLARABEL", **_TIGHT)
    return P.value


@settings(max_examples=8, deadline=None)
@given(st.integers(1, 12), st.integers(0, 10_000), st.floats(0.1, 50.0))
def test_projection_properties_and_cvxpy(K, seed, scale):
    V = scale * torch.randn(4, K, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    P = project_simplex(V)
    assert bool((P >= 0).all())
    torch.testing.assert_close(P.sum(-1), torch.ones(4, dtype=torch.float64), rtol=0, atol=1e-12)
    torch.testing.assert_close(project_simplex(P), P, rtol=0, atol=1e-14)  # idempotent
    # Optimality (variational inequality): <v - p, q - p> <= 0 for every vertex q = e_j of the simplex.
    gapv = (V - P) - ((V - P) * P).sum(-1, keepdim=True)
    assert float(gapv.max()) <= 1e-10 * (1 + scale)
    # Clarabel's own error grows with the scale of V (seen: 4.0e-8 at scale 32, K = 10, seed 1053; 1.2e-8 at scale
    # 1.1, K = 10, seed 348, an interior-point zero returned as 1.2e-8), where the variational inequality above
    # certifies P to 1e-10 (1 + scale): the comparison allows the solver's accuracy, the certificate is the check
    np.testing.assert_allclose(P.numpy(), _cvx_projection(V.numpy()), atol=3e-8 * (1 + scale))


def test_projection_batched_and_bad_input():
    V = torch.randn(2, 3, 5, dtype=torch.float64)
    torch.testing.assert_close(project_simplex(V), project_simplex(V.reshape(6, 5)).reshape(2, 3, 5))
    with pytest.raises(ValidationError, match="V contains NaN or inf"):
        project_simplex(torch.tensor([[0.0, float("nan")]]))
    with pytest.raises(ValidationError, match="floating"):
        project_simplex(torch.ones(3, dtype=torch.int64))


def _instance(K, seed, noise=0.05):
    # A P-F-like problem: Gaussian-kernel Lam, G = Lam-ish from samples, A from a perturbed stochastic matrix.
    g = torch.Generator().manual_seed(seed)
    c = torch.linspace(-1, 1, K, dtype=torch.float64)
    s = 2.0 / K
    Lam = torch.exp(-((c[:, None] - c[None, :]) ** 2) / (4 * s * s)) * s * np.sqrt(np.pi)
    X = torch.rand(8 * K, 1, generator=g, dtype=torch.float64) * 2.4 - 1.2
    Px = torch.exp(-((X - c) ** 2) / (2 * s * s))
    G = Px.T @ Px / X.shape[0]
    T = project_simplex(torch.eye(K, dtype=torch.float64) * 3 + torch.rand(K, K, generator=g, dtype=torch.float64))
    E = torch.randn(K, K, generator=g, dtype=torch.float64)
    A = G @ torch.linalg.solve(Lam, T @ Lam) + noise * E * G.norm() / K
    return G, A, Lam


def _cvx_nsdmd(G, A, Lam, weighting):
    Gh = torch.linalg.solve(Lam, G.T).T.numpy()
    K = G.shape[0]
    X = cp.Variable((K, K))
    if weighting == "paper":
        expr = Gh @ X - torch.linalg.solve(Lam, A.T).T.numpy()
    else:
        expr = Gh @ X @ Lam.numpy() - A.numpy()
    prob = cp.Problem(cp.Minimize(cp.sum_squares(expr)), [X >= 0, cp.sum(X, axis=1) == 1])
    prob.solve(solver="CLARABEL", **_TIGHT)
    return prob.value, X.value


@settings(max_examples=4, deadline=None)
@given(st.integers(3, 8), st.integers(0, 1000))
def test_nsdmd_paper_matches_cvxpy(K, seed):
    G, A, Lam = _instance(K, seed)
    res = nsdmd(G, A, Lam, weighting="paper")
    ref, _ = _cvx_nsdmd(G, A, Lam, "paper")
    P = res.P
    assert bool(res.converged)
    assert bool((P >= 0).all())
    torch.testing.assert_close(P.sum(0), torch.ones(K, dtype=torch.float64), rtol=0, atol=1e-12)
    # The certificate bounds the true gap, and Clarabel's optimum is within its own tolerance (~1e-8).
    assert float(res.objective) <= ref * (1 + 1e-7) + 1e-12
    assert float(res.objective) - float(res.residual) <= ref * (1 + 1e-7) + 1e-12
    assert abs(float(res.objective) - ref) <= 1e-6 * ref + 1e-12


def test_nsdmd_edmd_weighting_and_batch():
    Gs, As, Lams = zip(*[_instance(6, s) for s in (1, 2)], strict=True)
    G, A, Lam = torch.stack(Gs), torch.stack(As), torch.stack(Lams)
    res = nsdmd(G, A, Lam, "edmd", NSDMDOptions(max_iter=50000))
    for i in range(2):
        ref, _ = _cvx_nsdmd(Gs[i], As[i], Lams[i], "edmd")
        assert abs(float(res.objective[i]) - ref) <= 1e-5 * ref + 1e-12
        one = nsdmd(Gs[i], As[i], Lams[i], "edmd", NSDMDOptions(max_iter=50000))
        assert abs(float(one.objective) - float(res.objective[i])) <= 1e-6 * ref + 1e-12
    # nsdmd_objective evaluates the same quantity from P
    torch.testing.assert_close(nsdmd_objective(G, A, Lam, res.P, "edmd"), res.objective)


def test_pinv_is_rownormalised_projection():
    G, A, Lam = _instance(5, 3)
    res = nsdmd(G, A, Lam, weighting="pinv")
    Kmat = np.linalg.pinv(G.numpy()) @ A.numpy()
    Kmat = Kmat / Kmat.sum(1, keepdims=True)
    np.testing.assert_allclose(res.P_hat.numpy(), _cvx_projection(Kmat), atol=1e-8)


@pytest.mark.parametrize("solver", ["ipm", "fista"])  # without polish: ADMM or FISTA alone
def test_not_converged_warns_with_residual(solver):
    G, A, Lam = _instance(8, 5)
    with pytest.warns(ConvergenceWarning, match=r"duality gap [0-9.e+-]+ \(relative"):
        res = nsdmd(G, A, Lam, "edmd", NSDMDOptions(max_iter=3, polish=False, solver=solver))
    assert not bool(res.converged) and float(res.residual) > 0
    assert bool((res.P >= 0).all())  # still feasible
    torch.testing.assert_close(res.P.sum(0), torch.ones(8, dtype=torch.float64), rtol=0, atol=1e-12)


def test_nsdmd_bad_input():
    G, A, Lam = _instance(4, 0)
    with pytest.raises(ValidationError, match="weighting"):
        nsdmd(G, A, Lam, weighting="foo")
    Gb = G.clone()
    Gb[0, 0] = float("inf")
    with pytest.raises(ValidationError, match="G contains NaN or inf in 1 of 4 rows"):
        nsdmd(Gb, A, Lam)
    with pytest.raises(ValidationError, match="share K"):
        nsdmd(G, A[:3, :3], Lam)
    with pytest.raises(ValidationError, match="positive definite"):
        nsdmd(G, A, -Lam)
    with pytest.raises(ValidationError, match=r"nsdmd\.max_iter"):
        nsdmd(G, A, Lam, NSDMDOptions(max_iter=0))
    with pytest.raises(ValidationError, match="options"):
        nsdmd(G, A, Lam, "paper", {"max_iter": 10})
    for bad, word in ((dict(rtol=-1.0), r"nsdmd\.rtol"), (dict(atol=float("nan")), r"nsdmd\.atol"),
                      (dict(check_every=0), r"nsdmd\.check_every"), (dict(max_free=-1), r"nsdmd\.max_free"),
                      (dict(solver="newton"), r"nsdmd\.solver"), (dict(warmup=-1), r"nsdmd\.warmup")):
        with pytest.raises(ValidationError, match=word):
            NSDMDOptions(**bad)
    with pytest.raises(ValidationError, match=r"\(\.\.\., K, K\)"):
        nsdmd(G[0], A, Lam)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        nsdmd(G, A, Lam)  # a normal solve warns nothing


def test_callback_and_history_report_the_iterations():
    G, A, Lam = _instance(6, 3)
    seen = []
    res = nsdmd(G, A, Lam, "paper", NSDMDOptions(check_every=2), callback=seen.append, history=True)
    assert len(seen) >= 1 and res.history is not None and len(res.history) == len(seen)
    # one report per interior-point round (at its cumulative iteration count), strictly increasing, ending at
    # res.iterations
    its = [d["iteration"] for d in seen]
    assert its == sorted(set(its)) and its[0] >= 1
    # first-order only: one report every check_every iterations
    for solver in ("ipm", "fista"):  # ADMM, FISTA
        first = []
        r2 = nsdmd(G, A, Lam, "paper", NSDMDOptions(check_every=2, polish=False, solver=solver), callback=first.append)
        assert all(d["iteration"] % 2 == 0 or d["iteration"] == r2.iterations for d in first) and len(first) >= 2
    # the reported objective is the weighted residual of that iterate: the last one equals the result's (outside
    # truth: the residual form nsdmd_objective), and the gap is an upper bound on objective - optimum (cvxpy)
    last = seen[-1]
    assert last["iteration"] == res.iterations and last["active"] == 0
    np.testing.assert_allclose(last["objective"][0], float(res.objective), rtol=1e-9)
    ref, _ = _cvx_nsdmd(G, A, Lam, "paper")
    for d in seen:
        assert d["objective"][0] - ref <= d["gap"][0] + 1e-9 * ref
    assert seen[0]["objective"][0] >= last["objective"][0] - 1e-12
    # default: no history kept
    assert nsdmd(G, A, Lam).history is None
    with pytest.raises(ValidationError, match="callback"):
        nsdmd(G, A, Lam, callback=3)


def test_michelot_projection_equals_sort_projection():
    g = torch.Generator().manual_seed(0)
    for K in (1, 2, 7, 60):
        V = 3 * torch.randn(5, K, K, generator=g, dtype=torch.float64)
        torch.testing.assert_close(_project_simplex_michelot(V), project_simplex(V), rtol=0, atol=1e-14)


def _paper_qp(G, A, Lam):
    Gh = torch.linalg.solve(Lam, G.T).T
    C = torch.linalg.solve(Lam, A.T).T
    return Gh.T @ Gh, Gh.T @ C, (C**2).sum()


def test_column_face_solve_equals_dense_kkt():
    G, A, Lam = _instance(7, 11)
    H, B, _ = _paper_qp(G, A, Lam)
    g = torch.Generator().manual_seed(1)
    F = torch.rand(7, 7, generator=g) < 0.5
    F[torch.arange(7), torch.arange(7)] = True
    X = _column_face_solve(F, H, B)
    # outside truth: the dense KKT system of the equality-constrained QP, solved by numpy
    rows, cols = (a.numpy() for a in F.nonzero(as_tuple=True))
    nf = len(rows)
    Hn, Bn = H.numpy(), B.numpy()
    kkt = np.zeros((nf + 7, nf + 7))
    kkt[:nf, :nf] = 2 * Hn[np.ix_(rows, rows)] * (cols[:, None] == cols[None, :])
    kkt[nf + rows, np.arange(nf)] = 1.0
    kkt[:nf, nf:] = kkt[nf:, :nf].T
    sol = np.linalg.solve(kkt, np.concatenate([2 * Bn[rows, cols], np.ones(7)]))
    ref = np.zeros((7, 7))
    ref[rows, cols] = sol[:nf]
    np.testing.assert_allclose(X.numpy(), ref, atol=1e-10)
    assert _column_face_solve(torch.zeros(7, 7, dtype=torch.bool), H, B) is None  # a row with no free entry


@pytest.mark.parametrize("max_pdas", [50, 0])  # 0: only the monotone primal active set (the cycle fallback)
def test_active_set_phases_match_cvxpy(max_pdas):
    for seed in (4, 9):
        G, A, Lam = _instance(8, seed, noise=0.2)
        H, B, c0 = _paper_qp(G, A, Lam)
        X0 = torch.full((8, 8), 1 / 8, dtype=torch.float64)
        X, n = _active_set_paper(X0, H, B, c0, lambda f, gap: gap <= 1e-10 * f, max_pdas=max_pdas)
        assert n >= 1 and bool((X >= 0).all())
        torch.testing.assert_close(X.sum(1), torch.ones(8, dtype=torch.float64), rtol=0, atol=1e-12)
        ref, _ = _cvx_nsdmd(G, A, Lam, "paper")
        f = float(nsdmd_objective(G, A, Lam, X.T, "paper"))
        assert abs(f - ref) <= 1e-7 * ref


def test_solvers_agree_and_batch():
    Gs, As, Lams = zip(*[_instance(10, s, noise=0.1) for s in (5, 6)], strict=True)
    G, A, Lam = torch.stack(Gs), torch.stack(As), torch.stack(Lams)
    ipm = nsdmd(G, A, Lam)  # the working-set interior point
    fast = nsdmd(G, A, Lam, options=NSDMDOptions(solver="fista"))  # active set first
    slow = nsdmd(G, A, Lam, options=NSDMDOptions(solver="fista", polish=False, max_iter=100000))  # FISTA only
    admm = nsdmd(G, A, Lam, options=NSDMDOptions(polish=False, max_iter=100000))  # ADMM alone
    for res in (ipm, fast, slow, admm):
        assert bool(res.converged.all())
        torch.testing.assert_close(res.objective, ipm.objective, rtol=1e-8, atol=0)
    for i in range(2):
        ref, _ = _cvx_nsdmd(Gs[i], As[i], Lams[i], "paper")
        assert abs(float(ipm.objective[i]) - ref) <= 1e-6 * ref


@pytest.mark.parametrize("scale", [1.0, 1e-3, 1e3])
def test_batched_solve_equals_the_separate_solves(scale):
    """Batching is only a speed-up: each problem of a batch is judged by its own objective at every step (the
    polish of a stable support included), so the batch returns what the problems solved one by one return, and
    its iteration count is the largest of theirs. Problem 0 is rescaled so that the two objectives differ in scale
    (the P-F pipeline batches M0 with every M1_j)."""
    Gs, As, Lams = (list(M) for M in zip(*[_instance(6, s, noise=0.05) for s in (3, 4)], strict=True))
    Gs[0], As[0] = scale * Gs[0], scale * As[0]
    G, A, Lam = (torch.stack(M) for M in (Gs, As, Lams))
    opts = NSDMDOptions(check_every=3)
    for weighting in ("edmd", "paper"):
        both = nsdmd(G, A, Lam, weighting, opts)
        ones = [nsdmd(Gs[i], As[i], Lams[i], weighting, opts) for i in range(2)]
        assert both.iterations == max(one.iterations for one in ones), weighting
        for i, one in enumerate(ones):
            assert bool(both.converged[i]) and bool(one.converged)
            torch.testing.assert_close(both.P[i], one.P, rtol=0, atol=1e-12)
            torch.testing.assert_close(both.objective[i], one.objective, rtol=1e-12, atol=0)
            torch.testing.assert_close(both.residual[i], one.residual, rtol=0, atol=1e-12 * float(one.objective))


def _ill_instance(K, seed, N=None):
    """A scalar P-F problem whose outer bumps see no data: centres on [-1.5, 1.5], states on [-1, 1], so G is
    numerically singular (cond(G) 2e6 at K = 12, 1.6e8 at K = 16, 2e13 at K = 24)."""
    g = torch.Generator().manual_seed(seed)
    c = torch.linspace(-1.5, 1.5, K, dtype=torch.float64)
    s = 3.0 / (K - 1)
    Lam = torch.exp(-((c[:, None] - c[None, :]) ** 2) / (4 * s * s)) * s * np.sqrt(np.pi)
    N = N or 20 * K
    x = torch.rand(N, 1, generator=g, dtype=torch.float64) * 2 - 1
    y = x + 0.05 * x**3 + 0.1 * x * torch.randn(N, 1, generator=g, dtype=torch.float64)
    Px, Py = (torch.exp(-((v - c) ** 2) / (2 * s * s)) for v in (x, y))
    return Px.T @ Px / N, Px.T @ Py / N, Lam


@pytest.mark.parametrize("weighting", ["paper", "edmd"])
@pytest.mark.parametrize("K", [12, 16, 24])
def test_ipm_certifies_on_ill_conditioned_grams(K, weighting):
    """The default solver on numerically singular Grams: certified to rtol 1e-9 and no worse than Clarabel's
    optimum of the same problem (FISTA stalls on the "edmd" ones at K = 16 and 24: relative gap 0.3 after 20000
    iterations)."""
    G, A, Lam = _ill_instance(K, K)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = nsdmd(G, A, Lam, weighting)
    ref, _ = _cvx_nsdmd(G, A, Lam, weighting)
    f, gap = float(res.objective), float(res.residual)
    assert bool(res.converged) and gap <= 1e-9 * f
    assert f <= ref * (1 + 1e-8) + 1e-15
    assert f - gap <= ref * (1 + 1e-8) + 1e-15  # the certificate's lower bound is consistent with Clarabel
    assert bool((res.P >= 0).all())
    torch.testing.assert_close(res.P.sum(0), torch.ones(K, dtype=torch.float64), rtol=0, atol=1e-12)


def test_ipm_small_dense_budget_falls_back_to_admm():
    """A dense working set larger than max_free skips the interior point; ADMM then certifies or warns."""
    G, A, Lam = _instance(8, 2)
    res = nsdmd(G, A, Lam, "edmd", NSDMDOptions(max_free=1, warmup=0, max_iter=200000))
    ref, _ = _cvx_nsdmd(G, A, Lam, "edmd")
    assert bool(res.converged)
    assert abs(float(res.objective) - ref) <= 1e-6 * ref + 1e-12


def test_interior_point_blocks_equal_dense_linear_algebra():
    """The column-bucketed "paper" system and the dense "edmd" system: (Q + D)^-1 r and the Schur complement
    E (Q + D)^-1 E' against numpy on the explicit matrices."""
    K = 9
    g = torch.Generator().manual_seed(3)
    Hm = torch.randn(K, K, generator=g, dtype=torch.float64)
    H = Hm @ Hm.T / K
    Sm = torch.randn(K, K, generator=g, dtype=torch.float64)
    S = Sm @ Sm.T / K + torch.eye(K, dtype=torch.float64)
    W = torch.rand(K, K, generator=g) < 0.45
    W[torch.arange(K), torch.arange(K)] = True
    W[:, 0] = True  # one long column: several buckets
    cols, rows = W.t().nonzero(as_tuple=True)
    n = rows.numel()
    d = torch.rand(n, generator=g, dtype=torch.float64) + 0.1
    r = torch.randn(n, generator=g, dtype=torch.float64)
    E = np.zeros((K, n))
    E[rows.numpy(), np.arange(n)] = 1.0
    Hn, Sn, rn, cn = H.numpy(), S.numpy(), rows.numpy(), cols.numpy()
    for blk, Sq in ((_ColumnBlocks(H, rows, cols, K), np.eye(K)), (_DenseBlock(H, S, rows, cols, K), Sn)):
        Q = 2 * Hn[np.ix_(rn, rn)] * Sq[np.ix_(cn, cn)]
        M = blk.factor(d)
        inv = np.linalg.inv(Q + np.diag(d.numpy()))
        np.testing.assert_allclose(blk.solve(r).numpy(), inv @ r.numpy(), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(M.numpy(), E @ inv @ E.T, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(blk.matvec(r).numpy(), Q @ r.numpy(), rtol=1e-12, atol=1e-14)


def test_ipm_certifies_the_issue_family_at_k200():
    """The issue's problem family at K = 200 ("paper": RBF grid on [-12, 12], states on [-10, 10], so G is
    numerically singular). It once ended uncertified (a round where as many entries left the working set as
    entered kept the old restricted problem). The certificate is recomputed here with numpy from P alone."""
    basis = GaussianRBF.grid([[-12, 12]], 200)
    acc = GramAccumulator(basis)
    for ch in OneStepSampler(get_system("scalar_pf"), 0.01, 2000, 100, seed=0).chunks("zero"):
        acc.update(ch)
    G, A, Lam = acc.G, acc.A, basis.gram()
    res = nsdmd(G, A, Lam, "paper")
    X = res.P_hat.numpy()
    assert X.min() >= 0 and np.abs(X.sum(1) - 1).max() < 1e-12
    Gh = np.linalg.solve(Lam.numpy(), G.numpy().T).T
    C = np.linalg.solve(Lam.numpy(), A.numpy().T).T
    R = Gh @ X - C
    grad = 2 * Gh.T @ R
    gap = float((grad * X).sum() - grad.min(axis=1).sum())
    f = float((R**2).sum())
    assert gap <= 2e-9 * f  # float64 rounding of this recomputation on top of the solver's 1e-9
    np.testing.assert_allclose(float(res.objective), f, rtol=1e-10)
