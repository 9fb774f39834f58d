"""gEDMD's closed form for Gaussian bumps (no Hessians stored) against autograd second derivatives."""

from __future__ import annotations

import torch

from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.operators.gedmd import GeneratorAccumulator

F64 = torch.float64


def test_closed_form_generator_sums_match_autograd_derivatives() -> None:
    g = torch.Generator().manual_seed(0)
    K, n, B, R = 12, 4, 40, 9
    basis = GaussianRBF(torch.rand(K, n, generator=g, dtype=F64), 0.3 + torch.rand(K, n, generator=g, dtype=F64))
    x = torch.rand(B, n, generator=g, dtype=F64)
    y = x[:, None] + 0.1 * torch.randn(B, R, n, generator=g, dtype=F64)
    acc = GeneratorAccumulator(basis, dt=0.01, max_elements=500)  # several blocks
    acc.update_xy(x, y)
    # the same sums written out with autograd derivatives of each bump
    d = y - x[:, None]
    b = d.mean(1) / 0.01
    dc = d - d.mean(1, keepdim=True)
    a = torch.einsum("bri,brj->bij", dc, dc) / ((R - 1) * 0.01)
    E_b = torch.zeros(K, K, dtype=F64)
    E_a = torch.zeros(K, K, dtype=F64)
    for i in range(B):
        xi = x[i]
        P = basis(xi[None])[0]
        J = torch.autograd.functional.jacobian(lambda z: basis(z[None])[0], xi)
        H = torch.stack([torch.autograd.functional.hessian(lambda z, k=k: basis(z[None])[0, k], xi)
                         for k in range(K)])
        E_b += torch.outer(P, J @ b[i])
        E_a += torch.outer(P, 0.5 * torch.einsum("kij,ij->k", H, a[i]))
    assert torch.allclose(acc.E_drift, E_b / B, rtol=1e-10, atol=1e-12)
    assert torch.allclose(acc.E_diffusion, E_a / B, rtol=1e-10, atol=1e-12)
