"""Tests of sdeoc_torch.bases against outside truth: autograd derivatives, numpy formulas, scipy quadrature."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy import integrate
from torch.autograd.functional import jacobian as ad_jacobian
from torch.func import functional_call

from sdeoc_torch.bases import (
    Basis,
    GaussianRBF,
    Monomials,
    basis_from_spec,
    inverse_softplus,
    width_from_authors_sigma,
)
from sdeoc_torch.errors import ValidationError

F64 = torch.float64


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _rbf_numpy(x: np.ndarray, c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """The stated definition, written independently: exp(-sum_d (x_d - c_kd)^2 / (2 s_kd^2)), (B, K)."""
    return np.exp(-0.5 * (((x[:, None, :] - c[None]) / s[None]) ** 2).sum(-1))


# ---------------------------------------------------------------------------------------------- shared contract
def _make(name: str) -> Basis:
    g = _gen(1)
    if name == "rbf1d_fixed_scalar":
        return GaussianRBF.grid([[-2.0, 2.0]], 7)
    if name == "rbf2d_trainable_perdim":
        return GaussianRBF.grid(
            [[-1.0, 1.0], [-2.0, 2.0]], [3, 4], width=[0.6, 0.9], trainable_centers=True, trainable_widths=True
        )
    if name == "rbf2d_fixed_percentre":
        K = 5
        return GaussianRBF.random([[-1.0, 1.0], [-1.0, 1.0]], K, 0.4 + torch.rand(K, generator=g, dtype=F64), seed=3)
    if name == "rbf3d_trainable_Kn":
        K = 6
        w = 0.5 + torch.rand(K, 3, generator=g, dtype=F64)
        return GaussianRBF.random([[-1.0, 1.0]] * 3, K, w, generator=_gen(4), trainable_widths=True)
    if name == "mono1d_0_3":
        return Monomials(1, (0, 3))
    if name == "mono2d_1_4":
        return Monomials(2, (1, 4))
    if name == "mono3d_const_1_3":
        return Monomials(3, (1, 3), include_constant=True)
    raise KeyError(name)


BASES = [
    "rbf1d_fixed_scalar",
    "rbf2d_trainable_perdim",
    "rbf2d_fixed_percentre",
    "rbf3d_trainable_Kn",
    "mono1d_0_3",
    "mono2d_1_4",
    "mono3d_const_1_3",
]


@pytest.fixture(params=BASES)
def basis(request: pytest.FixtureRequest) -> Basis:
    return _make(request.param)


def _points(n: int, B: int = 4, seed: int = 0, dtype: torch.dtype = F64) -> torch.Tensor:
    return (2.0 * torch.rand(B, n, generator=_gen(seed), dtype=F64) - 1.0).to(dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_shapes_and_dtype_follow_input(basis: Basis, dtype: torch.dtype) -> None:
    x = _points(basis.n, B=5, dtype=dtype)
    f, j, h = basis(x), basis.jacobian(x), basis.hessian(x)
    assert f.shape == (5, basis.K) and j.shape == (5, basis.K, basis.n) and h.shape == (5, basis.K, basis.n, basis.n)
    assert f.dtype == j.dtype == h.dtype == dtype
    assert len(basis.names) == basis.K
    # float32 evaluation agrees with float64 to single precision
    if dtype == torch.float32:
        ref = basis(x.double())
        assert torch.allclose(f.double(), ref, rtol=1e-5, atol=1e-5)


def test_jacobian_and_hessian_match_autograd(basis: Basis) -> None:
    x = _points(basis.n, B=3, seed=5)
    J, H = basis.jacobian(x), basis.hessian(x)
    for b in range(x.shape[0]):

        def f(z: torch.Tensor) -> torch.Tensor:
            return basis(z[None])[0]

        j_ad = ad_jacobian(f, x[b], vectorize=True)  # (K, n)
        h_ad = ad_jacobian(lambda z: ad_jacobian(f, z, create_graph=True, vectorize=True), x[b], vectorize=True)
        torch.testing.assert_close(J[b], j_ad, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(H[b], h_ad, rtol=1e-12, atol=1e-12)
    # hessians are symmetric in (i, j)
    torch.testing.assert_close(H, H.transpose(-1, -2), rtol=0, atol=1e-14)


def test_batch_consistency(basis: Basis) -> None:
    x = _points(basis.n, B=7, seed=6)
    f, j, h = basis(x), basis.jacobian(x), basis.hessian(x)
    for i in (0, 3, 6):
        torch.testing.assert_close(basis(x[i : i + 1])[0], f[i], rtol=1e-14, atol=1e-15)
        torch.testing.assert_close(basis.jacobian(x[i : i + 1])[0], j[i], rtol=1e-14, atol=1e-15)
        torch.testing.assert_close(basis.hessian(x[i : i + 1])[0], h[i], rtol=1e-14, atol=1e-15)
    torch.testing.assert_close(torch.cat([basis(x[:2]), basis(x[2:])]), f, rtol=1e-14, atol=1e-15)


def test_spec_round_trip_through_json(basis: Basis) -> None:
    spec = json.loads(json.dumps(basis.spec()))
    assert spec["class"] == type(basis).__name__
    other = basis_from_spec(spec)
    assert type(other) is type(basis) and other.K == basis.K and other.n == basis.n
    assert type(basis).from_spec(spec).K == basis.K
    x = _points(basis.n, B=6, seed=7)
    torch.testing.assert_close(other(x), basis(x), rtol=1e-14, atol=1e-15)
    assert sorted(n for n, _ in other.named_parameters()) == sorted(n for n, _ in basis.named_parameters())


# ---------------------------------------------------------------------------------------------- Gaussian RBF values
def test_rbf_matches_stated_definition_and_authors_convention() -> None:
    c = torch.tensor([[0.5, -1.0], [2.0, 0.0]], dtype=F64)
    s = torch.tensor([[0.3, 0.7], [1.1, 0.2]], dtype=F64)
    b = GaussianRBF(c, s)
    torch.testing.assert_close(b.widths, s, rtol=1e-15, atol=0)
    x = _points(2, B=50, seed=8) * 3
    np.testing.assert_allclose(b(x).numpy(), _rbf_numpy(x.numpy(), c.numpy(), s.numpy()), rtol=1e-13, atol=1e-300)
    # one standard deviation along a dimension gives exp(-1/2)
    assert float(b(torch.tensor([[0.5 + 0.3, -1.0]], dtype=F64))[0, 0]) == pytest.approx(math.exp(-0.5), rel=1e-14)
    # authors' exp(-|x-c|^2/sigma^2) with sigma = 0.3443 equals ours with s = sigma/sqrt(2)
    sig = 0.3443
    iso = GaussianRBF([[0.0]], width_from_authors_sigma(sig))
    xs = torch.linspace(-1, 1, 11, dtype=F64)[:, None]
    np.testing.assert_allclose(iso(xs)[:, 0].numpy(), np.exp(-(xs[:, 0].numpy() ** 2) / sig**2), rtol=1e-14)


def test_expansion_is_as_accurate_as_direct_formula_float64() -> None:
    # The memory-efficient |x|^2 - 2x.c + |c|^2 path vs the exact-difference formula (numpy), on the hardest
    # realistic case: a wide box (+-14), narrow widths, and a far-off-origin box (centred at 1000).
    for offset, width in [(0.0, 0.1), (0.0, 0.34), (1000.0, 0.2)]:
        b = GaussianRBF.grid([[offset - 14.0, offset + 14.0]], 81, width=width)
        x = offset - 14.0 + 28.0 * torch.rand(4000, 1, generator=_gen(9), dtype=F64)
        got = b(x).numpy()
        ref = _rbf_numpy(x.numpy(), b.centers.numpy(), b.widths.numpy())
        big = ref > 1e-100
        rel = np.abs(got[big] - ref[big]) / ref[big]
        err = np.abs(got - ref).max()
        # cancellation error of the expansion ~ eps (R/s)^2 with R = 14 the half-extent: measured 3.6e-12 at s = 0.1
        assert err < 4 * np.finfo(np.float64).eps * (14.0 / width) ** 2 and err < 1e-11, (offset, width, err)
        assert rel.max() < 1e-11, (offset, width, rel.max())
        # float32 inputs: d2 accumulates in float64, so the result is good to float32 rounding
        x32 = x.float()  # compare with the truth at the float32-rounded points (the input rounding is not ours)
        got32 = b(x32)
        assert got32.dtype == torch.float32
        ref32 = _rbf_numpy(x32.double().numpy(), b.centers.numpy(), b.widths.numpy())
        assert np.abs(got32.double().numpy() - ref32).max() < 2e-7, (offset, width)
    # 3-D anisotropic per-centre widths
    K = 40
    b = GaussianRBF.random([[-3.0, 3.0]] * 3, K, 0.1 + torch.rand(K, 3, generator=_gen(1), dtype=F64), seed=2)
    x = 6 * torch.rand(2000, 3, generator=_gen(3), dtype=F64) - 3
    ref = _rbf_numpy(x.numpy(), b.centers.numpy(), b.widths.numpy())
    got = b(x).numpy()
    big = ref > 1e-100
    assert (np.abs(got[big] - ref[big]) / ref[big]).max() < 1e-11
    # values under sqrt(tiny) are flushed to exact zeros (documented); nothing above it is
    tiny_root = math.sqrt(torch.finfo(F64).tiny)
    assert np.all(got[ref < tiny_root * 0.5] == 0.0)
    assert np.all(got[ref > tiny_root * 2] > 0.0)


def test_grid_layout_default_width_and_margin() -> None:
    b = GaussianRBF.grid([[-1.0, 1.0], [0.0, 3.0]], [3, 4], margin=0.5)
    assert b.K == 12
    # default width = spacing: dim 0 spans [-1.5, 1.5] in 2 steps, dim 1 spans [-0.5, 3.5] in 3 steps
    torch.testing.assert_close(b.widths, torch.tensor([[1.5, 4.0 / 3.0]], dtype=F64).expand(12, 2))
    torch.testing.assert_close(b.centers[:4], torch.tensor([[-1.5, -0.5], [-1.5, 5 / 6], [-1.5, 13 / 6], [-1.5, 3.5]],
                                                            dtype=F64))
    assert float(b.centers[-1, 0]) == 1.5 and float(b.centers[4, 0]) == 0.0  # last dimension fastest
    one = GaussianRBF.grid([[2.0, 4.0]], 1)
    assert one.centers.tolist() == [[3.0]] and one.widths.tolist() == [[2.0]]
    w = GaussianRBF.grid([[-10, 10]], 75, width=0.25)
    assert w.K == 75 and torch.allclose(w.widths, torch.full((75, 1), 0.25, dtype=F64), rtol=1e-15, atol=0)
    assert float(w.centers[1, 0] - w.centers[0, 0]) == pytest.approx(20 / 74, rel=1e-14)


def test_random_is_reproducible_and_in_box() -> None:
    box = [[-1.0, 2.0], [3.0, 4.0]]
    a = GaussianRBF.random(box, 50, 0.3, seed=11)
    b = GaussianRBF.random(box, 50, 0.3, generator=_gen(11))
    c = GaussianRBF.random(box, 50, 0.3, seed=12)
    assert torch.equal(a.centers, b.centers) and not torch.equal(a.centers, c.centers)
    assert bool((a.centers[:, 0] >= -1).all() and (a.centers[:, 0] <= 2).all() and (a.centers[:, 1] >= 3).all())
    assert torch.equal(GaussianRBF.random(box, 5, 0.3).centers, GaussianRBF.random(box, 5, 0.3, seed=0).centers)
    per_dim = GaussianRBF.random(box, 4, [0.1, 0.2])
    torch.testing.assert_close(per_dim.widths, torch.tensor([[0.1, 0.2]] * 4, dtype=F64), rtol=1e-15, atol=0)


def test_sup_norm() -> None:
    b = GaussianRBF(torch.tensor([[0.0, 0.0], [3.0, -2.0]], dtype=F64), torch.tensor([[0.5, 1.0], [0.7, 0.3]]))
    assert b.sup_norm().tolist() == [1.0, 1.0]
    box = [[-1.0, 1.0], [-1.0, 1.0]]
    g = torch.linspace(-1, 1, 401, dtype=F64)
    grid = torch.cartesian_prod(g, g)
    torch.testing.assert_close(b.sup_norm(box), b(grid).amax(dim=0), rtol=1e-12, atol=0)


# ---------------------------------------------------------------------------------------------- closed forms vs scipy
def _quad(f, lo: float, hi: float) -> float:
    val, _ = integrate.quad(f, lo, hi, epsabs=0.0, epsrel=1e-12, limit=200)
    return val


def _nquad(f, ranges) -> float:
    val, _ = integrate.nquad(f, ranges, opts={"epsabs": 0.0, "epsrel": 1e-11, "limit": 100})
    return val


def _g1(x: float, c: float, s: float) -> float:
    return math.exp(-0.5 * ((x - c) / s) ** 2)


def test_gram_1d_vs_quad() -> None:
    b = GaussianRBF(torch.tensor([[-0.7], [0.2], [1.5]], dtype=F64), torch.tensor([0.3, 0.5, 0.9], dtype=F64))
    lam = b.gram().numpy()
    lam_box = b.gram([[-0.5, 1.0]]).numpy()
    c, s = b.centers[:, 0].tolist(), b.widths[:, 0].tolist()
    for k in range(3):
        for m in range(3):
            def f(x: float, k: int = k, m: int = m) -> float:
                return _g1(x, c[k], s[k]) * _g1(x, c[m], s[m])

            assert lam[k, m] == pytest.approx(_quad(f, -30.0, 30.0), rel=1e-9)
            assert lam_box[k, m] == pytest.approx(_quad(f, -0.5, 1.0), rel=1e-9)
    np.testing.assert_allclose(lam, lam.T, rtol=1e-15)


def _cubature(fv, ranges) -> float:
    """Adaptive vectorised 2-D/3-D quadrature (scipy); ``fv`` maps points ``(P, n)`` to ``(P,)``."""
    r = integrate.cubature(fv, [lo for lo, _ in ranges], [hi for _, hi in ranges], rtol=1e-12, atol=0.0)
    assert r.status == "converged"
    return float(r.estimate)


def test_gram_2d_anisotropic_vs_quadrature() -> None:
    c = torch.tensor([[0.0, 0.5], [0.8, -0.4], [-0.6, 0.1]], dtype=F64)
    s = torch.tensor([[0.4, 0.7], [0.6, 0.3], [0.5, 0.5]], dtype=F64)
    b = GaussianRBF(c, s)
    box = [[-1.0, 0.5], [-0.2, 1.0]]
    lam, lam_box = b.gram().numpy(), b.gram(box).numpy()
    cn, sn = c.numpy(), s.numpy()
    for k, m in [(0, 1), (1, 2), (2, 2), (0, 2)]:

        def fv(z: np.ndarray, k: int = k, m: int = m) -> np.ndarray:
            return np.exp(-0.5 * (((z - cn[k]) / sn[k]) ** 2).sum(-1) - 0.5 * (((z - cn[m]) / sn[m]) ** 2).sum(-1))

        assert lam[k, m] == pytest.approx(_cubature(fv, [[-8, 8], [-8, 8]]), rel=1e-9)
        assert lam_box[k, m] == pytest.approx(_cubature(fv, box), rel=1e-9)

    # one entry through nested 1-D adaptive quadrature (scipy nquad) as well
    def f(x: float, y: float) -> float:
        return _g1(x, 0.0, 0.4) * _g1(y, 0.5, 0.7) * _g1(x, 0.8, 0.6) * _g1(y, -0.4, 0.3)

    assert lam_box[0, 1] == pytest.approx(_nquad(f, box), rel=1e-9)


def test_integral_vs_quad_including_far_tails() -> None:
    # the last centre is 10 widths below the box: exercises the erfc branch (plain erf differences cancel there)
    b = GaussianRBF(torch.tensor([[0.0], [0.45], [-3.0]], dtype=F64), torch.tensor([0.3, 1.2, 0.3], dtype=F64))
    box = [0.0, 1.0]
    got, got_r = b.integral(box).numpy(), b.integral().numpy()
    for k in range(3):
        c, s = float(b.centers[k, 0]), float(b.widths[k, 0])
        assert got[k] == pytest.approx(_quad(lambda x: _g1(x, c, s), *box), rel=1e-9)  # noqa: B023
        assert got_r[k] == pytest.approx(math.sqrt(2 * math.pi) * s, rel=1e-14)
    assert 0 < got[2] < 1e-20
    # 2-D box
    b2 = GaussianRBF(torch.tensor([[0.2, -0.3]], dtype=F64), torch.tensor([[0.5, 0.8]], dtype=F64))
    box2 = [[-1.0, 0.3], [0.0, 2.0]]
    ref2 = _nquad(lambda x, y: _g1(x, 0.2, 0.5) * _g1(y, -0.3, 0.8), box2)
    assert float(b2.integral(box2)[0]) == pytest.approx(ref2, rel=1e-9)


def test_integral_quadratic_1d_vs_quad() -> None:
    b = GaussianRBF(torch.tensor([[-0.5], [1.0], [4.0]], dtype=F64), torch.tensor([0.4, 0.8, 0.5], dtype=F64))
    for box in ([-1.0, 2.0], None):
        got = b.integral_quadratic(2.5, box).numpy()
        for k in range(3):
            c, s = float(b.centers[k, 0]), float(b.widths[k, 0])
            lo, hi = box if box is not None else (c - 40 * s, c + 40 * s)
            assert got[k] == pytest.approx(_quad(lambda x: 2.5 * x * x * _g1(x, c, s), lo, hi), rel=1e-9)  # noqa: B023


def test_integral_quadratic_2d_general_q_vs_quadrature() -> None:
    c = torch.tensor([[0.3, -0.2], [-1.0, 0.9]], dtype=F64)
    s = torch.tensor([[0.5, 0.8], [0.4, 0.3]], dtype=F64)
    b = GaussianRBF(c, s)
    Q = np.array([[2.0, 0.7], [-0.3, 1.5]])  # non-symmetric on purpose: only its symmetric part matters
    box = [[-1.2, 1.0], [-0.5, 1.3]]
    got_box = b.integral_quadratic(torch.tensor(Q), box).numpy()
    got_r = b.integral_quadratic(Q.tolist(), None).numpy()
    cn, sn = c.numpy(), s.numpy()
    for k in range(2):

        def fv(z: np.ndarray, k: int = k) -> np.ndarray:
            return np.einsum("pi,ij,pj->p", z, Q, z) * np.exp(-0.5 * (((z - cn[k]) / sn[k]) ** 2).sum(-1))

        assert got_box[k] == pytest.approx(_cubature(fv, box), rel=1e-9)
        wide = [[cn[k, d] - 30 * sn[k, d], cn[k, d] + 30 * sn[k, d]] for d in range(2)]
        assert got_r[k] == pytest.approx(_cubature(fv, wide), rel=1e-9)

    def f(x: float, y: float) -> float:
        return (2.0 * x * x + 0.4 * x * y + 1.5 * y * y) * _g1(x, 0.3, 0.5) * _g1(y, -0.2, 0.8)

    assert got_box[0] == pytest.approx(_nquad(f, box), rel=1e-9)


def test_integral_quadratic_3d_matches_product_moments() -> None:
    # 3-D: independent check via 1-D quad moments (the integrand separates for each x_i x_j term)
    c = torch.tensor([[0.2, -0.4, 0.5]], dtype=F64)
    s = torch.tensor([[0.6, 0.3, 0.9]], dtype=F64)
    b = GaussianRBF(c, s)
    Q = np.array([[1.0, 0.2, -0.4], [0.2, 2.0, 0.3], [-0.4, 0.3, 0.5]])
    box = [[-1.0, 1.0], [-0.5, 0.8], [0.0, 2.0]]
    mom = [[_quad(lambda x, d=d, p=p: x**p * _g1(x, float(c[0, d]), float(s[0, d])), *box[d]) for p in range(3)]
           for d in range(3)]
    ref = 0.0
    for i in range(3):
        for j in range(3):
            term = Q[i, j]
            for d in range(3):
                term *= mom[d][(i == d) + (j == d)]
            ref += term
    assert float(b.integral_quadratic(Q, box)[0]) == pytest.approx(ref, rel=1e-10)


# ---------------------------------------------------------------------------------------------- trainable vs fixed
def test_trainable_vs_fixed_parameters_buffers_and_state_dict() -> None:
    box = [[-1.0, 1.0], [-1.0, 1.0]]
    fixed = GaussianRBF.grid(box, 3, width=0.5)
    both = GaussianRBF.grid(box, 3, width=0.5, trainable_centers=True, trainable_widths=True)
    only_w = GaussianRBF.grid(box, 3, width=0.5, trainable_widths=True)
    assert list(fixed.parameters()) == []
    assert sorted(n for n, _ in fixed.named_buffers()) == ["centers", "raw_widths"]
    assert sorted(n for n, _ in both.named_parameters()) == ["centers", "raw_widths"]
    assert [n for n, _ in only_w.named_parameters()] == ["raw_widths"]
    assert [n for n, _ in only_w.named_buffers()] == ["centers"]
    assert set(fixed.state_dict()) == set(both.state_dict()) == {"centers", "raw_widths"}
    # train a little, then move the state into a fixed basis: identical features
    x = _points(2, B=32, seed=2)
    for _ in range(3):  # plain gradient steps (no optimiser import needed)
        both.zero_grad()
        loss = (both(x).sum(dim=1) - 1.0).square().mean()
        loss.backward()
        with torch.no_grad():
            for p in both.parameters():
                p.sub_(0.1 * p.grad)
    assert not torch.equal(both.centers.detach(), fixed.centers)
    assert bool((both.widths > 0).all())
    fixed.load_state_dict(both.state_dict())
    torch.testing.assert_close(fixed(x), both(x).detach(), rtol=0, atol=0)
    # _set_widths updates a trainable Parameter in place (optimisers keep their reference)
    p = only_w.raw_widths
    only_w._set_widths(torch.full((9,), 0.25, dtype=F64))
    assert only_w.raw_widths is p and isinstance(p, torch.nn.Parameter)
    torch.testing.assert_close(only_w.widths, torch.full((9, 2), 0.25, dtype=F64), rtol=1e-15, atol=0)
    only_w.widths = 0.7
    assert torch.allclose(only_w.widths, torch.full((9, 2), 0.7, dtype=F64), rtol=1e-15, atol=0)


def test_inverse_softplus_round_trip() -> None:
    s = torch.tensor([1e-8, 1e-3, 0.3, 1.0, 19.0, 25.0, 300.0], dtype=F64)
    b = GaussianRBF(torch.zeros(7, 1, dtype=F64), s)
    torch.testing.assert_close(b.widths[:, 0], s, rtol=1e-14, atol=0)
    torch.testing.assert_close(torch.log1p(torch.exp(inverse_softplus(s[:5]))), s[:5], rtol=1e-14, atol=0)


def test_gradcheck_trainable_centres_and_widths() -> None:
    b = GaussianRBF(
        torch.tensor([[0.1, -0.2], [0.6, 0.4], [-0.5, 0.3]], dtype=F64),
        torch.tensor([[0.5, 0.7], [0.4, 0.9], [0.8, 0.6]], dtype=F64),
        trainable_centers=True,
        trainable_widths=True,
    )
    x = _points(2, B=4, seed=3)
    c0, r0 = b.centers.detach().clone().requires_grad_(), b.raw_widths.detach().clone().requires_grad_()

    def call(method: str, *args: object):
        wrapper = _Method(b, method, args)
        return lambda c, r: functional_call(wrapper, {"b.centers": c, "b.raw_widths": r}, ())

    assert torch.autograd.gradcheck(call("forward", x), (c0, r0))
    assert torch.autograd.gradcheck(call("jacobian", x), (c0, r0))
    assert torch.autograd.gradcheck(call("hessian", x), (c0, r0))
    assert torch.autograd.gradcheck(call("gram"), (c0, r0))
    assert torch.autograd.gradcheck(call("gram", [[-0.5, 0.5], [0.0, 1.0]]), (c0, r0))
    assert torch.autograd.gradcheck(call("integral", [[-0.5, 0.5], [0.0, 1.0]]), (c0, r0))
    assert torch.autograd.gradcheck(call("integral_quadratic", torch.eye(2, dtype=F64), [[-1, 1], [-1, 1]]), (c0, r0))


class _Method(torch.nn.Module):
    """Calls one method of a basis, so torch.func.functional_call can substitute its centres / raw widths."""

    def __init__(self, b: GaussianRBF, name: str, args: tuple) -> None:
        super().__init__()
        self.b, self.name, self.args = b, name, args

    def forward(self) -> torch.Tensor:
        return getattr(self.b, self.name)(*self.args)


# ---------------------------------------------------------------------------------------------- remove / select
def test_remove_centres_in_ball_and_select() -> None:
    b = GaussianRBF.grid([[-2.0, 2.0], [-2.0, 2.0]], 5, width=0.6, trainable_widths=True)  # spacing 1
    inside = b.centers_within(1.0)
    assert int(inside.sum()) == 5  # origin and its 4 axis neighbours
    kept = b.remove(inside)
    assert kept.K == 20 and kept.trainable_widths and not kept.trainable_centers
    assert bool((torch.linalg.vector_norm(kept.centers, dim=1) > 1.0).all())
    x = _points(2, B=9, seed=4) * 2
    torch.testing.assert_close(kept(x), b(x)[:, ~inside].detach(), rtol=0, atol=0)
    sel = b.select([0, 24, 12])
    torch.testing.assert_close(sel(x), b(x)[:, [0, 24, 12]].detach(), rtol=0, atol=0)
    assert int(b.centers_within(0.1, center=[1.0, 1.0]).sum()) == 1
    # the new basis does not share storage with the old one
    with torch.no_grad():
        kept.raw_widths.add_(1.0)
    assert torch.allclose(b.widths, torch.full((25, 2), 0.6, dtype=F64))


# ---------------------------------------------------------------------------------------------- monomials
def test_monomial_order_names_and_counts() -> None:
    m = Monomials(2, (1, 2))
    assert m.exponents.tolist() == [[1, 0], [0, 1], [2, 0], [1, 1], [0, 2]]
    assert m.exponents.dtype == torch.long
    assert m.names == ["x1", "x2", "x1^2", "x1 x2", "x2^2"]
    assert Monomials(2, (1, 4)).K == 14  # paper correction 3 (docs/THEORY.md#correction-3): not nine
    assert Monomials(1, (0, 3)).names == ["1", "x1", "x1^2", "x1^3"]
    assert Monomials(2, 3).degree == (1, 3)
    for n, lo, hi in [(1, 1, 5), (2, 0, 4), (3, 1, 4), (3, 2, 2), (4, 0, 3)]:
        expected = math.comb(n + hi, n) - (math.comb(n + lo - 1, n) if lo > 0 else 0)
        e = Monomials(n, (lo, hi)).exponents
        assert e.shape == (expected, n)
        deg = e.sum(dim=1)
        assert bool((deg[1:] >= deg[:-1]).all()) and int(deg.min()) == lo and int(deg.max()) == hi
        assert len({tuple(r) for r in e.tolist()}) == expected  # no duplicates
        for d in range(lo, hi + 1):  # descending lex within each degree
            rows = [tuple(r) for r in e[deg == d].tolist()]
            assert rows == sorted(rows, reverse=True)
    c = Monomials(2, (1, 2), include_constant=True)
    assert c.names[0] == "1" and c.K == 6
    assert Monomials(2, (0, 2), include_constant=True).K == 6


def test_monomial_values_and_index() -> None:
    m = Monomials(3, (0, 4))
    x = _points(3, B=20, seed=5) * 2
    ref = np.prod(x.numpy()[:, None, :] ** m.exponents.numpy()[None], axis=-1)
    np.testing.assert_allclose(m(x).numpy(), ref, rtol=1e-14, atol=1e-15)
    k = m.index_of((1, 0, 2))
    assert m.names[k] == "x1 x3^2"
    np.testing.assert_allclose(m(x)[:, k].numpy(), x[:, 0].numpy() * x[:, 2].numpy() ** 2, rtol=1e-14)
    assert m(torch.zeros(1, 3, dtype=F64))[0, 0] == 1.0  # 0^0 = 1


def test_coefficients_of_quadratic() -> None:
    Q = np.array([[1.0, 0.4], [-0.2, 2.0]])
    for m in (Monomials(2, (1, 4)), Monomials(2, (0, 2)), Monomials(2, (2, 3))):
        c = m.coefficients_of_quadratic(torch.tensor(Q))
        x = _points(2, B=30, seed=6) * 3
        np.testing.assert_allclose((m(x) @ c).numpy(), np.einsum("bi,ij,bj->b", x.numpy(), Q, x.numpy()), rtol=1e-13)
    c1 = Monomials(1, (0, 3)).coefficients_of_quadratic(3.0)
    assert c1.tolist() == [0.0, 0.0, 3.0, 0.0]
    m = Monomials(2, (1, 4))
    coef = m.coefficients_of({(0, 2): 1.0, (2, 0): 0.5})
    assert float(coef[m.index_of((2, 0))]) == 0.5 and float(coef[m.index_of((0, 2))]) == 1.0
    assert float(coef.sum()) == 1.5


# ---------------------------------------------------------------------------------------------- error paths
def test_rbf_bad_widths_and_centres() -> None:
    c = torch.zeros(3, 2, dtype=F64)
    for bad, msg in [(-1.0, "widths must be > 0"), (0.0, "widths must be > 0"), (float("nan"), "widths must be finite"),
                     (float("inf"), "widths must be finite"), (torch.ones(4), "widths must be a scalar"),
                     (torch.ones(3, 3), "widths must be a scalar"), ([[0.5, -0.1]], "widths must be > 0")]:
        with pytest.raises(ValidationError, match=msg):
            GaussianRBF(c, bad)
    b = GaussianRBF(c, 1.0)
    with pytest.raises(ValidationError, match="widths must be > 0"):
        b._set_widths(torch.tensor([1.0, 0.0, 1.0]))
    with pytest.raises(ValidationError, match="widths must be > 0"):
        b.widths = -2.0
    with pytest.raises(ValidationError, match=r"widths out of range for torch.float64: 1/s"):
        GaussianRBF(c, 1e-320)
    with pytest.raises(ValidationError, match=r"widths out of range for torch.float32: 1/s"):
        GaussianRBF(c, 1e-25, dtype=torch.float32)
    with pytest.raises(ValidationError, match="widths out of range"):
        GaussianRBF(c, 1e200)
    with pytest.raises(ValidationError, match="centers must be finite"):
        GaussianRBF([[0.0, float("nan")]], 1.0)
    with pytest.raises(ValidationError, match="centers must have shape"):
        GaussianRBF(torch.zeros(0, 2), 1.0)
    with pytest.raises(ValidationError, match="centers must have shape"):
        GaussianRBF(torch.zeros(2, 2, 2), 1.0)
    with pytest.raises(ValidationError, match="centers must be numeric"):
        GaussianRBF("abc", 1.0)
    with pytest.raises(ValidationError, match="dtype must be a floating dtype"):
        GaussianRBF(c, 1.0, dtype=torch.int64)


@pytest.mark.parametrize("name", ["rbf2d_fixed_percentre", "mono2d_1_4"])
def test_bad_inputs_x(name: str) -> None:
    b = _make(name)
    for method in (b, b.jacobian, b.hessian):
        with pytest.raises(ValidationError, match="x contains NaN or inf in 1 of 2 rows"):
            method(torch.tensor([[0.0, float("nan")], [0.0, 0.0]], dtype=F64))
        with pytest.raises(ValidationError, match="x must have n = 2 columns"):
            method(torch.zeros(3, 3, dtype=F64))
        with pytest.raises(ValidationError, match="x must be a floating tensor"):
            method(torch.zeros(3, 2, dtype=torch.long))
        with pytest.raises(ValidationError, match=r"x must have shape \(B, n\)"):
            method(torch.zeros(2, dtype=F64))
        with pytest.raises(ValidationError, match=r"x must be a torch.Tensor"):
            method([[0.0, 0.0]])
        with pytest.raises(ValidationError, match="x is empty"):
            method(torch.zeros(0, 2, dtype=F64))


def test_inverted_or_bad_boxes() -> None:
    b = GaussianRBF.grid([[-1.0, 1.0], [-1.0, 1.0]], 2)
    inverted = [[-1.0, 1.0], [1.0, -1.0]]
    for call in (b.integral, b.gram, b.sup_norm, lambda bx: b.integral_quadratic(torch.eye(2), bx)):
        with pytest.raises(ValidationError, match="box must have low < high"):
            call(inverted)
        with pytest.raises(ValidationError, match="box must have n = 2 rows"):
            call([[-1.0, 1.0]])
        with pytest.raises(ValidationError, match="box must be finite"):
            call([[-1.0, float("inf")], [0.0, 1.0]])
    with pytest.raises(ValidationError, match="box must have low < high"):
        GaussianRBF.grid([[1.0, 1.0]], 3)
    with pytest.raises(ValidationError, match="box must have low < high"):
        GaussianRBF.random([[2.0, 1.0]], 3, 0.5)


def test_constructor_and_selection_errors() -> None:
    with pytest.raises(ValidationError, match="num_per_dim must be >= 1"):
        GaussianRBF.grid([[-1, 1]], 0)
    with pytest.raises(ValidationError, match="num_per_dim must be an int or a sequence of n = 2"):
        GaussianRBF.grid([[-1, 1], [0, 1]], [2, 3, 4])
    with pytest.raises(ValidationError, match="margin must be finite and >= 0"):
        GaussianRBF.grid([[-1, 1]], 3, margin=-0.5)
    with pytest.raises(ValidationError, match="widths must be > 0"):
        GaussianRBF.grid([[-1, 1]], 3, width=-0.5)
    with pytest.raises(ValidationError, match="K must be >= 1"):
        GaussianRBF.random([[-1, 1]], 0, 0.5)
    with pytest.raises(ValidationError, match=r"generator must be a torch.Generator"):
        GaussianRBF.random([[-1, 1]], 3, 0.5, generator=0)
    b = GaussianRBF.grid([[-1, 1]], 3)
    with pytest.raises(ValidationError, match="mask removes all 3 centres"):
        b.remove(torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValidationError, match=r"mask must be a bool tensor of shape \(K,\) = \(3,\)"):
        b.remove(torch.ones(2, dtype=torch.bool))
    with pytest.raises(ValidationError, match="mask must be a bool tensor"):
        b.remove([0, 1, 0])
    with pytest.raises(ValidationError, match="index has entries out of range for K = 3"):
        b.select([0, 3])
    with pytest.raises(ValidationError, match="index selects no centres"):
        b.select(torch.zeros(0, dtype=torch.long))
    with pytest.raises(ValidationError, match="index must be a 1-D integer index"):
        b.select(torch.tensor([0.5]))
    with pytest.raises(ValidationError, match="radius must be finite and >= 0"):
        b.centers_within(-1.0)
    with pytest.raises(ValidationError, match="center must have n = 1 entries"):
        b.centers_within(1.0, center=[0.0, 0.0])
    with pytest.raises(ValidationError, match=r"Q must have shape \(n, n\) = \(1, 1\)"):
        b.integral_quadratic(torch.eye(2))
    with pytest.raises(ValidationError, match="Q must be finite"):
        b.integral_quadratic(float("nan"))


def test_monomial_errors() -> None:
    for deg, msg in [((3, 1), "degree must have lo <= hi"), ((-1, 2), r"degree\[0\] \(lo\) must be >= 0"),
                     ("ab", "degree must be an int or a pair"), ((1, 2, 3), "degree must be an int or a pair"),
                     (1.5, "degree must be an integer"), (0, "degree must be >= 1"),
                     ((1, 2.5), r"degree\[1\] \(hi\) must be an integer")]:
        with pytest.raises(ValidationError, match=msg):
            Monomials(2, deg)
    with pytest.raises(ValidationError, match="n must be >= 1"):
        Monomials(0)
    m = Monomials(2, (1, 3))
    with pytest.raises(ValidationError, match="exponent must have n = 2 entries"):
        m.index_of((1,))
    with pytest.raises(ValidationError, match=r"exponent \(4, 0\) is not in this basis"):
        m.index_of((4, 0))
    with pytest.raises(ValidationError, match="exponent must be a sequence"):
        m.index_of("x1")
    with pytest.raises(ValidationError, match="basis cannot represent q"):
        Monomials(2, (3, 4)).coefficients_of_quadratic(torch.eye(2))
    with pytest.raises(ValidationError, match="basis cannot represent q"):
        Monomials(2, 1).coefficients_of_quadratic(torch.eye(2))
    with pytest.raises(ValidationError, match="basis cannot represent the term"):
        m.coefficients_of({(0, 4): 1.0})
    with pytest.raises(ValidationError, match=r"Q must have shape \(n, n\) = \(2, 2\)"):
        m.coefficients_of_quadratic(torch.eye(3))


def test_spec_errors() -> None:
    with pytest.raises(ValidationError, match="spec must be a mapping with keys 'class' and 'args'"):
        basis_from_spec({"args": {}})
    with pytest.raises(ValidationError, match="spec must be a mapping"):
        basis_from_spec([1, 2])
    with pytest.raises(ValidationError, match=r"spec\['class'\] = 'Nope' is not a known basis"):
        basis_from_spec({"class": "Nope", "args": {}})
    with pytest.raises(ValidationError, match=r"spec\['class'\] = 'Monomials' is not a GaussianRBF"):
        GaussianRBF.from_spec(Monomials(1, 2).spec())
    with pytest.raises(ValidationError, match=r"spec\['version'\] = 99 is not supported"):
        basis_from_spec({**Monomials(1, 2).spec(), "version": 99})
    with pytest.raises(ValidationError, match=r"spec\['args'\] do not fit Monomials"):
        basis_from_spec({"class": "Monomials", "args": {"n": 1, "bogus": 2}})
    spec = GaussianRBF.grid([[-1, 1]], 3).spec()
    spec["args"]["dtype"] = "int64"
    with pytest.raises(ValidationError, match=r"spec\['args'\]\['dtype'\] = 'int64' is not a floating torch dtype"):
        basis_from_spec(spec)
    spec["args"]["dtype"] = "float64"
    spec["args"]["widths"] = [[-1.0]] * 3
    with pytest.raises(ValidationError, match="widths must be > 0"):
        basis_from_spec(spec)


def test_grid_and_random_read_length_n_width_as_per_dimension() -> None:
    one = GaussianRBF.grid([[-1.0, 1.0]], 5, width=[0.3])
    assert one.widths.shape == (5, 1) and torch.allclose(one.widths, torch.full((5, 1), 0.3, dtype=F64))
    # K = n = 2: a length-2 width is per dimension, not per centre (documented)
    two = GaussianRBF.grid([[-1.0, 1.0], [0.0, 1.0]], [2, 1], width=[0.3, 0.6])
    torch.testing.assert_close(two.widths, torch.tensor([[0.3, 0.6], [0.3, 0.6]], dtype=F64), rtol=1e-15, atol=0)
    per_centre = GaussianRBF.grid([[-1.0, 1.0]], 3, width=torch.tensor([0.1, 0.2, 0.3], dtype=F64))
    torch.testing.assert_close(per_centre.widths[:, 0], torch.tensor([0.1, 0.2, 0.3], dtype=F64), rtol=1e-15, atol=0)
    with pytest.raises(ValidationError, match="widths must be numeric"):
        GaussianRBF.grid([[-1.0, 1.0]], 3, width="wide")
