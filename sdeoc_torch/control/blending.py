"""Blending a local (LQR) law with the global P-F law near the origin (the paper's eq. (Blendingctrl)).

    rho_L(x) = max((x'Px)^-p - gamma, 0)          (eq. (localdensity), p = 3 in the paper)
    u(x) = rho_L / (rho_L + rho) * u_local(x) + rho / (rho_L + rho) * u_global(x)

``rho`` is the global occupation density ``Psi(x)'v`` of the convex program (whose basis functions in B_delta were
removed, so rho carries no singularity at 0), ``P`` the local Lyapunov (Riccati) matrix. ``rho_L`` is supported on
the ellipsoid ``x'Px < gamma^(-1/p)`` and blows up at the origin, so the local law takes over there.

The two densities have unrelated scales (rho's scale is that of h0); ``gamma`` (or ``radius`` in
:meth:`LocalDensity.from_radius`) and ``scale`` set where the hand-over happens. The paper used gamma = 2e7
(scalar), 1e3 (Duffing), 1e2 (Van der Pol).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

from .._validation import check_positive
from ..errors import ValidationError
from ..unchecked import CheckedModule

__all__ = ["LocalDensity", "BlendedController"]


class LocalDensity(CheckedModule):
    """``rho_L(x) = scale * max((x'Px)^-power - gamma, 0)``; ``+inf`` at x = 0. x: ``(B, n)`` -> ``(B,)``.

    Args:
        P: ``(n, n)`` symmetric positive definite (local Lyapunov matrix).
        gamma: threshold >= 0 (the support is ``x'Px < gamma^(-1/power)``; 0 = everywhere).
        power: the exponent (paper: 3).
        scale: multiplies rho_L (> 0), to balance it against the global density.
    """

    P: Tensor

    def __init__(self, P: Tensor, gamma: float, power: float = 3.0, scale: float = 1.0) -> None:
        super().__init__()
        P_ = torch.as_tensor(P, dtype=torch.float64)
        if P_.dim() == 0:
            P_ = P_.reshape(1, 1)
        if P_.dim() != 2 or P_.shape[0] != P_.shape[1] or not bool(torch.isfinite(P_).all()):
            raise ValidationError(f"P must be a finite square matrix, got shape {tuple(P_.shape)}")
        P_ = 0.5 * (P_ + P_.T)
        if float(torch.linalg.eigvalsh(P_).min()) <= 0:
            raise ValidationError("P must be positive definite")
        self.register_buffer("P", P_.clone())
        self.gamma = check_positive(gamma, "gamma", allow_zero=True)
        self.power = check_positive(power, "power")
        self.scale = check_positive(scale, "scale")

    @classmethod
    def from_radius(cls, P: Tensor, radius: float, power: float = 3.0, scale: float = 1.0) -> LocalDensity:
        """Support ``{x'Px < radius^2}``: ``gamma = radius^(-2 power)``."""
        radius = check_positive(radius, "radius")
        return cls(P, gamma=radius ** (-2.0 * float(power)), power=power, scale=scale)

    @property
    def support_level(self) -> float:
        """``c`` with support ``{x'Px < c}`` (inf when gamma = 0)."""
        return math.inf if self.gamma == 0 else self.gamma ** (-1.0 / self.power)

    def quadratic(self, x: Tensor) -> Tensor:
        """``x'Px``, ``(B,)``."""
        if self.checks_inputs and (x.dim() != 2 or x.shape[1] != self.P.shape[0]):
            raise ValidationError(f"x must have shape (B, {self.P.shape[0]}), got {tuple(x.shape)}")
        P = self.P.to(dtype=x.dtype, device=x.device)
        return torch.einsum("bi,ij,bj->b", x, P, x)

    def forward(self, x: Tensor) -> Tensor:
        v = self.quadratic(x)
        # v^-power is +inf at v = 0 (torch.pow gives inf), the intended singularity
        return self.scale * torch.clamp(v.pow(-self.power) - self.gamma, min=0.0)


class BlendedController(CheckedModule):
    """``u = w u_local + (1 - w) u_global`` with ``w = rho_L / (rho_L + rho)`` (eq. (Blendingctrl)).

    Args:
        global_controller: ``(B, n) -> (B, m)`` (e.g. :class:`~sdeoc_torch.control.density_ocp.DensityController`).
        local_controller: ``(B, n) -> (B, m)`` (e.g. :class:`~sdeoc_torch.control.lqr.LinearFeedback`).
        local_density: :class:`LocalDensity` (or any ``(B, n) -> (B,)`` module, >= 0).
        global_density: ``(B, n) -> (B,)`` module, >= 0; default ``global_controller.density``.

    Where both densities vanish the global law is used (w = 0); where rho_L is infinite (x = 0) w = 1. Batched and
    differentiable wherever the pieces are (away from the edge of rho_L's support, where the max() kinks).
    x: ``(B, n)`` -> ``(B, m)``. The pieces check the input; :meth:`unchecked` turns that off in all of them.
    """

    def __init__(
        self,
        global_controller: nn.Module,
        local_controller: nn.Module,
        local_density: nn.Module,
        global_density: nn.Module | None = None,
    ) -> None:
        super().__init__()
        for name, obj in (("global_controller", global_controller), ("local_controller", local_controller),
                          ("local_density", local_density)):
            if not isinstance(obj, nn.Module):
                raise ValidationError(f"{name} must be an nn.Module, got {type(obj).__name__}")
        if global_density is None:
            dens = getattr(global_controller, "density", None)
            if not callable(dens):
                raise ValidationError("global_density is required when global_controller has no density(x) method")
        elif not isinstance(global_density, nn.Module):
            raise ValidationError(f"global_density must be an nn.Module, got {type(global_density).__name__}")
        self.global_controller = global_controller
        self.local_controller = local_controller
        self.local_density = local_density
        self.global_density = global_density

    def _rho(self, x: Tensor) -> Tensor:
        if self.global_density is not None:
            return self.global_density(x)
        # the ignore: nn.Module.__getattr__ types the attribute Tensor | Module; __init__ checked it is callable
        fn: Callable[[Tensor], Tensor] = self.global_controller.density  # type: ignore[assignment]
        return fn(x)

    def weight(self, x: Tensor) -> Tensor:
        """Local weight ``w = rho_L / (rho_L + rho)`` in [0, 1], ``(B,)``."""
        return self._weight(x, self._rho(x))

    def _weight(self, x: Tensor, rho: Tensor) -> Tensor:
        rl = self.local_density(x)
        total = rl + rho.clamp(min=0.0)
        positive = total > 0
        # scalar branches instead of ones_like/zeros_like: the same values, two (B,) allocations fewer per call
        w = torch.where(positive, rl / torch.where(positive, total, 1.0), 0.0)
        return torch.where(torch.isinf(rl), 1.0, w)

    def forward(self, x: Tensor) -> Tensor:
        both = getattr(self.global_controller, "control_and_density", None)
        if self.global_density is None and callable(both):  # one basis evaluation for u_global and rho
            ug, rho = both(x)
        else:
            ug, rho = self.global_controller(x), self._rho(x)
        w = self._weight(x, rho).unsqueeze(-1)
        ul = self.local_controller(x)
        # where w is exactly 0 or 1 use the pure law, so a non-finite value of the unused law cannot leak in
        mixed = w * ul + (1.0 - w) * ug
        mixed = torch.where(w >= 1.0, ul, mixed)
        return torch.where(w <= 0.0, ug, mixed)
