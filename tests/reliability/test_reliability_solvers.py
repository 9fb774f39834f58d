"""Reliability: solver faults, forced through the public API, and what a caller sees.

(a) the primary convex solver (Clarabel) raising or stopping early -> SCS answers, a SolverInaccurateWarning names
    both, and the returned point satisfies the program's constraints (checked here with numpy, from the generator
    matrices, not with the library's residual);
(b) a truly infeasible program (mass-conserving generators, equality form, no B_delta removal: paper correction 7; and a
    user constraint that contradicts v >= 0) -> InfeasibleProblemError with the status and the mass-balance
    residuals, never a controller;
(c) an unbounded program (a negative state cost on the inequality form, whose feasible set is a cone) -> raises;
(d) NSDMD stopped at its iteration budget -> ConvergenceWarning carrying the Frank-Wolfe gap, recomputed here with
    numpy, a feasible finite result, and the gap bounding the true suboptimality (cvxpy optimum);
(e) KPI divergence (destabilising k0 with discount off; an uncontrollable unstable system; overflowing data) ->
    DivergenceError with a readable ``.diagnosis`` whose spectrum matches the closed-form generator eigenvalues;
(f) every way all solvers can fail -> SolverError / InfeasibleProblemError listing each attempt.
"""

from __future__ import annotations

import math
import re
import warnings

import cvxpy as cp
import numpy as np
import pytest
import torch
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL
from cvxpy.reductions.solvers.conic_solvers.scs_conif import SCS

from sdeoc_torch.bases import GaussianRBF, Monomials
from sdeoc_torch.control import KoopmanPolicyIteration
from sdeoc_torch.control.density_ocp import DensityOCP
from sdeoc_torch.control.model_based import galerkin_generators
from sdeoc_torch.errors import (
    ConvergenceWarning,
    DivergenceError,
    InfeasibleProblemError,
    SolverError,
    SolverInaccurateWarning,
)
from sdeoc_torch.operators import nsdmd
from sdeoc_torch.options import (
    DataDesign,
    DiscountOptions,
    NSDMDOptions,
    PolicyIterationOptions,
    ProgramOptions,
    SolverOptions,
)
from sdeoc_torch.systems import LinearSDE, ScalarCubic

F64 = torch.float64
DELTA, NCOL, WIDTH = 0.5, 40, 1.0
TIGHT_SCS = {"SCS": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200000}}


@pytest.fixture(scope="module")
def tiny():
    """Scalar cubic SDE, 9 Gaussian bumps (width 1) on [-4, 4], exact model-based (Galerkin) generators."""
    sysc = ScalarCubic(a=0.01, sigma=0.5, r=1.0, box=(-3.0, 3.0))
    basis = GaussianRBF.grid([[-4.0, 4.0]], 9, width=WIDTH)
    return sysc, basis, galerkin_generators(sysc, basis)


@pytest.fixture(scope="module")
def reference(tiny):
    sysc, basis, gen = tiny
    return DensityOCP(gen, basis, sysc, ProgramOptions(delta=DELTA, collocation=NCOL)).solve()


def _kept(basis, gen, delta=DELTA):
    """Generator blocks on the bumps outside B_delta, rebuilt from the full matrices with numpy."""
    c = basis.centers[:, 0].numpy()
    keep = np.abs(c) > delta
    return keep, gen.M0.numpy()[np.ix_(keep, keep)], gen.Mg[0].numpy()[np.ix_(keep, keep)], c[keep]


def _check_point(sol, basis, gen, tol):
    """The returned (v, w) satisfies v >= 0 and -(M0 v + Mg w) = 1 (checked with numpy), and the controller is
    Psi'w / Psi'v evaluated independently."""
    _, M0, Mg, ck = _kept(basis, gen)
    v, w = sol.v.numpy(), sol.W[:, 0].numpy()
    assert v.min() >= -tol * np.abs(v).max()
    gen_res = np.abs(-(M0 @ v + Mg @ w) - 1.0).max()
    assert gen_res < tol * (1.0 + np.abs(M0 @ v).max() + np.abs(Mg @ w).max()), gen_res
    x = np.linspace(-3.0, 3.0, 13)
    P = np.exp(-((x[:, None] - ck[None, :]) ** 2) / (2 * WIDTH**2))
    u = sol.controller(torch.from_numpy(x[:, None]))[:, 0].numpy()
    np.testing.assert_allclose(u, (P @ w) / (P @ v), rtol=1e-9, atol=1e-12)


def _raise_solver_error(self, *args, **kwargs):
    raise cp.error.SolverError("forced numerical failure")


# ------------------------------------------------------------------------------------------------ (a) fallback
@pytest.mark.parametrize("fault", ["clarabel raises", "clarabel iteration limit"])
def test_primary_solver_fault_falls_back_to_scs(tiny, reference, monkeypatch, fault):
    sysc, basis, gen = tiny
    opts = dict(TIGHT_SCS)
    if fault == "clarabel raises":
        monkeypatch.setattr(CLARABEL, "solve_via_data", _raise_solver_error)
    else:
        opts["CLARABEL"] = {"max_iter": 1}
    ocp = DensityOCP(gen, basis, sysc, ProgramOptions(delta=DELTA, collocation=NCOL), SolverOptions(options=opts))
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        sol = ocp.solve()
    msgs = [str(w.message) for w in rec if issubclass(w.category, SolverInaccurateWarning)]
    assert len(msgs) == 1 and "CLARABEL" in msgs[0] and "SCS" in msgs[0], msgs
    expect = "error: forced numerical failure" if fault == "clarabel raises" else "user_limit"
    assert sol.solver == "SCS" and sol.attempts[0] == ("CLARABEL", expect) and sol.attempts[1][0] == "SCS"
    assert expect in msgs[0]
    _check_point(sol, basis, gen, tol=1e-6)
    # the fallback's optimum is the primary's (SCS at 1e-9 against an unpatched Clarabel solve)
    assert sol.objective == pytest.approx(reference.objective, rel=1e-4)


def test_primary_solver_library_exception_falls_back(tiny, monkeypatch):
    sysc, basis, gen = tiny

    def boom(self, *args, **kwargs):
        raise RuntimeError("solver library crashed")

    monkeypatch.setattr(CLARABEL, "solve_via_data", boom)
    ocp = DensityOCP(gen, basis, sysc, ProgramOptions(delta=DELTA, collocation=NCOL), SolverOptions(options=TIGHT_SCS))
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        sol = ocp.solve()
    assert sol.solver == "SCS" and any(issubclass(w.category, SolverInaccurateWarning) for w in rec)


# ------------------------------------------------------------------------------------------- (b) infeasible
def test_mass_conserving_equality_is_infeasible_with_status_and_residuals(tiny):
    sysc, basis, gen = tiny
    # Independent Farkas certificate: s = int psi_k = sqrt(2 pi) * width. If s'M0 = 0 and s'Mg = 0 then
    # s'(-(M0 v + Mg w)) = 0 for every (v, w), while s'm = s'1 > 0: the equality has no solution.
    s = math.sqrt(2 * math.pi) * WIDTH * np.ones(basis.K)
    M0, Mg = gen.M0.numpy(), gen.Mg[0].numpy()
    scale = np.abs(M0).max()
    assert np.abs(s @ M0).max() < 1e-12 * scale and np.abs(s @ Mg).max() < 1e-12 * scale and s.sum() > 0
    ocp = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.0, collocation=NCOL))
    with pytest.raises(InfeasibleProblemError) as ei:
        ocp.solve()
    msg = str(ei.value)
    assert "DensityOCP is infeasible" in msg and "('CLARABEL', 'infeasible')" in msg and "paper correction 7" in msg
    # a certified infeasibility is final: no fallback solver is asked
    assert "SCS" not in msg
    # the residuals it reports are the column sums s'M0 computed above
    num = r"([-+0-9.]+e[-+][0-9]+)"
    lo, hi = (float(t) for t in re.search(rf"column sums s'M0 of the reduced generator: min {num}, max {num}",
                                          msg).groups())
    mb = s @ M0
    assert abs(lo - mb.min()) < 1e-12 * scale and abs(hi - mb.max()) < 1e-12 * scale


def test_infeasible_error_carries_structured_facts(tiny):
    sysc, basis, gen = tiny
    with pytest.raises(InfeasibleProblemError) as ei:
        DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.0, collocation=NCOL)).solve()
    assert ei.value.status == "infeasible" and ei.value.attempts == [("CLARABEL", "infeasible")]
    assert "mass_balance" in ei.value.diagnosis


def test_user_constraint_contradicting_positivity_is_infeasible(tiny):
    sysc, basis, gen = tiny
    ocp = DensityOCP(gen, basis, sysc, ProgramOptions(delta=DELTA, collocation=NCOL))
    ocp.to_cvxpy()
    v = ocp.variables["v"]  # nonneg: sum(v) <= -1 cannot hold
    with pytest.raises(InfeasibleProblemError, match="infeasible"):
        ocp.solve(extra_constraints=[cp.sum(v) <= -1.0])
    # the cached program is untouched: the plain solve still succeeds
    assert ocp.solve().status == "optimal"


# -------------------------------------------------------------------------------------------- (c) unbounded
def test_negative_state_cost_on_the_inequality_cone_is_unbounded(tiny):
    sysc, basis, gen = tiny
    feas = DensityOCP(gen, basis, sysc, ProgramOptions(delta=DELTA, collocation=NCOL, constraint="inequality")).solve()
    _keep, M0, Mg, _ = _kept(basis, gen)
    v, w = feas.v.numpy(), feas.W[:, 0].numpy()
    ctrl = feas.control_cost
    c = 2.0 * ctrl / v.sum() + 1.0  # state cost -c on every bump: makes the objective at (v, w) negative
    f = lambda t: -c * t * v.sum() + t * ctrl  # noqa: E731 -- objective along the ray t (v, w) (perspective: degree 1)
    # independent argument: t (v, w) stays feasible for t >= 1 (-(M0 tv + Mg tw) = t (..) >= t >= 1, tv >= 0) and the
    # objective goes to -inf along it
    for t in (1.0, 10.0, 1e3):
        assert (-(M0 @ (t * v) + Mg @ (t * w)) >= 1.0 - 1e-6).all() and (t * v >= -1e-9).all()
    assert f(1e3) < f(10.0) < f(1.0) < 0
    ocp = DensityOCP(gen, basis, sysc, ProgramOptions(delta=DELTA, collocation=NCOL, constraint="inequality"),
                     state_cost=torch.full((basis.K,), -c, dtype=F64))
    with pytest.raises(InfeasibleProblemError, match=r"DensityOCP is unbounded .*'CLARABEL', 'unbounded'"):
        ocp.solve()


# ----------------------------------------------------------------------------------------- (d) NSDMD budget
def _nsdmd_instance(K: int = 4, seed: int = 3):
    rng = np.random.default_rng(seed)
    Z = rng.standard_normal((60, K))
    G = Z.T @ Z / 60 + 0.1 * np.eye(K)
    Q = rng.standard_normal((K, K))
    Lam = Q @ Q.T / K + np.eye(K)
    A = G @ (np.eye(K) + 0.3 * rng.standard_normal((K, K)))
    return G, A, Lam


@pytest.mark.parametrize("weighting", ["paper", "edmd"])
def test_nsdmd_budget_warns_with_the_certified_gap(weighting):
    G, A, Lam = _nsdmd_instance()
    K = G.shape[0]
    with pytest.warns(ConvergenceWarning, match=r"duality gap ([0-9.e+-]+) \(relative") as rec:
        res = nsdmd(*(torch.from_numpy(M) for M in (G, A, Lam)), weighting,
                    NSDMDOptions(max_iter=2, polish=False))
    assert not bool(res.converged)
    P = res.P.numpy()
    assert np.isfinite(P).all() and P.min() >= 0 and np.abs(P.sum(0) - 1).max() < 1e-12  # feasible iterate
    # recompute the objective and the Frank-Wolfe gap from the definition f(X) = |G Lam^-1 X W - C|_F^2
    Gh = G @ np.linalg.inv(Lam)
    W, C = (np.eye(K), A @ np.linalg.inv(Lam)) if weighting == "paper" else (Lam, A)
    X = P.T
    grad = 2 * Gh.T @ (Gh @ X @ W - C) @ W.T
    gap = float((grad * X).sum() - grad.min(axis=1).sum())
    assert float(res.residual) == pytest.approx(gap, rel=1e-8)
    shown = float(re.search(r"duality gap ([0-9.e+-]+)", str(rec[0].message)).group(1))
    assert shown == pytest.approx(gap, rel=1e-3)
    # the gap certifies the true suboptimality (optimum from cvxpy on the same problem)
    Xv = cp.Variable((K, K), nonneg=True)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(Gh @ Xv @ W - C)), [cp.sum(Xv, axis=1) == 1])
    prob.solve(solver="CLARABEL")
    f_x = float(((Gh @ X @ W - C) ** 2).sum())
    assert 0 < f_x - prob.value <= gap * (1 + 1e-6) + 1e-9


# ------------------------------------------------------------------------------------------ (e) KPI diverges
def test_kpi_destabilising_k0_without_discount_stops_with_spectrum():
    a, s = 0.5, 0.3
    system = LinearSDE(A=a, B=1.0, Q=1.0, r=1.0, sigma=s, box=[[-1.0, 1.0]])
    k0 = torch.tensor([[1.0], [0.0]], dtype=F64)  # u = +x on {x, x^2}: closed loop dx = (a + 1) x dt + s x dW
    kpi = KoopmanPolicyIteration(system, Monomials(1, (1, 2)), DataDesign(n_states=2000, n_realizations=100,
                                 states="uniform"), discount=DiscountOptions(mode="none"))
    with pytest.raises(DivergenceError, match=r"not stabilising.*discount='auto'") as ei:
        kpi.fit(k0)
    d = ei.value.diagnosis
    assert d["iteration"] == 0 and d["stage"] == "policy iteration" and d["values"] is None
    torch.testing.assert_close(d["policies"][0], k0)
    # generator of the closed loop on {x, x^2}: eigenvalues (a + 1) and 2 (a + 1) + s^2 (Ito); EM bias O(dt)
    eig = np.sort(d["spectrum"].real.numpy())
    np.testing.assert_allclose(eig, [a + 1, 2 * (a + 1) + s * s], rtol=0.05)
    assert d["spectral_abscissa"] == pytest.approx(eig[-1])


def test_kpi_uncontrollable_unstable_system_exhausts_continuation():
    a, s = 0.4, 0.3
    system = LinearSDE(A=a, B=0.0, Q=1.0, r=1.0, sigma=s, box=[[-1.0, 1.0]])
    kpi = KoopmanPolicyIteration(system, Monomials(1, (1, 2)), DataDesign(n_states=2000, n_realizations=100,
                                 states="uniform"), PolicyIterationOptions(zero_gradient=False, max_iter=4))
    with pytest.raises(DivergenceError, match="did not reach a stabilising undiscounted policy") as ei:
        kpi.fit()
    d = ei.value.diagnosis
    assert d["lambda"] > d["spectral_abscissa"] > 0 and len(d["lambdas"]) == 4 and d["values"].shape == (4, 2)
    np.testing.assert_allclose(np.sort(d["spectrum"].real.numpy()), [a, 2 * a + s * s], rtol=0.05, atol=0.02)


def test_kpi_overflowing_data_is_a_divergence_not_a_matrix_error():
    # finite states whose quartic features overflow float64 (1e90^4): the Gram sums become inf
    system = LinearSDE(A=0.5, B=1.0, Q=1.0, r=1.0, sigma=0.3, box=[[-1e90, 1e90]])
    kpi = KoopmanPolicyIteration(system, Monomials(1, (1, 4)), DataDesign(n_states=50, n_realizations=5,
                                 states="uniform"))
    with pytest.raises(DivergenceError, match=r"not finite.*overflow") as ei:
        kpi.fit()
    d = ei.value.diagnosis
    assert d["stage"] == "data" and d["inputs"] == "zero" and "G" in d["non_finite"] and d["box"] == [[-1e90, 1e90]]


# -------------------------------------------------------------------------------------- (f) all solvers fail
def _fake_status(status: str):
    """Stand-in for cvxpy.Problem.solve that reports ``status`` and sets no values (as a failed solver does)."""

    def solve(self, *args, **kwargs):
        self._status = status
        return None

    return solve


@pytest.mark.parametrize("case", ["both raise", "both hit iteration limits", "residual above tolerance",
                                  "named solver fails, no fallback", "all report infeasible_inaccurate",
                                  "optimal status without values"])
def test_every_way_all_solvers_fail(tiny, monkeypatch, case):
    sysc, basis, gen = tiny
    opts: dict = {}
    kw: dict = {}
    err, expect = SolverError, ["CLARABEL", "SCS"]
    if case == "both raise":
        monkeypatch.setattr(CLARABEL, "solve_via_data", _raise_solver_error)
        monkeypatch.setattr(SCS, "solve_via_data", _raise_solver_error)
        pattern = r"\('CLARABEL', 'error: forced numerical failure'\), \('SCS', 'error: forced numerical failure'\)"
    elif case == "both hit iteration limits":
        opts = {"CLARABEL": {"max_iter": 1}, "SCS": {"max_iters": 1}}
        pattern = r"\('CLARABEL', 'user_limit'\), \('SCS', '\w+ but constraint residual"
    elif case == "residual above tolerance":
        kw = {"residual_tol": 0.0}
        pattern = r"\('CLARABEL', 'optimal but constraint residual .*\('SCS', '\w+ but constraint residual"
    elif case == "named solver fails, no fallback":
        opts, kw, expect = {"CLARABEL": {"max_iter": 1}}, {"solver": "CLARABEL"}, ["CLARABEL"]
        pattern = r"attempts: \[\('CLARABEL', 'user_limit'\)\]\. Change: "
    elif case == "all report infeasible_inaccurate":
        monkeypatch.setattr(cp.Problem, "solve", _fake_status(cp.INFEASIBLE_INACCURATE))
        err = InfeasibleProblemError
        pattern = r"is infeasible_inaccurate \(attempts: \[\('CLARABEL', 'infeasible_inaccurate'\), \('SCS', "
    else:
        monkeypatch.setattr(cp.Problem, "solve", _fake_status(cp.OPTIMAL))
        pattern = r"\('CLARABEL', 'optimal \(no values\)'\), \('SCS', 'optimal \(no values\)'\)"
    ocp = DensityOCP(gen, basis, sysc, ProgramOptions(delta=DELTA, collocation=NCOL), SolverOptions(options=opts))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # cvxpy's own "solution may be inaccurate"
        with pytest.raises(err) as ei:
            ocp.solve(**kw)
    msg = str(ei.value)
    assert re.search(pattern, msg), msg
    assert [s for s in ("CLARABEL", "SCS") if f"('{s}'," in msg] == expect
    # the message says what to change, by config keys
    remedy = "method.init_args.program.delta" if err is InfeasibleProblemError else "method.init_args.solver.name"
    assert remedy in msg and "method.init_args.program.constraint" in msg, msg
    # a failed solve leaves the object usable: undo the fault and the same instance solves
    monkeypatch.undo()
    if case not in ("both hit iteration limits", "named solver fails, no fallback"):
        sol = ocp.solve()
        assert sol.status == "optimal" and sol.solver == "CLARABEL"
