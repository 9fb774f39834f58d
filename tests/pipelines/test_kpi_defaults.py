"""KPIControl's defaults in 1-D and 2-D: the value dictionary (monomials and RBF) holds a quadratic cost, and the
dictionary recipe fills only the fields a config leaves out."""

from __future__ import annotations

import pytest
import torch

from sdeoc_torch.bases import Monomials
from sdeoc_torch.basis_factories import MonomialBasis
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.kpi_basis import KPIDictionary, with_cost_feature
from sdeoc_torch.options import PolicyIterationOptions
from sdeoc_torch.pipelines import KPIControl
from sdeoc_torch.systems import get_system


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
    assert isinstance(r.basis, KPIDictionary) and r.k0 == "local_lqr"
    assert (r.options.closed_loop, r.discount.mode, r.check.paths > 0) == ("pointwise", "fixed", True)
    assert r.check.min_near_origin > 0.9
    named = KPIControl(basis=MonomialBasis((1, 4))).resolve(2)
    assert (named.k0, named.options.closed_loop, named.discount.mode, named.check.paths) == ("zero", "data", "auto", 0)
    high = KPIControl().resolve(4)  # monomials 1..4, the same recipe
    assert isinstance(high.basis, MonomialBasis) and (high.k0, high.options.closed_loop) == ("local_lqr", "pointwise")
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
