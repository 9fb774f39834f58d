"""Basis dictionaries ``Psi : R^n -> R^K`` as :class:`torch.nn.Module` s.

Two families:

* :class:`GaussianRBF` -- non-negative Gaussian bumps for the Perron-Frobenius (density) side, with closed forms for
  ``Lambda = int Psi Psi'``, ``int_box Psi`` and ``int_box x'Qx Psi``.
* :class:`Monomials` -- graded-lex monomials for the Koopman side (policy iteration), with the coefficient vector of
  a quadratic form.

Every basis maps ``x: (B, n) -> (B, K)``, has analytic :meth:`Basis.jacobian` ``(B, K, n)`` and
:meth:`Basis.hessian` ``(B, K, n, n)``, and serialises to a JSON-able dict (:meth:`Basis.spec`, rebuilt by
:meth:`Basis.from_spec` / :func:`basis_from_spec`) so a basis can be saved without pickle.

**Gaussian width convention.** ``psi_k(x) = exp(-sum_d (x_d - c_kd)^2 / (2 s_kd^2))``: ``s`` is a standard deviation.
The authors' code uses ``exp(-|x - c|^2 / sigma^2)``, i.e. ``sigma_authors = sqrt(2) s``; convert with
:func:`width_from_authors_sigma`.
"""

from .base import Basis, basis_from_spec, inverse_softplus, width_from_authors_sigma
from .monomials import Monomials
from .rbf import GaussianRBF
from .spacing import centre_spacing, centres_box

__all__ = [
    "Basis",
    "GaussianRBF",
    "Monomials",
    "basis_from_spec",
    "centre_spacing",
    "centres_box",
    "width_from_authors_sigma",
    "inverse_softplus",
]

# The package is the classes' public address: artifacts and pickles name a class by its __module__, and files
# written before the package split name "sdeoc_torch.bases.GaussianRBF".
for _cls in (Basis, GaussianRBF, Monomials):
    _cls.__module__ = __name__
del _cls
