"""Local LQR and blending with m = 2 and 3 inputs: the fitted model and gain against the exact stochastic Riccati
solution of a linear SDE (an outside truth: the system's own closed form), and the blend's limits."""

from __future__ import annotations

import pytest
import torch

from sdeoc_torch.control.blending import BlendedController, LocalDensity
from sdeoc_torch.control.lqr import LinearFeedback, design_local_lqr, fit_local_linear_model, state_cost_matrix
from sdeoc_torch.systems import ControlAffineSDE, LinearSDE

F64 = torch.float64


def _system(m: int) -> LinearSDE:
    A = torch.tensor([[0.2, 1.0, 0.0], [-1.0, 0.1, 0.5], [0.0, -0.5, -0.3]], dtype=F64)
    B = torch.eye(3, dtype=F64)[:, :m] + 0.3
    return LinearSDE(A=A, B=B, sigma=0.3, Q=torch.diag(torch.tensor([1.0, 2.0, 0.5], dtype=F64)))


@pytest.mark.parametrize("m", [2, 3])
def test_fitted_multi_input_lqr_matches_the_exact_gain(m: int) -> None:
    system = _system(m)
    model = fit_local_linear_model(system, 0.01, 0.5, n_states=300, n_realizations=100, seed=3, common_noise=True)
    Ac, Bc = model.continuous()
    assert Bc.shape == (3, m)
    assert torch.allclose(Bc, system.B, atol=0.05)
    assert torch.allclose(Ac, system.A, atol=0.1)
    lqr = design_local_lqr(model, state_cost_matrix(system), system.r, method="stochastic")
    K_exact, _ = system.stochastic_lqr()
    assert lqr.K.shape == (m, 3)
    assert float((lqr.K - K_exact).norm() / K_exact.norm()) < 0.1


def test_blended_controller_with_two_inputs() -> None:
    K = torch.tensor([[1.0, 0.0], [0.0, 2.0]], dtype=F64)
    local = LinearFeedback(K)
    P = torch.eye(2, dtype=F64)

    class Global(torch.nn.Module):  # constant law u = (5, -5) with density 1
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return torch.tensor([[5.0, -5.0]], dtype=x.dtype).expand(x.shape[0], 2)

        def density(self, x: torch.Tensor) -> torch.Tensor:
            return torch.ones(x.shape[0], dtype=x.dtype)

    blend = BlendedController(Global(), local, LocalDensity.from_radius(P, 0.5, scale=1e6))
    x = torch.tensor([[0.01, -0.02], [2.0, 2.0], [0.0, 0.0]], dtype=F64)
    u = blend(x)
    assert u.shape == (3, 2)
    assert torch.allclose(u[0], local(x[:1])[0], atol=1e-6)  # deep inside: the local law
    assert torch.equal(u[1], torch.tensor([5.0, -5.0], dtype=F64))  # outside the support: the global law
    assert torch.equal(u[2], torch.zeros(2, dtype=F64))


class _Quartic(ControlAffineSDE):
    """q = x1^2 + 3 x1 x2 + 5 x2^2 + x1^4 (non-quadratic): its local Q is [[1, 1.5], [1.5, 5]]."""

    def __init__(self) -> None:
        super().__init__(n=2, m=1, p=1, sigma=0.0, r=1.0, box=[[-1.0, 1.0]] * 2)

    def q(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, 0] ** 2 + 3 * x[:, 0] * x[:, 1] + 5 * x[:, 1] ** 2 + x[:, 0] ** 4


def test_state_cost_matrix_of_a_non_quadratic_cost() -> None:
    Q = state_cost_matrix(_Quartic())
    assert torch.allclose(Q, torch.tensor([[1.0, 1.5], [1.5, 5.0]], dtype=F64), atol=1e-12)
    quad = _system(2)
    assert torch.equal(state_cost_matrix(quad), quad.q_matrix)
