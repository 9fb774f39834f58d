"""Where one-step data come from: the designed sampler of a simulator, built from a :class:`DataDesign`.

Every consumer of designed data (``estimate_generators``, the P-F and KPI pipelines, the learned basis, the local
LQR fit) builds its sampler here, so the same design gives the same states, box and noise everywhere.

Logged data are the other kind of source: a file read by :func:`~sdeoc_torch.transitions.load_transitions`, or a
plant (a system, a Gymnasium environment, a black-box simulator) logged by exploration with
:func:`~sdeoc_torch.collect.collect`, whose registry of source kinds is :data:`~sdeoc_torch.collect.COLLECTORS`.
Both give :class:`~sdeoc_torch.transitions.TransitionData` and are re-exported here, so that every data source is
found in one place.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import torch
from torch import Tensor

from ._validation import as_box
from .bases import centre_spacing
from .collect import COLLECTORS, ExplorationOptions, collect, register_collector, system_step
from .data import OneStepSampler, stream_generator
from .errors import ValidationError
from .options import DataDesign
from .transitions import TransitionData, load_transitions

__all__ = ["AMPLITUDE_STEP_SHARE", "FIT_TRANSITIONS", "resolve_design", "sampling_box", "design_sampler",
           "design_transitions", "load_transitions", "collect", "COLLECTORS", "register_collector",
           "ExplorationOptions", "TransitionData"]

#: the "plant" recipe's input amplitude: one step of the largest input moves the state (RMS over the box) by this
#: share of the basis's centre spacing
AMPLITUDE_STEP_SHARE = 0.25

#: transitions :func:`design_transitions` draws by default: the data of an SDE fitted to a simulator (one successor
#: per state, so its cost is that of about a thousand designed states x R = 1000)
FIT_TRANSITIONS = 1_000_000


def _margin(design: DataDesign, basis: Any) -> float:
    """The design's margin: as given, else its recipe's (0 on a basis without widths)."""
    if design.margin is not None:
        return float(design.margin)
    return 0.0 if not hasattr(basis, "widths") else float(design.filled().margin or 0.0)


def resolve_design(design: DataDesign, system: Any, basis: Any = None) -> DataDesign:
    """``design`` with every field set: the values given are kept, the others come from its recipe
    (:meth:`DataDesign.filled`) and these rules for the system and basis (idempotent):

    * a margin left to the recipe is 0 on a basis without widths (monomials: the margin is measured in widths);
    * the amplitude left to the rule (None) is ``a = AMPLITUDE_STEP_SHARE * h / (dt * G)``: ``h`` the centre
      spacing of ``basis`` (:func:`~sdeoc_torch.bases.centre_spacing`; a twentieth of the box's smallest side for a
      basis without centres), ``G`` the largest over inputs ``j`` of the RMS of ``|g_j(x)|`` over a scrambled
      Sobol sample of the system's box. Why: for gEDMD on a control-affine system any amplitude is unbiased and the
      control generator's noise falls like 1/a; a step of a fraction of the spacing keeps one-step (EDMD) data in
      the range where the basis resolves the move.
    """
    design = replace(design, margin=_margin(design, basis)).filled()
    if design.amplitude is not None:
        return design
    box = as_box(system.box, system.n, "system.box").to(torch.float64)
    h = centre_spacing(basis)
    if h is None:
        h = float((box[:, 1] - box[:, 0]).min()) / 20.0
    u01 = torch.quasirandom.SobolEngine(system.n, scramble=True, seed=0).draw(256, dtype=torch.float64)
    x = box[:, 0] + u01 * (box[:, 1] - box[:, 0])
    with torch.no_grad():
        gx = torch.as_tensor(system.g(x), dtype=torch.float64)  # (B, n, m)
    G = float(gx.pow(2).sum(dim=1).mean(dim=0).sqrt().max())
    if not G > 0:
        raise ValidationError(f"{type(system).__name__}.g(x) vanishes on the box: no input moves the state, so the "
                              "control generators cannot be estimated; set design.amplitude if this is intended")
    return replace(design, amplitude=AMPLITUDE_STEP_SHARE * h / (design.dt * G))


def sampling_box(system: Any, design: DataDesign, basis: Any = None, box: Any = None) -> Tensor | None:
    """The box of the initial states: ``box`` (default: the system's box, or with a margin the basis centres'
    hull), widened by ``design.margin`` times the largest basis width on every side. None means the system's box.
    """
    out = None if box is None else as_box(box, system.n, "box").to(torch.float64)
    margin = _margin(design, basis)  # only the margin: the amplitude rule is not needed for the box
    if margin == 0:
        return out
    if basis is None or not hasattr(basis, "widths") or not hasattr(basis, "centers"):
        raise ValidationError("design.margin is measured in basis widths: it needs a basis with centers and widths "
                              f"(got {type(basis).__name__}); set design.margin = 0")
    if out is None:
        c = basis.centers.detach().to(torch.float64)
        out = torch.stack([c.min(0).values, c.max(0).values], 1)
    pad = margin * float(basis.widths.detach().max())
    return out + torch.tensor([-pad, pad], dtype=torch.float64)


def design_sampler(system: Any, design: DataDesign, basis: Any = None, box: Any = None, *,
                   n_states: int | None = None, states: Tensor | str | None = None,
                   device: torch.device | str | None = None, dtype: torch.dtype = torch.float64) -> OneStepSampler:
    """The :class:`OneStepSampler` of ``design`` on :func:`sampling_box` (``n_states``, ``states``: overrides of
    the design's count and state design, e.g. an explicit ``(N, n)`` tensor)."""
    if not isinstance(design, DataDesign):
        raise ValidationError(f"design must be a DataDesign, got {type(design).__name__}")
    design = resolve_design(design, system, basis)
    if n_states is None and not isinstance(states, Tensor):
        n_states = design.n_states
    return OneStepSampler(system, design.dt, n_states, int(design.n_realizations or 1),
                          states=design.states if states is None else states,
                          seed=design.seed, max_chunk_elements=design.max_chunk_elements, dtype=dtype,
                          device=device, box=sampling_box(system, design, basis, box))


def design_transitions(system: Any, design: DataDesign, basis: Any = None, box: Any = None,
                       n_transitions: int = FIT_TRANSITIONS, chunk: int = 262144) -> TransitionData:
    """``n_transitions`` one-step transitions of the simulator ``system`` for a fitted SDE: states i.i.d. uniform on
    the design's :func:`sampling_box` (the box of its designed states), inputs i.i.d. uniform in ``[-a, a]^m`` (``a``
    the design's amplitude, :func:`resolve_design`), one Euler-Maruyama step of ``design.dt`` each, fresh noise; all
    drawn from streams of ``design.seed``. A regression on these is unbiased for any input law, and uniform inputs
    make the input fields' regressors well conditioned."""
    design = resolve_design(design, system, basis)
    sbox = sampling_box(system, design, basis, box)
    lo_hi = as_box(system.box if sbox is None else sbox, system.n, "box").to(torch.float64)
    gen = stream_generator(design.seed, "design_transitions")
    step, a = system_step(system, float(design.dt)), float(design.amplitude or 1.0)
    xs, us, ys = [], [], []
    with torch.no_grad():
        for start in range(0, n_transitions, chunk):
            B = min(chunk, n_transitions - start)
            x = lo_hi[:, 0] + (lo_hi[:, 1] - lo_hi[:, 0]) * torch.rand(B, system.n, generator=gen,
                                                                      dtype=torch.float64)
            u = a * (2.0 * torch.rand(B, system.m, generator=gen, dtype=torch.float64) - 1.0)
            xs.append(x)
            us.append(u)
            ys.append(step(x, u, gen))
    return TransitionData(torch.cat(xs), torch.cat(us), torch.cat(ys), float(design.dt))
