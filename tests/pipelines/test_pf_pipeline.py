"""PFControl's data stages against the core function: the excitation design and the data margin reach the
streamed accumulators exactly as :func:`estimate_generators` applies them to a widened box. The box selection runs
every candidate and keeps the one whose closed loop scores best."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sdeoc_torch.basis_factories import RBFGrid
from sdeoc_torch.control.blending import BlendedController
from sdeoc_torch.control.closed_loop import best_closed_loop, check_seed, closed_loop_score
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.methods import origin_is_the_target, pf_law
from sdeoc_torch.operators import estimate_generators
from sdeoc_torch.options import BasisSelection, DataDesign, EstimationOptions, LocalLQROptions, MonteCarloCheck
from sdeoc_torch.pipelines import PFControl, Reporter
from sdeoc_torch.pipelines.base import _run_stage
from sdeoc_torch.systems import ControlAffineSDE, ScalarPF


@pytest.mark.parametrize("estimator,common", [("gedmd", False), ("edmd", True)])
def test_pipeline_generators_equal_estimate_generators(estimator, common):
    system = ScalarPF()
    spec = RBFGrid(15, scale=1.4)
    design = DataDesign(n_states=200, n_realizations=20, common_noise=common, excitation="symmetric", amplitude=4.0,
                        margin=2.0, seed=7, max_chunk_elements=500)
    pipe = PFControl(basis=spec, design=design, estimation=EstimationOptions(estimator=estimator, mass_correction=True))
    reporter = Reporter()
    pipe.reporter = reporter
    for stage in pipe.method_stages(system, reporter):
        _run_stage(stage, reporter)
        if stage.name == "generators":
            break
    basis = spec.build(system)
    pad = 2.0 * float(basis.widths.max())
    box = spec.basis_box(system) + torch.tensor([-pad, pad], dtype=torch.float64)
    # the widened box given explicitly (no margin on top): the pipeline's margin must be exactly this box
    ref = estimate_generators(system, basis,
                              DataDesign(dt=0.01, n_states=200, n_realizations=20, common_noise=common, seed=7,
                                         excitation="symmetric", amplitude=4.0, margin=0.0),
                              EstimationOptions(estimator=estimator, mass_correction=True), box=box)
    M0, Mg = pipe.generators
    for got, want in ((M0, ref.M0), (Mg, ref.Mg)):
        np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=1e-8, atol=1e-8 * float(want.abs().max()))
    assert pipe.hparams()["design.excitation"] == "symmetric" and pipe.hparams()["design.margin"] == 2.0


def test_box_selection_keeps_the_candidate_with_the_best_closed_loop(run_method):
    system = ScalarPF()
    check = MonteCarloCheck(paths=64, T=5.0)
    pipe = PFControl(basis=RBFGrid(15), estimation=EstimationOptions(generators="model"),
                     selection=BasisSelection(scales=(1.8, 1.0), check=check))
    names = run_method(pipe, system)
    assert names == ["generators", "local_lqr", "program", "closed_loop", "box1_generators", "box1_local_lqr",
                     "box1_program", "box1_closed_loop", "selection"]
    record = pipe.metrics["basis_selection"]
    scores = {c["scale"]: c for c in record["candidates"]}
    assert sorted(scores) == [1.0, 1.8] and record["chosen_scale"] == best_closed_loop(scores)
    chosen = record["chosen_scale"]
    # what was restored is the chosen candidate: its law scores the same on the same draws, its centres span its box
    again = closed_loop_score(system, pipe.controller, 64, 5.0, float(pipe.design.dt), check_seed(pipe.design.seed))
    assert again == {k: scores[chosen][k] for k in again}
    assert float(pipe.basis.centers.max()) == pytest.approx(10.0 * chosen)
    assert pipe.metrics["program"]["K_kept"] == scores[chosen]["K"]


def test_box_selection_off_by_default_for_a_given_basis_and_refused_for_a_basis_without_a_box(run_method):
    system = ScalarPF()
    pipe = PFControl(basis=RBFGrid(15), estimation=EstimationOptions(generators="model"))
    assert "selection" not in run_method(pipe, system) and "basis_selection" not in pipe.metrics
    assert BasisSelection().scales_for(2, default_basis=True, simulator=True) == (1.8, 1.0)
    assert BasisSelection().scales_for(3, default_basis=True, simulator=True) == ()
    assert BasisSelection().scales_for(1, default_basis=True, simulator=False) == ()
    with pytest.raises(ValidationError, match=r"selection\.scales"):
        PFControl(basis=RBFGrid(15).build(system), selection=BasisSelection(scales=(1.8, 1.0)))
    with pytest.raises(ValidationError, match=r"selection\.scales"):
        BasisSelection(scales=(1.8, -1.0))
    with pytest.raises(ValidationError, match=r"selection\.check\.paths"):
        BasisSelection(check=MonteCarloCheck(paths=0))


def test_fitted_generators_are_one_more_candidate_on_the_kept_box(run_method):
    """``selection.generators``: after the box candidates, the generators of an SDE fitted to the simulator's
    transitions on the box kept so far; the candidate kept is restored whole (its law scores again as recorded)."""
    system = ScalarPF()
    check = MonteCarloCheck(paths=64, T=5.0)
    pipe = PFControl(basis=RBFGrid(15), design=DataDesign(n_states=400, n_realizations=100),
                     selection=BasisSelection(scales=(1.8, 1.0), check=check, generators=("fitted",)))
    names = run_method(pipe, system)
    assert names == ["data", "generators", "local_lqr", "program", "closed_loop", "box1_data", "box1_generators",
                     "box1_local_lqr", "box1_program", "box1_closed_loop", "fitted_sde_fit", "fitted_generators",
                     "fitted_local_lqr", "fitted_program", "fitted_closed_loop", "selection"]
    record = pipe.metrics["basis_selection"]
    keys = [(c["scale"], c["generators"]) for c in record["candidates"]]
    boxes = {k: c for k, c in zip(keys, record["candidates"], strict=True) if k[1] == "data"}
    assert keys[:2] == [(1.8, "data"), (1.0, "data")] and keys[2] == (best_closed_loop(boxes)[0], "fitted")
    scores = dict(zip(keys, record["candidates"], strict=True))
    best = best_closed_loop(scores)
    assert (record["chosen_scale"], record["chosen_generators"]) == best
    assert pipe.estimation.generators == best[1] and ("sde_fit" in pipe.metrics) == (best[1] == "fitted")
    again = closed_loop_score(system, pipe.controller, 64, 5.0, float(pipe.design.dt), check_seed(pipe.design.seed))
    assert again == {k: scores[best][k] for k in again}


def test_fitted_generators_by_default_only_next_to_designed_data(run_method):
    sel = BasisSelection()
    assert sel.generators_for(2, default_basis=True, simulator=True, estimation="data") == ("fitted",)
    assert sel.generators_for(2, default_basis=True, simulator=True, estimation="model") == ()
    assert sel.generators_for(3, default_basis=True, simulator=True, estimation="data") == ()
    assert sel.generators_for(1, default_basis=False, simulator=True, estimation="data") == ()
    assert BasisSelection(generators=("fitted", "model")).generators_for(2, False, True, "model") == ("fitted",)
    with pytest.raises(ValidationError, match=r"selection\.generators"):
        BasisSelection(generators=("gedmd",))


class _DiscountedAdditive(ControlAffineSDE):
    """``dx = (x - x^3 + u) dt + 0.5 dW``, q = x^2, r = 1, discount 0.5, D = [-2, 2]: additive noise, so the origin is
    not the P-F recipe's target."""

    def __init__(self) -> None:
        super().__init__(n=1, m=1, p=1, sigma=0.5, r=1.0, box=((-2.0, 2.0),), name="disc_additive",
                         q_matrix=torch.eye(1, dtype=torch.float64), discount=0.5)

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return x - x**3

    def g(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ones(x.shape[0], 1, 1, dtype=x.dtype, device=x.device)

    def noise(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ones(x.shape[0], 1, 1, dtype=x.dtype, device=x.device)


def test_where_the_origin_is_not_the_target_the_blended_law_is_one_more_candidate(run_method):
    """``selection.blend``: the kept candidate's law blended with its local LQR, scored without a new program; the
    law kept is the best candidate's, and a blended one is the unblended law mixed with the local LQR's."""
    system = _DiscountedAdditive()
    assert not origin_is_the_target(system)
    check = MonteCarloCheck(paths=64, T=5.0)
    pipe = PFControl(basis=RBFGrid(31), estimation=EstimationOptions(generators="model"),
                     selection=BasisSelection(scales=(1.8, 1.0), check=check, blend=True))
    names = run_method(pipe, system)
    assert names[-2:] == ["blended_closed_loop", "selection"]
    assert sum(name.endswith("program") for name in names) == 2  # the blended candidate solves no program
    record = pipe.metrics["basis_selection"]
    keys = [(c["scale"], c["generators"], c["blended"]) for c in record["candidates"]]
    scores = dict(zip(keys, record["candidates"], strict=True))
    unblended = {k: v for k, v in scores.items() if not k[2]}
    assert keys[-1] == (*best_closed_loop(unblended)[:2], True) and len(keys) == 3
    best = best_closed_loop(scores)
    assert (record["chosen_scale"], record["chosen_generators"], record["chosen_blended"]) == best
    again = closed_loop_score(system, pipe.controller, 64, 5.0, float(pipe.design.dt), check_seed(pipe.design.seed))
    assert again == {k: scores[best][k] for k in again}
    # the blended law is the program's law and the local LQR's, weighted by the local density, inside the bumps
    res = pipe.result
    law = pf_law(res.solution, res.ocp, system, res.local, pipe.local_options, blended=True)
    x = torch.linspace(-1.5, 1.5, 61, dtype=torch.float64)[:, None]
    inner = law.inner
    assert isinstance(inner, BlendedController)
    w = inner.weight(x)[:, None]
    torch.testing.assert_close(law(x), w * res.local.controller(x) + (1 - w) * res.solution.controller(x))
    assert float(w.max()) > 0.5 and float(w.min()) < 1e-3  # the local law rules near 0 only
    # also without other candidates (one box, no other source): the law alone and the blended one
    alone = PFControl(basis=RBFGrid(31), estimation=EstimationOptions(generators="model"),
                      selection=BasisSelection(check=check, blend=True))
    assert run_method(alone, system) == ["generators", "local_lqr", "program", "closed_loop", "blended_closed_loop",
                                         "selection"]
    # off where the origin is the target, and when blend_radius is given (the law is blended already)
    plain = PFControl(basis=RBFGrid(15), estimation=EstimationOptions(generators="model"),
                      selection=BasisSelection(scales=(1.8, 1.0), check=check, blend=True))
    assert "blended_closed_loop" not in run_method(plain, ScalarPF())
    given = PFControl(basis=RBFGrid(31), estimation=EstimationOptions(generators="model"),
                      local=LocalLQROptions(blend_radius=1.0), selection=BasisSelection(check=check, blend=True))
    assert "blended_closed_loop" not in run_method(given, system)
    assert isinstance(given.controller.inner, BlendedController)
    assert BasisSelection().blend_for(2, True, True) and not BasisSelection().blend_for(3, True, True)
    assert not BasisSelection().blend_for(1, False, True)
    with pytest.raises(ValidationError, match=r"selection\.blend"):
        BasisSelection(blend="yes")  # type: ignore[arg-type]
