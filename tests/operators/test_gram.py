"""Streaming Gram accumulation: exact formulas, chunking invariance, merging, split realisations, bad input."""

import math

import numpy as np
import pytest
import torch

from sdeoc_torch import ValidationError
from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.operators import GramAccumulator
from sdeoc_torch.operators.gram import _SeparablePlan
from sdeoc_torch.systems import get_system


def _data(N=60, R=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = 4 * torch.rand(N, 2, generator=g, dtype=torch.float64) - 2
    y = x[:, None, :] + 0.3 * torch.randn(N, R, 2, generator=g, dtype=torch.float64)
    return x, y


@pytest.fixture(scope="module")
def basis():
    return GaussianRBF.grid([[-2, 2], [-2, 2]], 4)


def _direct(basis, x, y):
    # Outside truth: the defining sums, written with explicit loops over realisations.
    N, R, _ = y.shape
    px = basis(x)
    G = px.T @ px / N
    A = sum(px.T @ basis(y[:, l]) for l in range(R)) / (N * R)
    return G, A


def test_matches_definition_and_chunking_invariance(basis):
    x, y = _data()
    G, A = _direct(basis, x, y)
    for max_elements, rows in [(2**21, 60), (16, 60), (5, 7), (100, 13)]:
        acc = GramAccumulator(basis, max_elements=max_elements)
        for b0 in range(0, 60, rows):
            acc.update_xy(x[b0 : b0 + rows], y[b0 : b0 + rows])
        assert acc.n_pairs == 60 * 7 and acc.n_states == 60
        torch.testing.assert_close(acc.G, G, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(acc.A, A, rtol=1e-12, atol=1e-14)


def test_split_realisations_count_each_state_once(basis):
    # The R = 7 realisations of every state arrive in three chunks (3 + 3 + 1): G must still be (1/N) sum psi psi'.
    x, y = _data()
    G, A = _direct(basis, x, y)
    acc = GramAccumulator(basis)
    for l0, l1 in [(0, 3), (3, 6), (6, 7)]:
        acc.update_xy(x, y[:, l0:l1], new_states=(l0 == 0))
    assert acc.n_states == 60 and acc.n_pairs == 420
    torch.testing.assert_close(acc.G, G, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(acc.A, A, rtol=1e-12, atol=1e-14)


def test_merge_of_two_halves_equals_whole_and_state_dict_roundtrip(basis, tmp_path):
    x, y = _data()
    whole = GramAccumulator(basis)
    whole.update_xy(x, y)
    a, b = GramAccumulator(basis), GramAccumulator(basis)
    a.update_xy(x[:25], y[:25])
    b.update_xy(x[25:], y[25:])
    torch.save(b.state_dict(), tmp_path / "b.pt")
    c = GramAccumulator(basis)
    c.load_state_dict(torch.load(tmp_path / "b.pt", weights_only=True))
    a.merge(c)
    assert a.n_pairs == whole.n_pairs and a.n_states == whole.n_states
    torch.testing.assert_close(a.G, whole.G, rtol=1e-13, atol=1e-15)
    torch.testing.assert_close(a.A, whole.A, rtol=1e-13, atol=1e-15)


def test_with_sampler_chunks(basis):
    system = get_system("duffing_pf")
    # small chunks so realisations are split across chunks
    s = OneStepSampler(system, 0.01, 40, 300, seed=3, max_chunk_elements=200)
    acc = GramAccumulator(basis)
    xs, ys = [], {}
    for ch in s.chunks("zero"):
        acc.update(ch)
        if ch.new_states:
            xs.append(ch.x)
        ys.setdefault(ch.state_slice, []).append(ch.y)
    x = torch.cat(xs)
    y = torch.cat([torch.cat(v, dim=1) for _, v in sorted(ys.items())])
    G, A = _direct(basis, x, y)
    assert acc.n_states == 40 and acc.n_pairs == 40 * 300
    torch.testing.assert_close(acc.G, G, rtol=1e-11, atol=1e-14)
    torch.testing.assert_close(acc.A, A, rtol=1e-11, atol=1e-14)


def test_bad_input(basis):
    x, y = _data(N=5, R=3)
    acc = GramAccumulator(basis)
    with pytest.raises(ValidationError, match="no data"):
        _ = acc.G
    y2 = y.clone()
    y2[1, 0, 0] = float("nan")
    y2[3, 2, 1] = float("inf")
    with pytest.raises(ValidationError, match="y contains NaN or inf in 2 of 5 rows"):
        acc.update_xy(x, y2)
    x2 = x.clone()
    x2[0, 0] = float("nan")
    with pytest.raises(ValidationError, match="x contains NaN or inf in 1 of 5 rows"):
        acc.update_xy(x2, y)
    with pytest.raises(ValidationError, match="n = 2"):
        acc.update_xy(x[:, :1], y[:, :, :1])
    with pytest.raises(ValidationError, match=r"\(B, Rc, n\)"):
        acc.update_xy(x, y[:, 0])
    with pytest.raises(ValidationError, match="floating"):
        acc.update_xy(x.long(), y)
    with pytest.raises(ValidationError, match=r"x .B, n. and y"):
        acc.update(object())
    with pytest.raises(ValidationError, match="max_elements"):
        GramAccumulator(basis, max_elements=0)
    with pytest.raises(ValidationError, match="dtype"):
        GramAccumulator(basis, dtype=torch.int64)
    other = GramAccumulator(GaussianRBF.grid([[-2, 2], [-2, 2]], 3))
    other.update_xy(x, y)
    acc.update_xy(x, y)
    with pytest.raises(ValidationError, match="K = 16 and K = 9"):
        acc.merge(other)
    with pytest.raises(ValidationError, match="state_dict"):
        acc.load_state_dict({"S_xx": None})


def _numpy_sums(basis, x, y):
    # Outside truth: numpy Gaussians from the stated formula, flushed below sqrt(tiny) as the basis documents.
    c, s = basis.centers.numpy(), basis.widths.numpy()

    def feats(z):
        e = np.exp(-0.5 * (((z[:, None, :] - c[None]) / s[None]) ** 2).sum(-1))
        return np.where(e > math.sqrt(np.finfo(np.float64).tiny), e, 0.0)

    xn, yn = x.numpy(), y.numpy()
    N, R, n = yn.shape
    px = feats(xn)
    py = feats(yn.reshape(N * R, n)).reshape(N, R, -1).sum(1)
    return torch.from_numpy(px.T @ px / N), torch.from_numpy(px.T @ py / (N * R))


@pytest.mark.parametrize(
    "case",
    [
        "1d_narrow",  # many centres provably zero per block (skipped) and exponents far below -700 (clamped)
        "3d_anisotropic",  # random centres, per-centre anisotropic widths, nothing skipped
        "split_realisations",  # R * K > max_elements: realisations of a state split across blocks
    ],
)
def test_rbf_fast_path_matches_numpy_and_generic_path(case):
    g = torch.Generator().manual_seed(5)
    if case == "1d_narrow":
        basis = GaussianRBF.grid([[-10, 10]], 60, width=0.1)
        x = 20 * torch.rand(90, 1, generator=g, dtype=torch.float64) - 10
        y = x[:, None] + 0.3 * torch.randn(90, 40, 1, generator=g, dtype=torch.float64)
        me = 2**14
    elif case == "3d_anisotropic":
        widths = 0.1 + 0.4 * torch.rand(30, 3, generator=g, dtype=torch.float64)
        basis = GaussianRBF.random([[-1, 1]] * 3, 30, widths, seed=1)
        x = 2 * torch.rand(70, 3, generator=g, dtype=torch.float64) - 1
        y = x[:, None] + 0.2 * torch.randn(70, 25, 3, generator=g, dtype=torch.float64)
        me = 2**12
    else:
        basis = GaussianRBF.grid([[-2, 2], [-2, 2]], 5, width=0.3)
        x, y = _data(N=20, R=130)
        me = 1000  # 130 * 25 > 1000: 4 pieces per state
    fast, slow = GramAccumulator(basis, max_elements=me), GramAccumulator(basis, max_elements=me, fast=False)
    half = x.shape[0] // 2
    for a in (fast, slow):  # two updates: the kernel's buffers are reused
        a.update_xy(x[:half], y[:half])
        a.update_xy(x[half:], y[half:])
    G, A = _numpy_sums(basis, x, y)
    # vs numpy: the basis' own expansion error eps (half-extent / width)^2 (2e-12 for 1d_narrow) bounds rtol
    for a in (fast, slow):
        torch.testing.assert_close(a.G, G, rtol=1e-10, atol=1e-300)
        torch.testing.assert_close(a.A, A, rtol=1e-10, atol=1e-150)  # documented: differs by < Rc sqrt(tiny)
    # fast vs generic: the same arithmetic up to summation order (and the GEMM's blocking)
    torch.testing.assert_close(fast.G, slow.G, rtol=1e-12, atol=1e-300)
    torch.testing.assert_close(fast.A, slow.A, rtol=1e-12, atol=1e-150)
    assert fast.evaluated + fast.skipped == x.shape[0] * y.shape[1] * basis.K
    if case == "1d_narrow":
        assert fast.skipped > 0.5 * (fast.evaluated + fast.skipped)  # the exact skip does fire here
    if case == "3d_anisotropic":
        assert fast.skipped == 0


def test_rbf_fast_path_follows_in_place_basis_changes_and_rejects_nan():
    basis = GaussianRBF.grid([[-2, 2], [-2, 2]], 4, trainable_centers=True)
    x, y = _data(N=10, R=5)
    acc = GramAccumulator(basis)
    acc.update_xy(x, y)
    with torch.no_grad():
        basis.centers.add_(0.3)  # an optimiser step: the cached GEMM operands must be rebuilt
    acc2 = GramAccumulator(basis, fast=False)
    acc2.update_xy(x, y)
    acc.load_state_dict({"S_xx": None, "S_xy": None, "n_pairs": 0, "n_states": 0})
    acc.update_xy(x, y)
    torch.testing.assert_close(acc.A, acc2.A, rtol=1e-12, atol=1e-300)
    y2 = y.clone()
    y2[4, 1, 0] = float("nan")
    with pytest.raises(ValidationError, match="y contains NaN or inf in 1 of 10 rows"):
        acc.update_xy(x, y2)
    assert acc.n_pairs == 50  # the failed update left the sums untouched


# ------------------------------------------------------------------------------------ tensor-grid (separable) path
@pytest.mark.parametrize("per_dim, n, R, me", [(6, 2, 40, 2**12), (4, 3, 300, 2**10), (5, 3, 7, 2**17)])
def test_separable_grid_path_matches_the_generic_path(per_dim, n, R, me):
    box = torch.tensor([[-1.0, 1.0], [-2.0, 0.5], [-0.5, 1.5]][:n], dtype=torch.float64)
    basis = GaussianRBF.grid(box, per_dim, width=[0.3, 0.5, 0.2][:n])
    assert _SeparablePlan.detect(basis, torch.device("cpu")) is not None
    g = torch.Generator().manual_seed(1)
    x = box[:, 0] + (box[:, 1] - box[:, 0]) * torch.rand(37, n, generator=g, dtype=torch.float64)
    y = x[:, None, :] + 0.4 * torch.randn(37, R, n, generator=g, dtype=torch.float64)
    fast, slow = GramAccumulator(basis, max_elements=me), GramAccumulator(basis, fast=False)
    fast.update_xy(x, y[:, : R // 2])  # a state's realisations split over two updates
    fast.update_xy(x, y[:, R // 2 :], new_states=False)
    slow.update_xy(x, y)
    assert fast._sep is not None  # the tensor-grid path was taken
    # outside truth for the sums: the definition in numpy
    c, s = basis.centers.numpy(), basis.widths.numpy()
    psi = lambda z: np.exp(-(((z[..., None, :] - c) / s) ** 2).sum(-1) / 2)  # noqa: E731
    A_np = psi(x.numpy()).T @ psi(y.numpy()).sum(1) / (37 * R)
    np.testing.assert_allclose(fast.A.numpy(), A_np, rtol=1e-11, atol=1e-300)
    torch.testing.assert_close(fast.A, slow.A, rtol=1e-11, atol=1e-300)
    torch.testing.assert_close(fast.G, slow.G, rtol=1e-12, atol=0.0)
    assert (fast.n_states, fast.n_pairs) == (37, 37 * R)


def test_separable_path_only_for_tensor_grids_and_rejects_nan():
    cpu = torch.device("cpu")
    grid = GaussianRBF.grid(torch.tensor([[-1.0, 1.0], [-1.0, 1.0]]), 4, width=0.4)
    assert _SeparablePlan.detect(grid, cpu) is not None
    # permuted centres, a missing centre, per-centre widths, 1-D: not a tensor product in grid order
    perm = GaussianRBF(grid.centers.flip(0), 0.4)
    holey = GaussianRBF(grid.centers[1:], 0.4)
    varw = GaussianRBF(grid.centers, torch.linspace(0.3, 0.5, grid.K, dtype=torch.float64))
    one_d = GaussianRBF.grid(torch.tensor([[-1.0, 1.0]]), 5)
    for b in (perm, holey, varw, one_d):
        assert _SeparablePlan.detect(b, cpu) is None
    acc = GramAccumulator(grid)
    y = torch.zeros(2, 3, 2, dtype=torch.float64)
    y[1, 2, 0] = float("nan")
    with pytest.raises(ValidationError, match="1 of 2 rows"):
        acc.update_xy(torch.zeros(2, 2, dtype=torch.float64), y)
