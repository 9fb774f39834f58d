"""``Psi(x)' C`` for a Gaussian RBF basis whose centres lie on a tensor grid, without the ``(B, K)`` matrix.

With one width per dimension (``s_d``, shared by all centres) a bump on a grid factorises,
``psi_k(x) = prod_d g_d[i_d(k)](x_d)`` with ``g_d[i](x_d) = exp(-(x_d - a_di)^2 / (2 s_d^2))``, so

    Psi(x)' C = sum_{i_1..i_n} g_1[i_1] ... g_n[i_n] C[i_1, ..., i_n]

costs ``n_1 + ... + n_n`` exponentials per state instead of ``K = n_1 ... n_n``, and one small matrix product per
dimension (centres removed from the grid, as the P-F program removes those near the origin, hold ``C = 0``). The
density-ratio controllers use it (:class:`~sdeoc_torch.control.density_ocp.DensityController`); the cost against
the ``(B, K)`` evaluation is in benchmarks/DEPLOY.md.

Values are those of :meth:`GaussianRBF.forward <sdeoc_torch.bases.GaussianRBF.forward>` to rounding (the 1-D
differences are exact, so it is if anything more accurate than the expanded distance there), except far from every
centre: ``GaussianRBF`` zeroes a bump below ``sqrt(tiny)`` (1.5e-154 in float64); here each 1-D factor is zeroed
below ``sqrt(tiny)^(1/n)``, so no product is ever below ``sqrt(tiny)`` either (no subnormal arithmetic), and a bump
can read 0 where ``GaussianRBF`` gives a value under ``sqrt(tiny)^(1/n)`` (1.2e-77 for n = 2, 6e-52 for n = 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..bases import GaussianRBF
from ..bases.base import _softplus

__all__ = ["GridStructure", "grid_structure", "grid_contract", "register_grid", "module_grid"]

# a subset of a grid is evaluated on the whole grid: refuse grids much larger than the basis (memory, time)
_MAX_GRID_FILL = 4
_WIDTH_RTOL = 1e-12


@dataclass(frozen=True)
class GridStructure:
    """Where each centre of a basis sits on a tensor grid (integers only: the coordinates and widths are read from
    the basis at every call, so they stay exact under ``load_state_dict``).

    Attributes:
        sizes: grid points per dimension ``(n_1, ..., n_n)``.
        axis_index: per dimension, ``(n_d,)`` indices of centres whose coordinate ``d`` is the grid's ``i``-th
            (``centers[axis_index[d], d]`` is the axis, increasing).
        slot: ``(K,)`` the row-major grid slot of each centre.
    """

    sizes: tuple[int, ...]
    axis_index: tuple[Tensor, ...]
    slot: Tensor


def grid_structure(basis: object) -> GridStructure | None:
    """The :class:`GridStructure` of ``basis``, or None when it has none or it would not help: one dimension (as
    many exponentials either way), not a :class:`GaussianRBF`, trainable
    centres or widths, widths that differ between centres, centres off a tensor grid (or two on one grid point),
    or a grid more than 4 x larger than the basis. Widths equal to 1e-12 relative count as equal (the first
    centre's are used: a change of order 1e-12 z^2 relative in each bump). A one-time host computation (call it
    at construction)."""
    if not isinstance(basis, GaussianRBF) or basis.centers.requires_grad or basis.raw_widths.requires_grad:
        return None
    c = basis.centers.detach().to("cpu", torch.float64)
    s = basis.widths.detach().to("cpu", torch.float64)
    # equal up to the last bits: widths set through softplus^-1 round-trip to within an ulp or two
    if not bool(((s - s[:1]).abs() <= _WIDTH_RTOL * s[:1]).all()):
        return None
    K, n = c.shape
    axes, slot, sizes = [], torch.zeros(K, dtype=torch.long), []
    for d in range(n):
        values, inverse = torch.unique(c[:, d], sorted=True, return_inverse=True)
        first = torch.full((values.numel(),), -1, dtype=torch.long)
        first.scatter_reduce_(0, inverse, torch.arange(K), reduce="amin", include_self=False)
        axes.append(first)
        sizes.append(int(values.numel()))
        slot = slot * sizes[-1] + inverse
    if n < 2 or math.prod(sizes) > _MAX_GRID_FILL * K or torch.unique(slot).numel() != K:
        return None
    return GridStructure(sizes=tuple(sizes), axis_index=tuple(axes), slot=slot)


def _factor(z: Tensor, half_lim: float, cut: float) -> Tensor:
    """``exp(-z^2)`` of scaled 1-D differences ``z`` ``(B, n_d)``, zeroed below ``cut``; in place without autograd."""
    if torch.is_grad_enabled() and z.requires_grad:
        g = torch.exp(-(z * z).clamp(max=half_lim))
        return torch.where(g > cut, g, torch.zeros((), dtype=z.dtype, device=z.device))
    return torch.threshold_(z.square_().clamp_(max=half_lim).neg_().exp_(), cut, 0.0)


def grid_contract(basis: GaussianRBF, grid: GridStructure, x: Tensor, C: Tensor) -> Tensor:
    """``basis(x) @ C`` for valid ``x`` ``(B, n)`` and ``C`` ``(K, M)``, as products of 1-D factors: ``(B, M)`` in
    ``x``'s dtype. Float32 input is computed in float64 (as :class:`GaussianRBF` accumulates its distances)."""
    work = x.dtype if (x.dtype == torch.float64 or x.device.type == "mps") else torch.float64
    xw = x.to(work)
    B, n, M = x.shape[0], len(grid.sizes), C.shape[1]
    centers = basis.centers.to(dtype=work, device=x.device)
    # z = (x - a) / (sqrt(2) s): the factor is exp(-z^2). Written without an inexact Python float: the ONNX
    # exporter stores such scalars in float32 (a sqrt(2) there cost 2e-8 relative in every bump)
    s = _softplus(basis.raw_widths[0]).to(dtype=work, device=x.device)
    scale = torch.rsqrt(2.0 * s * s)
    cut = math.sqrt(torch.finfo(work).tiny) ** (1.0 / n)  # a product of n factors >= cut never drops below sqrt(tiny)
    half_lim = -math.log(cut) + 1.0  # clamp a little past the cut: exp never sees an underflowing argument
    factors = [_factor((xw[:, d:d + 1] - centers[grid.axis_index[d].to(x.device), d]) * scale[d], half_lim, cut)
               for d in range(n)]
    # the coefficients on the full grid, one row per grid slot (zero where the basis has no centre)
    full = torch.zeros(math.prod(grid.sizes), M, dtype=work, device=x.device)
    full = full.index_copy(0, grid.slot.to(x.device), C.to(dtype=work, device=x.device))
    # keep the longest axis L for last: the outer product of the other factors (B, prod n_d) meets the coefficients
    # in one matrix product (columns ordered (M, n_L)), then L is summed against its factor (a batched product)
    last = 0
    for d in range(1, n):  # a plain loop: torch.compile cannot trace max(..., key=)
        if grid.sizes[d] > grid.sizes[last]:
            last = d
    others = [d for d in range(n) if d != last]
    coef = full.reshape(*grid.sizes, M).permute(*others, n, last)
    coef = coef.reshape(-1, M * grid.sizes[last])
    outer = factors[others[0]]
    for d in others[1:]:
        outer = (outer.unsqueeze(2) * factors[d].unsqueeze(1)).reshape(B, -1)
    per_axis = (outer @ coef).reshape(B, M, grid.sizes[last])
    return torch.bmm(per_axis, factors[last].unsqueeze(2)).reshape(B, M).to(x.dtype)


def register_grid(module: nn.Module, basis: object) -> tuple[int, ...] | None:
    """Detect the grid of ``basis`` (:func:`grid_structure`) and keep its index tensors on ``module`` as
    non-persistent buffers (they follow ``.to(device)``, stay out of the state_dict); returns the grid's sizes, or
    None (then nothing is registered)."""
    grid = grid_structure(basis)
    if grid is None:
        return None
    module.register_buffer("grid_slot", grid.slot, persistent=False)
    for d, index in enumerate(grid.axis_index):
        module.register_buffer(f"grid_axis_{d}", index, persistent=False)
    return grid.sizes


def module_grid(module: nn.Module, sizes: tuple[int, ...]) -> GridStructure:
    """The :class:`GridStructure` that :func:`register_grid` kept on ``module``."""
    axes = tuple(module.get_buffer(f"grid_axis_{d}") for d in range(len(sizes)))
    return GridStructure(sizes=sizes, axis_index=axes, slot=module.get_buffer("grid_slot"))
