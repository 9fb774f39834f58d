"""StackedBasis: the library's basis contract, and the stack is its parts side by side."""

from __future__ import annotations

import pytest
import torch

from sdeoc_torch.artifacts import load_controller, save_controller
from sdeoc_torch.bases import Basis, GaussianRBF, Monomials
from sdeoc_torch.bases.stacked import StackedBasis
from sdeoc_torch.control import PolynomialPolicy
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.testing import BasisContract

F64 = torch.float64


def _stack(n: int) -> StackedBasis:
    box = torch.tensor([[-1.5, 1.5]] * n, dtype=F64)
    return StackedBasis([Monomials(n, (1, 2)), GaussianRBF.grid(box, [4] * n if n > 1 else 4)])


class TestStacked1D(BasisContract):
    def make_basis(self) -> Basis:
        return _stack(1)


class TestStacked2D(BasisContract):
    def make_basis(self) -> Basis:
        return _stack(2)


def test_features_are_the_parts_side_by_side() -> None:
    b = _stack(2)
    mono, rbf = b.parts
    x = torch.rand(9, 2, dtype=F64) * 3 - 1.5
    assert b.K == 5 + 16
    assert torch.equal(b(x), torch.cat([mono(x), rbf(x)], dim=1))
    assert torch.equal(b.jacobian(x)[:, 5:], rbf.jacobian(x))
    assert b.names[:5] == mono.names


def test_parts_of_other_dimensions_are_refused() -> None:
    with pytest.raises(ValidationError, match="one dimension"):
        StackedBasis([Monomials(1, (1, 2)), Monomials(2, (1, 2))])
    with pytest.raises(ValidationError):
        StackedBasis([])


def test_a_law_on_a_stack_saves_and_loads(tmp_path) -> None:
    b = _stack(2)
    law = PolynomialPolicy(b, torch.linspace(-1.0, 1.0, b.K, dtype=F64)[:, None])
    x = torch.rand(9, 2, dtype=F64) * 3 - 1.5
    path = tmp_path / "law.safetensors"
    save_controller(law, path, example_input=x)
    assert torch.allclose(load_controller(path)(x), law(x), rtol=1e-13, atol=1e-14)
