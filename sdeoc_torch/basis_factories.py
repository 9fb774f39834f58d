"""Basis factories: YAML-friendly recipes (numbers, not tensors) that build a basis for a given system."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from ._validation import as_box, check_int, check_positive
from .bases import GaussianRBF, Monomials
from .bases.placement import PLACEMENTS, place_centers, spacing_widths
from .errors import ValidationError
from .options import DataDesign

#: default centres per dimension of :class:`RBFGrid` by state dimension (about 100, 450 and 730 functions; beyond
#: 3-D a grid is not the recipe: place the centres by the data instead)
GRID_POINTS_PER_DIM = {1: 97, 2: 21, 3: 9}
#: default scale of :class:`RBFGrid`'s box about the system's box (room for the paths that leave D)
GRID_SCALE = 1.8
#: default width factor (widths = factor x spacing) by state dimension, 1 where not listed (measured on the 1-D and
#: 2-D benchmarks: benchmarks/RECIPES.md)
GRID_WIDTH_FACTOR = {1: 0.75}

__all__ = ["GRID_POINTS_PER_DIM", "GRID_SCALE", "GRID_WIDTH_FACTOR", "BasisFactory", "RBFGrid", "MonomialBasis",
           "build_basis", "RBFScattered"]


class BasisFactory:
    """Builds a basis for a system (YAML-friendly: the arguments are numbers, not tensors).

    ``build(system, design)``: ``design`` is the :class:`~sdeoc_torch.options.DataDesign` of the pipeline that asks
    (None outside a pipeline); a factory that learns from data (:class:`~sdeoc_torch.learning.LearnedRBF`) draws
    its data with it, the others ignore it."""

    def build(self, system: Any, design: DataDesign | None = None) -> nn.Module:
        raise NotImplementedError


class RBFGrid(BasisFactory):
    """Gaussian RBFs on a regular grid (:meth:`sdeoc_torch.bases.GaussianRBF.grid`).

    Args:
        num_per_dim: centres per dimension (int or one per dimension); default :data:`GRID_POINTS_PER_DIM` for
            the system's dimension.
        box: ``(n, 2)`` box of the centres; default the system's box.
        scale: the box (default or given) is scaled by this factor about its centre (e.g. 1.4: a basis
            box of +-14 around D = +-10); default :data:`GRID_SCALE`.
        width: standard deviation ``s`` of the Gaussians; default ``width_factor`` times the grid spacing.
        width_factor: ``s = width_factor * spacing`` (ignored when ``width`` is given); default
            :data:`GRID_WIDTH_FACTOR` for the system's dimension.
        trainable: centres and widths are trainable parameters (see the learned-basis stage).
    """

    def __init__(
        self,
        num_per_dim: int | list[int] | None = None,
        box: list[list[float]] | None = None,
        scale: float = GRID_SCALE,
        width: float | None = None,
        width_factor: float | None = None,
        trainable: bool = False,
    ) -> None:
        self.num_per_dim = num_per_dim
        self.box = box
        self.scale = check_positive(scale, "scale")
        self.width = None if width is None else check_positive(width, "width")
        self.width_factor = None if width_factor is None else check_positive(width_factor, "width_factor")
        self.trainable = bool(trainable)

    def basis_box(self, system: Any) -> Tensor:
        b = as_box(system.box if self.box is None else self.box, system.n, "basis.box")
        mid, half = b.mean(1), 0.5 * (b[:, 1] - b[:, 0]) * self.scale
        return torch.stack([mid - half, mid + half], dim=1)

    def build(self, system: Any, design: DataDesign | None = None) -> nn.Module:
        return self.grid(system)

    def grid(self, system: Any) -> GaussianRBF:
        """The grid itself (for a factory that learns, its starting point: what sizes the data box)."""
        box = self.basis_box(system)
        num = self.num_per_dim
        if num is None:
            if system.n not in GRID_POINTS_PER_DIM:
                raise ValidationError(f"RBFGrid has no default size in {system.n}-D (a grid grows like k^n): set "
                                      "basis num_per_dim, or use a basis with centres placed by the data")
            num = GRID_POINTS_PER_DIM[system.n]
        nums = [num] * system.n if isinstance(num, int) else list(num)
        if len(nums) != system.n:
            raise ValidationError(f"basis.num_per_dim must be an int or have {system.n} entries, got {nums}")
        nums = [check_int(k, "basis.num_per_dim", minimum=2) for k in nums]
        width: float | Tensor | None = self.width
        factor = self.width_factor if self.width_factor is not None else GRID_WIDTH_FACTOR.get(system.n)
        if width is None and factor is not None:
            spacing = (box[:, 1] - box[:, 0]) / torch.tensor([k - 1 for k in nums], dtype=torch.float64)
            width = spacing * factor  # per dimension
            width = width.reshape(1, -1)
        kw = {"trainable_centers": True, "trainable_widths": True} if self.trainable else {}
        return GaussianRBF.grid(box, nums if system.n > 1 else nums[0], width=width, **kw)


class MonomialBasis(BasisFactory):
    """Monomials ``x^a`` with total degree in ``degree`` (:class:`sdeoc_torch.bases.Monomials`)."""

    def __init__(self, degree: int | Sequence[int] = (1, 4), include_constant: bool = False) -> None:
        self.degree = tuple(degree) if isinstance(degree, (list, tuple)) else degree
        self.include_constant = bool(include_constant)

    def build(self, system: Any, design: DataDesign | None = None) -> nn.Module:
        return Monomials(system.n, degree=self.degree, include_constant=self.include_constant)


def build_basis(spec: BasisFactory | nn.Module, system: Any, name: str = "basis",
                design: DataDesign | None = None) -> nn.Module:
    """``spec.build(system, design)`` for a factory, ``spec`` itself for a basis; checks that it lives on R^n."""
    basis = spec.build(system, design) if isinstance(spec, BasisFactory) else spec
    if not isinstance(basis, nn.Module) or getattr(basis, "n", None) != system.n:
        raise ValidationError(f"{name} must be a basis on R^{system.n}, got {basis!r}")
    return basis


class RBFScattered(BasisFactory):
    """Gaussian RBFs at data-placed centres (:func:`sdeoc_torch.bases.placement.place_centers`): ``num_centers``
    centres by seeded k-means or farthest-point sampling on ``n_samples`` states uniform in the basis box, with
    one width per dimension, ``width_factor`` times the centres' nearest-neighbour spacing
    (:func:`~sdeoc_torch.bases.placement.spacing_widths`). ``K`` is chosen freely in any dimension (a grid needs
    ``q^n``).

    Args:
        num_centers: K (>= 2).
        placement: "kmeans" or "farthest".
        box: ``(n, 2)`` box the states are drawn in; default the system's box; scaled by ``scale`` about its centre.
        scale: as in :class:`RBFGrid`.
        width_factor: widths ``s_d = width_factor * spacing_d``.
        n_samples: states drawn for the placement (default ``50 K``).
        seed: seeds the states and the placement (the same arguments give the same basis).
        center_at_origin: move the centre nearest to the origin onto it (the equilibrium): the P-F program removes
            the bumps in ``B_delta`` and mass can leave only through them (a grid recipe has a centre at 0).
    """

    def __init__(self, num_centers: int = 256, placement: str = "kmeans", box: list[list[float]] | None = None,
                 scale: float = 1.0, width_factor: float = 1.0, n_samples: int | None = None, seed: int = 0,
                 center_at_origin: bool = True) -> None:
        self.num_centers = check_int(num_centers, "basis.num_centers", minimum=2)
        if placement not in PLACEMENTS:
            raise ValidationError(f"basis.placement must be one of {PLACEMENTS}, got {placement!r}")
        self.placement = placement
        self.box = box
        self.scale = check_positive(scale, "basis.scale")
        self.width_factor = check_positive(width_factor, "basis.width_factor")
        self.n_samples = None if n_samples is None else check_int(n_samples, "basis.n_samples")
        self.seed = check_int(seed, "basis.seed", minimum=0)
        self.center_at_origin = bool(center_at_origin)

    def basis_box(self, system: Any) -> Tensor:
        """The box the states of the placement are drawn in (the given or system box, scaled)."""
        b = as_box(system.box if self.box is None else self.box, system.n, "basis.box")
        mid, half = b.mean(1), 0.5 * (b[:, 1] - b[:, 0]) * self.scale
        return torch.stack([mid - half, mid + half], dim=1)

    def build(self, system: Any, design: DataDesign | None = None) -> nn.Module:
        box = self.basis_box(system)
        centers = place_centers(box, self.num_centers, self.placement, self.n_samples, self.seed)
        if self.center_at_origin:
            centers[int(centers.norm(dim=1).argmin())] = 0.0
        return GaussianRBF(centers, self.width_factor * spacing_widths(centers, box))
