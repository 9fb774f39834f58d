"""The diagnostics: each check fires on the defect it names (with numbers from an independent computation), stays
silent on a healthy design, changes no computed matrix, and names options that a train.py config accepts."""

from __future__ import annotations

import json
import math
import textwrap
import warnings

import numpy as np
import pytest
import torch
from torch import nn

from sdeoc_torch import diagnostics as dg
from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.control.lqr import LinearFeedback
from sdeoc_torch.diagnostics import DiagnosticWarning
from sdeoc_torch.errors import IllConditionedWarning, ValidationError
from sdeoc_torch.operators import (
    GramAccumulator,
    design_moments,
    generators_from_accumulators,
    generators_from_grams,
)
from sdeoc_torch.options import DataDesign, EstimationOptions
from sdeoc_torch.systems import LinearSDE, ScalarPF, get_system


def _codes(records) -> list[str]:
    return [r["code"] for r in records]


def _accumulate(system, basis, x, R=8, seed=0, modes=("zero", ("step", 0, 1.0))):
    """Gram accumulators of exact one-step Euler data from the states ``x`` (one per mode of the paper design)."""
    gen = torch.Generator().manual_seed(seed)
    dt = 0.01
    accs = {}
    noise = torch.randn(x.shape[0], R, system.p, generator=gen, dtype=torch.float64)
    for key, mode in zip(("zero", "step0"), modes, strict=True):
        u = torch.zeros(x.shape[0], system.m, dtype=torch.float64) if mode == "zero" else \
            torch.ones(x.shape[0], system.m, dtype=torch.float64)
        drift = system.f(x) + (system.g(x) @ u[..., None])[..., 0]
        diff = system.sigma * system.noise(x)  # (B, n, p)
        y = x[:, None, :] + drift[:, None, :] * dt + math.sqrt(dt) * torch.einsum("bnp,brp->brn", diff, noise)
        acc = GramAccumulator(basis)
        acc.update_xy(x, y)
        accs[key] = acc
    return accs


def _design(N: int, R: int = 8) -> DataDesign:
    return DataDesign(dt=0.01, n_states=N, n_realizations=R, margin=0.0, common_noise=True, excitation="step",
                      amplitude=1.0)


# ------------------------------------------------------------------------------------------------ (a) N < K
def test_fewer_states_than_functions_warns_with_the_rank_bound_and_the_key():
    system = ScalarPF()
    basis = GaussianRBF.grid(torch.tensor([[-10.0, 10.0]]), 25)
    x = torch.linspace(-9.0, 9.0, 10, dtype=torch.float64)[:, None]
    accs = _accumulate(system, basis, x)
    est = EstimationOptions(estimator="edmd", reg=1e-8, mass_correction=True)
    with pytest.warns(DiagnosticWarning, match=r"10 data states for K = 25") as rec:
        _, _, diag = generators_from_accumulators(accs, basis, _design(10), est)
    found = [w.message.record for w in rec if isinstance(w.message, DiagnosticWarning)]
    small = next(r for r in found if r["code"] == "too_few_states")
    # the rank bound it states is the true rank of the data Gram matrix (computed independently)
    G = accs["zero"].G
    assert int(torch.linalg.matrix_rank(G)) <= 10
    assert small["values"] == {"n_states": 10, "n_pairs": 80, "K": 25}
    assert "method.init_args.design.n_states" in small["message"]
    assert "too_few_states" in _codes(diag["diagnostics"])
    json.dumps(diag["diagnostics"])  # JSON-able, as metrics.json needs


def test_kpi_remedies_name_its_own_options():
    d = dg.check_sample_size(10, 100, 14, remedy=dg.kpi_remedy(14))
    assert "method.init_args.policy_iteration.reg" in d.message and "estimation.reg" not in d.message
    G = torch.zeros(3, 3, dtype=torch.float64)
    G[0, 0] = 1.0
    g = dg.check_gram(G, remedy=dg.kpi_remedy(3))
    assert g.values["rank"] == 1 and "method.init_args.basis.init_args.degree" in g.message


def test_enough_states_is_silent():
    assert dg.check_sample_size(100, 800, 25) is None
    assert dg.check_sample_size(40, 40, 40) is None
    d = dg.check_sample_size(30, 3000, 40)  # many realisations do not raise the rank
    assert d is not None and d.code == "too_few_states" and d.values["n_pairs"] == 3000


# ------------------------------------------------------------------------------------- (b) bumps without data
def _analytic_coverage(centres: torch.Tensor, s: float, lo: float, hi: float) -> torch.Tensor:
    """E[psi_k(x)^2] / int psi_k^2 for x ~ U[lo, hi] (erf closed form), relative to its largest value."""
    e = torch.special.erf((hi - centres) / s) - torch.special.erf((lo - centres) / s)
    return e / e.max()


def test_bumps_without_data_are_counted_and_located():
    centres = torch.linspace(-10.0, 10.0, 21, dtype=torch.float64)
    basis = GaussianRBF(centres[:, None], 0.5)
    x = torch.linspace(-2.0, 2.0, 2001, dtype=torch.float64)[:, None]  # data only on [-2, 2]
    G = GramAccumulator(basis)
    G.update_xy(x, x[:, None, :])
    d = dg.check_coverage(G.G.diagonal(), basis.centers, basis.gram().diagonal())
    truth = _analytic_coverage(centres, 0.5, -2.0, 2.0) < dg.COVERAGE_MIN
    assert int(truth.sum()) == 14  # |c| >= 4: two widths past the data edge and more
    assert d is not None and d.code == "empty_basis_functions"
    assert d.values["count"] == 14
    assert d.values["empty_index"] == truth.nonzero().reshape(-1).tolist()
    assert d.values["centre_box"] == [[-10.0, 10.0]]
    assert "method.init_args.design.margin" in d.message and "method.init_args.basis.init_args.scale" in d.message


def test_one_sided_empty_region_gives_its_box():
    basis = GaussianRBF.grid(torch.tensor([[-1.0, 1.0], [-1.0, 1.0]]), [5, 5])
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(4000, 2, generator=gen, dtype=torch.float64) * 2 - 1
    # no data right of x1 = -0.25: the centres at x1 = 1 are 2.5 widths (0.5) away, those at x1 = 0.5 1.5 widths
    x = x[x[:, 0] < -0.25]
    G = GramAccumulator(basis)
    G.update_xy(x, x[:, None, :])
    d = dg.check_coverage(G.G.diagonal(), basis.centers, basis.gram().diagonal())
    assert d is not None and d.values["count"] == 5
    assert d.values["centre_box"] == [[1.0, 1.0], [-1.0, 1.0]]


def test_no_margin_is_not_an_empty_bump():
    """Data on the basis box itself (no margin): edge bumps keep about half their mass; nothing fires."""
    basis = GaussianRBF.grid(torch.tensor([[-1.0, 1.0], [-1.0, 1.0]]), [9, 9])
    x = torch.cartesian_prod(*(torch.linspace(-1, 1, 60, dtype=torch.float64),) * 2)
    G = GramAccumulator(basis)
    G.update_xy(x, x[:, None, :])
    assert dg.check_coverage(G.G.diagonal(), basis.centers, basis.gram().diagonal()) is None


# ------------------------------------------------------------------------------------------ (c) singular Gram
def test_duplicated_function_gives_a_rank_deficient_gram_and_the_remedies():
    c = torch.tensor([[-1.0], [0.0], [0.0], [1.0]], dtype=torch.float64)  # psi_1 == psi_2
    basis = GaussianRBF(c, 0.7)
    x = torch.linspace(-2, 2, 400, dtype=torch.float64)[:, None]
    G = GramAccumulator(basis)
    G.update_xy(x, x[:, None, :])
    assert int(torch.linalg.matrix_rank(G.G)) == 3  # independent truth
    d = dg.check_gram(G.G, reg=0.0, n_states=400)
    assert d is not None and d.code == "singular_gram" and d.values["rank"] == 3
    for key in ("estimation.reg", "basis.init_args.num_per_dim", "design.n_states"):
        assert f"method.init_args.{key}" in d.message
    # a ridge of the suggested size makes it regular (below the threshold)
    assert dg.check_gram(G.G, reg=float(d.values["suggested_reg"])) is None
    # and the ridge is what the EDMD solve sees: cond(G + reg I) from an independent eigen-solve
    ev = torch.linalg.eigvalsh(G.G + d.values["suggested_reg"] * torch.eye(4, dtype=torch.float64))
    assert float(ev[-1] / ev[0]) < dg.COND_MAX


def test_warnings_change_no_matrix():
    """The generators with the checks firing are those of the plain estimate (generators_from_grams)."""
    system = ScalarPF()
    c = torch.tensor([[-4.0], [0.0], [0.0], [4.0], [30.0]], dtype=torch.float64)  # a duplicate and an empty bump
    basis = GaussianRBF(c, 2.0)
    x = torch.linspace(-9.0, 9.0, 3, dtype=torch.float64)[:, None]  # and N < K
    accs = _accumulate(system, basis, x)
    est = EstimationOptions(estimator="edmd", reg=0.0, mass_correction=False)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        M0, Mg, diag = generators_from_accumulators(accs, basis, _design(3), est)
    assert {"too_few_states", "empty_basis_functions", "singular_gram", "mass_defect"} <= set(
        _codes(diag["diagnostics"]))
    assert any(issubclass(w.category, DiagnosticWarning) for w in rec)
    G, A, _ = design_moments(list(accs.values()))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IllConditionedWarning)
        M0_ref, Mg_ref, _ = generators_from_grams(G, A, basis.gram(), 0.01, "pf", "edmd", 0.0)
    assert torch.equal(M0, M0_ref) and torch.equal(Mg, Mg_ref)


# ------------------------------------------------------------------------------------------ (d) mass defect
def test_leaking_column_of_a_rate_matrix_is_found():
    gen = torch.Generator().manual_seed(1)
    K = 6
    Q = torch.rand(K, K, generator=gen, dtype=torch.float64)
    Q.fill_diagonal_(0.0)
    Q -= torch.diag(Q.sum(dim=0))  # a Markov rate matrix: columns sum to 0 (mass-conserving for s = 1)
    s = torch.ones(K, dtype=torch.float64)
    assert dg.check_mass_defect(Q, s) is None
    leak = Q.clone()
    leak[3, 3] -= 0.5 * abs(float(Q[3, 3]))  # column 3 loses a third of its outflow
    d = dg.check_mass_defect(leak, s)
    assert d is not None and d.values["worst_column"] == 3 and d.values["leaking_columns"] == 1
    assert d.values["worst_relative_defect"] == pytest.approx(1 / 3, rel=1e-12)
    assert "method.init_args.estimation.mass_correction: true" in d.message


def test_mass_correction_silences_the_mass_check():
    system = ScalarPF()
    basis = GaussianRBF.grid(torch.tensor([[-10.0, 10.0]]), 15)
    x = torch.linspace(-10.0, 10.0, 200, dtype=torch.float64)[:, None]
    accs = _accumulate(system, basis, x)
    with pytest.warns(DiagnosticWarning, match="mass_defect"):
        _, _, off = generators_from_accumulators(accs, basis, _design(200),
                                                    EstimationOptions(estimator="edmd", mass_correction=False))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DiagnosticWarning)
        M0, _, on = generators_from_accumulators(accs, basis, _design(200),
                                                 EstimationOptions(estimator="edmd", mass_correction=True))
    assert "mass_defect" in _codes(off["diagnostics"]) and "diagnostics" not in on
    s = basis.integral()
    assert float((s @ M0).abs().max()) < 1e-10 * float(M0.abs().max() * s.max())


# ------------------------------------------------------------------------------------- (f) closed loop at 0
class _Kinked(nn.Module):
    """u = -k x + 0 * sqrt(|x|): the value of a linear law, but autograd gives NaN at 0 (0 * inf)."""

    def __init__(self, k: float) -> None:
        super().__init__()
        self.k = k

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return -self.k * x + 0.0 * x.abs().sqrt()


@pytest.mark.parametrize(("k", "gamma", "fires"), [(0.5, 0.0, True), (2.0, 0.0, False), (0.5, 1.5, False),
                                                   (0.2, 1.5, True), (1.0, 0.0, True)])
def test_spectral_abscissa_against_the_discounted_threshold(k, gamma, fires):
    """dx = (x + u) dt, u = -k x: the closed loop is 1 - k; with discount gamma the cost is finite iff
    1 - k < gamma / 2."""
    system = LinearSDE(A=[[1.0]], B=[[1.0]], discount=gamma)
    d = dg.check_closed_loop(system, LinearFeedback(torch.tensor([[k]], dtype=torch.float64)))
    assert (d is not None) == fires
    if fires:
        assert d.values["spectral_abscissa"] == pytest.approx(1 - k, abs=1e-12)
        assert d.values["threshold"] == pytest.approx(gamma / 2)
        assert "method.init_args.local.radius" in d.message and "method.init_args.program.delta" in d.message


def test_the_discounted_lqr_passes_and_a_weaker_gain_fails():
    """The threshold gamma / 2 is the one the optimal law meets: the stochastic LQR of the discounted double well
    (Riccati of A - gamma / 2 I) passes, a tenth of its gain, which leaves the unstable x1 direction, fails."""
    system = get_system("double_well_discounted")
    K, _ = system.stochastic_lqr()
    assert dg.check_closed_loop(system, LinearFeedback(K)) is None
    A, B = system.linearization()
    a_opt = float(torch.linalg.eigvals(A - B @ K).real.max())
    assert a_opt < system.discount / 2
    d = dg.check_closed_loop(system, LinearFeedback(0.1 * K))
    assert d is not None
    assert d.values["spectral_abscissa"] == pytest.approx(float(torch.linalg.eigvals(A - 0.1 * B @ K).real.max()),
                                                          abs=1e-9)


def test_closed_loop_jacobian_of_a_2d_system_and_the_fallback():
    A = torch.tensor([[0.0, 1.0], [2.0, -1.0]], dtype=torch.float64)
    B = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
    K = torch.tensor([[3.0, 1.0]], dtype=torch.float64)
    system = LinearSDE(A=A, B=B)
    J, how = dg.closed_loop_jacobian(system, LinearFeedback(K))
    assert how == "autograd"
    torch.testing.assert_close(J, A - B @ K, rtol=0, atol=1e-12)
    J1, how1 = dg.closed_loop_jacobian(LinearSDE(A=[[1.0]], B=[[1.0]]), _Kinked(3.0))
    assert how1 == "central differences" and float(J1) == pytest.approx(-2.0, abs=1e-6)


def test_pipeline_diagnostics_moves_stage_records_and_warns_for_the_law():
    class _Run:
        name = "kpi"

        def __init__(self) -> None:
            self.metrics = {"generators": {"gap": 0.0, "diagnostics": [{"code": "x", "message": "m", "values": {}}]}}
            self.controller = LinearFeedback(torch.tensor([[0.5]]))

    run = _Run()
    with pytest.warns(DiagnosticWarning, match=r"not_stabilising_at_origin.*policy_iteration\.max_iter"):
        recs = dg.pipeline_diagnostics(run, LinearSDE(A=[[1.0]], B=[[1.0]]))
    assert _codes(recs) == ["x", "not_stabilising_at_origin"]
    assert "diagnostics" not in run.metrics["generators"]
    json.dumps(recs)


# ------------------------------------------------------------------------------ config keys named by messages
def test_config_key_refuses_unknown_keys():
    with pytest.raises(ValidationError, match="not one of the config keys"):
        dg.config_key("design.n_state")


PF_KEYS = """
system: {class_path: sdeoc_torch.systems.ScalarPF}
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.RBFGrid
      init_args: {num_per_dim: 21, scale: 1.4, width_factor: 0.9}
    design: {n_states: 300, n_realizations: 20, margin: 2.0}
    estimation: {reg: 1.0e-9, mass_correction: true}
    program: {delta: 0.4, constraint: inequality, input_bound: 50.0}
    solver: {name: SCS, fallbacks: [CLARABEL], residual_tol: 0.002, options: {SCS: {eps: 1.0e-6}}}
    local: {radius: 0.3, n_states: 80, method: continuous, blend_radius: 1.2}
"""

KPI_KEYS = """
system: {class_path: sdeoc_torch.systems.ScalarKPI}
method:
  class_path: sdeoc_torch.pipelines.KPIControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.MonomialBasis
      init_args: {degree: [1, 3], include_constant: false}
    k0: lqr
    policy_iteration: {q_tol: 0.02, max_iter: 7, reg: 1.0e-9}
"""


def test_every_key_a_message_names_is_accepted_from_yaml(tmp_path, train_module):
    """Parse (and build) a train.py config that sets every key of CONFIG_KEYS to a non-default value."""
    parser = train_module.build_parser()
    built = {}
    for name, text in (("pf", PF_KEYS), ("kpi", KPI_KEYS)):
        path = tmp_path / f"{name}.yaml"
        path.write_text(textwrap.dedent(text))
        cfg = parser.parse_args(["--config", str(path), "--out", str(tmp_path / name)])
        built[name] = getattr(parser, "instantiate", parser.instantiate_classes)(cfg).method
    pf, kpi = built["pf"], built["kpi"]
    set_in_yaml = {*_yaml_keys(PF_KEYS), *_yaml_keys(KPI_KEYS)}
    assert set(dg.CONFIG_KEYS) <= set_in_yaml, set(dg.CONFIG_KEYS) - set_in_yaml
    assert pf.design.n_states == 300 and pf.design.margin == 2.0 and pf.estimation.reg == 1e-9
    assert pf.program.delta == 0.4 and pf.program.constraint == "inequality" and pf.solver.residual_tol == 0.002
    assert pf.solver.name == "SCS" and tuple(pf.solver.fallbacks) == ("CLARABEL",)
    assert pf.local_options.radius == 0.3 and pf.local_options.blend_radius == 1.2
    assert pf.basis_spec.num_per_dim == 21 and pf.basis_spec.width_factor == 0.9
    assert kpi.options.q_tol == 0.02 and kpi.options.max_iter == 7 and kpi.k0 == "lqr"
    assert kpi.options.reg == 1e-9 and tuple(kpi.basis_spec.degree) == (1, 3)


def _yaml_keys(text: str) -> set[str]:
    import yaml

    init = yaml.safe_load(textwrap.dedent(text))["method"]["init_args"]
    out = set()
    for group, value in init.items():
        if isinstance(value, dict):
            inner = value.get("init_args", value) if "class_path" in value else value
            prefix = f"{group}.init_args" if "class_path" in value else group
            out |= {f"{prefix}.{k}" for k in inner}
        else:
            out.add(group)
    return out


# ------------------------------------------------------------------------------------ what a train.py user sees
TINY_PF = """
system: {class_path: sdeoc_torch.systems.ScalarPF}
method:
  class_path: sdeoc_torch.pipelines.PFControl
  init_args:
    basis:
      class_path: sdeoc_torch.basis_factories.RBFGrid
      init_args: {num_per_dim: 31, scale: 1.4}
    design: {n_states: 20, n_realizations: 20, margin: 1.0}
    estimation: {generators: data, estimator: gedmd, reg: 1.0e-6, mass_correction: true}
    program: {constraint: inequality}
    local: {n_states: 60, n_realizations: 20}
trainer: {enable_progress_bar: false, checkpoint_every_n_steps: 0}
"""


def test_train_py_user_sees_the_message_and_metrics_json_holds_it(tmp_path, train_module):
    path = tmp_path / "pf.yaml"
    path.write_text(textwrap.dedent(TINY_PF))
    out = tmp_path / "run"
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        train_module.main(["--config", str(path), "--out", str(out), "--evaluate", "false", "--runner", "plain"])
    texts = [str(w.message) for w in rec if issubclass(w.category, DiagnosticWarning)]
    assert any("20 data states for K = 31" in t and "method.init_args.design.n_states" in t for t in texts), texts
    m = json.loads((out / "metrics.json").read_text())
    assert "too_few_states" in _codes(m["diagnostics"])
    assert "diagnostics" not in m.get("generators", {})  # moved to the top level, once


def test_kpi_q_message_names_q_tol(tmp_path, train_module):
    """From a config KPI carries a q its named basis does not hold (q itself joins the value basis); where it cannot,
    on a log regressed directly (no q feature there), the refusal names the config key of q_tol."""
    text = KPI_KEYS.replace("degree: [1, 3]", "degree: [1, 1]").replace(
        "policy_iteration: {q_tol: 0.02, max_iter: 7, reg: 1.0e-9}",
        "policy_iteration: {max_iter: 3}\n    design: {n_states: 50, n_realizations: 5, states: uniform}") + \
        "trainer: {enable_progress_bar: false, checkpoint_every_n_steps: 0}\n"
    assert "degree: [1, 1]" in text and "max_iter: 3" in text
    path = tmp_path / "kpi.yaml"
    path.write_text(textwrap.dedent(text))
    train_module.main(["--config", str(path), "--out", str(tmp_path / "k"), "--evaluate", "false", "--runner", "plain"])
    metrics = json.loads((tmp_path / "k" / "metrics.json").read_text())
    assert any("CostFeature" in note for note in metrics["notes"])
    # a log of the same system, regressed directly: q = x^2 against the basis {x} is refused
    gen = torch.Generator().manual_seed(0)
    x = 2.0 * torch.rand(2000, 1, generator=gen, dtype=torch.float64) - 1.0
    u = 2.0 * torch.rand(2000, 1, generator=gen, dtype=torch.float64) - 1.0
    y = x + (-(x**3) + u) * 0.01 + 0.05 * x * torch.randn(2000, 1, generator=gen, dtype=torch.float64)
    np.savez(tmp_path / "log.npz", x=x.numpy(), u=u.numpy(), y=y.numpy(), dt=np.float64(0.01))
    logged = text.replace("    k0: lqr\n", "    k0: zero\n") + "data: {model: generators}\n"
    (tmp_path / "kpi_log.yaml").write_text(textwrap.dedent(logged))
    with pytest.raises(ValidationError, match=r"cannot represent q.*method\.init_args\.policy_iteration\.q_tol") as ei:
        train_module.main(["--config", str(tmp_path / "kpi_log.yaml"), "--data", str(tmp_path / "log.npz"),
                           "--out", str(tmp_path / "kl"), "--evaluate", "false", "--runner", "plain"])
    # q = x^2 against the basis {x}: the residual is that of the best multiple of x, far above the default
    assert "a value basis that contains q's terms" in str(ei.value)
