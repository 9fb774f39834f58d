"""CostFeature: q as one basis function, with derivatives against autograd's of q itself."""

from __future__ import annotations

import pytest
import torch

from sdeoc_torch.bases import Basis
from sdeoc_torch.bases.cost_feature import CostFeature
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.systems import get_system


def test_value_gradient_and_hessian_are_those_of_q() -> None:
    system = get_system("rotor4d")
    b = CostFeature(system)
    x = system.sample_box(6, torch.Generator().manual_seed(0))
    assert (b.n, b.K) == (4, 1)
    assert torch.equal(b(x)[:, 0], system.q(x))
    for i in range(x.shape[0]):
        grad = torch.autograd.functional.jacobian(lambda z: system.q(z[None])[0], x[i])
        hess = torch.autograd.functional.hessian(lambda z: system.q(z[None])[0], x[i])
        torch.testing.assert_close(b.jacobian(x)[i, 0], grad, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(b.hessian(x)[i, 0], hess, rtol=1e-12, atol=1e-14)


def test_it_cannot_be_rebuilt_from_a_spec() -> None:
    b = CostFeature(get_system("duffing_pf"))
    with pytest.raises(ValidationError, match="cannot be rebuilt"):
        Basis.from_spec(b.spec())
    with pytest.raises(ValidationError):
        CostFeature(object())
