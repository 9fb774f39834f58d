"""The system contract: checks every :class:`~sdeoc_torch.systems.ControlAffineSDE` must pass.

Subclass :class:`SystemContract` as ``class TestMySystem(SystemContract)`` and implement
:meth:`~SystemContract.make_system`; see :mod:`sdeoc_torch.testing` for the list of checks. Needs pytest.
"""

from __future__ import annotations

from typing import ClassVar

import pytest
import torch
from torch import Tensor
from torch.autograd.functional import jacobian as ad_jacobian

from sdeoc_torch.errors import ValidationError
from sdeoc_torch.systems import ControlAffineSDE

__all__ = ["SystemContract", "hjb_terms"]

F64 = torch.float64


def hjb_terms(system: ControlAffineSDE, x: Tensor) -> dict[str, Tensor]:
    """The terms of the stationary HJB at ``x`` ``(B, n)`` for the system's analytic value and policy.

    ``q + V'(f + g u) + r |u|^2 + (1/2) tr(D D' V'') - rho = 0`` with ``u`` = :meth:`analytic_policy`,
    ``D = sigma noise(x)`` and ``rho`` the system's ``average_cost_rate`` (0 when it has none: discounting-free
    problems whose cost stays finite). Derivatives of :meth:`analytic_value` by autograd. Returns each term
    ``(B,)`` plus ``"grad"`` ``(B, n)``.
    """
    z = x.detach().clone().requires_grad_(True)
    V = system.analytic_value(z)
    (grad_v,) = torch.autograd.grad(V.sum(), z, create_graph=True)
    rows = [torch.autograd.grad(grad_v[:, i].sum(), z, retain_graph=True)[0] for i in range(system.n)]
    H = torch.stack(rows, dim=1).detach()  # (B, n, n)
    grad_v = grad_v.detach()
    u = system.analytic_policy(x)
    D = system.diffusion(x)
    rho = float(getattr(system, "average_cost_rate", 0.0))
    return {
        "q": system.q(x),
        "grad_f": (grad_v * system.f(x)).sum(1),
        "grad_gu": (grad_v * torch.bmm(system.g(x), u.unsqueeze(-1)).squeeze(-1)).sum(1),
        "control": system.r * (u * u).sum(1),
        "generator": 0.5 * torch.einsum("bij,bik,bjk->b", H, D, D),
        "rho": torch.full_like(V.detach(), -rho),
        "grad": grad_v,
    }


class SystemContract:
    """Checks for a control-affine SDE ``dx = (f + g u) dt + sigma noise dW`` with running cost ``q + r |u|^2``.

    Hook: :meth:`make_system` (required); optionally :meth:`states`. The HJB check runs only when the system's
    ``analytic_exact`` is true (for the benchmark problems: sigma = 0, and r = 1 for luo2d; always for
    :class:`~sdeoc_torch.systems.LinearSDE`): add a subclass built with those parameters to cover it.
    """

    batch_size: ClassVar[int] = 16
    #: max over states of |HJB residual| / (sum of the magnitudes of its terms)
    hjb_rtol: ClassVar[float] = 1e-8
    #: analytic_policy vs the Hamiltonian minimiser -(1/2r) g' grad V, relative to max |u|
    policy_rtol: ClassVar[float] = 1e-10
    linearization_atol: ClassVar[float] = 1e-12

    # ------------------------------------------------------------------ hooks
    def make_system(self) -> ControlAffineSDE:
        """The system under test. Called afresh by every check."""
        raise NotImplementedError(f"{type(self).__name__} must implement make_system()")

    def states(self, system: ControlAffineSDE, num: int | None = None, seed: int = 0) -> Tensor:
        """``(num, n)`` float64 states uniform in the system's box (default the whole box)."""
        gen = torch.Generator().manual_seed(seed)
        return system.sample_box(self.batch_size if num is None else num, generator=gen)

    def _inputs(self, system: ControlAffineSDE, num: int, seed: int) -> Tensor:
        gen = torch.Generator().manual_seed(seed)
        return 2.0 * torch.rand(num, system.m, generator=gen, dtype=F64) - 1.0

    # ------------------------------------------------------------------ checks
    def test_dimensions_and_parameters(self) -> None:
        s = self.make_system()
        assert isinstance(s, ControlAffineSDE), f"a system is a ControlAffineSDE, got {type(s).__name__}"
        for name in ("n", "m", "p"):
            v = getattr(s, name)
            assert isinstance(v, int) and v >= 1, f"{name} must be an int >= 1, got {v!r}"
        assert s.sigma >= 0.0 and s.r > 0.0, f"need sigma >= 0 and r > 0, got sigma={s.sigma}, r={s.r}"

    def test_box(self) -> None:
        s = self.make_system()
        box = s.box
        assert isinstance(box, Tensor) and box.dtype == F64, f"box must be a float64 tensor, got {box!r}"
        assert box.shape == (s.n, 2), f"box must be (n, 2) = ({s.n}, 2), got {tuple(box.shape)}"
        assert bool(torch.isfinite(box).all()) and bool((box[:, 0] < box[:, 1]).all()), f"need low < high: {box}"

    def test_hook_shapes_and_dtype(self) -> None:
        s = self.make_system()
        x = self.states(s)
        B = x.shape[0]
        for name, shape in (("f", (B, s.n)), ("g", (B, s.n, s.m)), ("noise", (B, s.n, s.p)), ("q", (B,))):
            out = getattr(s, name)(x)
            assert tuple(out.shape) == shape, f"{name}(x): shape {tuple(out.shape)}, want {shape}"
            assert out.dtype == F64, f"{name}(x): dtype {out.dtype} for float64 states"
            assert bool(torch.isfinite(out).all()), f"{name}(x) is not finite on states in the box"

    def test_q_nonnegative_and_zero_at_origin(self) -> None:
        s = self.make_system()
        q = s.q(self.states(s, 4 * self.batch_size, seed=1))
        assert float(q.min()) >= 0.0, f"q must be >= 0, got min {float(q.min()):.3g}"
        q0 = s.q(torch.zeros(1, s.n, dtype=F64))
        assert float(q0[0]) == 0.0, f"q(0) must be 0, got {float(q0[0])!r}"

    def test_drift_is_f_plus_g_u(self) -> None:
        s = self.make_system()
        x = self.states(s, seed=2)
        u = self._inputs(s, x.shape[0], seed=3)
        ref = s.f(x) + torch.einsum("bnm,bm->bn", s.g(x), u)
        torch.testing.assert_close(s.drift(x, u), ref, rtol=1e-14, atol=1e-14)

    def test_diffusion_and_running_cost(self) -> None:
        s = self.make_system()
        x = self.states(s, seed=4)
        u = self._inputs(s, x.shape[0], seed=5)
        torch.testing.assert_close(s.diffusion(x), s.sigma * s.noise(x), rtol=1e-14, atol=0.0)
        torch.testing.assert_close(s.running_cost(x, u), s.q(x) + s.r * (u * u).sum(1), rtol=1e-14, atol=1e-14)

    def test_linearization_matches_autograd(self) -> None:
        s = self.make_system()
        A, B = s.linearization()
        assert A.shape == (s.n, s.n) and B.shape == (s.n, s.m), f"A {tuple(A.shape)}, B {tuple(B.shape)}"
        x0 = torch.zeros(s.n, dtype=F64)
        A_ref = ad_jacobian(lambda z: s.f(z.unsqueeze(0)).squeeze(0), x0)
        B_ref = s.g(x0.unsqueeze(0)).squeeze(0)
        torch.testing.assert_close(A, A_ref, rtol=0.0, atol=self.linearization_atol)
        torch.testing.assert_close(B, B_ref, rtol=0.0, atol=self.linearization_atol)

    @pytest.mark.parametrize("method", ["drift", "diffusion", "running_cost"])
    @pytest.mark.parametrize("bad", ["wrong_n", "nan", "int"])
    def test_bad_state_raises(self, method: str, bad: str) -> None:
        s = self.make_system()
        if bad == "wrong_n":
            x = torch.zeros(3, s.n + 1, dtype=F64)
        elif bad == "nan":
            x = self.states(s, 3, seed=6)
            x[1, 0] = float("nan")
        else:
            x = torch.zeros(3, s.n, dtype=torch.long)
        args = (x,) if method == "diffusion" else (x, torch.zeros(3, s.m, dtype=F64))
        with pytest.raises(ValidationError):
            getattr(s, method)(*args)

    @pytest.mark.parametrize("method", ["drift", "running_cost"])
    @pytest.mark.parametrize("bad", ["shape", "nan"])
    def test_bad_input_u_raises(self, method: str, bad: str) -> None:
        s = self.make_system()
        x = self.states(s, 3, seed=6)
        if bad == "shape":
            u = torch.zeros(2, s.m + 1, dtype=F64)
        else:
            u = torch.zeros(3, s.m, dtype=F64)
            u[0, -1] = float("nan")
        with pytest.raises(ValidationError):
            getattr(s, method)(x, u)

    def test_analytic_policy_minimises_hamiltonian(self) -> None:
        s = self.make_system()
        if not s.analytic_exact:
            pytest.skip(f"{s.name}: analytic_exact is False for these parameters")
        x = self.states(s, seed=7)
        terms = hjb_terms(s, x)
        u = s.analytic_policy(x)
        assert u.shape == (x.shape[0], s.m), f"analytic_policy: shape {tuple(u.shape)}"
        u_min = -torch.einsum("bnm,bn->bm", s.g(x), terms["grad"]) / (2.0 * s.r)
        tol = self.policy_rtol * max(1.0, float(u_min.abs().max()))
        torch.testing.assert_close(u, u_min, rtol=0.0, atol=tol)

    def test_analytic_solution_solves_hjb(self) -> None:
        s = self.make_system()
        if not s.analytic_exact:
            pytest.skip(f"{s.name}: analytic_exact is False for these parameters")
        x = self.states(s, seed=8)
        terms = hjb_terms(s, x)
        parts = [terms[k] for k in ("q", "grad_f", "grad_gu", "control", "generator", "rho")]
        residual = torch.stack(parts).sum(0)
        scale = torch.stack(parts).abs().sum(0).clamp_min(torch.finfo(F64).tiny)
        worst = float((residual.abs() / scale).max())
        assert worst <= self.hjb_rtol, f"{s.name}: relative HJB residual {worst:.3g} > {self.hjb_rtol:g}"
