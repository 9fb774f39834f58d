"""Local LQR from data and blending: checked against closed forms, scipy and data from the true SDE."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import torch
from torch import nn

from sdeoc_torch.control.blending import BlendedController, LocalDensity
from sdeoc_torch.control.lqr import (
    LinearFeedback,
    LocalLinearModel,
    design_local_lqr,
    dlqr,
    fit_linear_dmd,
    fit_local_linear_model,
    lqr,
    noise_operator_from_matrices,
)
from sdeoc_torch.errors import SolverError, ValidationError
from sdeoc_torch.systems import LinearSDE, get_system, solve_stochastic_care


# ------------------------------------------------------------------------------------------------ Riccati
def test_dlqr_scalar_closed_form_and_scipy() -> None:
    a, b, q, r = 1.02, 0.5, 2.0, 0.3
    K, P = dlqr(torch.tensor([[a]], dtype=torch.float64), torch.tensor([[b]], dtype=torch.float64), q, r)
    # scalar DARE: b^2 P^2 + (r - a^2 r - q b^2) P - q r = 0
    c1 = r - a * a * r - q * b * b
    P_exact = (-c1 + math.sqrt(c1 * c1 + 4 * b * b * q * r)) / (2 * b * b)
    assert float(P) == pytest.approx(P_exact, rel=1e-10)
    assert float(K) == pytest.approx(b * P_exact * a / (r + b * b * P_exact), rel=1e-10)
    rng = np.random.default_rng(0)
    A = rng.standard_normal((3, 3))
    B = rng.standard_normal((3, 2))
    Q = np.diag([1.0, 2.0, 0.5])
    R = np.array([[1.0, 0.2], [0.2, 0.7]])
    K2, P2 = dlqr(torch.from_numpy(A), torch.from_numpy(B), torch.from_numpy(Q), torch.from_numpy(R))
    P_ref = scipy.linalg.solve_discrete_are(A, B, Q, R)
    np.testing.assert_allclose(P2.numpy(), P_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(K2.numpy(), np.linalg.solve(R + B.T @ P_ref @ B, B.T @ P_ref @ A), rtol=1e-8)


def test_lqr_stochastic_scalar_closed_form() -> None:
    # dx = (a x + b u) dt + s x dW: P^2 b^2 / r - (2a + s^2) P - q = 0
    a, b, s, q, r = 0.3, 1.5, 0.5, 1.0, 0.7
    Pi = noise_operator_from_matrices(torch.tensor([[[s]]]))
    f64 = torch.float64
    K, P = lqr(torch.tensor([[a]], dtype=f64), torch.tensor([[b]], dtype=f64), q, r, noise_operator=Pi)
    c = 2 * a + s * s
    P_exact = r * (c + math.sqrt(c * c + 4 * q * b * b / r)) / (2 * b * b)
    assert float(P) == pytest.approx(P_exact, rel=1e-10)
    assert float(K) == pytest.approx(b * P_exact / r, rel=1e-10)
    # scalar_pf linearisation: P = (s^2 + sqrt(s^4 + 4)) / 2 = 1.1328
    _, P0 = lqr(torch.zeros(1, 1), torch.ones(1, 1), 1.0, 1.0, noise_operator_from_matrices(torch.tensor([[[0.5]]])))
    assert float(P0) == pytest.approx((0.25 + math.sqrt(0.0625 + 4)) / 2, rel=1e-10)


def test_lqr_matches_scipy_and_stochastic_care() -> None:
    rng = np.random.default_rng(1)
    A = rng.standard_normal((3, 3))
    B = rng.standard_normal((3, 1))
    Q = np.eye(3)
    _, P = lqr(torch.from_numpy(A), torch.from_numpy(B), torch.from_numpy(Q), 2.0)
    np.testing.assert_allclose(P.numpy(), scipy.linalg.solve_continuous_are(A, B, Q, 2.0 * np.eye(1)), rtol=1e-9)
    C = 0.1 * rng.standard_normal((2, 3, 3))
    _, P1 = lqr(torch.from_numpy(A), torch.from_numpy(B), torch.from_numpy(Q), 2.0,
                 noise_operator=noise_operator_from_matrices(torch.from_numpy(C)))
    _, P_ref = solve_stochastic_care(A, B, Q, 2.0, C)
    np.testing.assert_allclose(P1.numpy(), P_ref.numpy(), rtol=1e-8, atol=1e-10)
    # the generalised Riccati residual, written out independently
    res = A.T @ P1.numpy() + P1.numpy() @ A + sum(c.T @ P1.numpy() @ c for c in C) + Q \
        - P1.numpy() @ B @ B.T @ P1.numpy() / 2.0
    assert np.abs(res).max() < 1e-8


def test_lqr_errors() -> None:
    with pytest.raises(ValidationError, match="R"):
        lqr(torch.zeros(1, 1), torch.ones(1, 1), 1.0, 0.0)
    with pytest.raises(ValidationError, match="Q"):
        lqr(torch.zeros(2, 2), torch.ones(2, 1), -torch.eye(2), 1.0)
    with pytest.raises(ValidationError, match="A"):
        lqr(torch.zeros(2, 3), torch.ones(2, 1), torch.eye(2), 1.0)
    with pytest.raises(ValidationError, match="B"):
        dlqr(torch.eye(2), torch.ones(3, 1), torch.eye(2), 1.0)
    with pytest.raises(ValidationError, match="noise_operator"):
        lqr(torch.zeros(2, 2), torch.ones(2, 1), torch.eye(2), 1.0, noise_operator=torch.eye(3))
    with pytest.raises(ValidationError, match="NaN"):
        lqr(torch.tensor([[float("nan")]]), torch.ones(1, 1), 1.0, 1.0)
    # unstabilisable: unstable mode not reachable
    with pytest.raises(SolverError):
        lqr(torch.tensor([[1.0, 0.0], [0.0, -1.0]]), torch.tensor([[0.0], [1.0]]), torch.eye(2), 1.0)
    with pytest.raises(SolverError):
        dlqr(torch.tensor([[2.0, 0.0], [0.0, 0.5]]), torch.tensor([[0.0], [1.0]]), torch.eye(2), 1.0)
    # noise too strong to be mean-square stabilisable: dx = u dt + 3 x dW1 ... with B small is still stabilisable;
    # take B = 0 on the noisy axis: x1' = 0.1 x1 (no input), x1 noise
    with pytest.raises(SolverError):
        lqr(torch.tensor([[0.1, 0.0], [0.0, 0.0]]), torch.tensor([[0.0], [1.0]]), torch.eye(2), 1.0,
            noise_operator=noise_operator_from_matrices(torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])))


# ------------------------------------------------------------------------------------------------ DMD fit
def test_fit_linear_dmd_recovers_linear_sde() -> None:
    A = torch.tensor([[0.0, 1.0], [-2.0, -0.5]], dtype=torch.float64)
    B = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
    C = torch.tensor([[0.0, 0.0], [0.6, 0.0]], dtype=torch.float64)  # noise 0.6 x1 dW on x2
    sysl = LinearSDE(A, B, r=1.0, sigma=1.0, noise="multiplicative", noise_matrix=C, box=[[-1, 1], [-1, 1]])
    dt = 0.01
    model = fit_local_linear_model(sysl, dt, radius=1.0, n_states=300, n_realizations=100, seed=3)
    eye = torch.eye(2, dtype=torch.float64)
    # EM one-step map is exactly linear: y = (I + dt A) x + dt B u + noise; errors are Monte Carlo only
    assert torch.allclose(model.A, eye + dt * A, atol=2e-3)
    assert torch.allclose(model.B, dt * B, atol=2e-3)
    Pi_true = noise_operator_from_matrices(C.unsqueeze(0))
    assert model.noise_operator is not None
    assert float((model.noise_operator - Pi_true).abs().max()) < 0.05 * float(Pi_true.abs().max())
    assert 0.0 <= model.residual < 0.5  # the mean of R = 100 successors still carries noise
    _, Bc = model.continuous()
    assert torch.allclose(Bc, B, atol=0.2)


def test_local_lqr_scalar_pf_stochastic_gain_from_data() -> None:
    sysp = get_system("scalar_pf")
    model = fit_local_linear_model(sysp, 0.01, radius=1.0, n_states=400, n_realizations=200, seed=0)
    st = design_local_lqr(model, 1.0, sysp.r, method="stochastic")
    K_true, P_true = sysp.stochastic_lqr()  # 1.1328 from the model
    assert float(st.K) == pytest.approx(float(K_true), rel=0.05)
    assert float(st.P) == pytest.approx(float(P_true), rel=0.05)
    det = design_local_lqr(model, 1.0, sysp.r, method="continuous")
    assert float(det.K) == pytest.approx(1.0, rel=0.05)  # deterministic LQR of x' = u: K = 1
    dis = design_local_lqr(model, 1.0, sysp.r, method="discrete")
    assert float(dis.K) == pytest.approx(1.0, rel=0.06)
    u = st.controller(torch.tensor([[2.0]], dtype=torch.float64))
    assert float(u) == pytest.approx(-2.0 * float(st.K))


def test_fit_errors() -> None:
    x = torch.randn(10, 2, dtype=torch.float64)
    y = torch.randn(10, 3, 2, dtype=torch.float64)
    u = torch.zeros(10, 1, dtype=torch.float64)
    with pytest.raises(ValidationError, match="dt"):
        fit_linear_dmd(x, y, u, dt=0.0)
    with pytest.raises(ValidationError, match="y"):
        fit_linear_dmd(x, y[:5], u, dt=0.1)
    with pytest.raises(ValidationError, match="u"):
        fit_linear_dmd(x, y, u[:4], dt=0.1)
    with pytest.raises(ValidationError, match="realisations"):
        fit_linear_dmd(x, y[:, :1], u, dt=0.1)
    with pytest.raises(ValidationError, match="constant"):
        fit_linear_dmd(x, y, torch.randn(10, 3, 1, dtype=torch.float64), dt=0.1)
    ybad = y.clone()
    ybad[0, 0, 0] = float("inf")
    with pytest.raises(ValidationError, match="y"):
        fit_linear_dmd(x, ybad, u, dt=0.1)
    with pytest.raises(ValidationError, match="radius"):
        fit_local_linear_model(get_system("scalar_pf"), 0.01, radius=-1.0)
    with pytest.raises(ValidationError, match="model"):
        design_local_lqr("not a model", 1.0, 1.0)  # type: ignore[arg-type]
    m = LocalLinearModel(A=torch.eye(1, dtype=torch.float64), B=torch.ones(1, 1, dtype=torch.float64), dt=0.1)
    with pytest.raises(ValidationError, match="noise_operator"):
        design_local_lqr(m, 1.0, 1.0, method="stochastic")
    with pytest.raises(ValidationError, match="method"):
        design_local_lqr(m, 1.0, 1.0, method="foo")
    with pytest.raises(ValidationError, match="K"):
        LinearFeedback(torch.tensor([[float("nan")]]))


# ------------------------------------------------------------------------------------------------ blending
class _ConstLaw(nn.Module):
    def __init__(self, value: float, density: float | None = None) -> None:
        super().__init__()
        self.value = value
        self.dens = density

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.full((x.shape[0], 1), self.value, dtype=x.dtype) + 0.0 * x[:, :1]

    def density(self, x: torch.Tensor) -> torch.Tensor:
        return torch.full((x.shape[0],), float(self.dens), dtype=x.dtype) + 0.0 * x[:, 0]


def test_local_density_formula() -> None:
    P = torch.tensor([[2.0, 0.3], [0.3, 1.0]], dtype=torch.float64)
    ld = LocalDensity(P, gamma=5.0)
    x = torch.tensor([[0.1, 0.2], [0.5, -0.4], [2.0, 1.0], [0.0, 0.0]], dtype=torch.float64)
    q = np.einsum("bi,ij,bj->b", x.numpy(), P.numpy(), x.numpy())
    with np.errstate(divide="ignore"):
        expected = np.maximum(q ** -3.0 - 5.0, 0.0)
    got = ld(x).numpy()
    np.testing.assert_allclose(got[:3], expected[:3], rtol=1e-12)
    assert math.isinf(got[3])
    lr = LocalDensity.from_radius(P, 0.5)
    assert lr.support_level == pytest.approx(0.25)
    inside = torch.tensor([[0.2, 0.0]], dtype=torch.float64)  # x'Px = 0.08 < 0.25
    outside = torch.tensor([[0.5, 0.0]], dtype=torch.float64)  # 0.5 > 0.25
    assert float(lr(inside)) > 0 and float(lr(outside)) == 0.0


def test_blending_reduces_to_each_law_and_mixes() -> None:
    P = torch.eye(1, dtype=torch.float64)
    glob = _ConstLaw(-5.0, density=2.0)
    loc = LinearFeedback(torch.tensor([[1.5]]))
    bl = BlendedController(glob, loc, LocalDensity.from_radius(P, 1.0))
    x = torch.tensor([[0.0], [0.3], [0.9], [1.0], [1.5], [-4.0]], dtype=torch.float64)
    u = bl(x)
    # outside the support (|x| >= 1): the global law exactly
    assert torch.equal(u[3:], torch.full((3, 1), -5.0, dtype=torch.float64))
    # at the origin: the local law exactly (rho_L = inf)
    assert float(u[0]) == 0.0
    # inside: the convex combination of eq. (Blendingctrl)
    for i in (1, 2):
        xi = float(x[i])
        rl = xi ** -6 - 1.0
        w = rl / (rl + 2.0)
        assert float(u[i]) == pytest.approx(w * (-1.5 * xi) + (1 - w) * (-5.0), rel=1e-12)
    # near the origin the local law dominates
    xs = torch.tensor([[1e-3]], dtype=torch.float64)
    assert float(bl(xs)) == pytest.approx(-1.5e-3, rel=1e-6)
    # a global law that is NaN where its density is 0 does not leak into the local region
    class _NaNLaw(_ConstLaw):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return torch.full((x.shape[0], 1), float("nan"), dtype=x.dtype)

    bl2 = BlendedController(_NaNLaw(0.0, density=0.0), loc, LocalDensity.from_radius(P, 1.0))
    assert float(bl2(torch.tensor([[0.5]], dtype=torch.float64))) == pytest.approx(-0.75)
    # differentiable inside the blend region
    xg = torch.tensor([[0.6]], dtype=torch.float64, requires_grad=True)
    bl(xg).sum().backward()
    assert xg.grad is not None and bool(torch.isfinite(xg.grad).all())


def test_blending_errors() -> None:
    P = torch.eye(2, dtype=torch.float64)
    with pytest.raises(ValidationError, match="positive definite"):
        LocalDensity(-P, gamma=1.0)
    with pytest.raises(ValidationError, match="gamma"):
        LocalDensity(P, gamma=-1.0)
    with pytest.raises(ValidationError, match="P"):
        LocalDensity(torch.ones(2, 3), gamma=1.0)
    with pytest.raises(ValidationError, match="radius"):
        LocalDensity.from_radius(P, 0.0)
    ld = LocalDensity(P, gamma=1.0)
    with pytest.raises(ValidationError, match="x"):
        ld(torch.zeros(3, 3, dtype=torch.float64))
    loc = LinearFeedback(torch.ones(1, 2))
    with pytest.raises(ValidationError, match="global_controller"):
        BlendedController(lambda x: x, loc, ld)  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="global_density"):
        BlendedController(LinearFeedback(torch.ones(1, 2)), loc, ld)


def test_blending_density_controller_one_basis_pass_matches_formula() -> None:
    """With a DensityController the blend uses one basis evaluation; the law is still eq. (Blendingctrl), computed
    here directly with numpy from the Gaussian bumps."""
    from sdeoc_torch.bases import GaussianRBF
    from sdeoc_torch.control.density_ocp import DensityController

    basis = GaussianRBF.grid([[-2.0, 2.0]], 5)
    v = torch.tensor([1.0, 0.5, 0.2, 0.7, 1.3], dtype=torch.float64)
    W = torch.tensor([[2.0], [0.4], [0.0], [-0.6], [-2.5]], dtype=torch.float64)
    dc = DensityController(basis, v, W)
    P = torch.tensor([[2.0]], dtype=torch.float64)
    loc = LinearFeedback(torch.tensor([[1.2]], dtype=torch.float64))
    bl = BlendedController(dc, loc, LocalDensity.from_radius(P, 1.0, scale=3.0))
    x = torch.tensor([[0.0], [0.1], [0.4], [0.69], [0.8], [-1.7]], dtype=torch.float64)
    xs = x.numpy()[:, 0]
    c = np.linspace(-2.0, 2.0, 5)
    psi = np.exp(-((xs[:, None] - c[None, :]) ** 2) / 2.0)  # widths = spacing = 1
    rho, rb = psi @ v.numpy(), psi @ W.numpy()[:, 0]
    q = 2.0 * xs ** 2
    with np.errstate(divide="ignore", invalid="ignore"):  # rl = inf at x = 0: there w = 1
        rl = np.where(q < 1.0, 3.0 * (q ** -3.0 - 1.0), 0.0)
        w = np.where(np.isinf(rl), 1.0, rl / (rl + rho))
    want = np.where(np.isinf(rl), -1.2 * xs, w * (-1.2 * xs) + (1 - w) * rb / rho)
    np.testing.assert_allclose(bl(x).detach().numpy()[:, 0], want, rtol=1e-12, atol=1e-15)
    u, r = dc.control_and_density(x)
    np.testing.assert_allclose(r.numpy(), rho, rtol=1e-13)
    np.testing.assert_allclose(u.numpy()[:, 0], rb / rho, rtol=1e-13)
