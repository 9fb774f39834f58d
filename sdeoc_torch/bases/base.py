"""The :class:`Basis` contract, its spec (de)serialisation and the helpers every basis shares."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from .._validation import as_states
from ..errors import ValidationError

__all__ = ["Basis", "basis_from_spec", "width_from_authors_sigma", "inverse_softplus"]

_SQRT2 = math.sqrt(2.0)
_FORMAT_VERSION = 1

TensorLike = Tensor | float | Sequence


def width_from_authors_sigma(sigma: float | Tensor) -> float | Tensor:
    """Authors' width (``exp(-|x-c|^2/sigma^2)``) to ours (``exp(-|x-c|^2/(2 s^2))``): ``s = sigma / sqrt(2)``."""
    return sigma / _SQRT2


def _softplus(raw: Tensor) -> Tensor:
    # logaddexp(raw, 0) = log(1 + e^raw) without the threshold shortcut of F.softplus (which is off by up to e^-20)
    # and with the exact gradient sigmoid(raw) everywhere.
    return torch.logaddexp(raw, torch.zeros((), dtype=raw.dtype, device=raw.device))


def inverse_softplus(s: Tensor) -> Tensor:
    """``raw`` with ``softplus(raw) = s`` for ``s > 0``: ``s + log(1 - e^-s)``, stable for tiny and large ``s``."""
    return s + torch.log(-torch.expm1(-s))


def _as_float_tensor(value: Any, name: str, dtype: torch.dtype, device: torch.device | None) -> Tensor:
    if isinstance(value, Tensor):
        t = value.detach()
        if t.dtype == torch.bool or t.is_complex():
            raise ValidationError(f"{name} must be real-valued, got dtype {t.dtype}")
    else:
        # parse Python numbers / lists as float64 (torch's default float32 would round them before the cast)
        try:
            t = torch.as_tensor(value, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError) as e:
            raise ValidationError(f"{name} must be numeric: {e}") from None
    t = t.to(dtype=dtype, device=device)
    if not bool(torch.isfinite(t).all()):
        raise ValidationError(f"{name} must be finite (no NaN or inf)")
    return t


class Basis(nn.Module):
    """Abstract dictionary ``Psi : R^n -> R^K``.

    Subclasses implement :meth:`_features`, :meth:`_jacobian`, :meth:`_hessian` on validated input and
    :meth:`_spec_args`; the public methods validate ``x`` (floating, ``(B, n)``, finite) first. Outputs follow the
    dtype and device of ``x``.
    """

    _registry: ClassVar[dict[str, type[Basis]]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        Basis._registry[cls.__name__] = cls

    @property
    def n(self) -> int:
        """Input (state) dimension."""
        raise NotImplementedError

    @property
    def K(self) -> int:
        """Number of features."""
        raise NotImplementedError

    @property
    def names(self) -> list[str]:
        """One human-readable name per feature (for logs and plots)."""
        return [f"psi{k + 1}" for k in range(self.K)]

    def forward(self, x: Tensor) -> Tensor:
        """Features. ``x: (B, n) -> (B, K)``."""
        return self._features(as_states(x, self.n, "x"))

    def jacobian(self, x: Tensor) -> Tensor:
        """``J[b, k, i] = d psi_k / d x_i`` at ``x[b]``. ``x: (B, n) -> (B, K, n)``."""
        return self._jacobian(as_states(x, self.n, "x"))

    def hessian(self, x: Tensor) -> Tensor:
        """``H[b, k, i, j] = d^2 psi_k / d x_i d x_j`` at ``x[b]``. ``x: (B, n) -> (B, K, n, n)``."""
        return self._hessian(as_states(x, self.n, "x"))

    def _features(self, x: Tensor) -> Tensor:
        raise NotImplementedError

    def _jacobian(self, x: Tensor) -> Tensor:
        raise NotImplementedError

    def _hessian(self, x: Tensor) -> Tensor:
        raise NotImplementedError

    def _spec_args(self) -> dict[str, Any]:
        raise NotImplementedError

    def spec(self) -> dict[str, Any]:
        """JSON-able description ``{"class", "version", "args"}`` (tensors as nested lists); see :meth:`from_spec`."""
        return {"class": type(self).__name__, "version": _FORMAT_VERSION, "args": self._spec_args()}

    @classmethod
    def from_spec(cls, spec: Mapping[str, Any]) -> Basis:
        """Rebuild a basis from :meth:`spec`. Called on :class:`Basis` it dispatches on ``spec["class"]``."""
        if not isinstance(spec, Mapping) or "class" not in spec or "args" not in spec:
            raise ValidationError("spec must be a mapping with keys 'class' and 'args' (as written by Basis.spec())")
        name = spec["class"]
        target = Basis._registry.get(name) if isinstance(name, str) else None
        if target is None:
            raise ValidationError(f"spec['class'] = {name!r} is not a known basis ({sorted(Basis._registry)})")
        if cls is not Basis and not issubclass(target, cls):
            raise ValidationError(f"spec['class'] = {name!r} is not a {cls.__name__}")
        version = spec.get("version", _FORMAT_VERSION)
        if version != _FORMAT_VERSION:
            raise ValidationError(f"spec['version'] = {version!r} is not supported (expected {_FORMAT_VERSION})")
        args = spec["args"]
        if not isinstance(args, Mapping):
            raise ValidationError("spec['args'] must be a mapping")
        try:
            return target._from_spec_args(dict(args))
        except TypeError as e:
            raise ValidationError(f"spec['args'] do not fit {name}: {e}") from None

    @classmethod
    def _from_spec_args(cls, args: dict[str, Any]) -> Basis:
        return cls(**args)


def basis_from_spec(spec: Mapping[str, Any]) -> Basis:
    """Rebuild any basis from its :meth:`Basis.spec` dict (no pickle involved)."""
    return Basis.from_spec(spec)
