"""KPI's default value dictionary in 1-D and 2-D: low-degree monomials next to Gaussian RBFs on the box; and the
cost itself as one more function where the dictionary does not hold it (:func:`with_cost_feature`).

Monomials alone (the KPI default before) fit polynomial problems only: a drift with ``sin x1`` or a value with
wells between the origin and the box edge is not held by degree 4, and higher degrees make the moments blow up.
The dictionary here holds

* the monomials of degree 0..2 (``degree``): a quadratic cost ``x'Qx`` exactly (KPI must represent q), the
  constant (the generator's exact zero mode, removed from the spectrum) and the linear laws (a local LQR start);
* Gaussian RBFs on a regular grid over the box ``scale x D`` (where KPI's data lie: the centres do not reach
  past the states, so the policy iteration draws its states on the same box), ``num_per_dim`` per dimension,
  widths by the library's grid rule (:data:`~sdeoc_torch.basis_factories.GRID_WIDTH_FACTOR`: 0.75 spacings in 1-D,
  one spacing otherwise). A box larger than D moves the edge of the fit, where the value is least determined (no
  boundary condition holds it there), away from the states the law starts from (benchmarks/RECIPES.md, "KPI's
  value box").
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ._validation import check_int, check_positive
from .bases import Basis, Monomials
from .bases.cost_feature import CostFeature
from .bases.placement import sample_in_box
from .bases.stacked import StackedBasis
from .basis_factories import BasisFactory, RBFGrid
from .control.kpi_cost import Q_REPRESENTED
from .errors import ValidationError
from .options import DataDesign

__all__ = ["KPI_GRID_POINTS", "KPIDictionary", "with_cost_feature"]

#: RBF centres per dimension of :class:`KPIDictionary` (1-D and 2-D; a grid grows like k^n)
KPI_GRID_POINTS = 9


class KPIDictionary(BasisFactory):
    """Monomials of degree ``degree`` stacked with a ``num_per_dim``-per-dimension Gaussian RBF grid on the
    system's box (module docstring); ``K = C(n + 2, 2) + num_per_dim^n`` with the defaults.

    Args:
        num_per_dim: RBF centres per dimension (default :data:`KPI_GRID_POINTS`).
        degree: ``(lo, hi)`` of the monomials (default ``(0, 2)``).
        width_factor: RBF width in grid spacings (default the library's grid rule for the dimension).
        scale: the grid's box is ``scale x D`` about D's centre (:meth:`box`; KPI's states are drawn there).
    """

    def __init__(self, num_per_dim: int = KPI_GRID_POINTS, degree: tuple[int, int] | list[int] = (0, 2),
                 width_factor: float | None = None, scale: float = 1.0) -> None:
        self.num_per_dim = check_int(num_per_dim, "basis.num_per_dim", minimum=2)
        self.degree = (int(degree[0]), int(degree[1]))
        self.width_factor = width_factor
        self.scale = check_positive(scale, "basis.scale")

    def box(self, system: Any) -> Tensor:
        """``(n, 2)``: the box of the RBF grid and of KPI's states, ``scale x D``."""
        return RBFGrid(scale=self.scale).basis_box(system)

    def build(self, system: Any, design: DataDesign | None = None) -> nn.Module:
        if int(system.n) > 2:
            raise ValidationError(f"KPIDictionary is a grid, for n <= 2 (got n = {system.n}): in higher dimensions "
                                  "use monomials (MonomialBasis) or RBFs placed by the data (RBFScattered)")
        rbf = RBFGrid(num_per_dim=self.num_per_dim, scale=self.scale, width_factor=self.width_factor).grid(system)
        return StackedBasis([Monomials(int(system.n), self.degree), rbf])


#: sample states of the check whether a basis holds q (seeded; the KPI data are drawn later, by the design)
_Q_CHECK_STATES = 2000


def with_cost_feature(basis: Basis, system: Any, seed: int = 0, tol: float = Q_REPRESENTED,
                      box: Tensor | None = None) -> tuple[Basis, Basis | None]:
    """``(value basis, policy basis)``: ``(basis, None)`` when ``basis`` holds ``system.q`` (relative
    least-squares residual at most ``tol``, by default :data:`~sdeoc_torch.control.kpi_cost.Q_REPRESENTED`, on 2000
    seeded states uniform in ``box``, default the system's box), else ``(basis + [q], basis)``: ``q`` as one more
    value function (:class:`~sdeoc_torch.bases.cost_feature.CostFeature`) and the law in ``basis`` (fitted by least
    squares), so that the law can be saved while the value holds the cost exactly."""
    x = sample_in_box(system.box if box is None else box, _Q_CHECK_STATES, seed)
    phi, q = basis(x), system.q(x)
    fit = phi @ torch.linalg.lstsq(phi, q[:, None], driver="gelsd").solution
    rel = float((fit[:, 0] - q).norm() / q.norm().clamp_min(1e-300))
    if rel <= tol:
        return basis, None
    return StackedBasis([basis, CostFeature(system)]), basis
