"""The local LQR from logged transitions (methods.local_lqr_from_transitions): truth from the stochastic Riccati
equation of the true linear SDE (its A, B and multiplicative noise), and the errors for a log that cannot give it."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from sdeoc_torch.errors import ValidationError
from sdeoc_torch.methods import local_lqr_from_transitions
from sdeoc_torch.options import LocalLQROptions
from sdeoc_torch.systems import LinearSDE
from sdeoc_torch.transitions import TransitionData

F64 = torch.float64


def em_log(system: LinearSDE, N: int, dt: float, seed: int, half_width: float = 1.0) -> TransitionData:
    """Euler-Maruyama transitions of a linear SDE with multiplicative noise sigma C x dW from x ~ U(box) and
    inputs u ~ U(-1, 1) (one successor per state; the true A, B, C are used only here, to make the log)."""
    gen = torch.Generator().manual_seed(seed)
    n, m = system.n, system.m
    x = half_width * (2.0 * torch.rand(N, n, generator=gen, dtype=F64) - 1.0)
    u = 2.0 * torch.rand(N, m, generator=gen, dtype=F64) - 1.0
    w = math.sqrt(dt) * torch.randn(N, 1, generator=gen, dtype=F64)
    y = x + (x @ system.A.T + u @ system.B.T) * dt + system.sigma * (x @ system.noise_matrix.T) * w
    return TransitionData(x, u, y, dt)


@pytest.mark.parametrize("n", [1, 2])
def test_local_lqr_from_a_log_matches_the_stochastic_riccati_gain(n: int) -> None:
    # 1-D: dx = (-0.5 x + u) dt + 0.5 x dW; 2-D: a damped oscillator with input on x2 and noise 0.5 x dW. The fit
    # uses the transitions with |x|_inf <= 0.3 (3e5 of 1e6 from U(-1, 1); 7.2e5 of 2e6 from U(-0.5, 0.5)^2).
    # Seeds 10-14 gave gain errors <= 1.2% (1-D) and <= 2.9% (2-D); tolerance 5%. The deterministic gain is
    # 11% (1-D) and 20% (2-D) off, so the noise operator from the residuals is needed to pass.
    if n == 1:
        system = LinearSDE(A=-0.5, B=1.0, Q=1.0, r=1.0, sigma=0.5, box=[[-1.0, 1.0]])
    else:
        system = LinearSDE(A=[[0.0, 1.0], [-1.0, -0.5]], B=[[0.0], [1.0]], Q=[[1.0, 0.0], [0.0, 1.0]], r=1.0,
                           sigma=0.5, box=[[-1.0, 1.0]] * 2)
    log = em_log(system, 1_000_000 if n == 1 else 2_000_000, 0.01, seed=n, half_width=1.0 if n == 1 else 0.5)
    local = local_lqr_from_transitions(system, log, LocalLQROptions(radius=0.3, method="stochastic"))
    K_true = system.lqr_gain
    K_det = LinearSDE(A=system.A, B=system.B, Q=system.q_matrix, r=1.0, sigma=0.0).lqr_gain
    rel = float((local.K - K_true).norm() / K_true.norm())
    assert rel < 0.05, rel
    assert float((K_det - K_true).norm() / K_true.norm()) > 0.1  # the test tells stochastic from deterministic
    assert local.model is not None and local.model.noise_operator is not None
    assert torch.allclose(local.model.B / local.model.dt, system.B, atol=0.05)
    assert local.model.n_samples == int((log.x.abs() <= 0.3).all(dim=1).sum())
    # a task (cost only) gives the same law, and the continuous design runs without the noise operator
    task = SimpleNamespace(n=n, m=1, r=1.0, q_matrix=system.q_matrix, box=system.box)
    torch.testing.assert_close(local_lqr_from_transitions(task, log, LocalLQROptions(radius=0.3)).K, local.K)
    cont = local_lqr_from_transitions(task, log, LocalLQROptions(radius=0.3, method="continuous"))
    assert cont.model is not None and cont.model.noise_operator is None


def test_too_few_transitions_near_the_origin_and_no_excitation() -> None:
    system = LinearSDE(A=-0.5, B=1.0, Q=1.0, r=1.0, sigma=0.5, box=[[-1.0, 1.0]])
    log = em_log(system, 2000, 0.01, seed=3)
    found = int((log.x.abs() <= 0.005).sum())
    with pytest.raises(ValidationError, match=rf"found {found} logged transitions .* needs at least 20 .*radius"):
        local_lqr_from_transitions(system, log, LocalLQROptions(radius=0.005))
    fed_back = TransitionData(log.x, -2.0 * log.x, log.y, log.dt)  # u = -2 x exactly: no excitation
    with pytest.raises(ValidationError, match="excitation"):
        local_lqr_from_transitions(system, fed_back, LocalLQROptions(radius=0.3))
