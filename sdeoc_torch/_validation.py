"""Input checks shared by the public entry points. Each raises ValidationError naming the argument."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from .errors import ValidationError

__all__ = ["as_states", "as_box", "check_positive", "check_int", "check_finite", "check_device"]


def check_finite(t: torch.Tensor, name: str) -> None:
    """Raise if ``t`` holds NaN or inf; the message counts the bad rows (first dim).

    A tensor on the ``meta`` device has no values, so there is nothing to check (shape-only tracing passes)."""
    if t.device.type == "meta":
        return
    if t.is_floating_point() and not bool(torch.isfinite(t).all()):
        bad = ~torch.isfinite(t)
        rows = int(bad.reshape(bad.shape[0], -1).any(dim=1).sum()) if t.dim() > 0 else 1
        raise ValidationError(f"{name} contains NaN or inf in {rows} of {t.shape[0] if t.dim() else 1} rows")


def check_device(t: torch.Tensor, device: torch.device, name: str, where: str) -> None:
    """Raise if ``t`` is not on ``device``; ``where`` says what lives there (e.g. "the accumulator's sums").

    Used where inputs are combined with state that cannot follow them (running sums, a second matrix), so the
    caller gets the argument and both devices instead of a kernel's "Expected all tensors to be on the same
    device"."""
    if t.device != torch.device(device):
        raise ValidationError(
            f"{name} is on device {t.device}, {where} on {device}: move it first ({name}.to({str(device)!r}))"
        )


def as_states(
    x: torch.Tensor,
    n: int | None = None,
    name: str = "x",
    dtype: torch.dtype | None = None,
    allow_empty: bool = False,
) -> torch.Tensor:
    """Check a batch of states ``(B, n)``: a floating tensor, 2-D, ``n`` columns, finite.

    Returns ``x`` (cast to ``dtype`` when given). Integer tensors are rejected rather than cast
    silently, since they almost always mean a mistake upstream.
    """
    if not isinstance(x, torch.Tensor):
        raise ValidationError(f"{name} must be a torch.Tensor of shape (B, n), got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValidationError(f"{name} must be a floating tensor, got dtype {x.dtype}")
    if x.dim() != 2:
        raise ValidationError(f"{name} must have shape (B, n), got {tuple(x.shape)}")
    if n is not None and x.shape[1] != n:
        raise ValidationError(f"{name} must have n = {n} columns, got shape {tuple(x.shape)}")
    if x.shape[0] == 0 and not allow_empty:
        raise ValidationError(f"{name} is empty (shape {tuple(x.shape)})")
    check_finite(x, name)
    return x if dtype is None else x.to(dtype)


def as_box(box: torch.Tensor | Sequence, n: int | None = None, name: str = "box") -> torch.Tensor:
    """Normalise a box to a float64 tensor ``(n, 2)`` of ``[low, high]`` rows, with low < high, finite.

    Accepts ``(n, 2)`` nested sequences/tensors, or a pair ``(low, high)`` for a 1-D box.
    """
    try:
        b = torch.as_tensor(box, dtype=torch.float64)
    except (TypeError, ValueError) as e:
        raise ValidationError(f"{name} must be numeric of shape (n, 2): {e}") from None
    if b.dim() == 1 and b.numel() == 2:
        b = b.reshape(1, 2)
    if b.dim() != 2 or b.shape[1] != 2 or b.shape[0] == 0:
        raise ValidationError(f"{name} must have shape (n, 2) with rows [low, high], got {tuple(b.shape)}")
    if n is not None and b.shape[0] != n:
        raise ValidationError(f"{name} must have n = {n} rows, got {b.shape[0]}")
    if not bool(torch.isfinite(b).all()):
        raise ValidationError(f"{name} must be finite, got {b.tolist()}")
    if not bool((b[:, 0] < b[:, 1]).all()):
        raise ValidationError(f"{name} must have low < high in every row (empty or inverted), got {b.tolist()}")
    return b


def check_positive(value: float, name: str, allow_zero: bool = False) -> float:
    """Return ``float(value)`` if it is finite and > 0 (>= 0 with ``allow_zero``)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValidationError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValidationError(f"{name} must be finite and {bound}, got {value!r}")
    return v


def check_int(value: int | float, name: str, minimum: int = 1) -> int:
    """Return ``int(value)`` if it is an integer (or integral float like 5e3) >= ``minimum``."""
    if isinstance(value, bool):
        raise ValidationError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if not isinstance(value, int):
        raise ValidationError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValidationError(f"{name} must be >= {minimum}, got {value}")
    return value
