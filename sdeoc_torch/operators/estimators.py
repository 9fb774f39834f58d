"""The estimator registry: data moments -> transfer generators, one small entry per method, chosen by name.

Each :class:`Estimator` maps the moments of the ``1 + m`` input modes (u = 0 first, then the unit steps) to the
generators of those modes, ``(1 + m, K, K)``, in the requested form ("pf": acting on density coefficients, or
"koopman": acting on observable coefficients). Its last argument, ``solver``, is ``{"options": NSDMDOptions,
"callback": callable | None}`` (what :func:`~sdeoc_torch.operators.nsdmd` takes besides the data); estimators
without an iterative solver ignore it. :func:`check_contract` holds every check of an estimator against a
data design in one place. Users add an estimator with :func:`register_estimator`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from ..errors import ValidationError
from ..options import DataDesign
from .edmd import edmd, pf_from_koopman
from .gedmd import gedmd
from .nsdmd import nsdmd

__all__ = ["Estimator", "ESTIMATORS", "get_estimator", "register_estimator", "check_contract"]

Tensor = torch.Tensor
#: ``fit(G, A, Lam, dt, kind, reg, solver) -> (generators (1 + m, K, K), diagnostics)``
FitFn = Callable[[Tensor, Tensor, Tensor | None, float, str, float, dict[str, Any]], tuple[Tensor, dict[str, Any]]]


@dataclass(frozen=True)
class Estimator:
    """One estimator.

    Attributes:
        name: registry key. description: one line for listings.
        fit: the map from moments to generators (see the module docstring).
        accumulator: "gram" (``E[Psi Psi']``, ``E[Psi(x) Psi(y)']``: :class:`GramAccumulator`) or "generator"
            (per-state drift/diffusion moments: :class:`GeneratorAccumulator`).
        linear: the estimate is linear in the moments ``A``, so any input design can be recombined into the
            u = 0 / unit-step moments first; False (a constrained fit of each mode) needs the paper's design.
        needs_gram: the basis Gram matrix ``Lambda`` is required for every form (not only for "pf").
    """

    name: str
    description: str
    fit: FitFn
    accumulator: str = "gram"
    linear: bool = True
    needs_gram: bool = False


def _need_gram(Lam: Tensor | None, what: str) -> Tensor:
    if Lam is None:
        raise ValidationError(f"Lam (the basis Gram matrix) is required for {what}")
    return Lam


def _fit_gedmd(G: Tensor, E: Tensor, Lam: Tensor | None, dt: float, kind: str, reg: float,
               solver: dict[str, Any]) -> tuple[Tensor, dict[str, Any]]:
    gens = gedmd(G, E, reg=reg)  # E is already a generator moment: dt is not used
    if kind == "pf":
        gens = pf_from_koopman(gens, _need_gram(Lam, "P-F generators"))
    return gens, {}


def _fit_edmd(G: Tensor, A: Tensor, Lam: Tensor | None, dt: float, kind: str, reg: float,
              solver: dict[str, Any]) -> tuple[Tensor, dict[str, Any]]:
    koopman = edmd(G, A, reg=reg)
    eye = torch.eye(A.shape[-1], dtype=torch.float64, device=A.device)
    if kind == "koopman":
        return (koopman - eye) / dt, {}
    return (pf_from_koopman(koopman, _need_gram(Lam, "P-F generators")) - eye) / dt, {}


def _nsdmd_fit(weighting: str) -> FitFn:
    def fit(G: Tensor, A: Tensor, Lam: Tensor | None, dt: float, kind: str, reg: float,
            solver: dict[str, Any]) -> tuple[Tensor, dict[str, Any]]:
        Lam = _need_gram(Lam, "NSDMD")
        res = nsdmd(G, A, Lam, weighting, solver["options"], callback=solver["callback"])
        diag = {"objective": res.objective.tolist(), "gap": res.residual.tolist(), "iterations": res.iterations,
                "converged": res.converged.tolist()}
        P = res.P
        if kind == "koopman":  # K = Lam^-1 P' Lam (duality, inverse of pf_from_koopman)
            P = torch.linalg.solve(Lam, P.transpose(-1, -2) @ Lam)
        return (P - torch.eye(A.shape[-1], dtype=torch.float64, device=A.device)) / dt, diag

    return fit


ESTIMATORS: dict[str, Estimator] = {
    e.name: e for e in (
        Estimator("gedmd", "gEDMD Koopman generator (G + reg I)^-1 E from drift/diffusion estimates; P-F by "
                  "duality Lam^-1 L' Lam", _fit_gedmd, accumulator="generator"),
        Estimator("edmd", "EDMD Koopman matrix (G + reg I)^-1 A; P-F by duality Lam^-1 K' Lam", _fit_edmd),
        Estimator("nsdmd", "NSDMD, paper weighting ||G Lam^-1 P_hat - A Lam^-1||", _nsdmd_fit("paper"),
                  linear=False, needs_gram=True),
        Estimator("nsdmd_edmd", "NSDMD, EDMD weighting ||G Lam^-1 P_hat Lam - A||", _nsdmd_fit("edmd"),
                  linear=False, needs_gram=True),
        Estimator("pinv", "row-normalised pinv(G) A projected onto the simplex (read as P')", _nsdmd_fit("pinv"),
                  linear=False, needs_gram=True),
    )
}


def get_estimator(name: str) -> Estimator:
    """The registered estimator ``name`` (ValidationError listing the choices otherwise)."""
    if name not in ESTIMATORS:
        raise ValidationError(f"estimator must be one of {sorted(ESTIMATORS)}, got {name!r}")
    return ESTIMATORS[name]


def register_estimator(estimator: Estimator) -> None:
    """Add (or replace) an estimator; it is then selectable by name everywhere (configs included)."""
    if not isinstance(estimator, Estimator):
        raise ValidationError(f"estimator must be an Estimator, got {type(estimator).__name__}")
    if estimator.accumulator not in ("gram", "generator"):
        raise ValidationError(f"Estimator.accumulator must be 'gram' or 'generator', got {estimator.accumulator!r}")
    ESTIMATORS[estimator.name] = estimator


def check_contract(name: str, design: DataDesign) -> Estimator:
    """Every check of estimator ``name`` against a data design; returns the estimator.

    A non-linear estimator (NSDMD, pinv) fits each input mode separately, so the modes cannot be recombined: it
    needs the paper's design (``excitation="step"`` with amplitude 1)."""
    est = get_estimator(name)
    design = design.filled()
    if not est.linear and (design.excitation != "step" or design.amplitude != 1.0):
        raise ValidationError(f"estimator {name!r} fits each input mode separately: it needs "
                              "design.excitation='step' with design.amplitude=1 (the paper's design: recipe: paper)")
    return est
