"""python-control interop (the optional ``[control]`` extra: ``pip install sdeoc_torch[control]``).

This module imports ``control`` at its top on purpose: ``import sdeoc_torch`` does not import it, so the package
works without the extra and only ``import sdeoc_torch.interop`` needs it.

* :func:`to_statespace`: a fitted :class:`~sdeoc_torch.control.lqr.LocalLinearModel` (or the model of a
  :class:`~sdeoc_torch.control.lqr.LocalLQR`), or the linearisation at the origin of a
  :class:`~sdeoc_torch.systems.ControlAffineSDE`, as a ``control.StateSpace`` plant ``u -> x`` (full-state output,
  ``C = I``, ``D = 0``) in continuous or discrete form; a
  :class:`~sdeoc_torch.control.lqr.LinearFeedback` as the static gain ``x -> u = -K x``. Signal names are
  ``u[j]`` and ``x[i]`` on both sides, so ``control.interconnect`` joins them by name, and
  ``control.feedback(plant, law, sign=1)`` is the closed loop ``A - B K`` (``sign=1``: the law already carries
  the minus).
* :func:`from_statespace`: a python-control plant as a :class:`LocalLinearModel` (so
  :func:`~sdeoc_torch.control.lqr.design_local_lqr` and the blending use it).
* :func:`lqr_gain`: ``(K, P)`` of a plant from the library's Riccati solvers (:func:`sdeoc_torch.riccati.lqr` for
  a continuous plant, :func:`sdeoc_torch.riccati.dlqr` for a discrete one): the same contract as
  ``control.lqr`` / ``control.dlqr`` (``u = -K x``, value ``x'Px``), checked against them by the tests.

Conventions: the discrete form of a continuous model is the library's Euler one-step map ``A_d = I + A_c dt``,
``B_d = B_c dt`` -- the map the one-step data sample, whose inverse is :meth:`LocalLinearModel.continuous`. For a
zero-order-hold discretisation use ``control.sample_system(to_statespace(obj), dt)`` instead.

The stochastic LQR (multiplicative noise, ``A'P + PA + Pi(P) + Q - P B R^{-1} B'P = 0``, the library's local LQR
``method="stochastic"``) has no python-control counterpart: a ``StateSpace`` carries no noise operator, so
:func:`to_statespace` drops ``LocalLinearModel.noise_operator``, and ``control.lqr`` on the result gives the
deterministic gain. :func:`lqr_gain` takes the noise operator explicitly (continuous plants only).
"""

from __future__ import annotations

from typing import Any

import control
import numpy as np
import torch
from torch import Tensor

from .control.lqr import LinearFeedback, LocalLinearModel, LocalLQR
from .errors import ValidationError
from .riccati import dlqr, lqr
from .systems import ControlAffineSDE

__all__ = ["from_statespace", "lqr_gain", "to_statespace"]

_FORMS = ("continuous", "discrete")


def _np(t: Tensor) -> np.ndarray:
    return t.detach().to(device="cpu", dtype=torch.float64).numpy().copy()


def _names(prefix: str, k: int) -> list[str]:
    return [f"{prefix}[{i}]" for i in range(k)]


def _plant(A: np.ndarray, B: np.ndarray, dt: float, name: str) -> control.StateSpace:
    """The full-state plant ``u -> x`` (``dt = 0``: continuous, as python-control marks it)."""
    n, m = B.shape
    return control.ss(A, B, np.eye(n), np.zeros((n, m)), dt, states=_names("x", n), inputs=_names("u", m),
                      outputs=_names("x", n), name=name)


def _check_form(form: str) -> str:
    if form not in _FORMS:
        raise ValidationError(f"form must be 'continuous' or 'discrete', got {form!r}")
    return form


def _model_matrices(obj: Any, form: str, dt: float | None) -> tuple[np.ndarray, np.ndarray, float, str]:
    """``(A, B, dt, name)`` of the plant of ``obj`` in ``form`` (``dt = 0`` for continuous)."""
    if isinstance(obj, LocalLQR):
        if obj.model is None:
            raise ValidationError("obj: this LocalLQR has no model (designed without one); pass the model itself")
        obj = obj.model
    if isinstance(obj, LocalLinearModel):
        if dt is not None and float(dt) != obj.dt:
            raise ValidationError(f"dt: the model was fitted at dt = {obj.dt}; got dt = {dt}")
        if form == "discrete":
            return _np(obj.A), _np(obj.B), float(obj.dt), "local_linear_model"
        Ac, Bc = obj.continuous()
        return _np(Ac), _np(Bc), 0.0, "local_linear_model"
    if isinstance(obj, ControlAffineSDE):
        A, B = (_np(t) for t in obj.linearization())
        if form == "continuous":
            return A, B, 0.0, obj.name
        if dt is None or not float(dt) > 0 or not np.isfinite(float(dt)):
            raise ValidationError(f"dt: the discrete form of a system's linearisation needs a step dt > 0, got {dt!r}")
        return np.eye(A.shape[0]) + A * float(dt), B * float(dt), float(dt), obj.name
    raise ValidationError(
        "obj must be a LocalLinearModel, LocalLQR, LinearFeedback or ControlAffineSDE, got " + type(obj).__name__
    )


def to_statespace(obj: LocalLinearModel | LocalLQR | LinearFeedback | ControlAffineSDE, form: str = "continuous",
                  dt: float | None = None) -> control.StateSpace:
    """``obj`` as a ``control.StateSpace`` (float64 matrices).

    Args:
        obj: a :class:`LocalLinearModel` (continuous: ``(A_d - I)/dt, B_d/dt``; discrete: ``(A_d, B_d)`` at the
            model's ``dt``), a :class:`LocalLQR` (its model), a :class:`ControlAffineSDE` (its linearisation at the
            origin; discrete: the Euler map at ``dt``), or a :class:`LinearFeedback` (the static gain
            ``D = -K`` from ``x`` to ``u`` with timebase None, so it combines with either form; ``form`` and
            ``dt`` are ignored for it).
        form: ``"continuous"`` (python-control ``dt = 0``) or ``"discrete"`` (``dt`` = the step).
        dt: the step of the discrete form of a system's linearisation; for a model it must be None or the
            model's own step.

    Returns: a plant ``u[j] -> x[i]`` with states ``x[i]`` (``C = I``, ``D = 0``), or the static law
    ``x[i] -> u[j]``. A noise operator has no place in a StateSpace and is dropped (module docstring).
    Raises :class:`ValidationError` for another type, an unknown form, or a missing or contradicting ``dt``.
    """
    form = _check_form(form)
    if isinstance(obj, LinearFeedback):
        K = _np(obj.K)
        m, n = K.shape
        return control.ss(np.zeros((0, 0)), np.zeros((0, n)), np.zeros((m, 0)), -K, None,
                          inputs=_names("x", n), outputs=_names("u", m), name="linear_feedback")
    A, B, step, name = _model_matrices(obj, form, dt)
    return _plant(A, B, step, name)


def _ss_form(plant: control.StateSpace) -> str:
    if plant.dt is None:
        raise ValidationError("plant: a StateSpace with timebase None is neither continuous nor discrete")
    return "continuous" if control.isctime(plant, strict=True) else "discrete"


def from_statespace(plant: control.StateSpace, dt: float | None = None) -> LocalLinearModel:
    """A python-control plant as a :class:`LocalLinearModel` (its ``A``, ``B``; ``C`` and ``D`` are not used: the
    library's models are full-state).

    A discrete plant gives ``(A, B)`` at its step (``dt`` needed only when its timebase is ``True``, i.e. discrete
    with an unspecified step, and otherwise None or equal to it); a continuous plant needs ``dt`` and gives the
    Euler map ``(I + A dt, B dt)``. No noise operator: :func:`~sdeoc_torch.control.lqr.design_local_lqr` then takes
    ``method="continuous"`` or ``"discrete"``.
    """
    if not isinstance(plant, control.StateSpace):
        raise ValidationError(f"plant must be a control.StateSpace, got {type(plant).__name__}")
    form = _ss_form(plant)
    A = np.asarray(plant.A, dtype=float)
    B = np.asarray(plant.B, dtype=float)
    if A.shape[0] == 0 or B.shape[1] == 0:
        raise ValidationError(f"plant must have at least one state and one input, got A {A.shape}, B {B.shape}")
    if form == "discrete" and plant.dt is not True:
        if dt is not None and float(dt) != float(plant.dt):
            raise ValidationError(f"dt: the plant is discrete with dt = {plant.dt}; got dt = {dt}")
        dt = float(plant.dt)
    if dt is None or not float(dt) > 0 or not np.isfinite(float(dt)):
        raise ValidationError(f"dt: a {form} plant without a step needs dt > 0, got {dt!r}")
    step = float(dt)
    if form == "continuous":
        A, B = np.eye(A.shape[0]) + A * step, B * step
    return LocalLinearModel(A=torch.from_numpy(A.copy()), B=torch.from_numpy(B.copy()), dt=step)


def lqr_gain(plant: control.StateSpace | LocalLinearModel | LocalLQR | ControlAffineSDE,
             Q: Tensor | np.ndarray | float, R: Tensor | np.ndarray | float, form: str | None = None,
             dt: float | None = None, noise_operator: Tensor | np.ndarray | None = None) -> tuple[Tensor, Tensor]:
    """``(K (m, n), P (n, n))`` float64, ``u = -K x``: the LQR of ``plant`` from the library's Riccati solvers.

    Args:
        plant: a ``control.StateSpace`` (its timebase decides: continuous -> :func:`sdeoc_torch.riccati.lqr`, the
            counterpart of ``control.lqr``; discrete -> :func:`sdeoc_torch.riccati.dlqr`, the counterpart of
            ``control.dlqr``), or anything :func:`to_statespace` takes (converted with ``form`` and ``dt``).
        Q, R: state and input weights (``R`` a scalar means ``R I``), as given: for a sampled continuous cost
            pass ``Q dt``, ``R dt`` to a discrete plant (MATLAB ``lqrd``'s first-order rule).
        form: for a StateSpace None (or its own form); otherwise ``"continuous"`` (default) or ``"discrete"``.
        dt: passed to :func:`to_statespace`.
        noise_operator: ``(n*n, n*n)`` ``Pi`` of multiplicative noise (continuous plants only): the stochastic
            LQR, which python-control does not have (None: the deterministic CARE, equal to ``control.lqr``).

    Raises :class:`ValidationError` for a noise operator on a discrete plant or a form that contradicts the
    plant's; :class:`~sdeoc_torch.errors.SolverError` when the plant is not (mean-square) stabilisable.
    """
    if isinstance(plant, control.StateSpace):
        own = _ss_form(plant)
        if form is not None and _check_form(form) != own:
            raise ValidationError(f"form: the plant is {own}, got form = {form!r}")
        form = own
    else:
        form = "continuous" if form is None else form
        plant = to_statespace(plant, form, dt)
    A = np.asarray(plant.A, dtype=float)
    B = np.asarray(plant.B, dtype=float)
    if form == "discrete":
        if noise_operator is not None:
            raise ValidationError("noise_operator: the stochastic LQR is continuous-time only; the plant is discrete")
        return dlqr(A, B, Q, R)
    return lqr(A, B, Q, R, noise_operator=noise_operator)
