"""Reliability: property-based checks (hypothesis, few derandomised examples each) against independent numpy
references: simplex projection, bases, chunk-invariance of the Gram sums, EDMD = least squares."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sdeoc_torch.bases import GaussianRBF, Monomials
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.operators import GramAccumulator, edmd, project_simplex
from sdeoc_torch.systems import DuffingPF, ScalarPF

FEW = settings(max_examples=12, deadline=None, derandomize=True)
seeds = st.integers(min_value=0, max_value=2**31 - 1)


def _np_simplex(v: np.ndarray) -> np.ndarray:
    """Textbook sort-based projection (Held-Wolfe-Crowder / Duchi et al.), one row."""
    u = np.sort(v)[::-1]
    css = np.cumsum(u)
    k = np.arange(1, v.size + 1)
    rho = np.nonzero(u - (css - 1) / k > 0)[0][-1]
    tau = (css[rho] - 1) / (rho + 1)
    return np.maximum(v - tau, 0.0)


# ----------------------------------------------------------------------------------------------- simplex
@FEW
@given(seed=seeds, rows=st.integers(1, 6), k=st.integers(1, 40), scale=st.sampled_from([1e-3, 1.0, 1e3]))
def test_simplex_projection_properties(seed, rows, k, scale):
    g = torch.Generator().manual_seed(seed)
    V = scale * torch.randn(rows, k, generator=g, dtype=torch.float64)
    P = project_simplex(V)
    assert P.shape == V.shape and P.dtype == torch.float64
    assert bool((P >= 0).all())
    torch.testing.assert_close(P.sum(dim=1), torch.ones(rows, dtype=torch.float64), rtol=0, atol=1e-12)
    ref = np.stack([_np_simplex(r) for r in V.numpy()])
    np.testing.assert_allclose(P.numpy(), ref, rtol=0, atol=1e-12 * max(1.0, scale))
    torch.testing.assert_close(project_simplex(P), P, rtol=0, atol=1e-13)  # idempotent
    # translation along the all-ones direction does not move the projection
    torch.testing.assert_close(project_simplex(V + 7.25), P, rtol=0, atol=1e-11 * max(1.0, scale))
    # optimality: P is no farther from V than any random simplex point
    Q = torch.distributions.Dirichlet(torch.ones(k, dtype=torch.float64)).sample((rows,))
    assert bool(((P - V).norm(dim=1) <= (Q - V).norm(dim=1) + 1e-12).all())


# ----------------------------------------------------------------------------------------------- bases
@FEW
@given(seed=seeds, n=st.integers(1, 3), K=st.integers(1, 12), B=st.integers(1, 9))
def test_gaussian_rbf_values_positivity_and_batch_invariance(seed, n, K, B):
    g = torch.Generator().manual_seed(seed)
    c = 3 * torch.randn(K, n, generator=g, dtype=torch.float64)
    s = 0.2 + torch.rand(K, n, generator=g, dtype=torch.float64)
    x = 3 * torch.randn(B, n, generator=g, dtype=torch.float64)
    basis = GaussianRBF(c, s)
    psi = basis(x)
    assert psi.shape == (B, K)
    assert bool((psi >= 0).all() and (psi <= 1).all())
    xn, cn, sn = x.numpy(), c.numpy(), s.numpy()
    ref = np.exp(-(((xn[:, None, :] - cn[None]) ** 2) / (2 * sn[None] ** 2)).sum(-1))
    # exp(-d2/2) carries the rounding of d2 (computed by expansion about the centres' midpoint m: the scale is
    # |x - m|^2 + |c - m|^2, the basis' documented error model) times d2's size; values under
    # sqrt(tiny) = 1.5e-154 are flushed to 0 (the basis' documented contract)
    mid = 0.5 * (cn.max(0) + cn.min(0))
    scale = ((((xn - mid)[:, None, :] ** 2 + (cn - mid)[None] ** 2) / sn[None] ** 2).sum(-1))
    tol = 1e-15 * (1 + scale) * ref + 1.5e-154
    assert (np.abs(psi.detach().numpy() - ref) <= tol).all()
    rows = torch.cat([basis(x[i : i + 1]) for i in range(B)])
    assert (np.abs((rows - psi).detach().numpy()) <= 2 * tol).all()
    # at a centre its own feature is exactly 1
    torch.testing.assert_close(basis(c)[torch.arange(K), torch.arange(K)], torch.ones(K, dtype=torch.float64))


@FEW
@given(seed=seeds, n=st.integers(1, 3), hi=st.integers(1, 4), B=st.integers(1, 9))
def test_monomials_values_and_batch_invariance(seed, n, hi, B):
    g = torch.Generator().manual_seed(seed)
    x = 2 * torch.randn(B, n, generator=g, dtype=torch.float64)
    basis = Monomials(n, degree=(1, hi), include_constant=True)
    psi = basis(x)
    E = basis.exponents.numpy()
    assert psi.shape == (B, E.shape[0]) and E.shape[1] == n
    assert (E.sum(1) <= hi).all() and len({tuple(e) for e in E}) == E.shape[0]  # distinct, within degree
    ref = np.prod(x.numpy()[:, None, :] ** E[None], axis=-1)
    np.testing.assert_allclose(psi.numpy(), ref, rtol=1e-13, atol=1e-13)
    rows = torch.cat([basis(x[i : i + 1]) for i in range(B)])
    torch.testing.assert_close(rows, psi, rtol=1e-14, atol=0)
    # even monomials are non-negative everywhere
    even = (E % 2 == 0).all(1)
    assert bool((psi[:, torch.as_tensor(even)] >= 0).all())


# ----------------------------------------------------------------------------------------------- Gram sums
def _np_gram(basis, x: torch.Tensor, y: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    px = basis(x).detach().numpy()
    N, R, n = y.shape
    py = basis(y.reshape(N * R, n)).detach().numpy().reshape(N, R, -1)
    return px.T @ px / N, px.T @ py.mean(axis=1) / N


@FEW
@given(seed=seeds, N=st.integers(1, 30), R=st.integers(1, 6), caps=st.lists(st.integers(1, 400), min_size=2,
                                                                             max_size=3),
       kind=st.sampled_from(["rbf", "monomial"]))
def test_gram_sums_do_not_depend_on_block_caps_or_splits(seed, N, R, caps, kind):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(N, 2, generator=g, dtype=torch.float64)
    y = x[:, None, :] + 0.3 * torch.randn(N, R, 2, generator=g, dtype=torch.float64)
    basis = GaussianRBF.grid([[-2, 2], [-2, 2]], 4) if kind == "rbf" else Monomials(2, degree=(0, 3),
                                                                                    include_constant=True)
    G_ref, A_ref = _np_gram(basis, x, y)
    for cap in caps:
        acc = GramAccumulator(basis, max_elements=cap)
        cut = int(torch.randint(0, N + 1, (1,), generator=g))  # two updates split at a random state
        for lo, hi in ((0, cut), (cut, N)):
            if hi > lo:
                acc.update_xy(x[lo:hi], y[lo:hi])
        assert acc.n_states == N and acc.n_pairs == N * R
        np.testing.assert_allclose(acc.G.numpy(), G_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(acc.A.numpy(), A_ref, rtol=0, atol=1e-12)


@settings(max_examples=4, deadline=None, derandomize=True)
@given(seed=st.integers(0, 1000), chunk_elems=st.lists(st.integers(8, 3000), min_size=2, max_size=2))
def test_sampler_chunk_size_does_not_change_the_gram_sums(seed, chunk_elems):
    for system, basis in ((ScalarPF(), GaussianRBF.grid([[-10, 10]], 9)),
                          (DuffingPF(), GaussianRBF.grid(DuffingPF().box, 4))):
        out = []
        for mce in chunk_elems:
            sampler = OneStepSampler(system, 0.01, 60, 7, seed=seed, max_chunk_elements=mce)
            acc = GramAccumulator(basis)
            for c in sampler.chunks(inputs=("step", 0)):
                acc.update(c)
            out.append((acc.G, acc.A, acc.n_states, acc.n_pairs))
        (G1, A1, n1, p1), (G2, A2, n2, p2) = out
        assert (n1, p1) == (n2, p2) == (60, 420)
        torch.testing.assert_close(G1, G2, rtol=0, atol=1e-12)
        torch.testing.assert_close(A1, A2, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------------------------- EDMD
@FEW
@given(seed=seeds, K=st.integers(1, 8), extra=st.integers(0, 40))
def test_edmd_equals_least_squares(seed, K, extra):
    N = 2 * K + 5 + extra
    rng = np.random.default_rng(seed)
    px = rng.standard_normal((N, K))
    py = px @ rng.standard_normal((K, K)) + 0.1 * rng.standard_normal((N, K))
    G = torch.from_numpy(px.T @ px / N)
    A = torch.from_numpy(px.T @ py / N)
    Kmat = edmd(G, A)
    ref = np.linalg.lstsq(px, py, rcond=None)[0]
    cond = np.linalg.cond(px)
    np.testing.assert_allclose(Kmat.numpy(), ref, rtol=0, atol=1e-13 * cond**2 * max(1.0, np.abs(ref).max()))


def test_edmd_ridge_equals_ridge_regression():
    rng = np.random.default_rng(4)
    px, py = rng.standard_normal((50, 6)), rng.standard_normal((50, 6))
    lam = 0.3
    G, A = torch.from_numpy(px.T @ px / 50), torch.from_numpy(px.T @ py / 50)
    ref = np.linalg.solve(px.T @ px / 50 + lam * np.eye(6), px.T @ py / 50)
    np.testing.assert_allclose(edmd(G, A, reg=lam).numpy(), ref, rtol=1e-12, atol=1e-13)

