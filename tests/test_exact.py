"""Judging against the exact optimum: the reference of evaluate_controllers for systems with analytic_exact (any n),
the relative L2 errors of a law and a value against it, and the evaluation stage of a pipeline on a 4-D system."""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor, nn

from sdeoc_torch.errors import ValidationError
from sdeoc_torch.evaluation import (
    EXACT_NAME,
    REFERENCE_NAME,
    AnalyticController,
    ExactReference,
    evaluate_controllers,
    exact_law_errors,
)
from sdeoc_torch.pipelines.base import EvaluationConfig, Pipeline, run_pipeline
from sdeoc_torch.systems import Rotor4D, get_system

F64 = torch.float64


class Scaled(nn.Module):
    """``c u*(x)``: the exact law, wrong by the factor c (a float32 buffer, so the cast to the module is exercised)."""

    def __init__(self, system, c: float) -> None:
        super().__init__()
        self.system = system
        self.register_buffer("c", torch.tensor(c, dtype=torch.float32))

    def forward(self, x: Tensor) -> Tensor:
        return (self.c * self.system.analytic_policy(x.double())).to(x.dtype)


class ScaledValue(nn.Module):
    def __init__(self, system, c: float) -> None:
        super().__init__()
        self.system, self.c = system, c

    def forward(self, x: Tensor) -> Tensor:
        return self.c * self.system.analytic_value(x)


def test_exact_law_is_the_reference_in_4d():
    s = Rotor4D()
    res = evaluate_controllers(s, {"same": AnalyticController(s), "half": Scaled(s, 0.5)}, n_paths=300, T=10.0,
                               dt=0.01, seed=0)  # reference=True: the exact optimum, no grid (n = 4)
    ref = res.reference
    assert ref is not None and ref.kind == "exact" and ref.solver["kind"] == "exact"
    assert EXACT_NAME in res and REFERENCE_NAME not in res
    # the reference law on the same paths: ratio 1 exactly, no error
    assert res["same"].ratio == 1.0 and res["same"].ratio_stderr == 0.0 and res[EXACT_NAME].ratio == 1.0
    # J* against E V*(x0) = 0.5 E|x0|^2 = 0.5 * 4 * 1.5^2 / 3 = 1.5 (closed form under U(D)): within Monte Carlo
    # error of the cost and of x0, plus the tail beyond T and the Euler-Maruyama bias (small at dt = 0.01)
    assert abs(ref.J_star - 1.5) <= 4.0 * ref.J_star_stderr + 0.03
    assert abs(ref.value_mean - 1.5) <= 4.0 * ref.value_stderr
    # u = 0.5 u* pays more, by far more than its paired error
    assert res["half"].ratio > 1.0 + 5.0 * res["half"].ratio_stderr
    assert "exact optimal law" in res.table()


def test_exact_reference_is_refused_without_an_exact_optimum():
    s = get_system("duffing_pf")
    with pytest.raises(ValidationError, match="analytic_exact is False"):
        ExactReference(s)
    with pytest.raises(ValidationError, match="analytic_exact is False"):
        exact_law_errors(s, lambda x: torch.zeros(x.shape[0], 1, dtype=x.dtype))
    with pytest.raises(ValidationError, match="reserved"):
        evaluate_controllers(Rotor4D(), {EXACT_NAME: AnalyticController(Rotor4D())}, n_paths=2, T=0.1, dt=0.1)


@pytest.mark.parametrize("name", ["rotor4d", "rotor6d", "luo2d_kpi"])
def test_relative_errors_of_law_and_value(name):
    s = get_system(name, sigma=0.0) if name == "luo2d_kpi" else get_system(name)
    exact = exact_law_errors(s, AnalyticController(s), value=s.analytic_value, n_states=1000, seed=3)
    assert exact.u_rel_l2 == 0.0 and exact.V_rel_l2 == 0.0 and exact.n_states == 1000 and exact.seed == 3
    # c u* against u*: ||(c - 1) u*|| / ||u*|| = |c - 1| whatever the states (float32 rounding in the law)
    wrong = exact_law_errors(s, Scaled(s, 0.8), value=ScaledValue(s, 1.1), n_states=1000, seed=3)
    assert wrong.u_rel_l2 == pytest.approx(0.2, rel=1e-6) and wrong.V_rel_l2 == pytest.approx(0.1, rel=1e-12)
    default = exact_law_errors(s, Scaled(s, 0.8))
    assert default.V_rel_l2 is None and default.n_states == 10_000
    with pytest.raises(ValidationError, match="value must return shape"):
        exact_law_errors(s, AnalyticController(s), value=lambda x: x, n_states=10)


class _Given(Pipeline):
    """A method that returns a given law and value (no data, no stages of its own)."""

    def __init__(self, controller: nn.Module, value: nn.Module | None) -> None:
        super().__init__()
        self._given = (controller, value)

    def method_stages(self, system, reporter):
        self.controller, self.value = self._given
        yield from ()


def test_pipeline_evaluation_judges_a_4d_system_against_its_exact_optimum():
    s = Rotor4D()
    cfg = EvaluationConfig(n_paths=100, T=5.0, dt=0.02, plot_paths=0, baselines=["lqr_linearization"])
    assert cfg.judges_exact(s) and not cfg.wants_reference(s)
    p = run_pipeline(_Given(Scaled(s, 0.9), ScaledValue(s, 1.0)), s, evaluation=cfg)
    assert p.reference is None and "reference" not in p.timings  # no grid was solved
    assert p.metrics["evaluation"]["reference"]["kind"] == "exact"
    err = p.metrics["exact_errors"]
    assert err["u_rel_l2"] == pytest.approx(0.1, rel=1e-6) and err["V_rel_l2"] == 0.0 and err["n_states"] == 10_000
    assert p.evaluation_result["method"].ratio > 1.0
    # exact = False keeps the previous judging: the grid only (here n = 4 > reference_max_dim, so none)
    off = EvaluationConfig(n_paths=20, T=1.0, dt=0.05, plot_paths=0, baselines=[], exact=False)
    p = run_pipeline(_Given(Scaled(s, 0.9), None), s, evaluation=off)
    assert p.evaluation_result.reference is None and p.metrics["exact_errors"]["V_rel_l2"] is None
    assert math.isfinite(p.evaluation_result["method"].J)
