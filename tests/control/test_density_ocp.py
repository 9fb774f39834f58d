"""The P-F density program: against an independently written cvxpy formulation, relaxations, bounds, state
constraints, stabilisation, and every error path."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import cvxpy as cp
import numpy as np
import pytest
import torch

from sdeoc_torch.artifacts import load_controller, save_controller
from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.control.density_ocp import (
    STABILIZATION_PROGRAM,
    DensityController,
    DensityOCP,
    stabilization_program,
)
from sdeoc_torch.control.model_based import galerkin_generators
from sdeoc_torch.control.program_terms import check_variants
from sdeoc_torch.data import simulate
from sdeoc_torch.errors import InfeasibleProblemError, SolverError, SolverInaccurateWarning, ValidationError
from sdeoc_torch.operators import TransferGenerators
from sdeoc_torch.options import ProgramOptions, SolverOptions
from sdeoc_torch.systems import ScalarCubic


@pytest.fixture(scope="module")
def tiny() -> tuple[ScalarCubic, GaussianRBF, object]:
    sysc = ScalarCubic(a=0.01, sigma=0.5, r=1.0, box=(-3.0, 3.0))
    basis = GaussianRBF.grid([[-4.0, 4.0]], 9, width=1.0)
    return sysc, basis, galerkin_generators(sysc, basis)


@pytest.fixture(scope="module")
def medium() -> tuple[ScalarCubic, GaussianRBF, object]:
    sysc = ScalarCubic(a=0.01, sigma=0.5, r=1.0, box=(-6.0, 6.0))
    basis = GaussianRBF.grid([[-9.0, 9.0]], 37, width=0.5)
    return sysc, basis, galerkin_generators(sysc, basis)


def _independent_program(M0: np.ndarray, Mg: np.ndarray, c: np.ndarray, s: float, r: float, delta: float,
                         n_col: int, relax: bool = False) -> tuple[float, np.ndarray, np.ndarray]:
    """The program written from scratch: removal of |c| <= delta, d = int x^2 psi (closed form), perspective cost
    as one quad_over_lin per collocation point with trapezoid-free uniform weights, equality -(M0 v + Mg w) = 1."""
    keep = np.abs(c) > delta
    M0k, Mgk, ck = M0[np.ix_(keep, keep)], Mg[np.ix_(keep, keep)], c[keep]
    d = math.sqrt(2 * math.pi) * s * (s * s + ck * ck)
    xs = np.linspace(c.min() - s, c.max() + s, n_col)
    h = xs[1] - xs[0]
    xs_s = xs[np.abs(xs) > delta]
    Psi = np.exp(-((xs_s[:, None] - ck[None, :]) ** 2) / (2 * s * s))
    v = cp.Variable(keep.sum(), nonneg=True)
    w = cp.Variable(keep.sum())
    cost = d @ v + r * h * sum(cp.quad_over_lin(Psi[i] @ w, Psi[i] @ v) for i in range(len(xs_s)))
    lhs = -(M0k @ v + Mgk @ w)
    cons = [lhs >= 1.0] if relax else [lhs == 1.0]
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver="CLARABEL")
    assert prob.status == "optimal"
    return float(prob.value), v.value, w.value


@pytest.mark.parametrize("backend", ["quad_over_lin", "soc"])
def test_matches_independent_formulation(tiny, backend) -> None:
    sysc, basis, gen = tiny
    ocp = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, collocation=40, perspective_backend=backend))
    sol = ocp.solve()
    val, v, w = _independent_program(gen.M0.numpy(), gen.Mg[0].numpy(), basis.centers[:, 0].numpy(), 1.0, 1.0,
                                     0.5, 40)
    assert sol.objective == pytest.approx(val, rel=1e-6)
    assert sol.status == "optimal" and sol.solver == "CLARABEL" and sol.residual < 1e-7
    # the controller is the same function
    x = torch.linspace(-3.0, 3.0, 25, dtype=torch.float64).reshape(-1, 1)
    ck = basis.centers[:, 0].numpy()
    ck = ck[np.abs(ck) > 0.5]
    P = np.exp(-((x.numpy() - ck[None, :]) ** 2) / 2.0)
    np.testing.assert_allclose(sol.controller(x)[:, 0].numpy(), (P @ w) / (P @ v), rtol=1e-4, atol=1e-5)
    assert sol.state_cost + sol.control_cost == pytest.approx(sol.objective)


def test_inequality_relaxation_is_a_relaxation(tiny) -> None:
    sysc, basis, gen = tiny
    eq = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, collocation=40)).solve()
    ineq_ocp = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, collocation=40, constraint="inequality"))
    ineq = ineq_ocp.solve()
    val, _, _ = _independent_program(gen.M0.numpy(), gen.Mg[0].numpy(), basis.centers[:, 0].numpy(), 1.0, 1.0,
                                     0.5, 40, relax=True)
    assert ineq.objective == pytest.approx(val, rel=1e-6)
    assert ineq.objective <= eq.objective * (1 + 1e-8)
    g = -(ineq_ocp.M0 @ ineq.v + ineq_ocp.Mg[0] @ ineq.W[:, 0])
    assert float((g - 1.0).min()) > -1e-7


def test_kappa_repaired_is_bounded_and_the_printed_one_is_not(tiny) -> None:
    sysc, basis, gen = tiny
    kap = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, collocation=40, control_cost="kappa")).solve()
    per = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, collocation=40)).solve()
    x = torch.linspace(-3.0, 3.0, 13, dtype=torch.float64).reshape(-1, 1)
    assert bool(torch.isfinite(kap.controller(x)).all())
    assert float(kap.controller(x).abs().max()) < 1e3
    # the repaired kappa cost sum w'Dw / (s 1'v) lower-bounds int rho_bar^2 / rho, so its optimum is not larger
    assert kap.objective <= per.objective * (1 + 1e-6)
    # the program as printed (kappa free above s 1'v): the control term can be driven to 0 -- |W| blows up
    keep = (basis.centers[:, 0].abs() > 0.5).numpy()
    M0 = gen.M0.numpy()[np.ix_(keep, keep)]
    Mg = gen.Mg[0].numpy()[np.ix_(keep, keep)]
    ck = basis.centers[:, 0].numpy()[keep]
    d = math.sqrt(2 * math.pi) * (1 + ck**2)
    D = basis.remove(torch.from_numpy(~keep)).gram().numpy()
    L = np.linalg.cholesky(D)
    v = cp.Variable(keep.sum(), nonneg=True)
    w = cp.Variable(keep.sum())
    kappa = cp.Variable(pos=True)
    prob = cp.Problem(cp.Minimize(d @ v + cp.quad_over_lin(L.T @ w, kappa)),
                      [-(M0 @ v + Mg @ w) == 1.0, cp.sum(v) <= kappa])
    # the infimum (control term -> 0) is not attained: the solver either fails, reports unboundedness, or
    # returns a point with kappa run away
    try:
        prob.solve(solver="CLARABEL")
    except cp.error.SolverError:
        return
    assert prob.status in ("optimal", "optimal_inaccurate", "unbounded", "unbounded_inaccurate")
    if prob.status.startswith("optimal"):
        assert float(kappa.value) > 1e3 * float(np.sum(v.value))  # kappa ran away
        assert prob.value < kap.objective


def test_h0_parameter_scales_the_solution_and_user_constraints(tiny) -> None:
    sysc, basis, gen = tiny
    ocp = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, collocation=40))
    prob = ocp.to_cvxpy()
    assert set(ocp.variables) >= {"v", "w0"} and set(ocp.parameters) == {"source", "r"}
    assert prob is ocp.to_cvxpy()
    s1 = ocp.solve()
    ocp.parameters["source"].value = 2.0 * ocp.source.numpy()
    s2 = ocp.solve()
    # the program is positively homogeneous in (v, W, source): v doubles, the controller does not change
    assert torch.allclose(s2.v, 2 * s1.v, rtol=1e-4, atol=1e-7)
    x = torch.linspace(-3.0, 3.0, 13, dtype=torch.float64).reshape(-1, 1)
    assert torch.allclose(s2.controller(x), s1.controller(x), rtol=1e-4, atol=1e-6)
    ocp.parameters["source"].value = ocp.source.numpy()
    # a user constraint: cap the control coefficient of the outermost kept bump
    w0 = ocp.variables["w0"]
    s3 = ocp.solve(extra_constraints=[w0[-1] >= -0.1 * float(s1.v[-1])])
    assert float(s3.W[-1, 0]) >= -0.1 * float(s1.v[-1]) - 1e-7
    assert s3.objective >= s1.objective * (1 - 1e-8)


@pytest.mark.parametrize("mode", ["coefficients", "collocation"])
def test_input_bound_holds_on_a_dense_grid(medium, mode) -> None:
    sysc, basis, gen = medium
    free = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5)).solve()
    x = torch.linspace(-8.0, 8.0, 3001, dtype=torch.float64).reshape(-1, 1)
    assert float(free.controller(x).abs().max()) > 10.0  # the bound below is active
    # (a bound below the drift 0.01 x^3 at the basis edge, e.g. 3, makes the program infeasible, as it should)
    sol = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, input_bound=9.0, input_bound_mode=mode)).solve()
    u = sol.controller(x)
    # coefficient mode: u is a convex combination of w_k/v_k, so the bound holds everywhere up to solver tolerance;
    # collocation mode: exactly at the collocation points, between them up to interpolation error
    tol = 1e-6 if mode == "coefficients" else 2e-2
    assert float(u.abs().max()) <= 9.0 * (1 + tol)
    assert sol.objective >= free.objective * (1 - 1e-8)
    assert float(sol.controller(torch.tensor([[5.0]], dtype=torch.float64))) < -4.0  # still pushes hard


def test_state_constraint_keeps_density_out_and_pushes_away(medium) -> None:
    sysc, basis, gen = medium
    F = [[3.5, 20.0]]
    ocp = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, constraint="inequality"), forbidden=F,
                     forbidden_tol=1e-4)
    sol = ocp.solve()
    assert sol.info["forbidden_mass"] <= 1e-4 * (1 + 1e-3)
    assert sol.info["forbidden_mass"] < 1e-4 * sol.info["total_mass"]
    free = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, constraint="inequality")).solve()
    # near F the constrained law pushes away harder than the unconstrained one
    xb = torch.tensor([[2.5], [3.0]], dtype=torch.float64)
    assert bool((sol.controller(xb) < free.controller(xb)).all())
    # closed loop from x0 in [-5, 2.5]: the fraction of time spent in F is small
    gen0 = torch.Generator().manual_seed(0)
    x0 = -5.0 + 7.5 * torch.rand(400, 1, generator=gen0, dtype=torch.float64)
    res = simulate(sysc, sol.controller, x0, T=4.0, dt=0.005, seed=1, record_every=1)
    assert res.paths is not None
    frac = float((res.paths[:, :, 0] >= 3.5).double().mean())
    assert frac < 1e-3
    assert not bool(res.diverged.any())


def test_stabilization_feasibility(medium) -> None:
    sysc, basis, gen = medium
    prog = stabilization_program(gen, basis, sysc, margin=1.0,
                                 program=replace(STABILIZATION_PROGRAM, delta=0.5, input_bound=20.0))
    sol = prog.solve()
    g = -(prog.M0 @ sol.v + prog.Mg[0] @ sol.W[:, 0])
    assert float(g.min()) >= 1.0 - 1e-6
    x = torch.linspace(0.6, 6.0, 28, dtype=torch.float64).reshape(-1, 1)
    assert bool((sol.controller(x) < 0).all()) and bool((sol.controller(-x) > 0).all())
    gen0 = torch.Generator().manual_seed(2)
    x0 = -6.0 + 12.0 * torch.rand(300, 1, generator=gen0, dtype=torch.float64)
    res = simulate(sysc, sol.controller, x0, T=10.0, dt=0.005, seed=3)
    assert not bool(res.diverged.any())
    assert float((res.x_final.abs() < 0.6).double().mean()) > 0.99


def test_infeasible_without_removal_is_reported(tiny) -> None:
    sysc, basis, gen = tiny
    # mass-conserving: paper correction 7 (docs/THEORY.md#correction-7)
    ocp = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.0, collocation=40))
    assert float(ocp.mass_balance().abs().max()) < 1e-8
    with pytest.raises(InfeasibleProblemError, match="infeasible") as ei:
        ocp.solve()
    assert "CLARABEL" in str(ei.value) and "column sums" in str(ei.value)


def test_failed_solves_never_return_a_controller(tiny) -> None:
    sysc, basis, gen = tiny
    ocp = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, collocation=40))
    with pytest.raises(SolverError, match="residual"):
        ocp.solve(residual_tol=0.0)
    # primary stopped after 2 iterations: the fallback (SCS) answers, with a warning
    ocp2 = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, collocation=40),
                      SolverOptions(options={"CLARABEL": {"max_iter": 2},
                                             "SCS": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200000}}))
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        sol = ocp2.solve()
    assert any(issubclass(w.category, SolverInaccurateWarning) for w in rec)
    assert sol.solver == "SCS" and sol.attempts[0][0] == "CLARABEL"
    ref = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, collocation=40)).solve()
    assert sol.objective == pytest.approx(ref.objective, rel=1e-3)


def test_density_controller_and_artifact_roundtrip(tiny, tmp_path) -> None:
    sysc, basis, gen = tiny
    sol = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, collocation=40)).solve()
    ctrl = sol.controller
    x = torch.linspace(-4.0, 4.0, 17, dtype=torch.float64).reshape(-1, 1)
    psi = ctrl.basis(x)
    assert torch.allclose(ctrl(x), (psi @ ctrl.W) / (psi @ ctrl.v).unsqueeze(1))
    assert torch.allclose(ctrl.density(x), psi @ ctrl.v)
    far = torch.tensor([[1e4]], dtype=torch.float64)
    assert float(ctrl(far)) == 0.0  # every bump underflows: 0, not NaN
    path = tmp_path / "pf.pt"
    save_controller(ctrl, path, example_input=x)
    back = load_controller(path)
    assert torch.allclose(back(x), ctrl(x))
    with pytest.raises(ValidationError, match="v must be"):
        DensityController(basis, torch.ones(3), torch.ones(3, 1))


def test_bad_inputs_fail_before_any_solve(tiny) -> None:
    sysc, basis, gen = tiny
    K = basis.K
    M0, Mg = gen.M0, gen.Mg
    with pytest.raises(ValidationError, match="M0 must have shape"):
        DensityOCP(M0=M0[:5, :5], Mg=Mg, basis=basis, system=sysc)
    with pytest.raises(ValidationError, match="Mg must have shape"):
        DensityOCP(M0=M0, Mg=Mg[:, :5], basis=basis, system=sysc)
    with pytest.raises(ValidationError, match="for this basis"):
        DensityOCP(gen, GaussianRBF.grid([[-4.0, 4.0]], 11), sysc)
    with pytest.raises(ValidationError, match="either"):
        DensityOCP(gen, basis, sysc, M0=M0, Mg=Mg)
    with pytest.raises(ValidationError, match="M0 and Mg"):
        DensityOCP(object(), basis, sysc)
    with pytest.raises(ValidationError, match="NaN"):
        DensityOCP(M0=M0 * float("nan"), Mg=Mg, basis=basis, system=sysc)
    with pytest.raises(ValidationError, match="r must be"):
        DensityOCP(gen, basis, sysc, r=0.0)
    with pytest.raises(ValidationError, match="r must be"):
        DensityOCP(gen, basis, sysc, r=-1.0)
    with pytest.raises(ValidationError, match="r is required"):
        DensityOCP(gen, basis, None, state_cost=torch.ones(K, dtype=torch.float64))
    with pytest.raises(ValidationError, match="removes all"):
        DensityOCP(gen, basis, sysc, ProgramOptions(delta=100.0))
    with pytest.raises(ValidationError, match="no collocation point"):
        DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, collocation=torch.zeros(4, 1, dtype=torch.float64)))
    with pytest.raises(ValidationError, match="origin"):
        DensityOCP(gen, basis, sysc, forbidden=[[-1.0, 1.0]])
    with pytest.raises(ValidationError, match="origin"):
        DensityOCP(gen, basis, sysc, forbidden=lambda x: x[:, 0].abs() < 0.2)
    with pytest.raises(ValidationError, match="forbidden"):
        DensityOCP(gen, basis, sysc, forbidden=[[2.0, 1.0]])
    with pytest.raises(ValidationError, match="constraint"):
        DensityOCP(gen, basis, sysc, ProgramOptions(constraint="<="))
    with pytest.raises(ValidationError, match="control_cost"):
        DensityOCP(gen, basis, sysc, ProgramOptions(control_cost="l2"))
    with pytest.raises(ValidationError, match="kappa"):
        DensityOCP(gen, basis, sysc, ProgramOptions(control_cost="kappa", positivity="collocation"))
    with pytest.raises(ValidationError, match="input_bound"):
        DensityOCP(gen, basis, sysc, ProgramOptions(input_bound=0.0))
    with pytest.raises(ValidationError, match="input_bound"):
        DensityOCP(gen, basis, sysc, ProgramOptions(input_bound=[1.0, 2.0]))
    with pytest.raises(ValidationError, match="input_bound_mode"):
        DensityOCP(gen, basis, sysc, ProgramOptions(input_bound=1.0, positivity="collocation"))
    with pytest.raises(ValidationError, match="h0"):
        DensityOCP(gen, basis, sysc, h0=-torch.ones(K, dtype=torch.float64))
    with pytest.raises(ValidationError, match="h0"):
        DensityOCP(gen, basis, sysc, h0=torch.ones(3, dtype=torch.float64))
    with pytest.raises(ValidationError, match="h0"):
        DensityOCP(gen, basis, sysc, h0=-1.0)
    with pytest.raises(ValidationError, match="not installed"):
        DensityOCP(gen, basis, sysc, solver=SolverOptions(name="MOSEK_NOT_HERE"))
    with pytest.raises(ValidationError, match="basis"):
        DensityOCP(gen, None, sysc)
    with pytest.raises(ValidationError, match="inputs"):
        DensityOCP(M0=M0, Mg=torch.stack([Mg[0], Mg[0]]), basis=basis, system=sysc)
    with pytest.raises(ValidationError, match="state_cost"):
        DensityOCP(gen, basis, None, r=1.0, state_cost=torch.ones(3, dtype=torch.float64))
    with pytest.raises(ValidationError, match="not both"):
        DensityOCP(gen, basis, sysc, ProgramOptions(h0_scale=2.0), h0=1.0)
    with pytest.raises(ValidationError, match="ProgramOptions"):
        DensityOCP(gen, basis, sysc, {"delta": 0.5})
    with pytest.raises(ValidationError, match="SolverOptions"):
        DensityOCP(gen, basis, sysc, solver="SCS")
    with pytest.raises(ValidationError, match="fixes constraint"):
        stabilization_program(gen, basis, sysc, program=ProgramOptions())


def test_h0_scale_is_the_scaled_default_source(tiny) -> None:
    sysc, basis, gen = tiny
    scaled = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, collocation=40, h0_scale=2.0))
    given = DensityOCP(gen, basis, sysc, ProgramOptions(delta=0.5, collocation=40), h0=2.0)
    assert torch.equal(scaled.source, 2.0 * torch.ones(scaled.K_kept, dtype=torch.float64))
    assert torch.equal(scaled.source, given.source)


def test_every_program_option_has_a_builder() -> None:
    for kw in ({"constraint": "inequality"}, {"control_cost": "kappa"}, {"control_cost": "none"},
               {"perspective_backend": "soc"}, {"perspective_backend": "quad_over_lin"},
               {"positivity": "collocation", "input_bound_mode": "collocation", "input_bound": 1.0}):
        check_variants(ProgramOptions(**kw))


def test_koopman_generators_are_converted_to_pf(tiny) -> None:
    sysc, basis, gen = tiny
    Lam = basis.gram()
    # Koopman coefficients L with M = Lam^-1 L' Lam  <=>  L = Lam^-1 M' Lam
    L0 = torch.linalg.solve(Lam, gen.M0.T @ Lam)
    Lg = torch.stack([torch.linalg.solve(Lam, gen.Mg[0].T @ Lam)])
    tg = TransferGenerators(M0=L0, Mg=Lg, kind="koopman", dt=0.01, estimator="edmd")
    ocp = DensityOCP(tg, basis, sysc, ProgramOptions(delta=0.5, collocation=40))
    scale = float(gen.M0.abs().max())
    assert float((ocp.M0_full - gen.M0).abs().max()) < 1e-6 * scale
    assert float((ocp.Mg_full - gen.Mg).abs().max()) < 1e-6 * scale


def test_collocation_counts_per_dimension() -> None:
    basis = GaussianRBF.grid([[-1.0, 1.0], [-2.0, 2.0]], [3, 5])
    K = basis.K
    M0, Mg = -torch.eye(K, dtype=torch.float64), torch.zeros(1, K, K, dtype=torch.float64)
    ocp = DensityOCP(M0=M0, Mg=Mg, basis=basis, r=1.0, state_cost=torch.ones(K),
                     program=ProgramOptions(delta=0.1, collocation=[4, 6]))
    X = ocp.collocation_all
    assert X.shape == (24, 2)
    assert torch.unique(X[:, 0]).numel() == 4 and torch.unique(X[:, 1]).numel() == 6
    # cell volume = product of the per-dimension spacings on the centres' hull widened by one width
    s = basis.widths[0]
    h = torch.tensor([(2 + 2 * float(s[0])) / 3, (4 + 2 * float(s[1])) / 5], dtype=torch.float64)
    assert float(ocp.omega[0]) == pytest.approx(float(h.prod()))
    with pytest.raises(ValidationError, match="one count per dimension"):
        DensityOCP(M0=M0, Mg=Mg, basis=basis, r=1.0, state_cost=torch.ones(K),
                   program=ProgramOptions(collocation=[4, 6, 8]))
