"""EDMD against numpy lstsq, OU spectra, P-F duality, control generators, save/load, bad input."""

import math
import warnings

import numpy as np
import pytest
import torch

from sdeoc_torch import ArtifactError, IllConditionedWarning, ValidationError
from sdeoc_torch.bases import GaussianRBF, Monomials
from sdeoc_torch.operators import (
    GramAccumulator,
    TransferGenerators,
    edmd,
    estimate_generators,
    koopman_generator,
    mass_correct,
    pf_from_koopman,
)
from sdeoc_torch.options import DataDesign, EstimationOptions
from sdeoc_torch.systems import OrnsteinUhlenbeck, get_system


def test_edmd_equals_lstsq():
    g = torch.Generator().manual_seed(0)
    basis = GaussianRBF.grid([[-2, 2]], 8)
    x = 4 * torch.rand(300, 1, generator=g, dtype=torch.float64) - 2
    y = x[:, None] * 0.9 + 0.2 * torch.randn(300, 5, 1, generator=g, dtype=torch.float64)
    acc = GramAccumulator(basis)
    acc.update_xy(x, y)
    Kmat = edmd(acc.G, acc.A)
    px = basis(x).numpy()
    pyb = np.mean([basis(y[:, l]).numpy() for l in range(5)], axis=0)
    ref = np.linalg.lstsq(px, pyb, rcond=None)[0]
    np.testing.assert_allclose(Kmat.numpy(), ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())


def test_ornstein_uhlenbeck_spectrum():
    # dx = -theta x dt + s dW, monomials 1, x, x^2, x^3: E[x_dt^k | x] is a degree-k polynomial with leading
    # coefficient (1 - theta dt)^k, so the Koopman eigenvalues are (1 - theta dt)^k ≈ exp(-k theta dt).
    theta, dt = 1.0, 0.05
    system = OrnsteinUhlenbeck(theta=theta, sigma=0.5)
    basis = Monomials(1, degree=(0, 3))
    paper = DataDesign(dt=dt, n_states=4000, n_realizations=200, seed=1, recipe="paper")
    gens = estimate_generators(system, basis, paper, EstimationOptions(recipe="paper"), kind="koopman")
    L0 = gens.L0
    ev = torch.linalg.eigvals(L0).real.sort(descending=True).values
    k = torch.arange(4, dtype=torch.float64)
    exact_em = ((1 - theta * dt) ** k - 1) / dt
    torch.testing.assert_close(ev, exact_em, rtol=0, atol=0.05)  # statistical error of N R = 8e5 pairs
    assert abs(float(ev[1]) + theta) < 0.05 + theta * theta * dt  # ≈ -k theta up to the EM bias
    Kev = torch.linalg.eigvals(torch.eye(4, dtype=torch.float64) + dt * L0).real.sort(descending=True).values
    torch.testing.assert_close(Kev, torch.exp(-k * theta * dt), rtol=0, atol=0.01)
    # Control: g = 1. Exact EM Koopman matrices on monomials from Gaussian moments: y = a x + b + sd xi with
    # E[y^0..3] = 1, m, m^2 + sd^2, m^3 + 3 m sd^2 (m = a x + b); b = dt for u = 1, 0 for u = 0.
    a, sd2 = 1 - theta * dt, 0.25 * dt

    def em_koopman(b):
        P = np.polynomial.polynomial
        m = np.array([b, a])
        cols = [np.array([1.0]), m, P.polyadd(P.polymul(m, m), [sd2]), P.polyadd(P.polymul(P.polymul(m, m), m),
                                                                                  3 * sd2 * m)]
        Km = np.zeros((4, 4))
        for k, c in enumerate(cols):
            Km[: len(c), k] = c
        return torch.tensor(Km)

    Lg_exact = (em_koopman(dt) - em_koopman(0.0)) / dt  # ≈ d/dx: k x^(k-1) plus O(dt) terms
    torch.testing.assert_close(gens.Lg[0], Lg_exact, rtol=0, atol=0.03)
    torch.testing.assert_close(L0, (em_koopman(0.0) - torch.eye(4, dtype=torch.float64)) / dt, rtol=0, atol=0.1)


def test_pf_duality():
    g = torch.Generator().manual_seed(2)
    Kmat = torch.randn(5, 5, generator=g, dtype=torch.float64)
    Q = torch.randn(5, 5, generator=g, dtype=torch.float64)
    Lam = Q @ Q.T + 5 * torch.eye(5, dtype=torch.float64)
    P = pf_from_koopman(Kmat, Lam)
    c, v = torch.randn(5, generator=g, dtype=torch.float64), torch.randn(5, generator=g, dtype=torch.float64)
    # <K c, v>_Lam = <c, P v>_Lam
    torch.testing.assert_close((Kmat @ c) @ Lam @ v, c @ Lam @ (P @ v))
    torch.testing.assert_close(koopman_generator(Kmat, 0.1), (Kmat - torch.eye(5, dtype=torch.float64)) / 0.1)


@pytest.mark.parametrize("mass", [False, True])
def test_control_generator_constant_g(mass):
    # scalar_pf has g = 1: the P-F generator of the control field is rho -> -d rho / dx.
    system = get_system("scalar_pf")
    basis = GaussianRBF.grid([[-12, 12]], 41)
    with pytest.warns(IllConditionedWarning):  # cond(G) ~1e11 on this overlapping basis: said, not hidden
        paper = DataDesign(dt=0.01, n_states=3000, n_realizations=40, seed=0, recipe="paper")
        gens = estimate_generators(system, basis, paper, EstimationOptions(estimator="edmd", mass_correction=mass),
                                   kind="pf")
    xs = torch.linspace(-6, 6, 121, dtype=torch.float64)[:, None]
    v = torch.exp(-((basis.centers[:, 0] - 1.0) ** 2) / (2 * 1.5**2))
    est = basis(xs) @ (gens.Mg[0] @ v)
    exact = -(basis.jacobian(xs)[..., 0] @ v)
    corr = float(torch.corrcoef(torch.stack([est, exact]))[0, 1])
    gain = float(est @ exact / (exact @ exact))
    assert corr > 0.99 and abs(gain - 1) < 0.05, (corr, gain)
    if mass:
        s = basis.integral()
        assert float((s @ gens.M0).abs().max()) < 1e-10 * float(gens.M0.abs().max())
        assert float((s @ gens.Mg[0]).abs().max()) < 1e-10 * float(gens.Mg.abs().max())


def test_mass_correct_definition():
    g = torch.Generator().manual_seed(0)
    M = torch.randn(2, 4, 4, generator=g, dtype=torch.float64)
    s = torch.rand(4, generator=g, dtype=torch.float64) + 0.5
    Mc = mass_correct(M, s)
    torch.testing.assert_close(s @ Mc, torch.zeros(2, 4, dtype=torch.float64), rtol=0, atol=1e-14)
    off = ~torch.eye(4, dtype=torch.bool)
    torch.testing.assert_close(Mc[:, off], M[:, off])  # only the diagonal moves
    with pytest.raises(ValidationError, match="mass must be finite and > 0"):
        mass_correct(M, -s)
    with pytest.raises(ValidationError, match=r"mass must be a \(4,\)"):
        mass_correct(M, s[:3])


def test_save_load_without_pickle(tmp_path):
    basis = GaussianRBF.grid([[-1, 1]], 5)
    M0 = torch.randn(5, 5, dtype=torch.float64)
    Mg = torch.randn(1, 5, 5, dtype=torch.float64)
    tg = TransferGenerators(M0, Mg, kind="pf", dt=0.01, estimator="edmd", basis_spec=basis.spec(),
                            metadata={"n_states": 10})
    tg.save(tmp_path / "g.pt")
    back = TransferGenerators.load(tmp_path / "g.pt")
    torch.testing.assert_close(back.M0, M0)
    torch.testing.assert_close(back.Mg, Mg)
    assert back.kind == "pf" and back.dt == 0.01 and back.metadata == {"n_states": 10}
    torch.testing.assert_close(back.basis()(torch.zeros(2, 1, dtype=torch.float64)),
                               basis(torch.zeros(2, 1, dtype=torch.float64)))
    torch.save({"M0": M0, "Mg": Mg, "meta": "{not json"}, tmp_path / "bad.pt")
    with pytest.raises(ArtifactError, match="JSON"):
        TransferGenerators.load(tmp_path / "bad.pt")

    class Evil:
        def __reduce__(self):
            return (print, ("executed",))

    torch.save({"M0": M0, "Mg": Mg, "meta": Evil()}, tmp_path / "evil.pt")
    with pytest.raises(ArtifactError):
        TransferGenerators.load(tmp_path / "evil.pt")
    with pytest.raises(ValidationError, match="kind"):
        TransferGenerators(M0, Mg, kind="foo", dt=0.01, estimator="edmd")
    with pytest.raises(ValidationError, match="Mg must have shape"):
        TransferGenerators(M0, Mg[:, :3], kind="pf", dt=0.01, estimator="edmd")
    with pytest.raises(ValidationError, match="L0 is defined"):
        _ = tg.L0


def test_edmd_bad_input_and_ill_conditioning():
    g = torch.Generator().manual_seed(0)
    X = torch.randn(50, 4, generator=g, dtype=torch.float64)
    G = X.T @ X / 50
    A = torch.randn(4, 4, generator=g, dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        edmd(G, A)  # well conditioned: silent
    Gs = G.clone()
    Gs[:, 3] = Gs[:, 2]
    Gs[3, :] = Gs[2, :]  # exactly singular
    with pytest.warns(IllConditionedWarning, match=r"cond\(G \+ reg I\) = (inf|[0-9.e+]+) with reg = 0; added ridge"):
        Kmat = edmd(Gs, A)
    assert bool(torch.isfinite(Kmat).all())
    ev = torch.linalg.eigvalsh(G)
    Gi = G + torch.outer(torch.ones(4), torch.ones(4)).double() * 0  # copy
    Gi = Gi - (ev[0] - float(ev[-1]) * 1e-11) * torch.eye(4, dtype=torch.float64)  # cond ~1e11
    with pytest.warns(IllConditionedWarning, match="with reg = 0.001"):
        edmd(Gi, A, reg=1e-3, warn_cond=10.0)
    Gn = G.clone()
    Gn[1, 2] = float("nan")
    with pytest.raises(ValidationError, match="G contains NaN or inf in 1 of 4 rows"):
        edmd(Gn, A)
    with pytest.raises(ValidationError, match="reg"):
        edmd(G, A, reg=-1.0)
    with pytest.raises(ValidationError, match="dt"):
        koopman_generator(A, 0.0)
    with pytest.raises(ValidationError, match="positive definite"):
        pf_from_koopman(A, -G)
    assert math.isfinite(float(edmd(G, A, reg=0.1).sum()))
