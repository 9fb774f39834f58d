"""Control-affine systems that are not among the benchmarks, written as a user writes one (docs: README, "your own
system"), to check that the library's defaults work without hand tuning (benchmarks/RECIPES.md).

Use them from a config with ``system: {class_path: recipe_systems.CubicGain1D}`` and ``PYTHONPATH=benchmarks``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from sdeoc_torch.systems import ControlAffineSDE


class CubicGain1D(ControlAffineSDE):
    """dx = (0.5 x - 0.2 x^3 + (1 + 0.3 x^2) u) dt + 0.4 x dW, q = x^2, r = 1, D = [-3, 3] (open loop unstable at
    0, stable at +-1.58; a state-dependent input gain; multiplicative noise)."""

    def __init__(self) -> None:
        super().__init__(n=1, m=1, p=1, sigma=0.4, r=1.0, box=((-3.0, 3.0),), name="cubic_gain_1d",
                         q_matrix=torch.eye(1, dtype=torch.float64))

    def f(self, x: Tensor) -> Tensor:
        return 0.5 * x - 0.2 * x**3

    def g(self, x: Tensor) -> Tensor:
        return (1.0 + 0.3 * x**2).unsqueeze(-1)

    def noise(self, x: Tensor) -> Tensor:
        return x.unsqueeze(-1)


class Pendulum2D(ControlAffineSDE):
    """x1' = x2, x2' = sin(x1) - 0.2 x2 + (1 + 0.2 cos x1) u; noise 0.3 x1 dW on x2; q = |x|^2, r = 1, D = [-2, 2]^2
    (an inverted pendulum about its upright position: open loop unstable at 0)."""

    def __init__(self) -> None:
        super().__init__(n=2, m=1, p=1, sigma=0.3, r=1.0, box=((-2.0, 2.0), (-2.0, 2.0)), name="pendulum_2d",
                         q_matrix=torch.eye(2, dtype=torch.float64))

    def f(self, x: Tensor) -> Tensor:
        return torch.stack((x[:, 1], torch.sin(x[:, 0]) - 0.2 * x[:, 1]), dim=-1)

    def g(self, x: Tensor) -> Tensor:
        gx = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype, device=x.device)
        gx[:, 1, 0] = 1.0 + 0.2 * torch.cos(x[:, 0])
        return gx

    def noise(self, x: Tensor) -> Tensor:
        return torch.stack((torch.zeros_like(x[:, 0]), x[:, 0]), dim=-1).unsqueeze(-1)


class TwoInput2D(ControlAffineSDE):
    """x1' = x2 + 0.3 sin(2 x1) + u1, x2' = -x1 + 0.4 x2 - 0.2 x2^3 + (1 + 0.2 x1^2) u2; noise 0.2 x dW (one Wiener
    process per coordinate); q = |x|^2, r = 1, D = [-2, 2]^2 (two inputs, an unstable focus at 0, a limit cycle)."""

    def __init__(self) -> None:
        super().__init__(n=2, m=2, p=2, sigma=0.2, r=1.0, box=((-2.0, 2.0), (-2.0, 2.0)), name="two_input_2d",
                         q_matrix=torch.eye(2, dtype=torch.float64))

    def f(self, x: Tensor) -> Tensor:
        x1, x2 = x[:, 0], x[:, 1]
        return torch.stack((x2 + 0.3 * torch.sin(2.0 * x1), -x1 + 0.4 * x2 - 0.2 * x2**3), dim=-1)

    def g(self, x: Tensor) -> Tensor:
        gx = torch.zeros(x.shape[0], 2, 2, dtype=x.dtype, device=x.device)
        gx[:, 0, 0] = 1.0
        gx[:, 1, 1] = 1.0 + 0.2 * x[:, 0] ** 2
        return gx

    def noise(self, x: Tensor) -> Tensor:
        return torch.diag_embed(x)


class TanhGain1D(ControlAffineSDE):
    """dx = (x - 0.5 tanh(2 x) + 0.3 x^2 + (1 / (1 + x^2)) u) dt + 0.3 x dW, q = 2 x^2, r = 0.5, D = [-2, 2]
    (an asymmetric drift, an input gain that fades away from 0)."""

    def __init__(self) -> None:
        super().__init__(n=1, m=1, p=1, sigma=0.3, r=0.5, box=((-2.0, 2.0),), name="tanh_gain_1d",
                         q_matrix=2.0 * torch.eye(1, dtype=torch.float64))

    def f(self, x: Tensor) -> Tensor:
        return x - 0.5 * torch.tanh(2.0 * x) + 0.3 * x**2

    def g(self, x: Tensor) -> Tensor:
        return (1.0 / (1.0 + x**2)).unsqueeze(-1)

    def noise(self, x: Tensor) -> Tensor:
        return x.unsqueeze(-1)


class VanDerPol2D(ControlAffineSDE):
    """x1' = x2, x2' = -x1 + 0.8 (1 - x1^2) x2 + u; noise 0.2 x1 dW on x2; q = x1^2 + 0.5 x2^2, r = 0.5,
    D = [-2.5, 2.5]^2 (the unstable focus of a Van der Pol oscillator, its limit cycle inside D)."""

    def __init__(self) -> None:
        super().__init__(n=2, m=1, p=1, sigma=0.2, r=0.5, box=((-2.5, 2.5), (-2.5, 2.5)), name="van_der_pol_2d",
                         q_matrix=torch.diag(torch.tensor([1.0, 0.5], dtype=torch.float64)))

    def f(self, x: Tensor) -> Tensor:
        x1, x2 = x[:, 0], x[:, 1]
        return torch.stack((x2, -x1 + 0.8 * (1.0 - x1**2) * x2), dim=-1)

    def g(self, x: Tensor) -> Tensor:
        gx = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype, device=x.device)
        gx[:, 1, 0] = 1.0
        return gx

    def noise(self, x: Tensor) -> Tensor:
        return torch.stack((torch.zeros_like(x[:, 0]), x[:, 0]), dim=-1).unsqueeze(-1)


class Asym1D(ControlAffineSDE):
    """dx = (0.5 x + 0.2 x^2 + u) dt + 0.3 x dW, q = x^2, r = 1, D = [-1, 3]."""

    def __init__(self) -> None:
        super().__init__(n=1, m=1, p=1, sigma=0.3, r=1.0, box=((-1.0, 3.0),), name="asym_1d",
                         q_matrix=torch.eye(1, dtype=torch.float64))

    def f(self, x: Tensor) -> Tensor:
        return 0.5 * x + 0.2 * x**2

    def g(self, x: Tensor) -> Tensor:
        return torch.ones(x.shape[0], 1, 1, dtype=x.dtype, device=x.device)

    def noise(self, x: Tensor) -> Tensor:
        return x.unsqueeze(-1)


class AsymVdP(ControlAffineSDE):
    """x1' = x2, x2' = -x1 + 0.5 (1 - x1^2) x2 + (1 + 0.1 x1) u; noise 0.2 (x1, x2) dW (one Wiener process per
    coordinate); q = |x|^2, r = 1, D = [-1.5, 2.5] x [-2, 1.5]."""

    def __init__(self) -> None:
        super().__init__(n=2, m=1, p=2, sigma=0.2, r=1.0, box=((-1.5, 2.5), (-2.0, 1.5)), name="asym_vdp",
                         q_matrix=torch.eye(2, dtype=torch.float64))

    def f(self, x: Tensor) -> Tensor:
        x1, x2 = x[:, 0], x[:, 1]
        return torch.stack((x2, -x1 + 0.5 * (1 - x1**2) * x2), dim=-1)

    def g(self, x: Tensor) -> Tensor:
        gx = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype, device=x.device)
        gx[:, 1, 0] = 1.0 + 0.1 * x[:, 0]
        return gx

    def noise(self, x: Tensor) -> Tensor:
        return torch.diag_embed(x)


class Discounted1D(ControlAffineSDE):
    """dx = (x - x^3 + u) dt + 0.5 dW (additive), q = x^2, r = 1, discount 0.5, D = [-2, 2]."""

    def __init__(self) -> None:
        super().__init__(n=1, m=1, p=1, sigma=0.5, r=1.0, box=((-2.0, 2.0),), name="disc_1d",
                         q_matrix=torch.eye(1, dtype=torch.float64), discount=0.5)

    def f(self, x: Tensor) -> Tensor:
        return x - x**3

    def g(self, x: Tensor) -> Tensor:
        return torch.ones(x.shape[0], 1, 1, dtype=x.dtype, device=x.device)

    def noise(self, x: Tensor) -> Tensor:
        return torch.ones(x.shape[0], 1, 1, dtype=x.dtype, device=x.device)


class DiscountedPendulum2D(ControlAffineSDE):
    """x1' = x2, x2' = 2 sin(x1) - 0.3 x2 + u / (1 + 0.25 x1^2); additive noise 0.3 dW1 on x1 and (0.4 + 0.2 x2) dW2
    on x2; q = |x|^2, r = 1, discount 0.5, D = [-2, 2]^2 (written in session 9, after the fitted-SDE candidate, to
    probe it on fields that are not polynomials and noise that does not vanish at 0)."""

    def __init__(self) -> None:
        super().__init__(n=2, m=1, p=2, sigma=1.0, r=1.0, box=((-2.0, 2.0), (-2.0, 2.0)), name="disc_pendulum_2d",
                         q_matrix=torch.eye(2, dtype=torch.float64), discount=0.5)

    def f(self, x: Tensor) -> Tensor:
        return torch.stack((x[:, 1], 2.0 * torch.sin(x[:, 0]) - 0.3 * x[:, 1]), dim=-1)

    def g(self, x: Tensor) -> Tensor:
        gx = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype, device=x.device)
        gx[:, 1, 0] = 1.0 / (1.0 + 0.25 * x[:, 0] ** 2)
        return gx

    def noise(self, x: Tensor) -> Tensor:
        s = torch.zeros(x.shape[0], 2, 2, dtype=x.dtype, device=x.device)
        s[:, 0, 0] = 0.3
        s[:, 1, 1] = 0.4 + 0.2 * x[:, 1]
        return s


class DiscountedPendulumHeld2D(ControlAffineSDE):
    """x1' = x2, x2' = 1.5 sin(x1) - x2 + u; additive noise 0.3 dW1 on x1 and 0.3 dW2 on x2; q = |x|^2, r = 1,
    discount 0.5, D = [-2, 2]^2: DiscountedPendulum2D with a gain that does not fade, so that the optimum holds the
    state near 0 (written in session 9 to probe the fitted-SDE candidate under additive noise)."""

    def __init__(self) -> None:
        super().__init__(n=2, m=1, p=2, sigma=0.3, r=1.0, box=((-2.0, 2.0), (-2.0, 2.0)), name="disc_pendulum_held",
                         q_matrix=torch.eye(2, dtype=torch.float64), discount=0.5)

    def f(self, x: Tensor) -> Tensor:
        return torch.stack((x[:, 1], 1.5 * torch.sin(x[:, 0]) - x[:, 1]), dim=-1)

    def g(self, x: Tensor) -> Tensor:
        gx = torch.zeros(x.shape[0], 2, 1, dtype=x.dtype, device=x.device)
        gx[:, 1, 0] = 1.0
        return gx

    def noise(self, x: Tensor) -> Tensor:
        return torch.eye(2, dtype=x.dtype, device=x.device).expand(x.shape[0], 2, 2)


class QuadraticTwoInput2D(ControlAffineSDE):
    """x1' = x1 - x1 x2 + u1, x2' = -0.5 x2 + x1^2 + (1 + 0.3 x1) u2; noise 0.2 x1 dW1 on x1 and 0.2 x2 dW2 on x2;
    q = |x|^2, r = 1, D = [-1.5, 1.5]^2: two inputs, an unstable mode with a quadratic coupling, an input gain that
    varies with the state (written in session 10 to probe both methods' defaults, after their changes)."""

    def __init__(self) -> None:
        super().__init__(n=2, m=2, p=2, sigma=0.2, r=1.0, box=((-1.5, 1.5), (-1.5, 1.5)), name="quadratic_two_input",
                         q_matrix=torch.eye(2, dtype=torch.float64))

    def f(self, x: Tensor) -> Tensor:
        x1, x2 = x[:, 0], x[:, 1]
        return torch.stack((x1 - x1 * x2, -0.5 * x2 + x1 * x1), dim=-1)

    def g(self, x: Tensor) -> Tensor:
        gx = torch.zeros(x.shape[0], 2, 2, dtype=x.dtype, device=x.device)
        gx[:, 0, 0] = 1.0
        gx[:, 1, 1] = 1.0 + 0.3 * x[:, 0]
        return gx

    def noise(self, x: Tensor) -> Tensor:
        return torch.diag_embed(x)


class DiscountedDrift1D(ControlAffineSDE):
    """dx = (0.5 x + 0.4 sin(2 x) + u / (1 + 0.2 x^2)) dt + 0.4 dW; q = x^2, r = 0.5, discount 0.3, D = [-2.5, 2.5]:
    additive noise, an unstable drift that is not a polynomial, a gain that fades (written in session 10 to probe
    both methods' defaults, after their changes)."""

    def __init__(self) -> None:
        super().__init__(n=1, m=1, p=1, sigma=0.4, r=0.5, box=((-2.5, 2.5),), name="discounted_drift_1d",
                         q_matrix=torch.eye(1, dtype=torch.float64), discount=0.3)

    def f(self, x: Tensor) -> Tensor:
        return 0.5 * x + 0.4 * torch.sin(2.0 * x)

    def g(self, x: Tensor) -> Tensor:
        return (1.0 / (1.0 + 0.2 * x * x)).unsqueeze(-1)

    def noise(self, x: Tensor) -> Tensor:
        return torch.ones(x.shape[0], 1, 1, dtype=x.dtype, device=x.device)
