"""The hand-over to a fallback law where the estimation data do not reach (control/coverage.py): the weight against
its formula computed with numpy, its limits (inside well-covered data, far outside the basis, over functions the
data miss) and the blended law's pieces; the box weight past the outermost bumps against its formula; artifacts,
export and the unchecked copy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from sdeoc_torch.artifacts import load_controller, save_controller
from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.control import BoxWeight, CoverageWeight, CoveredController, LinearFeedback
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.export import export_controller

F64 = torch.float64


def grid_basis() -> GaussianRBF:
    c = torch.linspace(-2.0, 2.0, 9, dtype=F64)
    centres = torch.cartesian_prod(c, c)
    return GaussianRBF(centres, 0.75 * 0.5)


def lower_median(v: np.ndarray) -> float:
    """torch.median's convention: the lower of the two middle values."""
    return float(np.sort(v)[(v.size - 1) // 2])


def states(n: int, lo: float, hi: float, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return lo + (hi - lo) * torch.rand(n, 2, generator=gen, dtype=F64)


def test_weight_matches_its_formula_with_numpy() -> None:
    basis = grid_basis()
    data = states(5000, -2.0, 0.5, 0)  # the data miss the functions with centres x > 1
    w = CoverageWeight.from_states(basis, [data[:2000], data[2000:]], share=0.1)
    P = basis(data).numpy()
    mass = (P * P).sum(0)
    a = np.minimum(1.0, mass / (0.1 * lower_median(mass)))
    s0 = lower_median(P.sum(1))
    x = states(300, -4.0, 4.0, 1)
    Px = basis(x).numpy()
    expected = np.clip(Px @ a / np.maximum(Px.sum(1), s0), 0.0, 1.0)
    np.testing.assert_allclose(w.coverage.numpy(), a, rtol=1e-12)
    assert w.floor == pytest.approx(s0, rel=1e-12)
    np.testing.assert_allclose(w(x).numpy(), expected, rtol=1e-10, atol=1e-14)


def test_weight_limits() -> None:
    basis = grid_basis()
    data = states(20000, -2.5, 0.5, 2)
    w = CoverageWeight.from_states(basis, [data])
    inside = states(500, -1.5, 0.0, 3)
    assert float(w(inside).min()) > 0.999  # well-covered functions carry these points
    far = torch.tensor([[6.0, 0.0], [0.0, -6.0], [5.0, 5.0]], dtype=F64)
    assert float(w(far).max()) < 1e-6  # past the outermost functions
    missed = torch.tensor([[1.75, 1.75], [2.0, 1.5]], dtype=F64)  # functions the data never reach
    assert float(w(missed).max()) < 0.05
    values = w(states(2000, -5.0, 5.0, 4))
    assert bool(((values >= 0) & (values <= 1)).all())


def test_covered_controller_pieces_artifact_and_unchecked(tmp_path) -> None:
    basis = grid_basis()
    w = CoverageWeight.from_states(basis, [states(20000, -2.5, 0.5, 5)])
    inner = LinearFeedback(torch.tensor([[1.0, 2.0]], dtype=F64))
    fallback = LinearFeedback(torch.tensor([[-3.0, 0.5]], dtype=F64))
    ctrl = CoveredController(inner, fallback, w)
    x = states(400, -5.0, 5.0, 6)
    c = w(x).unsqueeze(-1)
    np.testing.assert_allclose(ctrl(x).numpy(), (c * inner(x) + (1 - c) * fallback(x)).numpy(), rtol=1e-12,
                               atol=1e-12)
    far = torch.tensor([[7.0, -7.0]], dtype=F64)
    torch.testing.assert_close(ctrl(far), fallback(far))
    path = tmp_path / "covered.safetensors"
    save_controller(ctrl, path, example_input=x)
    again = load_controller(path)
    torch.testing.assert_close(again(x), ctrl(x), rtol=0, atol=0)
    torch.testing.assert_close(ctrl.unchecked()(x), ctrl(x), rtol=0, atol=0)
    export_controller(ctrl, tmp_path / "covered.pt2", example_input=x)  # checks the program against ctrl to 1e-12


class _NaNLaw(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.full((x.shape[0], 1), float("nan"), dtype=x.dtype)


def test_unused_law_cannot_leak_and_bad_input() -> None:
    basis = grid_basis()
    w = CoverageWeight.from_states(basis, [states(5000, -2.0, 2.0, 7)])
    fallback = LinearFeedback(torch.tensor([[-1.0, -1.0]], dtype=F64))
    ctrl = CoveredController(_NaNLaw(), fallback, w)
    far = torch.tensor([[40.0, 40.0]], dtype=F64)  # every function underflows: c is exactly 0
    assert float(w(far)) == 0.0
    torch.testing.assert_close(ctrl(far), fallback(far))
    with pytest.raises(ValidationError, match="coverage"):
        CoverageWeight(basis, torch.full((basis.K,), 1.5, dtype=F64), 1.0)
    with pytest.raises(ValidationError, match="no data state"):
        CoverageWeight.from_states(basis, [torch.full((10, 2), 50.0, dtype=F64)])
    with pytest.raises(ValidationError, match=r"nn\.Module"):
        CoveredController(lambda x: x, fallback, w)  # type: ignore[arg-type]


def test_box_weight_is_one_on_the_centres_box_and_gaussian_past_it(tmp_path) -> None:
    basis = GaussianRBF(torch.tensor([[-2.0, -1.0], [0.0, 0.0], [2.0, 1.0]], dtype=F64),
                        torch.tensor([[0.5, 0.25], [0.3, 0.2], [0.4, 0.1]], dtype=F64))
    w = BoxWeight.of_basis(basis)
    assert w is not None
    torch.testing.assert_close(w.box, torch.tensor([[-2.0, 2.0], [-1.0, 1.0]], dtype=F64), rtol=0, atol=0)
    torch.testing.assert_close(w.widths, torch.tensor([0.5, 0.25], dtype=F64), rtol=1e-15, atol=0)  # largest per dim
    x = states(2000, -4.0, 4.0, 7)
    xn = x.numpy()
    excess = np.maximum(-2.0 - xn, 0) + np.maximum(xn - 2.0, 0), np.maximum(-1.0 - xn, 0) + np.maximum(xn - 1.0, 0)
    truth = np.exp(-0.5 * ((excess[0][:, 0] / 0.5) ** 2 + (excess[1][:, 1] / 0.25) ** 2))
    np.testing.assert_allclose(w(x).numpy(), truth, rtol=1e-12, atol=0)
    inside = (xn[:, 0] >= -2) & (xn[:, 0] <= 2) & (np.abs(xn[:, 1]) <= 1)
    assert inside.any() and bool((w(x)[torch.as_tensor(inside)] == 1.0).all())  # exactly 1: the inner law unmixed
    inner = LinearFeedback(torch.tensor([[1.0, 2.0]], dtype=F64))
    ctrl = CoveredController(inner, LinearFeedback(torch.tensor([[-3.0, 0.5]], dtype=F64)), w)
    path = tmp_path / "box.safetensors"
    save_controller(ctrl, path, example_input=x)
    torch.testing.assert_close(load_controller(path)(x), ctrl(x), rtol=0, atol=0)
    torch.testing.assert_close(ctrl.unchecked()(x), ctrl(x), rtol=0, atol=0)
    export_controller(ctrl, tmp_path / "box.pt2", example_input=x)
    assert BoxWeight.of_basis(nn.Linear(2, 2)) is None
    with pytest.raises(ValidationError):
        BoxWeight(torch.tensor([[1.0, -1.0]], dtype=F64), torch.ones(1, dtype=F64))
    with pytest.raises(ValidationError):
        w(torch.zeros(3, 3, dtype=F64))
