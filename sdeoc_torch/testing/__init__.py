"""Reusable contract tests for bases, systems and data sources (needs pytest: ``pip install sdeoc_torch[dev]``).

A user who writes a basis, a system or a data source subclasses the matching contract in a test module and
implements one hook; pytest then runs every check of the contract on it, the same checks the library's own classes
pass (``tests/testing/test_contracts.py``). The contracts are plain classes whose names do not start with ``Test``, so
pytest collects only the subclasses (name those ``Test...``). Do not give a subclass an ``__init__``.

Example, for a user's basis::

    # tests/test_my_basis.py
    import torch
    from sdeoc_torch.bases import Basis
    from sdeoc_torch.testing import BasisContract

    class Bumps(Basis):  # psi_k(x) = 1 / (1 + |x - c_k|^2)
        def __init__(self, centers):
            super().__init__()
            self.register_buffer("centers", torch.as_tensor(centers, dtype=torch.float64))

        n = property(lambda self: self.centers.shape[1])
        K = property(lambda self: self.centers.shape[0])

        def _features(self, x):
            return 1.0 / (1.0 + ((x[:, None, :] - self.centers) ** 2).sum(-1))

        def _spec_args(self):
            return {"centers": self.centers.tolist()}

    class TestBumps(BasisContract):
        nonnegative = True  # also check psi >= 0

        def make_basis(self):
            return Bumps([[0.0, 0.0], [0.5, -0.5], [-1.0, 1.0]])

Checks whose method the class lacks (here ``jacobian``, ``hessian``, ``gram``, ``integral``) are skipped, not
failed; a method that raises NotImplementedError counts as absent.

**BasisContract** (hook ``make_basis() -> basis``; points uniform in ``point_range`` per coordinate):

* ``n``, ``K`` are ints >= 1; ``forward`` maps ``(B, n)`` float64 to ``(B, K)`` float64, ``jacobian`` to
  ``(B, K, n)``, ``hessian`` to ``(B, K, n, n)``; values are finite.
* ``nonnegative = True`` on the test class: values >= 0.
* Batch consistency: rows evaluated one by one, or in two batches, equal one batch (``batch_rtol = 1e-13``).
* ``jacobian`` / ``hessian`` equal ``torch.autograd.functional.jacobian`` of ``forward`` (``derivative_rtol =
  1e-10``, ``derivative_atol = 1e-12``).
* ``spec()`` survives ``json.dumps`` / ``json.loads`` and :func:`sdeoc_torch.bases.basis_from_spec` rebuilds the
  same class, sizes, trainable parameter names and values (``spec_rtol = 1e-14``).
* Bad input raises :class:`~sdeoc_torch.errors.ValidationError` in ``forward``, ``jacobian`` and ``hessian``: wrong
  number of columns, a NaN, an integer tensor, a 1-D tensor.
* ``gram(box)``, ``integral(box)`` and ``integral_quadratic(Q, box)`` equal a tensor-product composite
  Gauss-Legendre estimate over ``quadrature_box`` (default the point box) to ``quadrature_rtol = 1e-8`` times the
  largest entry; over ``R^n`` (``box=None``) as well when :meth:`~BasisContract.whole_space_box` gives a box
  holding all the mass. ``make_quadrature_basis()`` supplies a smaller basis; ``quadrature = False`` skips these
  checks for bases where quadrature is too expensive.

**SystemContract** (hook ``make_system() -> ControlAffineSDE``; states uniform in ``system.box``):

* ``n``, ``m``, ``p`` ints >= 1, ``sigma >= 0``, ``r > 0``; ``box`` float64 ``(n, 2)`` with low < high.
* ``f (B, n)``, ``g (B, n, m)``, ``noise (B, n, p)``, ``q (B,)``, float64 and finite; ``q >= 0``, ``q(0) == 0``.
* ``drift(x, u) == f + g u``, ``diffusion == sigma noise``, ``running_cost == q + r |u|^2``.
* ``linearization()`` equals the autograd Jacobian of ``f`` and ``g`` at 0.
* ``drift`` / ``diffusion`` / ``running_cost`` raise ValidationError for a wrong ``n``, a NaN, an integer tensor,
  a wrongly shaped ``u`` and a NaN in ``u``.
* When ``analytic_exact`` is true: ``analytic_policy`` is the Hamiltonian minimiser ``-(1/2r) g' grad V`` and
  ``q + grad V'(f + g u) + r |u|^2 + (1/2) tr(D D' V'') - rho`` vanishes to ``hjb_rtol = 1e-8`` of the sum of the
  terms' magnitudes (autograd derivatives of ``analytic_value``; ``rho`` = the system's ``average_cost_rate``,
  0 when it has none). The benchmark problems are exact only for sigma = 0 (and luo2d only for r = 1), so test a
  ``sigma=0`` instance as well.

**DataSourceContract** (hook ``make_source(max_chunk_elements=None, sigma=None)``, a fixed seed; for
:class:`~sdeoc_torch.data.OneStepSampler` or anything with its chunk API):

* The chunks cover every (state, realisation) pair exactly once, ``chunks()`` yields ``n_chunks()`` chunks, each
  chunk's ``x`` is ``initial_states()[state_slice]`` and holds at most ``max_chunk_elements`` successor entries.
* ``chunk(i)`` (in any order) equals the i-th chunk of ``chunks()``.
* Two builds with the same seed give bit-identical data; so do the chunk sizes ``chunk_sizes``.
* Successors are finite; with ``sigma = 0`` and ``inputs="zero"`` every successor is ``x + dt f(x)``.
"""

from __future__ import annotations

import pytest

# before the submodules load: pytest then explains a failed check with the values involved, as in a test file
pytest.register_assert_rewrite(*(f"{__name__}.{m}" for m in ("basis_contract", "data_contract", "system_contract")))

from .basis_contract import BasisContract  # noqa: E402
from .data_contract import Assembled, DataSourceContract, assemble  # noqa: E402
from .system_contract import SystemContract, hjb_terms  # noqa: E402

__all__ = ["BasisContract", "SystemContract", "DataSourceContract", "assemble", "Assembled", "hjb_terms"]
