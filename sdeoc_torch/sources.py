"""Where one-step data come from: the designed sampler of a simulator, built from a :class:`DataDesign`.

Every consumer of designed data (``estimate_generators``, the P-F and KPI pipelines, the learned basis, the local
LQR fit) builds its sampler here, so the same design gives the same states, box and noise everywhere.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ._validation import as_box
from .data import OneStepSampler
from .errors import ValidationError
from .options import DataDesign

__all__ = ["sampling_box", "design_sampler"]


def sampling_box(system: Any, design: DataDesign, basis: Any = None, box: Any = None) -> Tensor | None:
    """The box of the initial states: ``box`` (default: the system's box, or with a margin the basis centres'
    hull), widened by ``design.margin`` times the largest basis width on every side. None means the system's box.
    """
    out = None if box is None else as_box(box, system.n, "box").to(torch.float64)
    if design.margin == 0:
        return out
    if basis is None or not hasattr(basis, "widths") or not hasattr(basis, "centers"):
        raise ValidationError("design.margin is measured in basis widths: it needs a basis with centers and widths "
                              f"(got {type(basis).__name__}); set design.margin = 0")
    if out is None:
        c = basis.centers.detach().to(torch.float64)
        out = torch.stack([c.min(0).values, c.max(0).values], 1)
    pad = design.margin * float(basis.widths.detach().max())
    return out + torch.tensor([-pad, pad], dtype=torch.float64)


def design_sampler(system: Any, design: DataDesign, basis: Any = None, box: Any = None, *,
                   n_states: int | None = None, states: Tensor | str | None = None,
                   device: torch.device | str | None = None, dtype: torch.dtype = torch.float64) -> OneStepSampler:
    """The :class:`OneStepSampler` of ``design`` on :func:`sampling_box` (``n_states``, ``states``: overrides of
    the design's count and state design, e.g. an explicit ``(N, n)`` tensor)."""
    if not isinstance(design, DataDesign):
        raise ValidationError(f"design must be a DataDesign, got {type(design).__name__}")
    if n_states is None and not isinstance(states, Tensor):
        n_states = design.n_states
    return OneStepSampler(system, design.dt, n_states, design.n_realizations,
                          states=design.states if states is None else states,
                          seed=design.seed, max_chunk_elements=design.max_chunk_elements, dtype=dtype,
                          device=device, box=sampling_box(system, design, basis, box))
