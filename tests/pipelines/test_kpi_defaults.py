"""KPIControl's defaults in 1-D and 2-D: the value dictionary (monomials and RBF) holds a quadratic cost, the
dictionary recipe fills only the fields a config leaves out, and the dictionary's degrees are chosen by the closed
loop."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from sdeoc_torch.bases import Monomials
from sdeoc_torch.bases.cost_feature import CostFeature
from sdeoc_torch.basis_factories import MonomialBasis
from sdeoc_torch.control import BoxWeight, CoveredController, PolynomialPolicy
from sdeoc_torch.control.closed_loop import best_closed_loop, check_seed, closed_loop_score
from sdeoc_torch.control.kpi import KoopmanPolicyIteration
from sdeoc_torch.errors import ConvergenceWarning, DivergenceError, ValidationError
from sdeoc_torch.kpi_basis import KPIDictionary, with_cost_feature
from sdeoc_torch.options import (
    VALUE_SCALE_CANDIDATES,
    BasisSelection,
    DataDesign,
    DiscountOptions,
    EstimationOptions,
    MonteCarloCheck,
    PolicyIterationOptions,
)
from sdeoc_torch.pipelines import KPIControl
from sdeoc_torch.pipelines.kpi import HANDOVER_SHARE, RETRY_LAMBDA0
from sdeoc_torch.reference import solve_hjb_grid
from sdeoc_torch.systems import ControlAffineSDE, ScalarKPI, get_system


def test_dictionary_holds_a_quadratic_cost_and_refuses_three_dimensions() -> None:
    system = get_system("duffing_pf")
    basis = KPIDictionary().build(system)
    assert basis.K == 6 + 81
    x = system.sample_box(500, torch.Generator().manual_seed(0))
    phi = basis(x)
    coef = torch.linalg.lstsq(phi, system.q(x)[:, None]).solution
    assert float((phi @ coef)[:, 0].sub(system.q(x)).abs().max()) < 1e-8 * float(system.q(x).abs().max())
    with pytest.raises(ValidationError, match="n <= 2"):
        KPIDictionary().build(get_system("vdp3_pf"))


def test_pipeline_fills_the_dictionary_recipe_only_for_what_is_left_out() -> None:
    r = KPIControl().resolve(2)
    assert isinstance(r.basis, KPIDictionary) and r.k0 == "stabilising_lqr"
    assert (r.options.closed_loop, r.discount.mode, r.check.paths > 0) == ("pointwise", "fixed", True)
    assert r.check.min_near_origin > 0.9
    named = KPIControl(basis=MonomialBasis((1, 4))).resolve(2)
    assert (named.k0, named.options.closed_loop, named.discount.mode, named.check.paths) == ("zero", "data", "auto", 0)
    high = KPIControl().resolve(4)  # monomials 1..4, the same recipe
    assert isinstance(high.basis, MonomialBasis)
    assert (high.k0, high.options.closed_loop) == ("stabilising_lqr", "pointwise")
    mine = KPIControl(k0="zero", policy_iteration=PolicyIterationOptions(closed_loop="projected")).resolve(1)
    assert (mine.k0, mine.options.closed_loop, mine.discount.mode) == ("zero", "projected", "fixed")


def test_q_joins_the_value_basis_only_where_the_basis_does_not_hold_it() -> None:
    rotor = get_system("rotor4d")  # q of degree 6 against monomials 1..4
    mono = Monomials(4, (1, 4))
    value, law = with_cost_feature(mono, rotor)
    assert law is mono and value.K == mono.K + 1
    x = rotor.sample_box(50, torch.Generator().manual_seed(1))
    assert torch.equal(value(x)[:, -1], rotor.q(x))
    duffing = get_system("duffing_pf")
    basis = KPIDictionary().build(duffing)
    assert with_cost_feature(basis, duffing) == (basis, None)


def test_dictionary_selection_keeps_the_degrees_whose_closed_loop_scores_best(run_method) -> None:
    system = ScalarKPI()
    check = MonteCarloCheck(paths=32, T=5.0)
    pipe = KPIControl(design=DataDesign(states="uniform", n_states=400, n_realizations=40),
                      selection=BasisSelection(degrees=((0, 2), (0, 4)), check=check))
    names = run_method(pipe, system)
    assert names == ["identify", "policy_iteration", "degree0-4_identify", "degree0-4_policy_iteration",
                     "box1.8_identify", "box1.8_policy_iteration", "selection"]
    record = pipe.metrics["basis_selection"]
    scores = {(tuple(c["degree"]), c["scale"]): c for c in record["candidates"]}
    # the larger box is tried with the degree that scored best on D
    on_d = {k: v for k, v in scores.items() if k[1] == 1.0}
    assert list(scores)[2] == (best_closed_loop(on_d)[0], 1.8)
    chosen = (tuple(record["chosen_degree"]), record["chosen_scale"])
    assert chosen == best_closed_loop(scores)
    # the kept law is the chosen candidate's: it scores the same on the same draws
    again = closed_loop_score(system, pipe.controller, 32, 5.0, float(pipe.design.dt), check_seed(pipe.design.seed))
    assert again == {k: scores[chosen][k] for k in again}


def test_a_candidate_that_raised_is_left_out_and_all_raising_raises_the_first() -> None:
    pipe = KPIControl()
    first, second = DivergenceError("first failed"), DivergenceError("second failed")
    pipe._candidates = {((0, 2), 1.0): {"error": first, "K": 3, "box": None},
                        ((0, 4), 1.0): {"error": second, "K": 5, "box": None}}
    with pytest.raises(DivergenceError, match="first failed"):
        pipe._select()
    assert pipe._best_degree() == (0, 2)  # none scored: the first one's
    pipe._candidates[((0, 4), 1.0)] = {"score": {"diverged_share": 0.5, "mean_cost": 9.0}, "K": 5, "result": "law",
                                       "value_saved": True, "identify": {}, "box": None}
    assert pipe._best_degree() == (0, 4)
    pipe._select()
    assert pipe.result == "law" and pipe.metrics["basis_selection"]["chosen_degree"] == [0, 4]
    assert pipe.metrics["basis_selection"]["candidates"][0]["error"] == "first failed"
    with pytest.raises(ValidationError, match="names its basis"):
        KPIControl(basis=MonomialBasis((1, 4)), selection=BasisSelection(degrees=((0, 2),)))
    with pytest.raises(ValidationError, match="lo <= hi"):
        BasisSelection(degrees=((3, 2),))
    with pytest.raises(ValidationError, match="value_scales"):
        BasisSelection(value_scales=(1.0, -1.8))
    with pytest.raises(ValidationError, match="twice"):
        BasisSelection(value_scales=(1.8, 1.8))
    with pytest.raises(ValidationError, match="names its basis"):
        KPIControl(basis=MonomialBasis((1, 4)), selection=BasisSelection(value_scales=(1.8,)))


def test_value_scales_default_only_for_the_default_dictionary_on_a_simulator_in_one_and_two_dimensions() -> None:
    sel = BasisSelection()
    assert sel.value_scales_for(2, True, True) == VALUE_SCALE_CANDIDATES
    assert sel.value_scales_for(1, True, True) == VALUE_SCALE_CANDIDATES
    assert sel.value_scales_for(4, True, True) == sel.value_scales_for(2, False, True) == ()
    assert sel.value_scales_for(2, True, False) == ()
    assert BasisSelection(value_scales=(1.4,)).value_scales_for(2, False, True) == (1.4,)


def test_a_larger_value_box_holds_the_grid_the_states_and_the_hand_over() -> None:
    """KPIDictionary(scale=s) puts its RBF grid on s x D about D's centre; KPI draws its states on that box (they
    reach past D), and the pipeline hands the law over past that box, not past D."""
    system = get_system("duffing_pf")
    box = torch.as_tensor(system.box, dtype=torch.float64)
    mid, half = box.mean(1), 0.5 * (box[:, 1] - box[:, 0])
    spec = KPIDictionary(scale=1.8)
    big = spec.box(system)
    torch.testing.assert_close(big, torch.stack([mid - 1.8 * half, mid + 1.8 * half], 1))
    basis = spec.build(system)
    centres = basis.parts[1].centers.detach()
    torch.testing.assert_close(torch.stack([centres.min(0).values, centres.max(0).values], 1), big)
    kpi = KoopmanPolicyIteration(system, basis, DataDesign(states="uniform", n_states=2000, n_realizations=2),
                                 PolicyIterationOptions(closed_loop="pointwise"), box=big)
    x = kpi.sampler.initial_states()
    assert bool(((x >= big[:, 0]) & (x <= big[:, 1])).all())
    assert bool((x.abs() > box[:, 1]).any(dim=1).float().mean() > 0.5)  # most of 1.8^2 x D lies outside D
    with pytest.raises(ValidationError, match="scale"):
        KPIDictionary(scale=0.0)
    pipe = KPIControl()
    pipe._fallback, pipe._value_box = torch.nn.Linear(2, 1).double(), big
    weight = pipe._handed_over(system, torch.nn.Linear(2, 1).double()).weight
    edge = torch.tensor([[float(big[0, 1]) - 1e-9, 0.0], [float(box[0, 1]) + 1e-3, 0.0]], dtype=torch.float64)
    assert torch.equal(weight(edge), torch.ones(2, dtype=torch.float64))  # past D but inside 1.8 x D: 1
    far = torch.tensor([[float(big[0, 1]) + 20 * HANDOVER_SHARE * float(big[0, 1] - big[0, 0]), 0.0]],
                       dtype=torch.float64)
    assert float(weight(far)[0]) < 1e-80  # exp(-200) past the larger box


def test_the_law_is_handed_over_to_the_local_lqr_past_the_box(run_method) -> None:
    """Inside D the returned law is KPI's own, bit for bit; far past D it is the local LQR the run fitted (the
    first policy of the gain ladder), with the box weight's Gaussian of a tenth of each side in between."""
    system = ScalarKPI()
    check = MonteCarloCheck(paths=32, T=5.0)
    pipe = KPIControl(design=DataDesign(states="uniform", n_states=400, n_realizations=40),
                      selection=BasisSelection(degrees=((0, 2),), check=check))
    run_method(pipe, system)
    law = pipe.controller
    assert isinstance(law, CoveredController) and isinstance(law.inner, PolynomialPolicy)
    assert isinstance(law.weight, BoxWeight) and law.fallback is pipe._k0[0]  # the ladder's law, made once
    lo, hi = (float(v) for v in system.box[0])
    inside = torch.linspace(lo, hi, 201, dtype=torch.float64)[:, None]
    assert torch.equal(law(inside), pipe.result.policy()(inside))
    side = hi - lo
    far = torch.tensor([[hi + 20 * HANDOVER_SHARE * side], [lo - 20 * HANDOVER_SHARE * side]], dtype=torch.float64)
    torch.testing.assert_close(law(far), law.fallback(far), rtol=1e-12, atol=1e-12)  # weight exp(-200) there
    one_s = torch.tensor([[hi + HANDOVER_SHARE * side]], dtype=torch.float64)
    c = float(law.weight(one_s))
    assert c == pytest.approx(math.exp(-0.5), rel=1e-12)  # one fall-off width past the box


def test_kpi_refuses_generators_fitted_with_what_to_do() -> None:
    with pytest.raises(ValidationError, match="--data"):
        KPIControl(estimation=EstimationOptions(generators="fitted"))


class _CosineCost(ControlAffineSDE):
    """``dx = (-0.5 x + u) dt + 0.3 x dW``, ``q = x^2 + 1 - cos(2 x)`` (not a polynomial), r = 1, D = [-1.5, 1.5]."""

    def __init__(self) -> None:
        super().__init__(n=1, m=1, p=1, sigma=0.3, r=1.0, box=[[-1.5, 1.5]], name="cosine_cost")

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return -0.5 * x

    def g(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ones(x.shape[0], 1, 1, dtype=x.dtype, device=x.device)

    def noise(self, x: torch.Tensor) -> torch.Tensor:
        return x.unsqueeze(-1)

    def q(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, 0] ** 2 + 1.0 - torch.cos(2.0 * x[:, 0])


def test_a_named_basis_that_does_not_hold_q_gets_q_itself_and_the_true_cost_s_value(run_method) -> None:
    """KPIControl with a named monomial basis that does not hold q (where KoopmanPolicyIteration alone refuses q):
    q joins the value basis as one more function, the law stays in the named basis, and the value is that of the
    true cost (grid HJB). With q_tol raised above the residual the user's choice, the projection, is kept."""
    system = _CosineCost()
    design = DataDesign(dt=0.01, n_states=2000, n_realizations=200, states="uniform", recipe="paper")

    def pipe(q_tol: float) -> KPIControl:
        return KPIControl(basis=MonomialBasis((1, 6)), k0="zero", design=design,
                          policy_iteration=PolicyIterationOptions(closed_loop="projected", q_tol=q_tol),
                          check=MonteCarloCheck(paths=0))

    with pytest.raises(ValidationError, match="basis cannot represent q"):
        KoopmanPolicyIteration(system, Monomials(1, (1, 6)), design,
                               PolicyIterationOptions(closed_loop="projected")).fit()
    carried = pipe(1e-6)
    run_method(carried, system)
    kpi = carried.result
    assert kpi.meta["q_residual"] < 1e-10  # q is held exactly: it is one of the value functions
    assert not carried._value_saved and "CostFeature" in carried.metrics["notes"][-1]
    value = kpi.value_function()
    assert isinstance(value.basis.parts[-1], CostFeature) and value.basis.K == 7
    ref = solve_hjb_grid(system, num=2001)
    lo, hi = (0.8 * float(v) for v in system.box[0])
    x = torch.linspace(lo, hi, 25, dtype=torch.float64)[:, None]
    v_kpi, v_ref = value(x).detach(), ref.value(x)
    assert float((v_kpi - v_ref).abs().max() / v_ref.abs().max()) < 0.05
    projected = pipe(0.05)
    with pytest.warns(ConvergenceWarning, match="projection on the value basis"):
        run_method(projected, system)
    assert projected._value_saved and projected.result.value_function().basis.K == 6


def test_when_no_candidate_passes_the_recipe_s_schedule_is_retried_once_from_a_smaller_first_discount() -> None:
    """``KPIControl._retries_discount``: only with the recipe's fixed schedule from its default first discount, and
    only when every candidate failed; the failures go to the notes and the candidates are cleared for the retry."""
    pipe = KPIControl()
    res = pipe.resolve(2)
    assert (res.discount.mode, res.discount.lambda0) == ("fixed", None)
    failed = {((0, 2), 1.0): {"error": DivergenceError("check failed"), "K": 3, "box": None}}
    pipe._candidates = dict(failed)
    assert pipe._retries_discount(res) and pipe._candidates == {}
    assert "retried from lambda0 = 1" in pipe.metrics["notes"][-1] and "check failed" in pipe.metrics["notes"][-1]
    assert RETRY_LAMBDA0 < 3.0  # gentler than the schedule's default start
    pipe._candidates = {**failed, ((0, 4), 1.0): {"score": {"diverged_share": 0.0, "mean_cost": 1.0}, "K": 5,
                                                   "result": "law", "value_saved": True, "identify": {},
                                                   "box": None}}
    assert not pipe._retries_discount(res)  # one candidate passed
    pipe._candidates = dict(failed)
    retried = replace(res, discount=replace(res.discount, lambda0=RETRY_LAMBDA0))
    assert not pipe._retries_discount(retried)  # once only
    mine = KPIControl(discount=DiscountOptions(mode="fixed"))
    mine._candidates = dict(failed)
    assert not mine._retries_discount(mine.resolve(2))  # a schedule the config names is the user's
