"""A second 4-D two-input system with an exact optimum, for checking that configs/rotor4d_kpi.yaml carries no knob
tuned to the rotor: only ``system.class_path`` is swapped to ``dimension_systems.Coupled4D``
(``PYTHONPATH=benchmarks python train.py --config <copy> --out DIR``; results in benchmarks/DIMENSION.md).

Converse-HJB construction with a quartic value ``V* = 0.5 |x|^2 + 0.25 x1^4``: with ``w = grad V* =
(x1 + x1^3, x2, x3, x4)`` the drift is a state-dependent rotation of ``w`` (which ``w . f`` does not see) plus
``(-0.3 w1, 0.2 x2, -0.5 x3, 0.2 x4)`` (x2 and x4 open-loop unstable), the inputs act on x2 (gain 1) and on x4
(gain ``1 + x1^2``), the noise is ``sigma x1 dW1`` on x2 and ``sigma x3 dW2`` on x4, and
``q = (1/4r) |g' w|^2 - w . f - (1/2) tr(D D' hess V*)``:

    q = 0.05 x2^2 + (0.25 (1 + x1^2)^2 - 0.2) x4^2 + 0.3 (x1 + x1^3)^2 + 0.5 x3^2 - (sigma^2 / 2) (x1^2 + x3^2),

positive definite for sigma < sqrt(0.6) (r = 1). The optimal law is ``u* = -(1/2) g' w = -(x2, (1 + x1^2) x4) / 2``.

``LogCoupled4D`` is the same construction with a value and a cost that are not polynomials:
``V* = 0.5 |x|^2 + 0.5 log(1 + x1^2)``, so ``w1 = x1 + x1 / (1 + x1^2)``, and the gain on x4 is
``gamma = 1 + 0.5 sin(x1)^2`` (also in the rotation), so that

    q = 0.05 x2^2 + (0.25 gamma^2 - 0.2) x4^2 + 0.3 w1^2 + 0.5 x3^2 - (sigma^2 / 2) (x1^2 + x3^2),

positive definite for sigma < sqrt(0.6) (``w1^2 >= x1^2``, ``gamma >= 1``); ``u* = -(x2, gamma x4) / 2``.

Run as a script, it prints the largest HJB residual of each construction on random states (autograd).
"""

from __future__ import annotations

import torch
from torch import Tensor

from sdeoc_torch.systems import ControlAffineSDE


class Coupled4D(ControlAffineSDE):
    """The system of the module docstring, sigma = 0.5, r = 1, D = [-1.5, 1.5]^4."""

    def __init__(self, sigma: float = 0.5, name: str = "coupled4d") -> None:
        super().__init__(n=4, m=2, p=2, sigma=sigma, r=1.0, box=[[-1.5, 1.5]] * 4, name=name)

    @staticmethod
    def _w1(x1: Tensor) -> Tensor:
        """The first component of ``grad V*``."""
        return x1 + x1**3

    @staticmethod
    def _gain(x1: Tensor) -> Tensor:
        """The input gain on x4, also the rotation's rate."""
        return 1.0 + x1 * x1

    def f(self, x: Tensor) -> Tensor:
        x1, x2, x3, x4 = x.unbind(1)
        w1, rot = self._w1(x1), self._gain(x1)
        return torch.stack((x2 + 0.3 * x3 - 0.3 * w1, -w1 + 0.2 * x2, -0.3 * w1 + rot * x4 - 0.5 * x3,
                            -rot * x3 + 0.2 * x4), dim=1)

    def g(self, x: Tensor) -> Tensor:
        out = torch.zeros(x.shape[0], 4, 2, dtype=x.dtype, device=x.device)
        out[:, 1, 0] = 1.0
        out[:, 3, 1] = self._gain(x[:, 0])
        return out

    def noise(self, x: Tensor) -> Tensor:
        out = torch.zeros(x.shape[0], 4, 2, dtype=x.dtype, device=x.device)
        out[:, 1, 0] = x[:, 0]
        out[:, 3, 1] = x[:, 2]
        return out

    def q(self, x: Tensor) -> Tensor:
        x1, x2, x3, x4 = x.unbind(1)
        s2 = self.sigma**2
        return (0.05 * x2**2 + (0.25 * self._gain(x1) ** 2 - 0.2) * x4**2 + 0.3 * self._w1(x1) ** 2 + 0.5 * x3**2
                - 0.5 * s2 * (x1**2 + x3**2))

    @property
    def analytic_exact(self) -> bool:
        return self.sigma**2 < 0.6

    def analytic_policy(self, x: Tensor) -> Tensor:
        return -0.5 * torch.stack((x[:, 1], self._gain(x[:, 0]) * x[:, 3]), dim=1)

    def analytic_value(self, x: Tensor) -> Tensor:
        return 0.5 * (x * x).sum(1) + 0.25 * x[:, 0] ** 4


class LogCoupled4D(Coupled4D):
    """The non-polynomial system of the module docstring, sigma = 0.5, r = 1, D = [-1.5, 1.5]^4."""

    def __init__(self, sigma: float = 0.5) -> None:
        super().__init__(sigma=sigma, name="log_coupled4d")

    @staticmethod
    def _w1(x1: Tensor) -> Tensor:
        return x1 + x1 / (1.0 + x1 * x1)

    @staticmethod
    def _gain(x1: Tensor) -> Tensor:
        return 1.0 + 0.5 * torch.sin(x1) ** 2

    def analytic_value(self, x: Tensor) -> Tensor:
        return 0.5 * (x * x).sum(1) + 0.5 * torch.log1p(x[:, 0] ** 2)


def hjb_residual(system: ControlAffineSDE, num: int = 2000, seed: int = 0) -> float:
    """max |q + grad V . (f + g u*) + r |u*|^2 + (1/2) tr(D D' hess V)| over ``num`` states in the box."""
    x = system.sample_box(num, generator=torch.Generator().manual_seed(seed)).requires_grad_(True)
    (grad,) = torch.autograd.grad(system.analytic_value(x).sum(), x, create_graph=True)
    hess = torch.stack([torch.autograd.grad(grad[:, i].sum(), x, retain_graph=True)[0] for i in range(system.n)], 1)
    x, grad, hess = x.detach(), grad.detach(), hess.detach()
    u = system.analytic_policy(x)
    D = system.diffusion(x)
    res = (system.q(x) + (grad * system.drift(x, u)).sum(1) + system.r * (u * u).sum(1)
           + 0.5 * torch.einsum("bij,bik,bjk->b", hess, D, D))
    return float(res.abs().max())


if __name__ == "__main__":
    for s in (Coupled4D(), LogCoupled4D()):
        x = s.sample_box(100_000, generator=torch.Generator().manual_seed(1))
        ratio = s.q(x) / (x * x).sum(1)
        print(f"{s.name}: max HJB residual {hjb_residual(s):.2e}, min q / |x|^2 on 1e5 states {float(ratio.min()):.3e}")
