"""What Koopman policy iteration returns: the policy and value modules and the per-iteration record."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from .._validation import as_states
from ..artifacts import save_controller, save_value
from ..bases import Basis
from ..errors import DivergenceError, ValidationError
from ..unchecked import CheckedModule
from .checked import basis_features

__all__ = ["KPIHistory", "KPIResult", "PolynomialPolicy", "ValueFunction"]


class PolynomialPolicy(CheckedModule):
    """Feedback law ``u = Phi(x)' C``: ``x: (B, n) -> (B, m)``.

    Holds the basis (an ``nn.Module``) and the coefficient buffer ``coef`` ``(K, m)``. Saved without pickle by
    :meth:`save` (basis spec + state_dict through :mod:`sdeoc_torch.artifacts`). :meth:`unchecked` skips the
    input checks.
    """

    coef: Tensor

    def __init__(self, basis: Basis, coef: Tensor) -> None:
        super().__init__()
        if not isinstance(basis, Basis):
            raise ValidationError(f"basis must be a sdeoc_torch Basis, got {type(basis).__name__}")
        if not isinstance(coef, Tensor) or not coef.is_floating_point():
            raise ValidationError("coef must be a floating tensor of shape (K, m)")
        if coef.dim() == 1:
            coef = coef[:, None]
        if coef.dim() != 2 or coef.shape[0] != basis.K:
            raise ValidationError(f"coef must have shape (K, m) with K = {basis.K}, got {tuple(coef.shape)}")
        if not bool(torch.isfinite(coef).all()):
            raise ValidationError("coef contains NaN or inf")
        self.basis = basis
        self.register_buffer("coef", coef.detach().clone())

    @property
    def n(self) -> int:
        return self.basis.n

    @property
    def m(self) -> int:
        return int(self.coef.shape[1])

    def forward(self, x: Tensor) -> Tensor:
        """``x: (B, n) -> (B, m)``; computed in the coefficient dtype on ``x``'s device, returned in ``x``'s dtype."""
        if self.checks_inputs:
            x = as_states(x, self.n, "x")
        psi = basis_features(self.basis, x.to(self.coef.dtype), self.checks_inputs)
        return (psi @ self.coef.to(x.device)).to(x.dtype)

    def save(self, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
        """Save without pickle (:func:`sdeoc_torch.artifacts.save_controller`: basis spec + state_dict, checked by
        a reload); load with :func:`sdeoc_torch.artifacts.load_controller`."""
        x = torch.zeros(2, self.n, dtype=self.coef.dtype, device=self.coef.device)
        x[1] = 0.5
        return save_controller(self, path, metadata=metadata, example_input=x)


class ValueFunction(CheckedModule):
    """Value function ``V(x) = Phi(x)' W``: ``x: (B, n) -> (B,)``; buffer ``W`` ``(K,)``. Saved like the policy."""

    W: Tensor

    def __init__(self, basis: Basis, W: Tensor) -> None:
        super().__init__()
        if not isinstance(basis, Basis):
            raise ValidationError(f"basis must be a sdeoc_torch Basis, got {type(basis).__name__}")
        if not isinstance(W, Tensor) or not W.is_floating_point() or W.shape != (basis.K,):
            raise ValidationError(f"W must be a floating tensor of shape (K,) = ({basis.K},)")
        if not bool(torch.isfinite(W).all()):
            raise ValidationError("W contains NaN or inf")
        self.basis = basis
        self.register_buffer("W", W.detach().clone())

    @property
    def n(self) -> int:
        return self.basis.n

    def forward(self, x: Tensor) -> Tensor:
        """``x: (B, n) -> (B,)`` (on ``x``'s device)."""
        if self.checks_inputs:
            x = as_states(x, self.n, "x")
        return (basis_features(self.basis, x.to(self.W.dtype), self.checks_inputs) @ self.W.to(x.device)).to(x.dtype)

    def gradient(self, x: Tensor) -> Tensor:
        """``grad V``: ``x: (B, n) -> (B, n)``."""
        x = as_states(x, self.n, "x")
        return torch.einsum("bkn,k->bn", self.basis.jacobian(x.to(self.W.dtype)), self.W.to(x.device)).to(x.dtype)

    def save(self, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
        """Save without pickle (:func:`sdeoc_torch.artifacts.save_value`); load with
        :func:`sdeoc_torch.artifacts.load_value`."""
        x = torch.zeros(2, self.n, dtype=self.W.dtype, device=self.W.device)
        x[1] = 0.5
        return save_value(self, path, metadata=metadata, example_input=x)


@dataclass(frozen=True)
class KPIHistory:
    """The per-iteration record of one :meth:`~sdeoc_torch.control.KoopmanPolicyIteration.fit`; ``I`` = number of
    iterations run.

    Attributes:
        values: ``(I, K)`` ``W_i``, the value of policy ``k_i`` (discounted while ``lambdas[i] > 0``).
        policies: ``(I + 1, Kp, m)`` ``k_0 .. k_I`` (``k_0`` = the projected initial policy).
        lambdas, spectral_abscissa, changes, residuals: ``(I,)`` per-iteration discount, max real part of the
            closed-loop spectrum (trivial constant mode removed), relative change of ``W``, relative evaluation
            residual ``|(Lc - lambda I) W + b| / |b|``.
        spectra: list of ``I`` complex tensors, the closed-loop spectrum per iteration.
    """

    values: Tensor
    policies: Tensor
    lambdas: Tensor
    spectral_abscissa: Tensor
    changes: Tensor
    residuals: Tensor
    spectra: list[Tensor]


@dataclass
class KPIResult:
    """Outcome of :meth:`~sdeoc_torch.control.KoopmanPolicyIteration.fit`; ``I`` = number of iterations run.

    Attributes:
        W: ``(K,)`` value coefficients of the last evaluated policy.
        policy_coef: ``(Kp, m)`` coefficients of the returned (last improved) policy.
        history: the per-iteration record (:class:`KPIHistory`); its fields ``values``, ``policies``,
            ``lambdas``, ``spectral_abscissa``, ``changes``, ``residuals`` and ``spectra`` are also readable
            (read-only) as attributes of the result itself.
        converged: the convergence test passed (``lambda = 0`` and ``change < tol``).
        final_spectral_abscissa: of the returned policy's projected closed-loop generator.
        mc: Monte Carlo check of the returned policy (``None`` when ``check.paths = 0``).
        meta: JSON-able data design and options of the run.
    """

    basis: Basis
    policy_basis: Basis
    W: Tensor
    policy_coef: Tensor
    history: KPIHistory
    converged: bool
    final_spectral_abscissa: float
    mc: dict[str, float] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    # The history's fields stay readable under their names from before the grouping (callers, tests, summary()).
    @property
    def values(self) -> Tensor:
        return self.history.values

    @property
    def policies(self) -> Tensor:
        return self.history.policies

    @property
    def lambdas(self) -> Tensor:
        return self.history.lambdas

    @property
    def spectral_abscissa(self) -> Tensor:
        return self.history.spectral_abscissa

    @property
    def changes(self) -> Tensor:
        return self.history.changes

    @property
    def residuals(self) -> Tensor:
        return self.history.residuals

    @property
    def spectra(self) -> list[Tensor]:
        return self.history.spectra

    @property
    def iterations(self) -> int:
        return int(self.values.shape[0])

    def policy(self, i: int = -1) -> PolynomialPolicy:
        """Policy ``k_i`` as an ``nn.Module`` ``(B, n) -> (B, m)`` (default: the returned policy)."""
        return PolynomialPolicy(self.policy_basis, self.policies[i])

    def value_function(self, i: int = -1) -> ValueFunction:
        """Value ``V_i`` as an ``nn.Module`` ``(B, n) -> (B,)`` (default: the last evaluated)."""
        return ValueFunction(self.basis, self.values[i])

    def history_on(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Per-iteration values and policies on states ``x`` ``(B, n)``: ``(V (I, B), U (I + 1, B, m))``."""
        x = as_states(x, self.basis.n, "x").to(self.values.dtype)
        phi = self.basis(x)
        phi_p = self.policy_basis(x)
        return self.values @ phi.T, torch.einsum("bk,ikm->ibm", phi_p, self.policies)

    def summary(self) -> dict[str, Any]:
        """JSON-able summary (lists of floats)."""
        return {
            "iterations": self.iterations,
            "converged": self.converged,
            "W": self.W.tolist(),
            "policy_coef": self.policy_coef.tolist(),
            "lambdas": self.lambdas.tolist(),
            "spectral_abscissa": self.spectral_abscissa.tolist(),
            "changes": self.changes.tolist(),
            "residuals": self.residuals.tolist(),
            "final_spectral_abscissa": self.final_spectral_abscissa,
            "mc": self.mc,
            "value_names": self.basis.names,
            "policy_names": self.policy_basis.names,
        }


@dataclass
class _History:
    """The iterates of one :meth:`KoopmanPolicyIteration.fit`, and the DivergenceError that reports them."""

    policies: list[Tensor]
    values: list[Tensor] = field(default_factory=list)
    lambdas: list[float] = field(default_factory=list)
    abscissae: list[float] = field(default_factory=list)
    changes: list[float] = field(default_factory=list)
    residuals: list[float] = field(default_factory=list)
    spectra: list[Tensor] = field(default_factory=list)

    def record(self, W: Tensor, coef: Tensor, lam: float, s: float, change: float, res: float,
               spec: Tensor) -> None:
        self.values.append(W)
        self.policies.append(coef)
        self.lambdas.append(lam)
        self.abscissae.append(s)
        self.changes.append(change)
        self.residuals.append(res)
        self.spectra.append(spec.detach().cpu())

    def fail(self, msg: str, it: int, spec: Tensor | None, lam: float) -> DivergenceError:
        return DivergenceError(msg, diagnosis={
            "iteration": it,
            "stage": "policy iteration",
            "spectrum": None if spec is None else spec.detach().cpu(),
            "spectral_abscissa": None if spec is None else float(spec.real.max()),
            "lambda": lam,
            "values": torch.stack(self.values) if self.values else None,
            "policies": torch.stack(self.policies),
            "lambdas": list(self.lambdas),
            "spectral_abscissae": list(self.abscissae),
        })
