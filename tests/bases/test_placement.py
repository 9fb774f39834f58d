"""Data-placed RBF centres (sdeoc_torch.bases.placement, basis_factories.RBFScattered) against truths fixed by the
construction of the test data: cluster means, sample endpoints, grid spacings."""

from __future__ import annotations

import pytest
import torch

from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.bases.placement import (
    farthest_point_centers,
    kmeans_centers,
    place_centers,
    sample_in_box,
    spacing_widths,
)
from sdeoc_torch.basis_factories import RBFScattered, build_basis
from sdeoc_torch.errors import ValidationError

F64 = torch.float64


class _Box4:
    n = 4
    box = torch.tensor([[-1.5, 1.5]] * 4, dtype=F64)


def test_kmeans_recovers_separated_cluster_means() -> None:
    means = torch.tensor([[-3.0, -3.0], [3.0, -3.0], [-3.0, 3.0], [3.0, 3.0]], dtype=F64)
    g = torch.Generator().manual_seed(3)
    pts = torch.cat([m + 0.1 * torch.randn(500, 2, generator=g, dtype=F64) for m in means])
    c = kmeans_centers(pts, 4, seed=0)
    # each true mean has one centre within 3 standard errors of the sample mean (0.1 / sqrt(500))
    dist = torch.cdist(means, c).min(dim=1).values
    assert float(dist.max()) < 0.02
    # and the four centres are distinct clusters
    assert torch.cdist(c, means).argmin(dim=1).unique().numel() == 4


def test_kmeans_is_seeded() -> None:
    pts = sample_in_box(torch.tensor([[0.0, 1.0], [0.0, 1.0]], dtype=F64), 2000, seed=1)
    a, b = kmeans_centers(pts, 20, seed=0), kmeans_centers(pts, 20, seed=0)
    assert torch.equal(a, b)
    assert not torch.equal(a, kmeans_centers(pts, 20, seed=1))


def test_farthest_point_takes_both_ends_of_an_interval() -> None:
    pts = torch.linspace(0.0, 1.0, 101, dtype=F64).reshape(-1, 1)
    c = farthest_point_centers(pts, 3, seed=4).reshape(-1)
    # from any start the farthest point is an endpoint, then the other endpoint
    assert {0.0, 1.0} <= set(c.tolist())
    # every selected centre is a point of the sample
    assert torch.isin(c, pts.reshape(-1)).all()


def test_farthest_point_covers_the_sample() -> None:
    pts = sample_in_box(torch.tensor([[0.0, 1.0], [0.0, 1.0]], dtype=F64), 3000, seed=2)
    c = farthest_point_centers(pts, 64, seed=0)
    cover = torch.cdist(pts, c).min(dim=1).values.max()
    # 64 discs of radius r cover the unit square only if 64 pi r^2 >= 1
    assert float(cover) >= (1.0 / (64 * torch.pi)) ** 0.5
    assert float(cover) < 0.15


def test_spacing_widths_of_a_regular_grid() -> None:
    box = torch.tensor([[0.0, 2.0], [0.0, 1.0]], dtype=F64)
    grid = GaussianRBF.grid(box, 5, width=1.0).centers  # spacings 0.5 and 0.25
    w = spacing_widths(grid, box)
    assert torch.allclose(w, torch.tensor([[0.5, 0.25]], dtype=F64))


def test_place_centers_refuses_unknown_placement_and_too_few_points() -> None:
    box = torch.tensor([[0.0, 1.0]], dtype=F64)
    with pytest.raises(ValidationError, match="placement"):
        place_centers(box, 4, placement="grid")
    with pytest.raises(ValidationError, match="n_samples"):
        place_centers(box, 10, n_samples=5)


@pytest.mark.parametrize("placement", ["kmeans", "farthest"])
def test_rbf_scattered_factory(placement: str) -> None:
    fac = RBFScattered(60, placement=placement, width_factor=0.5, seed=2)
    basis = build_basis(fac, _Box4())
    assert isinstance(basis, GaussianRBF) and basis.K == 60 and basis.n == 4
    c = basis.centers
    assert bool(((c >= -1.5) & (c <= 1.5)).all())
    assert float(c.norm(dim=1).min()) == 0.0  # a centre on the equilibrium
    w = basis.widths
    assert torch.allclose(w, w[:1].expand_as(w))  # one width per dimension, shared
    assert torch.allclose(w[:1], 0.5 * spacing_widths(fac.build(_Box4()).centers, _Box4.box), rtol=0.05)
    assert torch.equal(fac.build(_Box4()).centers, c)  # same arguments, same basis


def test_rbf_scattered_checks_its_arguments() -> None:
    with pytest.raises(ValidationError, match="placement"):
        RBFScattered(10, placement="sobol")
    with pytest.raises(ValidationError, match="num_centers"):
        RBFScattered(1)
    with pytest.raises(ValidationError, match="width_factor"):
        RBFScattered(10, width_factor=0.0)
