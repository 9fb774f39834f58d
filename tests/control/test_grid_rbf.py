"""Grid-factorised RBF contraction: Psi(x)'C from 1-D factors equals the direct sum over bumps, and the density-ratio
controllers that use it equal the direct formula u = Psi'W / Psi'v."""

from __future__ import annotations

import math

import pytest
import torch

from sdeoc_torch.artifacts import load_controller, save_controller
from sdeoc_torch.bases import GaussianRBF, Monomials
from sdeoc_torch.control import DensityController
from sdeoc_torch.control.grid_rbf import grid_contract, grid_structure

F64 = torch.float64


def _direct(basis: GaussianRBF, x: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """sum_k exp(-sum_d (x_d - c_kd)^2 / (2 s_kd^2)) C_k, straight from the definition (exact differences)."""
    c, s = basis.centers.detach(), basis.widths.detach()
    d2 = (((x[:, None, :] - c[None]) / s[None]) ** 2).sum(-1)
    return torch.exp(-0.5 * d2) @ C


def _states(box, count: int, seed: int, scale: float = 1.5) -> torch.Tensor:
    b = torch.tensor(box, dtype=F64)
    u = torch.rand(count, b.shape[0], generator=torch.Generator().manual_seed(seed), dtype=F64)
    return b.mean(1) + (2 * u - 1) * 0.5 * scale * (b[:, 1] - b[:, 0])


CASES = {
    "2d_square": ([[-3.0, 3.0], [-3.0, 3.0]], 17, None, 0.3),
    "2d_anisotropic": ([[-1.0, 2.0], [-4.0, 4.0]], [9, 13], [0.4, 0.9], 0.0),
    "3d_vdp3_like": ([[-1.5, 1.5], [-1.5, 1.5], [-4.0, 2.0]], [7, 7, 13], None, 0.5),
}


@pytest.mark.parametrize("name", CASES)
def test_contraction_equals_the_sum_over_bumps(name):
    box, num, width, delta = CASES[name]
    basis = GaussianRBF.grid(box, num, width=width)
    if delta > 0:  # the P-F program removes the bumps centred near the origin: a grid with holes
        basis = basis.remove(basis.centers_within(delta))
    grid = grid_structure(basis)
    assert grid is not None and math.prod(grid.sizes) >= basis.K
    x = _states(box, 500, seed=1)
    C = torch.randn(basis.K, 3, generator=torch.Generator().manual_seed(2), dtype=F64)
    got, truth = grid_contract(basis, grid, x, C), _direct(basis, x, C)
    torch.testing.assert_close(got, truth, rtol=1e-12, atol=1e-13)
    # float32 states: computed in float64, returned in float32 (as GaussianRBF accumulates its distances)
    got32 = grid_contract(basis, grid, x.float(), C)
    assert got32.dtype == torch.float32
    torch.testing.assert_close(got32.double(), truth, rtol=1e-5, atol=1e-5)


def test_far_from_every_centre_no_value_below_sqrt_tiny():
    basis = GaussianRBF.grid([[-1.0, 1.0], [-1.0, 1.0]], 5, width=0.1)
    grid = grid_structure(basis)
    x = torch.tensor([[0.0, 0.0], [3.0, 0.0], [40.0, 40.0], [1e3, -1e3]], dtype=F64)
    C = torch.eye(basis.K, dtype=F64)  # Psi(x) itself
    psi = grid_contract(basis, grid, x, C)
    tiny = math.sqrt(torch.finfo(F64).tiny)
    assert bool(((psi == 0) | (psi >= tiny)).all())  # no subnormal or near-subnormal bump
    torch.testing.assert_close(psi[0], _direct(basis, x[:1], C)[0], rtol=1e-13, atol=0)
    assert bool((psi[2:] == 0).all())
    # a bump below sqrt(tiny)^(1/2) (the per-factor cut in 2-D) reads 0; above it, its value
    truth = _direct(basis, x[1:2], C)[0]
    keep = truth >= tiny ** 0.5
    torch.testing.assert_close(psi[1][keep], truth[keep], rtol=1e-12, atol=0)
    assert bool((psi[1][~keep] == 0).all())


def test_bases_without_a_grid_are_not_factorised():
    g = torch.Generator().manual_seed(0)
    assert grid_structure(GaussianRBF.grid([[-1.0, 1.0]], 9)) is None  # 1-D: as many exps either way
    assert grid_structure(GaussianRBF.random([[-1.0, 1.0], [-1.0, 1.0]], 30, 0.3, generator=g)) is None
    grid = GaussianRBF.grid([[-1.0, 1.0], [-1.0, 1.0]], 4)
    per_centre = GaussianRBF(grid.centers, torch.linspace(0.2, 0.5, grid.K, dtype=F64))
    assert grid_structure(per_centre) is None  # widths differ between centres
    assert grid_structure(GaussianRBF.grid([[-1.0, 1.0], [-1.0, 1.0]], 4, trainable_centers=True)) is None
    twice = GaussianRBF(torch.cat([grid.centers, grid.centers[:1]]), 0.3)
    assert grid_structure(twice) is None  # two centres on one grid point
    sparse = GaussianRBF(torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0], [4.0, 4.0]]), 0.3)
    assert grid_structure(sparse) is None  # a 5 x 5 grid for 5 centres: more work, not less
    assert grid_structure(Monomials(2, degree=(0, 2))) is None


def test_density_controller_on_a_grid_equals_the_ratio_of_sums():
    box = [[-3.0, 3.0], [-3.0, 3.0]]
    basis = GaussianRBF.grid(box, 13)
    basis = basis.remove(basis.centers_within(0.3))
    g = torch.Generator().manual_seed(3)
    v = torch.rand(basis.K, generator=g, dtype=F64) + 0.05
    W = torch.randn(basis.K, 2, generator=g, dtype=F64)
    ctrl = DensityController(basis, v, W)
    assert ctrl._grid_sizes == (13, 13)
    x = _states(box, 800, seed=4)
    rho, rb = _direct(basis, x, v[:, None])[:, 0], _direct(basis, x, W)
    torch.testing.assert_close(ctrl(x), rb / rho[:, None], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(ctrl.density(x), rho, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(ctrl.rho_bar(x), rb, rtol=1e-12, atol=1e-14)
    u, r = ctrl.control_and_density(x)
    torch.testing.assert_close(u, ctrl(x), rtol=0, atol=0)
    torch.testing.assert_close(r, rho, rtol=1e-12, atol=1e-14)
    # the gradient through the factorised path is the gradient of the formula
    xg = x[:50].clone().requires_grad_(True)
    (ctrl(xg) ** 2).sum().backward()
    xr = x[:50].clone().requires_grad_(True)
    ((_direct(basis, xr, W) / _direct(basis, xr, v[:, None])) ** 2).sum().backward()
    torch.testing.assert_close(xg.grad, xr.grad, rtol=1e-10, atol=1e-12)
    # the grid's index tensors are not state: a saved controller is the same file, and loads onto the grid path
    assert not any(k.startswith("grid_") for k in ctrl.state_dict())


def test_saved_grid_controller_loads_onto_the_grid_path(tmp_path):
    basis = GaussianRBF.grid([[-2.0, 2.0], [-2.0, 2.0]], 7)
    ctrl = DensityController(basis, torch.rand(basis.K, dtype=F64) + 0.1, torch.randn(basis.K, 1, dtype=F64))
    back = load_controller(save_controller(ctrl, tmp_path / "c.safetensors"))
    assert back._grid_sizes == (7, 7)
    x = _states([[-2.0, 2.0], [-2.0, 2.0]], 100, seed=5)
    torch.testing.assert_close(back(x), ctrl(x), rtol=0, atol=0)
