"""The basis contract: checks every dictionary ``Psi : R^n -> R^K`` of sdeoc_torch must pass.

Subclass :class:`BasisContract` as ``class TestMyBasis(BasisContract)`` and implement :meth:`~BasisContract.make_basis`;
see :mod:`sdeoc_torch.testing` for the list of checks and an example. Needs pytest.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import pytest
import torch
from torch import Tensor, nn
from torch.autograd.functional import jacobian as ad_jacobian

from sdeoc_torch.bases import Basis, basis_from_spec
from sdeoc_torch.errors import ValidationError

from ._quadrature import box_rule, uniform_points

__all__ = ["BasisContract"]

F64 = torch.float64


def _method_or_skip(basis: nn.Module, name: str) -> Callable[..., Any]:
    fn = getattr(basis, name, None)
    if fn is None or not callable(fn):
        pytest.skip(f"{type(basis).__name__} has no {name}()")
    return fn


def _call_or_skip(basis: nn.Module, name: str, *args: Any) -> Any:
    """``basis.name(*args)``; the check is skipped when the basis lacks the method or leaves it unimplemented."""
    fn = _method_or_skip(basis, name)
    try:
        return fn(*args)
    except NotImplementedError:
        pytest.skip(f"{type(basis).__name__}.{name}() is not implemented")


def _close(got: Tensor, want: Tensor, rtol: float, atol: float, what: str) -> None:
    torch.testing.assert_close(got, want, rtol=rtol, atol=atol, msg=lambda m: f"{what}: {m}")


class BasisContract:
    """Checks for a basis (``nn.Module`` with ``.n``, ``.K``, ``forward (B, n) -> (B, K)``).

    Hook: :meth:`make_basis` (required); optionally :meth:`make_quadrature_basis`, :meth:`point_box`,
    :meth:`quadrature_box`, :meth:`whole_space_box`. Class attributes tune the checks (tolerances below are the
    defaults the library's bases meet).
    """

    #: values must be >= 0 (Perron-Frobenius bases: densities are non-negative combinations)
    nonnegative: ClassVar[bool] = False
    #: compare gram/integral/integral_quadratic with quadrature (turn off for bases where that is too expensive)
    quadrature: ClassVar[bool] = True
    #: entries within ``quadrature_rtol * max |entry|`` of the Gauss-Legendre estimate
    quadrature_rtol: ClassVar[float] = 1e-8
    #: interval the test points are drawn from in every coordinate (see :meth:`point_box`)
    point_range: ClassVar[tuple[float, float]] = (-1.0, 1.0)
    batch_size: ClassVar[int] = 7
    #: analytic jacobian/hessian vs autograd
    derivative_rtol: ClassVar[float] = 1e-10
    derivative_atol: ClassVar[float] = 1e-12
    #: rows one by one vs one batch (matmul blocking may move the last bits)
    batch_rtol: ClassVar[float] = 1e-13
    batch_atol: ClassVar[float] = 1e-14
    #: rebuilt from spec vs original (widths stored through softplus may move by an ulp)
    spec_rtol: ClassVar[float] = 1e-14
    spec_atol: ClassVar[float] = 1e-15

    # ------------------------------------------------------------------ hooks
    def make_basis(self) -> Basis:
        """The basis under test (float64). Called afresh by every check."""
        raise NotImplementedError(f"{type(self).__name__} must implement make_basis()")

    def make_quadrature_basis(self) -> Basis:
        """A small basis for the quadrature checks (default :meth:`make_basis`); keep K and n small."""
        return self.make_basis()

    def point_box(self, basis: Basis) -> list[list[float]]:
        """Box ``(n, 2)`` the test points are drawn from (default ``point_range`` in every coordinate)."""
        return [list(self.point_range)] * int(basis.n)

    def quadrature_box(self, basis: Basis) -> list[list[float]]:
        """Box of the ``gram(box)`` / ``integral(box)`` checks (default :meth:`point_box`)."""
        return self.point_box(basis)

    def whole_space_box(self, basis: Basis) -> Sequence | None:
        """A box holding all but a negligible part of every feature's mass, to check ``gram()`` / ``integral()``
        over ``R^n`` (``box=None``) by quadrature; None (default) skips those (only decaying bases have one)."""
        return None

    def quadrature_rule(self, n: int) -> tuple[int, int]:
        """``(panels, order)`` per dimension of the composite Gauss-Legendre rule (``(panels * order)^n`` points)."""
        return {1: (64, 10), 2: (12, 10), 3: (4, 10)}.get(n, (2, 6))

    # ------------------------------------------------------------------ helpers
    def points(self, basis: Basis, num: int | None = None, seed: int = 0) -> Tensor:
        """``(num, n)`` float64 test points uniform in :meth:`point_box`."""
        return uniform_points(self.point_box(basis), self.batch_size if num is None else num, seed)

    def _rule(self, basis: Basis, box: Sequence) -> tuple[Tensor, Tensor, Tensor]:
        panels, order = self.quadrature_rule(int(basis.n))
        pts, wts = box_rule(box, panels, order)
        with torch.no_grad():
            psi = basis(pts)
        return pts, wts, psi

    def _quadrature_boxes(self, basis: Basis) -> list[tuple[str, Sequence | None, Sequence]]:
        """``(label, box passed to the basis, box integrated over)`` for the box and, when given, R^n."""
        if not self.quadrature:
            pytest.skip(f"{type(self).__name__}.quadrature is False")
        box = self.quadrature_box(basis)
        cases: list[tuple[str, Sequence | None, Sequence]] = [(f"box {box}", box, box)]
        whole = self.whole_space_box(basis)
        if whole is not None:
            cases.append(("R^n", None, whole))
        return cases

    # ------------------------------------------------------------------ checks
    def test_sizes_are_positive_ints(self) -> None:
        basis = self.make_basis()
        assert isinstance(basis, nn.Module), f"a basis is an nn.Module, got {type(basis).__name__}"
        assert isinstance(basis.n, int) and basis.n >= 1, f"n must be an int >= 1, got {basis.n!r}"
        assert isinstance(basis.K, int) and basis.K >= 1, f"K must be an int >= 1, got {basis.K!r}"

    def test_shapes_and_float64_preserved(self) -> None:
        basis = self.make_basis()
        x = self.points(basis)
        B, n, K = x.shape[0], basis.n, basis.K
        out = basis(x)
        assert out.shape == (B, K) and out.dtype == F64, f"forward: {tuple(out.shape)} {out.dtype}, want {(B, K)}"
        for name, shape in (("jacobian", (B, K, n)), ("hessian", (B, K, n, n))):
            fn = getattr(basis, name, None)
            if fn is None:
                continue
            try:
                d = fn(x)
            except NotImplementedError:
                continue
            assert d.shape == shape and d.dtype == F64, f"{name}: {tuple(d.shape)} {d.dtype}, want {shape} float64"

    def test_values_finite(self) -> None:
        basis = self.make_basis()
        out = basis(self.points(basis, 4 * self.batch_size, seed=1))
        assert bool(torch.isfinite(out).all()), "forward returned NaN or inf on points in the box"

    def test_nonnegative(self) -> None:
        if not self.nonnegative:
            pytest.skip("nonnegative is False for this basis")
        basis = self.make_basis()
        out = basis(self.points(basis, 4 * self.batch_size, seed=2))
        low = float(out.detach().min())
        assert low >= 0.0, f"a non-negative basis returned {low:.3g}"

    @pytest.mark.parametrize("method", ["forward", "jacobian", "hessian"])
    def test_batch_consistency(self, method: str) -> None:
        basis = self.make_basis()
        fn = basis if method == "forward" else _method_or_skip(basis, method)
        x = self.points(basis, seed=3)
        try:
            batched = fn(x)
        except NotImplementedError:
            pytest.skip(f"{method} is not implemented")
        rows = torch.cat([fn(x[i : i + 1]) for i in range(x.shape[0])])
        _close(rows, batched, self.batch_rtol, self.batch_atol, f"{method}: rows one by one vs batched")
        split = torch.cat([fn(x[:2]), fn(x[2:])])
        _close(split, batched, self.batch_rtol, self.batch_atol, f"{method}: two batches vs one")

    def test_jacobian_matches_autograd(self) -> None:
        basis = self.make_basis()
        x = self.points(basis, 3, seed=4)
        J = _call_or_skip(basis, "jacobian", x)
        for b in range(x.shape[0]):
            ref = ad_jacobian(lambda z: basis(z[None])[0], x[b], vectorize=True)  # (K, n)
            _close(J[b].detach(), ref.detach(), self.derivative_rtol, self.derivative_atol, f"jacobian at x[{b}]")

    def test_hessian_matches_autograd(self) -> None:
        basis = self.make_basis()
        x = self.points(basis, 3, seed=5)
        H = _call_or_skip(basis, "hessian", x)

        def grad(z: Tensor) -> Tensor:
            return ad_jacobian(lambda w: basis(w[None])[0], z, create_graph=True, vectorize=True)

        for b in range(x.shape[0]):
            ref = ad_jacobian(grad, x[b], vectorize=True)  # (K, n, n)
            _close(H[b].detach(), ref.detach(), self.derivative_rtol, self.derivative_atol, f"hessian at x[{b}]")

    def test_spec_round_trip(self) -> None:
        basis = self.make_basis()
        spec = _call_or_skip(basis, "spec")
        # through JSON: a spec must be saveable as text, not just as a Python dict
        spec = json.loads(json.dumps(spec))
        other = basis_from_spec(spec)
        assert type(other) is type(basis), f"rebuilt {type(other).__name__}, want {type(basis).__name__}"
        assert (other.n, other.K) == (basis.n, basis.K), "rebuilt basis has other sizes"
        names = sorted(n for n, _ in basis.named_parameters())
        assert sorted(n for n, _ in other.named_parameters()) == names, "trainable parameters differ after rebuild"
        x = self.points(basis, seed=6)
        with torch.no_grad():
            _close(other(x), basis(x), self.spec_rtol, self.spec_atol, "values after basis_from_spec(spec())")

    @pytest.mark.parametrize("method", ["forward", "jacobian", "hessian"])
    @pytest.mark.parametrize("bad", ["wrong_n", "nan", "int", "one_dim"])
    def test_bad_input_raises(self, method: str, bad: str) -> None:
        basis = self.make_basis()
        fn = basis if method == "forward" else _method_or_skip(basis, method)
        n = basis.n
        if bad == "wrong_n":
            x = torch.zeros(3, n + 1, dtype=F64)
        elif bad == "nan":
            x = self.points(basis, 3, seed=7)
            x[1, -1] = float("nan")
        elif bad == "int":
            x = torch.zeros(3, n, dtype=torch.long)
        else:
            x = torch.zeros(n, dtype=F64)
        with pytest.raises(ValidationError):
            fn(x)

    def test_gram_matches_quadrature(self) -> None:
        basis = self.make_quadrature_basis()
        _method_or_skip(basis, "gram")
        for label, arg, over in self._quadrature_boxes(basis):
            got = _call_or_skip(basis, "gram", arg).detach()
            _, wts, psi = self._rule(basis, over)
            ref = psi.t() @ (wts[:, None] * psi)
            tol = self.quadrature_rtol * float(ref.abs().max())
            _close(got, ref, 0.0, tol, f"gram over {label} vs Gauss-Legendre")
            _close(got, got.t(), 0.0, tol, f"gram over {label} is symmetric")

    def test_integral_matches_quadrature(self) -> None:
        basis = self.make_quadrature_basis()
        _method_or_skip(basis, "integral")
        for label, arg, over in self._quadrature_boxes(basis):
            got = _call_or_skip(basis, "integral", arg).detach()
            _, wts, psi = self._rule(basis, over)
            ref = wts @ psi
            _close(got, ref, 0.0, self.quadrature_rtol * float(ref.abs().max()), f"integral over {label}")

    def test_integral_quadratic_matches_quadrature(self) -> None:
        basis = self.make_quadrature_basis()
        _method_or_skip(basis, "integral_quadratic")
        n = basis.n
        # a full symmetric positive definite Q, so off-diagonal moments are exercised too
        Q = 2.0 * torch.eye(n, dtype=F64) + 0.3 * (torch.ones(n, n, dtype=F64) - torch.eye(n, dtype=F64))
        for label, arg, over in self._quadrature_boxes(basis):
            got = _call_or_skip(basis, "integral_quadratic", Q, arg).detach()
            pts, wts, psi = self._rule(basis, over)
            ref = (wts * torch.einsum("pi,ij,pj->p", pts, Q, pts)) @ psi
            _close(got, ref, 0.0, self.quadrature_rtol * float(ref.abs().max()), f"integral_quadratic over {label}")
