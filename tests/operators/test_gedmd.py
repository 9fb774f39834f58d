"""gEDMD generator estimation: closed-form generators (OU spectrum, -d/dx for constant g, linear drift), the
per-state drift/covariance estimates against numpy, streaming invariance (chunking, split realisations, merge,
state_dict), the estimator entry points, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sdeoc_torch.bases import GaussianRBF, Monomials
from sdeoc_torch.data import OneStepChunk, OneStepSampler
from sdeoc_torch.errors import ValidationError
from sdeoc_torch.operators import (
    GeneratorAccumulator,
    estimate_generators,
    excitation_modes,
    gedmd,
    generators_from_grams,
    pf_from_koopman,
    unit_step_moments,
)
from sdeoc_torch.options import DataDesign, EstimationOptions
from sdeoc_torch.systems import LinearSDE, OrnsteinUhlenbeck, get_system

F64 = torch.float64


def _acc(sampler: OneStepSampler, basis, inputs="zero", common_noise=True, **kw) -> GeneratorAccumulator:
    acc = GeneratorAccumulator(basis, sampler.dt, **kw)
    for ch in sampler.chunks(inputs=inputs, common_noise=common_noise):
        acc.update(ch)
    return acc


def test_per_state_estimates_match_numpy_definition():
    """E from the accumulator equals the definition evaluated with numpy (mean increment, np.cov with ddof 1)."""
    g = torch.Generator().manual_seed(0)
    basis = GaussianRBF.grid([[-2, 2], [-1, 1]], 3)
    x = torch.rand(7, 2, generator=g, dtype=F64) * 2 - 1
    y = x[:, None] + 0.05 * torch.randn(7, 9, 2, generator=g, dtype=F64) + 0.01
    dt = 0.02
    acc = GeneratorAccumulator(basis, dt)
    acc.update_xy(x, y)
    P, J, H = basis(x).numpy(), basis.jacobian(x).numpy(), basis.hessian(x).numpy()
    E = np.zeros((basis.K, basis.K))
    for i in range(7):
        d = (y[i] - x[i]).numpy()
        b = d.mean(0) / dt
        a = np.cov(d.T, ddof=1) / dt
        LP = J[i] @ b + 0.5 * np.einsum("kij,ij->k", H[i], a)
        E += np.outer(P[i], LP)
    np.testing.assert_allclose(acc.E.numpy(), E / 7, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(acc.G.numpy(), P.T @ P / 7, rtol=1e-12, atol=1e-15)
    assert acc.n_states == 7 and acc.n_pairs == 63


def test_ou_monomial_generator_eigenvalues_from_data():
    """OU dx = -theta x dt + s dW: on 1, x, .., x^4 the generator is triangular with eigenvalues -k theta."""
    theta = 1.0
    sysm = OrnsteinUhlenbeck(theta=theta, sigma=0.5, box=[[-2, 2]])
    basis = Monomials(1, degree=(1, 4), include_constant=True)
    L = _acc(OneStepSampler(sysm, 0.01, 2000, 2000, states="grid", seed=0), basis).generator()
    ev = torch.linalg.eigvals(L)
    assert float(ev.imag.abs().max()) < 1e-8
    ev = torch.sort(ev.real, descending=True).values
    k = torch.arange(5, dtype=F64)
    # Monte Carlo spread over 8 seeds at this size: sd 0.004 (k = 1) .. 0.03 (k = 4); the tolerance is ~4 sd
    assert abs(float(ev[0])) < 1e-10  # the constant is annihilated exactly (J = H = 0)
    assert torch.all((ev[1:] + k[1:] * theta).abs() < 0.03 * k[1:]), ev


def test_constant_g_control_generator_is_minus_d_dx_on_a_grid():
    """scalar_pf has g = 1: with common noise the step-minus-zero drift is exactly 1 per state, and Mg must be the
    Galerkin matrix of -d/dx (P-F) / d/dx (Koopman). Truth: numpy derivatives of Gaussian sums."""
    sysm = get_system("scalar_pf")
    basis = GaussianRBF.grid([[-10, 10]], 41)
    S = OneStepSampler(sysm, 0.01, 4000, 8, states="grid", seed=1)
    a0, a1 = _acc(S, basis), _acc(S, basis, inputs=("step", 0))
    np.testing.assert_allclose((a1.E_drift - a0.E_drift).numpy(),
                               (a1.E - a0.E).numpy(), atol=1e-9)  # same states, same noise: diffusion cancels
    Lam = basis.gram()
    _, Mg, _ = generators_from_grams(a0.G, torch.stack([a0.E, a1.E]), Lam, 0.01, "pf", "gedmd")
    c = basis.centers[:, 0].numpy()
    s = float(basis.widths[0, 0])
    xs = np.linspace(-7, 7, 141)
    v = np.exp(-0.5 * (c - 1.0) ** 2 / 1.5**2)
    phi = np.exp(-0.5 * (xs[:, None] - c) ** 2 / s**2)  # (P, K)
    dphi = -(xs[:, None] - c) / s**2 * phi
    truth = -(dphi @ v)
    pred = phi @ Mg[0].numpy() @ v
    assert np.corrcoef(pred, truth)[0, 1] > 0.99999
    assert np.linalg.norm(pred - truth) / np.linalg.norm(truth) < 2e-3
    # Koopman kind: Lg c is the least-squares projection of d/dx (Psi'c) onto the span over the grid states
    _, Lg, _ = generators_from_grams(a0.G, torch.stack([a0.E, a1.E]), None, 0.01, "koopman", "gedmd")
    cc = np.sin(c / 2)
    xg = S.initial_states()[:, 0].numpy()
    Pg = np.exp(-0.5 * (xg[:, None] - c) ** 2 / s**2)
    d_pg = -(xg[:, None] - c) / s**2 * Pg
    proj = np.linalg.lstsq(Pg, d_pg @ cc, rcond=None)[0]
    np.testing.assert_allclose(Lg[0].numpy() @ cc, proj, rtol=1e-7, atol=1e-7 * np.abs(proj).max())


def test_linear_drift_is_exact_with_linear_monomials():
    """x' = A x + B u: on (1, x1, x2) the Koopman generator maps x_i to (A x)_i exactly (sigma = 0, R = 1), and
    with multiplicative noise and common noise the control part maps x_i to B_i exactly."""
    A = np.array([[-1.0, 0.5], [-0.3, -2.0]])
    Bm = np.array([[1.0], [0.5]])
    basis = Monomials(2, degree=(1, 1), include_constant=True)
    xt = torch.tensor([[0.3, -0.7], [1.1, 0.4], [-0.2, 0.9]], dtype=F64)
    P = basis(xt).numpy()
    lin = [int(np.argmax(basis.exponents[:, d].numpy() * (basis.exponents.sum(1).numpy() == 1))) for d in range(2)]
    det = LinearSDE(A=A.tolist(), B=Bm.tolist(), sigma=0.0, box=[[-1, 1], [-1, 1]])
    acc = _acc(OneStepSampler(det, 0.1, 50, 1, states="sobol"), basis, diffusion="none")
    L = acc.generator().numpy()
    for i, k in enumerate(lin):
        np.testing.assert_allclose(P @ L[:, k], xt.numpy() @ A[i], atol=1e-10)
    noisy = LinearSDE(A=A.tolist(), B=Bm.tolist(), sigma=0.4, box=[[-1, 1], [-1, 1]])
    S = OneStepSampler(noisy, 0.1, 50, 30, states="sobol")
    a0, a1 = _acc(S, basis), _acc(S, basis, inputs=("step", 0))
    _, Lg, _ = generators_from_grams(a0.G, torch.stack([a0.E, a1.E]), None, 0.1, "koopman", "gedmd")
    for i, k in enumerate(lin):
        np.testing.assert_allclose(P @ Lg[0, :, k].numpy(), np.full(3, Bm[i, 0]), atol=1e-10)


def test_split_realisations_chunking_and_merge_equal_the_whole():
    sysm = get_system("scalar_pf")
    basis = GaussianRBF.grid([[-10, 10]], 15)
    whole = _acc(OneStepSampler(sysm, 0.01, 300, 600, states="grid", seed=2), basis)
    # 600 realisations do not fit a 500-element chunk: each state's realisations come in 2+ pieces
    Ssmall = OneStepSampler(sysm, 0.01, 300, 600, states="grid", seed=2, max_chunk_elements=500)
    assert Ssmall.realizations_per_chunk < 600
    split = GeneratorAccumulator(basis, 0.01)
    chunks = list(Ssmall.chunks())
    split.update(chunks[0])
    assert split.pending_states > 0 and split.n_states == 0
    with pytest.raises(ValidationError, match="wait"):
        split.state_dict()
    with pytest.raises(ValidationError, match="partial"):
        split.merge(whole)
    with pytest.raises(ValidationError, match="no complete states"):
        _ = split.G
    for ch in reversed(chunks[1:]):  # order does not matter
        split.update(ch)
    assert split.pending_states == 0 and split.n_states == 300 and split.n_pairs == 300 * 600
    for name in ("G", "E_drift", "E_diffusion"):
        np.testing.assert_allclose(getattr(split, name).numpy(), getattr(whole, name).numpy(), rtol=1e-9,
                                   atol=1e-12)
    # shards merged = whole; state_dict round trip
    parts = []
    for r in range(3):
        a = GeneratorAccumulator(basis, 0.01)
        S = OneStepSampler(sysm, 0.01, 300, 600, states="grid", seed=2)
        for ch in S.chunks(state_range=OneStepSampler.shard_range(300, r, 3)):
            a.update(ch)
        parts.append(a)
    merged = GeneratorAccumulator(basis, 0.01).merge(parts[0]).merge(parts[1]).merge(parts[2])
    np.testing.assert_allclose(merged.E.numpy(), whole.E.numpy(), rtol=1e-12, atol=1e-14)
    assert merged.n_states == 300
    fresh = GeneratorAccumulator(basis, 0.01)
    fresh.load_state_dict(merged.state_dict())
    assert torch.equal(fresh.E, merged.E) and fresh.n_pairs == merged.n_pairs
    with pytest.raises(ValidationError, match="twice"):
        dup = GeneratorAccumulator(basis, 0.01)
        dup.update(chunks[0])
        dup.update(chunks[0])
        dup.update(chunks[0])


def test_estimate_generators_gedmd_pf_is_dual_of_koopman_and_pools_diffusion():
    sysm = get_system("scalar_pf")
    basis = GaussianRBF.grid([[-10, 10]], 21)
    design = DataDesign(dt=0.01, n_states=400, n_realizations=50, states="grid", common_noise=False, seed=3,
                        recipe="paper")
    est = EstimationOptions(estimator="gedmd", recipe="paper")
    pf = estimate_generators(sysm, basis, design, est, kind="pf")
    kp = estimate_generators(sysm, basis, design, est, kind="koopman")
    Lam = basis.gram()
    np.testing.assert_allclose(pf.M0.numpy(), pf_from_koopman(kp.M0, Lam).numpy(), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(pf.Mg.numpy(), pf_from_koopman(kp.Mg, Lam).numpy(), rtol=1e-9, atol=1e-9)
    assert pf.metadata["states"] == "grid" and pf.estimator == "gedmd"
    # the pooled control generator uses the drift parts only
    S = OneStepSampler(sysm, 0.01, 400, 50, states="grid", seed=3)
    a0, a1 = _acc(S, basis, common_noise=False), _acc(S, basis, ("step", 0), common_noise=False)
    Lg = gedmd(a0.G, a1.E_drift - a0.E_drift)
    np.testing.assert_allclose(kp.Mg[0].numpy(), Lg.numpy(), rtol=1e-8, atol=1e-8)


def _design_drift(sysm, basis, S, excitation, amplitude, common_noise):
    modes = excitation_modes(sysm.m, excitation, amplitude)
    E = torch.stack([_acc(S, basis, spec, common_noise=common_noise).E_drift for spec in modes.values()])
    return unit_step_moments(E, excitation, amplitude)


def test_excitation_designs_recover_the_control_drift():
    """u-affine drift moments: every design gives E(e_j) - E(0) = (1/N) sum Psi (J g)' exactly with common noise
    (g from the model, independent of the data), and with fresh noise the error falls like 1/amplitude."""
    sysm = get_system("scalar_pf")
    basis = GaussianRBF.grid([[-10, 10]], 21)
    S = OneStepSampler(sysm, 0.01, 400, 40, states="grid", seed=5)
    x = S.initial_states()
    truth = (basis(x)[:, :, None] * torch.einsum("bkn,bnm->bkm", basis.jacobian(x), sysm.g(x))[:, None, :, 0]).mean(0)
    for exc, amp in (("step", 1.0), ("step", 7.0), ("symmetric", 3.0)):
        E = _design_drift(sysm, basis, S, exc, amp, common_noise=True)
        tol = 1e-9 * float(truth.abs().max())
        np.testing.assert_allclose((E[1] - E[0]).numpy(), truth.numpy(), rtol=1e-9, atol=tol)
    err = {}
    for a in (1.0, 10.0):
        E = _design_drift(sysm, basis, S, "step", a, common_noise=False)
        err[a] = float((E[1] - E[0] - truth).norm())
    assert err[10.0] < err[1.0] / 5  # 1/a: 10x expected
    assert err[1.0] > 1e-3 * float(truth.norm())  # fresh noise is really there


def test_excitation_errors():
    with pytest.raises(ValidationError, match="excitation"):
        excitation_modes(1, "ramp")
    with pytest.raises(ValidationError, match="amplitude"):
        excitation_modes(1, "step", 0.0)
    with pytest.raises(ValidationError, match="2 m modes"):
        unit_step_moments(torch.zeros(3, 2, 2), "symmetric")
    assert list(excitation_modes(2, "symmetric", 2.0)) == ["plus0", "minus0", "plus1", "minus1"]


def test_gedmd_errors():
    basis = GaussianRBF.grid([[-1, 1]], 4)
    with pytest.raises(ValidationError, match="jacobian"):
        GeneratorAccumulator(lambda x: x, 0.1)
    with pytest.raises(ValidationError, match="dt"):
        GeneratorAccumulator(basis, 0.0)
    with pytest.raises(ValidationError, match="diffusion"):
        GeneratorAccumulator(basis, 0.1, diffusion="exact")
    acc = GeneratorAccumulator(basis, 0.1)
    x = torch.zeros(3, 1, dtype=F64)
    with pytest.raises(ValidationError, match="2 realisations"):
        acc.update_xy(x, torch.zeros(3, 1, 1, dtype=F64))
    with pytest.raises(ValidationError, match="y"):
        acc.update_xy(x, torch.zeros(3, 2, dtype=F64))
    with pytest.raises(ValidationError, match="n = 1"):
        acc.update_xy(torch.zeros(3, 2, dtype=F64), torch.zeros(3, 2, 2, dtype=F64))
    with pytest.raises(ValidationError, match=r"NaN|inf"):
        acc.update_xy(x, torch.full((3, 2, 1), float("nan"), dtype=F64))
    with pytest.raises(ValidationError, match="chunk"):
        acc.update(object())
    bad = OneStepChunk(x=x, y=torch.zeros(3, 2, 1, dtype=F64), u=torch.zeros(3, 2, 1, dtype=F64),
                       realization_slice=(0, 5), n_realizations=10)
    with pytest.raises(ValidationError, match="realization_slice"):
        acc.update(bad)
    with pytest.raises(ValidationError, match="dt"):
        acc.merge(GeneratorAccumulator(basis, 0.2))
    with pytest.raises(ValidationError, match="GeneratorAccumulator"):
        acc.merge(object())
    with pytest.raises(ValidationError, match="state_dict"):
        acc.load_state_dict({"S_xx": None})
    G = torch.eye(4, dtype=F64)
    E = torch.zeros(2, 4, 4, dtype=F64)
    with pytest.raises(ValidationError, match="diffusion_part"):
        generators_from_grams(G, E, G, 0.1, "pf", "edmd", diffusion_part=E)
    with pytest.raises(ValidationError, match="diffusion_part"):
        generators_from_grams(G, E, G, 0.1, "pf", "gedmd", diffusion_part=E[:1, :2, :2])
    with pytest.raises(ValidationError, match="Lam"):
        generators_from_grams(G, E, None, 0.1, "pf", "gedmd")
    with pytest.raises(ValidationError, match="estimator"):
        estimate_generators(get_system("scalar_pf"), basis, DataDesign(dt=0.1, n_states=10, n_realizations=2),
                            EstimationOptions(estimator="gedmd2"))


def test_estimate_generators_symmetric_design_equals_unit_steps_with_common_noise():
    """With common noise the drift moments of u = +-a e_j average to those of u = 0 and differ by 2 a g: the
    symmetric design reproduces the paper's u = 0 / u = e_j estimate to rounding (gEDMD, control-affine)."""
    sysm = get_system("scalar_pf")
    basis = GaussianRBF.grid([[-10, 10]], 15)
    kw = dict(dt=0.01, n_states=300, n_realizations=30, states="grid", common_noise=True, seed=2)
    est = EstimationOptions(estimator="gedmd", mass_correction=True)
    ref = estimate_generators(sysm, basis, DataDesign(**kw), est)
    sym = estimate_generators(sysm, basis, DataDesign(excitation="symmetric", amplitude=5.0, **kw), est)
    for a, b in ((ref.M0, sym.M0), (ref.Mg, sym.Mg)):
        np.testing.assert_allclose(b.numpy(), a.numpy(), rtol=1e-7, atol=1e-7 * float(a.abs().max()))
    assert sym.metadata["excitation"] == "symmetric" and sym.metadata["step_amplitude"] == 5.0
    with pytest.raises(ValidationError, match="excitation='step'"):
        estimate_generators(sysm, basis, DataDesign(dt=0.01, n_states=300, n_realizations=30, excitation="symmetric"),
                            EstimationOptions(estimator="nsdmd"))
