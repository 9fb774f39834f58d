"""The library's own bases, systems and data sources run through the reusable contracts of sdeoc_torch.testing."""

from __future__ import annotations

import pytest
import torch

from sdeoc_torch.bases import Basis, GaussianRBF, Monomials
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.systems import LinearSDE, OrnsteinUhlenbeck, ScalarPF, get_system
from sdeoc_torch.testing import BasisContract, DataSourceContract, SystemContract

F64 = torch.float64


# ---------------------------------------------------------------------------------------------------------- bases
class _RBFContract(BasisContract):
    nonnegative = True

    def whole_space_box(self, basis: GaussianRBF) -> list[list[float]]:
        # 12 widths past the outermost centres: the mass left outside is below e^-72
        c, s = basis.centers.detach(), basis.widths.detach()
        lo, hi = (c - 12.0 * s).amin(dim=0), (c + 12.0 * s).amax(dim=0)
        return torch.stack([lo, hi], dim=1).tolist()


class TestRBFGrid1D(_RBFContract):
    point_range = (-2.5, 2.5)

    def make_basis(self) -> GaussianRBF:
        return GaussianRBF.grid([[-2.0, 2.0]], 7)


class TestRBFGrid1DTrainable(_RBFContract):
    def make_basis(self) -> GaussianRBF:
        return GaussianRBF.grid([[-1.0, 1.0]], 5, width=0.4, margin=0.2, trainable_centers=True,
                                trainable_widths=True)


class TestRBFGrid2D(_RBFContract):
    def make_basis(self) -> GaussianRBF:
        return GaussianRBF.grid([[-1.0, 1.0], [-2.0, 2.0]], [3, 4], width=[0.6, 0.9])

    def quadrature_box(self, basis: GaussianRBF) -> list[list[float]]:
        # an off-centre box, so the erf/erfc branches of the closed forms are both exercised
        return [[-0.7, 1.3], [-2.5, 0.4]]


class TestRBFGrid2DTrainable(_RBFContract):
    def make_basis(self) -> GaussianRBF:
        return GaussianRBF.grid([[-1.0, 1.0], [-1.0, 1.0]], 3, trainable_centers=True, trainable_widths=True)


class TestMonomials1D(BasisContract):
    def make_basis(self) -> Monomials:
        return Monomials(1, (0, 4))


class TestMonomials2D(BasisContract):
    def make_basis(self) -> Monomials:
        return Monomials(2, (1, 4))


class TestMonomials3DConstant(BasisContract):
    point_range = (-1.5, 1.5)

    def make_basis(self) -> Monomials:
        return Monomials(3, (1, 3), include_constant=True)


class Bumps(Basis):
    """The basis of the sdeoc_torch.testing docstring: ``1 / (1 + |x - c_k|^2)``, no derivatives, no closed forms."""

    def __init__(self, centers: list[list[float]]) -> None:
        super().__init__()
        self.register_buffer("centers", torch.as_tensor(centers, dtype=F64))

    n = property(lambda self: self.centers.shape[1])
    K = property(lambda self: self.centers.shape[0])

    def _features(self, x: torch.Tensor) -> torch.Tensor:
        return 1.0 / (1.0 + ((x[:, None, :] - self.centers) ** 2).sum(-1))

    def _spec_args(self) -> dict:
        return {"centers": self.centers.tolist()}


class TestDocstringExampleBasis(BasisContract):
    nonnegative = True

    def make_basis(self) -> Bumps:
        return Bumps([[0.0, 0.0], [0.5, -0.5], [-1.0, 1.0]])


# -------------------------------------------------------------------------------------------------------- systems
class TestScalarPF(SystemContract):
    def make_system(self):
        return get_system("scalar_pf")


class TestScalarPFDeterministic(SystemContract):
    def make_system(self):
        return get_system("scalar_pf", sigma=0.0)


class TestScalarKPI(SystemContract):
    def make_system(self):
        return get_system("scalar_kpi")


class TestScalarKPIDeterministic(SystemContract):
    def make_system(self):
        return get_system("scalar_kpi", sigma=0.0)


class TestDuffingPF(SystemContract):
    def make_system(self):
        return get_system("duffing_pf")


class TestVanDerPol3PF(SystemContract):
    def make_system(self):
        return get_system("vdp3_pf")


class TestLuo2dKPI(SystemContract):
    def make_system(self):
        return get_system("luo2d_kpi")


class TestLuo2dKPIDeterministic(SystemContract):
    def make_system(self):
        return get_system("luo2d_kpi", sigma=0.0)


class TestLinearSDEMultiplicative(SystemContract):
    def make_system(self):
        # unstable open loop with multiplicative noise: the generator term of the HJB is far from zero
        return LinearSDE(A=[[0.0, 1.0], [-1.0, 0.5]], B=[[0.0], [1.0]], Q=[[2.0, 0.3], [0.3, 1.0]], r=0.5,
                         sigma=0.8, noise_matrix=[[1.0, 0.0], [0.5, 1.0]])


class TestLinearSDEDeterministic(SystemContract):
    def make_system(self):
        return LinearSDE(A=[[0.3, 2.0], [-1.0, 0.0]], B=[[1.0, 0.0], [0.5, 2.0]], r=2.0)


class TestOrnsteinUhlenbeck(SystemContract):
    def make_system(self):
        # additive noise: x'Px is the relative value, the HJB carries the average cost rate
        return OrnsteinUhlenbeck(theta=2.0, sigma=0.7, n=2)


# ---------------------------------------------------------------------------------------------------- data sources
class _SamplerContract(DataSourceContract):
    system_name = "scalar_pf"
    states = "uniform"
    n_states = 130  # three state blocks of 64
    n_realizations = 20

    def make_source(self, *, max_chunk_elements: int | None = None, sigma: float | None = None) -> OneStepSampler:
        overrides = {} if sigma is None else {"sigma": sigma}
        extra = {} if max_chunk_elements is None else {"max_chunk_elements": max_chunk_elements}
        return OneStepSampler(get_system(self.system_name, **overrides), 0.01, self.n_states, self.n_realizations,
                              states=self.states, seed=5, **extra)


class TestSamplerGrid(_SamplerContract):
    states = "grid"
    input_modes = ("zero", ("step", 0), "random")


class TestSamplerSobol(_SamplerContract):
    system_name = "duffing_pf"
    states = "sobol"
    n_states = 100


class TestSamplerUniform(_SamplerContract):
    system_name = "vdp3_pf"
    chunk_sizes = (7, 500)


# ------------------------------------------------------------------------------ the contracts fail on broken classes
# A contract that cannot fail checks nothing: each broken class below violates one clause, and the matching check
# must reject it (AssertionError, or pytest's Failed for "DID NOT RAISE").
_REJECTED = (AssertionError, pytest.fail.Exception)


class _OffJacobianRBF(GaussianRBF):
    def _jacobian(self, x: torch.Tensor) -> torch.Tensor:
        return 1.001 * super()._jacobian(x)

    def gram(self, box=None) -> torch.Tensor:
        return (1.0 + 1e-6) * super().gram(box)


class _UncheckedMonomials(Monomials):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._features(x)  # skips the input validation


class _BrokenBasis(BasisContract):
    nonnegative = True

    def make_basis(self) -> GaussianRBF:
        return _OffJacobianRBF.grid([[-1.0, 1.0]], 4)


class _NegativeBasis(BasisContract):
    nonnegative = True  # wrong: monomials of odd degree are negative on half the box

    def make_basis(self) -> Monomials:
        return _UncheckedMonomials(1, (1, 2))


def test_basis_contract_rejects_broken_bases() -> None:
    with pytest.raises(_REJECTED):
        _BrokenBasis().test_jacobian_matches_autograd()
    with pytest.raises(_REJECTED):
        _BrokenBasis().test_gram_matches_quadrature()
    with pytest.raises(_REJECTED):
        _NegativeBasis().test_nonnegative()
    with pytest.raises(_REJECTED):
        _NegativeBasis().test_bad_input_raises("forward", "nan")
    _BrokenBasis().test_hessian_matches_autograd()  # the untouched parts still pass


class _ClaimsExactNoisyScalar(ScalarPF):
    analytic_exact = True  # wrong for sigma = 0.5: the deterministic value misses the generator term


class _OffsetCostLinear(LinearSDE):
    def q(self, x: torch.Tensor) -> torch.Tensor:
        return super().q(x) + 1.0  # q(0) = 1


class _BrokenHJB(SystemContract):
    def make_system(self):
        return _ClaimsExactNoisyScalar()


class _BrokenCost(SystemContract):
    def make_system(self):
        return _OffsetCostLinear()


def test_system_contract_rejects_broken_systems() -> None:
    with pytest.raises(_REJECTED):
        _BrokenHJB().test_analytic_solution_solves_hjb()
    with pytest.raises(_REJECTED):
        _BrokenCost().test_q_nonnegative_and_zero_at_origin()
    with pytest.raises(_REJECTED):
        _BrokenCost().test_analytic_solution_solves_hjb()
    _BrokenHJB().test_analytic_policy_minimises_hamiltonian()  # u* = -(1/2r) g' V' holds for any V


class _ChunkSeededSampler(OneStepSampler):
    def _chunk(self, index, *args):
        c = super()._chunk(index, *args)
        # seeded by the chunk index, so the data depends on how the states are chunked
        gen = torch.Generator().manual_seed(index)
        c.y = c.y + 1e-3 * torch.randn(c.y.shape, generator=gen, dtype=c.y.dtype)
        return c


class _BrokenSource(_SamplerContract):
    def make_source(self, *, max_chunk_elements: int | None = None, sigma: float | None = None) -> OneStepSampler:
        overrides = {} if sigma is None else {"sigma": sigma}
        extra = {} if max_chunk_elements is None else {"max_chunk_elements": max_chunk_elements}
        return _ChunkSeededSampler(get_system("scalar_pf", **overrides), 0.01, 130, 20, seed=5, **extra)


def test_data_source_contract_rejects_chunk_dependent_data() -> None:
    with pytest.raises(_REJECTED):
        _BrokenSource().test_chunk_size_does_not_change_data()
    with pytest.raises(_REJECTED):
        _BrokenSource().test_noiseless_zero_input_is_euler_step()
    _BrokenSource().test_same_seed_same_data()  # reproducible, just not chunk-invariant
