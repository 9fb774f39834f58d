"""Learnable bases: RBF centres and widths optimised by gradient on a score that cannot collapse.

Objectives (higher is better; each maps ``(basis, x (B, n), y (B, R, n)) -> ()`` float64 score):

* :class:`VAMP2` -- the VAMP-2 score of the Koopman/transfer operator (Wu & Noe, J. Nonlinear Sci. 30, 2020) on
  one-step pairs: with ``C00 = E psi(x) psi(x)'``, ``C11 = E psi(y) psi(y)'``, ``C01 = E psi(x) psi(y)'`` (means over
  pairs; optionally of mean-free features)

      score = || (C00 + eps I)^{-1/2} C01 (C11 + eps I)^{-1/2} ||_F^2 .

  It is the sum of the squared singular values of the whitened cross-covariance: invariant to invertible linear maps
  of the features (for ``eps = 0``), bounded by ``K``, and a degenerate basis (coinciding centres, vanishing widths,
  features that never fire) *loses* singular values, so it cannot be maximised by collapsing. We compute it through
  Cholesky factors ``L L' = C + eps I``: ``|| L0^{-1} C01 L1^{-T} ||_F^2`` is the same number (``L^{-1}`` and
  ``(C + eps I)^{-1/2}`` differ by an orthogonal factor) and its backward pass has no ``1 / (lambda_i - lambda_j)``
  terms, which an ``eigh``-based inverse square root has and which blow up at the (near-)degenerate spectra that
  symmetric grids produce.
* :class:`PredictionError` -- minus the held-out relative error of the EDMD one-step prediction of fixed test
  observables (e.g. ``x``, ``x^2``, ``q``): fit ``K = (G + reg I)^{-1} A`` and the projection ``c`` of each observable
  on half of the states, predict ``E[phi(y) | x] ~ Psi(x)' K c`` on the other half. It measures what EDMD does with
  the basis on functions the controller cares about; it cannot collapse either (an empty span predicts nothing).

:func:`fit_basis` is the plain-PyTorch loop (Adam, seeded minibatches of initial states, projection of centres to a
box and widths to ``[lo, hi]`` after every step, optional held-out score). :class:`LearnedRBF` is a
:class:`~sdeoc_torch.basis_factories.RBFGrid` that learns its basis on the pipeline's own one-step data before
handing it over (frozen) -- usable from a YAML config. This module imports neither Lightning nor TensorBoard; the
Lightning wrapper is :class:`sdeoc_torch.lightning.basis_learning.BasisLearningModule`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from ._validation import as_box, as_states, check_int, check_positive
from .bases import GaussianRBF, inverse_softplus
from .basis_factories import RBFGrid
from .data import OneStepChunk, OneStepSampler
from .errors import SDEOCError, ValidationError
from .options import DataDesign
from .sources import design_sampler

__all__ = [
    "vamp2_score",
    "Objective",
    "VAMP2",
    "PredictionError",
    "OneStepData",
    "as_one_step_data",
    "ParameterBounds",
    "basis_optimizer",
    "project_basis_",
    "FitResult",
    "fit_basis",
    "frozen_copy",
    "LearnedRBF",
    "BasisLearningOptions",
    "LEARNED_RBF_MOVED_KEYS",
]


# ---------------------------------------------------------------------------------------------------- scores
def _check_eps(eps: float) -> float:
    return check_positive(eps, "eps", allow_zero=True)


def vamp2_score(psi_x: Tensor, psi_y: Tensor, eps: float = 1e-8, mean_free: bool = False) -> Tensor:
    """VAMP-2 score of paired features, in float64 (differentiable).

    Args:
        psi_x: ``(N, K)`` features of the initial states.
        psi_y: ``(N, R, K)`` features of R successors per state (or ``(N, K)`` for one).
        eps: Tikhonov term added to ``C00`` and ``C11`` before the inverse square roots (absolute, in the units of
            the features squared; RBF features lie in ``(0, 1]``). Directions of ``C00`` with eigenvalue below
            ``eps`` contribute little, so ``eps`` also sets how much near-linear dependence is tolerated.
        mean_free: subtract the mean of ``psi_x`` (over states) and of ``psi_y`` (over all successors) first. Then the
            constant function is not counted; with ``mean_free=False`` and a basis spanning the constants, it
            contributes exactly 1.

    Returns:
        ``()`` float64 tensor, ``|| (C00 + eps I)^{-1/2} C01 (C11 + eps I)^{-1/2} ||_F^2`` with ``C00 = mean_i psi_x
        psi_x'``, ``C11 = mean_{i,l} psi_y psi_y'``, ``C01 = mean_{i,l} psi_x psi_y'``.
    """
    if not isinstance(psi_x, Tensor) or not isinstance(psi_y, Tensor):
        raise ValidationError("psi_x and psi_y must be tensors")
    if psi_x.dim() != 2 or psi_x.shape[0] < 2 or psi_x.shape[1] < 1:
        raise ValidationError(f"psi_x must have shape (N, K) with N >= 2, got {tuple(psi_x.shape)}")
    if psi_y.dim() == 2:
        psi_y = psi_y.unsqueeze(1)
    N, K = psi_x.shape
    if psi_y.dim() != 3 or psi_y.shape[0] != N or psi_y.shape[2] != K or psi_y.shape[1] < 1:
        raise ValidationError(f"psi_y must have shape (N, R, K) = ({N}, R, {K}), got {tuple(psi_y.shape)}")
    for t, nm in ((psi_x, "psi_x"), (psi_y, "psi_y")):
        if not t.is_floating_point() or not bool(torch.isfinite(t).all()):
            raise ValidationError(f"{nm} must be a finite floating tensor")
    eps = _check_eps(eps)
    px = psi_x.to(torch.float64)
    py = psi_y.to(torch.float64)
    R = py.shape[1]
    if mean_free:
        px = px - px.mean(dim=0, keepdim=True)
        py = py - py.mean(dim=(0, 1), keepdim=True)
    eye = torch.eye(K, dtype=torch.float64, device=px.device)
    c00 = px.t() @ px / N
    c01 = px.t() @ py.mean(dim=1) / N
    pyf = py.reshape(N * R, K)
    c11 = pyf.t() @ pyf / (N * R)
    l0, info0 = torch.linalg.cholesky_ex(c00 + eps * eye)
    l1, info1 = torch.linalg.cholesky_ex(c11 + eps * eye)
    if int(info0) != 0 or int(info1) != 0:
        raise SDEOCError(
            "vamp2_score: C00 + eps I or C11 + eps I is not positive definite (linearly dependent or vanishing "
            f"features); increase eps (now {eps:g})"
        )
    m = torch.linalg.solve_triangular(l0, c01, upper=False)  # L0^-1 C01
    m = torch.linalg.solve_triangular(l1, m.t(), upper=False).t()  # L0^-1 C01 L1^-T
    return (m * m).sum()


class Objective:
    """A score to *maximise*: ``objective(basis, x (B, n), y (B, R, n)) -> ()`` float64 tensor (differentiable)."""

    name = "objective"

    def __call__(self, basis: nn.Module, x: Tensor, y: Tensor) -> Tensor:
        raise NotImplementedError

    @staticmethod
    def _features(basis: nn.Module, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        B, R, n = y.shape
        px = basis(x.to(torch.float64))
        py = basis(y.reshape(B * R, n).to(torch.float64)).reshape(B, R, -1)
        return px, py


class VAMP2(Objective):
    """VAMP-2 score of the basis on one-step pairs (:func:`vamp2_score`); bounded by ``K``.

    Args:
        eps: regularisation of the inverse square roots (absolute). mean_free: centre the features first.
    """

    name = "vamp2"

    def __init__(self, eps: float = 1e-8, mean_free: bool = False) -> None:
        self.eps = _check_eps(eps)
        self.mean_free = bool(mean_free)

    def __call__(self, basis: nn.Module, x: Tensor, y: Tensor) -> Tensor:
        px, py = self._features(basis, x, y)
        return vamp2_score(px, py, eps=self.eps, mean_free=self.mean_free)

    def __repr__(self) -> str:
        return f"VAMP2(eps={self.eps:g}, mean_free={self.mean_free})"


class PredictionError(Objective):
    """Minus the held-out relative error of EDMD's one-step prediction of fixed test observables.

    On a batch of B states the first half (``fit``) gives ``G``, ``A`` (as :class:`~sdeoc_torch.operators
    .GramAccumulator`), ``K = (G + reg I)^{-1} A`` and the least-squares coefficients ``c = (G + reg I)^{-1}
    mean psi(x) phi(x)'`` of the observables; on the second half (``test``) the score is

        - sum_j mean_i (phibar_j(x_i) - Psi(x_i)' K c_j)^2 / mean_i (phibar_j(x_i) - mean phibar_j)^2

    with ``phibar_j(x_i) = mean_l phi_j(y_i^l)`` the empirical conditional mean. It is bounded above by 0 (perfect
    prediction), and minus the number of observables is what the zero predictor scores, so it cannot collapse.

    Args:
        observables: callable ``(B, n) -> (B, J)`` (or ``(B,)``), e.g. ``lambda x: torch.cat([x, x**2], 1)``.
        reg: Tikhonov term of the two solves (absolute, as in :func:`sdeoc_torch.operators.edmd`).
    """

    name = "prediction"

    def __init__(self, observables: Callable[[Tensor], Tensor], reg: float = 1e-8) -> None:
        if not callable(observables):
            raise ValidationError(f"observables must be callable (B, n) -> (B, J), got {type(observables).__name__}")
        self.observables = observables
        self.reg = check_positive(reg, "reg", allow_zero=True)

    def _phi(self, z: Tensor) -> Tensor:
        with torch.no_grad():
            out = self.observables(z)
        if not isinstance(out, Tensor) or out.shape[0] != z.shape[0] or out.dim() not in (1, 2):
            raise ValidationError("observables must return a tensor of shape (B, J) or (B,)")
        return (out.unsqueeze(1) if out.dim() == 1 else out).to(torch.float64)

    def __call__(self, basis: nn.Module, x: Tensor, y: Tensor) -> Tensor:
        B, R, n = y.shape
        if B < 4:
            raise ValidationError(f"PredictionError needs a batch of at least 4 states, got {B}")
        px, py = self._features(basis, x, y)
        h = B // 2
        K = px.shape[1]
        eye = torch.eye(K, dtype=torch.float64, device=px.device)
        phi_x = self._phi(x.to(torch.float64))
        phibar = self._phi(y.reshape(B * R, n).to(torch.float64)).reshape(B, R, -1).mean(dim=1)
        a, b = slice(0, h), slice(h, B)
        G = px[a].t() @ px[a] / h + self.reg * eye
        A = px[a].t() @ py[a].mean(dim=1) / h
        c = torch.linalg.solve(G, px[a].t() @ phi_x[a] / h)  # (K, J)
        pred = px[b] @ torch.linalg.solve(G, A) @ c  # (B - h, J)
        target = phibar[b]
        err = ((target - pred) ** 2).mean(dim=0)
        var = ((target - target.mean(dim=0)) ** 2).mean(dim=0).clamp_min(torch.finfo(torch.float64).tiny)
        return -(err / var).sum()

    def __repr__(self) -> str:
        return f"PredictionError(reg={self.reg:g})"


# ---------------------------------------------------------------------------------------------------- data
@dataclass
class OneStepData:
    """In-memory one-step pairs. ``x``: ``(N, n)``, ``y``: ``(N, R, n)``, both float64."""

    x: Tensor
    y: Tensor

    @property
    def n_states(self) -> int:
        return int(self.x.shape[0])

    @property
    def n_realizations(self) -> int:
        return int(self.y.shape[1])

    def batch(self, generator: torch.Generator, batch_states: int | None,
              batch_realizations: int | None) -> tuple[Tensor, Tensor]:
        """A minibatch ``(x (B, n), y (B, Rb, n))``: B states without replacement and the same Rb realisations
        (without replacement) for each; ``None`` takes all. Drawn on the CPU from ``generator``."""
        N, R = self.n_states, self.n_realizations
        x, y = self.x, self.y
        if batch_states is not None and batch_states < N:
            idx = torch.randperm(N, generator=generator)[:batch_states].to(x.device)
            x, y = x[idx], y[idx]
        if batch_realizations is not None and batch_realizations < R:
            ridx = torch.randperm(R, generator=generator)[:batch_realizations].to(x.device)
            y = y[:, ridx]
        return x, y


def as_one_step_data(data: Any, max_states: int | None = None, inputs: Any = "zero",
                     common_noise: bool = True) -> OneStepData:
    """Normalise ``data`` to :class:`OneStepData`.

    Args:
        data: a :class:`~sdeoc_torch.data.OneStepSampler` (its chunks for ``inputs`` are gathered, at most
            ``max_states`` initial states), a :class:`~sdeoc_torch.data.OneStepChunk`, an :class:`OneStepData`, or a
            pair ``(x (N, n), y (N, R, n))``.
        max_states: cap on the states taken from a sampler (memory: ``max_states * R * n`` float64).
        inputs, common_noise: passed to :meth:`OneStepSampler.chunk`.
    """
    if isinstance(data, OneStepData):
        x, y = data.x, data.y
    elif isinstance(data, OneStepSampler):
        cap = data.n_states if max_states is None else min(check_int(max_states, "max_states"), data.n_states)
        xs, ys, got = [], [], 0
        nr = -(-data.n_realizations // data.realizations_per_chunk)
        if nr != 1:
            raise ValidationError("data: a sampler whose realisations are split over chunks is not supported; "
                                  "raise its max_chunk_elements or pass (x, y)")
        for i in range(data.n_chunks()):
            if got >= cap:
                break
            ch = data.chunk(i, inputs=inputs, common_noise=common_noise)
            take = min(cap - got, ch.x.shape[0])
            xs.append(ch.x[:take])
            ys.append(ch.y[:take])
            got += take
        x, y = torch.cat(xs), torch.cat(ys)
    elif isinstance(data, OneStepChunk):
        x, y = data.x, data.y
    elif isinstance(data, (tuple, list)) and len(data) == 2:
        x, y = data
    else:
        raise ValidationError(
            f"data must be a OneStepSampler, OneStepChunk, OneStepData or a pair (x, y), got {type(data).__name__}"
        )
    x = as_states(x, None, "data.x").to(torch.float64)
    if not isinstance(y, Tensor) or not y.is_floating_point():
        raise ValidationError("data.y must be a floating tensor of shape (N, R, n) or (N, n)")
    if y.dim() == 2:
        y = y.unsqueeze(1)
    if y.dim() != 3 or y.shape[0] != x.shape[0] or y.shape[2] != x.shape[1] or y.shape[1] == 0:
        raise ValidationError(f"data.y must have shape (N, R, n) = ({x.shape[0]}, R, {x.shape[1]}), "
                              f"got {tuple(y.shape)}")
    if not bool(torch.isfinite(y).all()):
        raise ValidationError("data.y contains NaN or inf")
    if x.shape[0] < 2:
        raise ValidationError(f"data must hold at least 2 initial states, got {x.shape[0]}")
    return OneStepData(x, y.to(torch.float64))


# ---------------------------------------------------------------------------------------------------- optimisation
@dataclass
class ParameterBounds:
    """Feasible set the parameters are projected onto after every step.

    Attributes:
        center_box: ``(n, 2)`` box the centres are clipped to (None: no clipping).
        width_min, width_max: ``(n,)`` bounds of the standard deviations per dimension (None: unbounded).
        pinned: ``(K,)`` bool, bumps held at ``pinned_centers`` ``(P, n)`` / ``pinned_widths`` ``(P, n)`` (e.g. the
            bump at the origin, which the density program removes with ``B_delta``: if learning moved every centre
            out of ``B_delta`` nothing would be removed and the program would be infeasible: paper correction 7,
            docs/THEORY.md#correction-7).
    """

    center_box: Tensor | None = None
    width_min: Tensor | None = None
    width_max: Tensor | None = None
    pinned: Tensor | None = None
    pinned_centers: Tensor | None = None
    pinned_widths: Tensor | None = None

    def pin(self, basis: GaussianRBF, mask: Any) -> ParameterBounds:
        """Hold the bumps ``mask`` (``(K,)`` bool) at their current centres and widths. Returns ``self``."""
        mk = torch.as_tensor(mask)
        if mk.dtype != torch.bool or tuple(mk.shape) != (basis.K,):
            raise ValidationError(f"mask must be a (K,) = ({basis.K},) bool tensor, got {mk.dtype} {tuple(mk.shape)}")
        if bool(mk.all()):
            raise ValidationError("mask pins every bump: nothing left to learn")
        mk = mk.to(basis.centers.device)
        self.pinned = mk
        self.pinned_centers = basis.centers.detach()[mk].clone()
        self.pinned_widths = basis.widths.detach()[mk].clone()
        return self

    @classmethod
    def default(cls, basis: GaussianRBF, data: OneStepData | None = None, center_box: Any = None,
                width_bounds: tuple[float, float] | None = None) -> ParameterBounds:
        """Defaults: centres within ``center_box`` (default: the bounding box of the basis' initial centres and,
        when given, of the data's initial states); widths within ``width_bounds`` (default ``[0.25 min s0,
        (box length)]`` per dimension, ``s0`` the initial widths) -- the floor keeps a bump from shrinking to a spike
        that only fits noise, the ceiling from flattening into a constant."""
        c = basis.centers.detach().to(torch.float64)
        lo, hi = c.amin(dim=0), c.amax(dim=0)
        if data is not None:
            lo = torch.minimum(lo, data.x.amin(dim=0).to(lo))
            hi = torch.maximum(hi, data.x.amax(dim=0).to(hi))
        box = torch.stack([lo, hi], 1) if center_box is None else as_box(center_box, basis.n, "center_box").to(c)
        if bool((box[:, 1] <= box[:, 0]).any()):
            box = torch.stack([box[:, 0] - 0.5, box[:, 1] + 0.5], 1)
        s0 = basis.widths.detach().to(torch.float64)
        if width_bounds is None:
            wmin, wmax = 0.25 * s0.amin(dim=0), (box[:, 1] - box[:, 0])
        else:
            if not isinstance(width_bounds, (tuple, list)) or len(width_bounds) != 2:
                raise ValidationError(f"width_bounds must be a pair (low, high), got {width_bounds!r}")
            a = check_positive(width_bounds[0], "width_bounds[0]")
            b = check_positive(width_bounds[1], "width_bounds[1]")
            if not a < b:
                raise ValidationError(f"width_bounds must satisfy low < high, got {width_bounds!r}")
            wmin = torch.full((basis.n,), a, dtype=torch.float64)
            wmax = torch.full((basis.n,), b, dtype=torch.float64)
        wmax = torch.maximum(wmax, wmin * 1.0001)
        return cls(box, wmin, wmax)


def _trainable(basis: nn.Module) -> list[tuple[str, nn.Parameter]]:
    return [(k, p) for k, p in basis.named_parameters() if p.requires_grad]


def basis_optimizer(basis: GaussianRBF, lr: float) -> torch.optim.Adam:
    """Adam over the basis' trainable tensors with per-group step sizes in the basis' own units.

    ``lr`` is relative to the initial mean width ``s_bar``: centres use ``lr * s_bar``, raw widths ``lr * s_bar``
    as well (for ``s >~ 1`` the softplus is nearly the identity, so a width moves by about ``lr * s_bar`` per step),
    i.e. Adam moves everything by about ``lr`` bump widths per step whatever the units of the state.
    """
    lr = check_positive(lr, "lr")
    params = _trainable(basis)
    if not params:
        raise ValidationError("basis has no trainable parameters (build it with trainable_centers=True and/or "
                              "trainable_widths=True)")
    scale = float(basis.widths.detach().mean())
    return torch.optim.Adam([{"params": [p for _, p in params], "lr": lr * scale}])


@torch.no_grad()
def project_basis_(basis: GaussianRBF, bounds: ParameterBounds) -> None:
    """Clip the centres to ``bounds.center_box`` and the widths to ``[width_min, width_max]`` in place."""
    if bounds.center_box is not None and basis.trainable_centers:
        b = bounds.center_box.to(basis.centers)
        basis.centers.copy_(torch.maximum(torch.minimum(basis.centers, b[:, 1]), b[:, 0]))
    if basis.trainable_widths and (bounds.width_min is not None or bounds.width_max is not None):
        s = basis.widths
        lo = bounds.width_min.to(s) if bounds.width_min is not None else torch.zeros_like(s[0])
        hi = bounds.width_max.to(s) if bounds.width_max is not None else torch.full_like(s[0], math.inf)
        clipped = torch.maximum(torch.minimum(s, hi), lo)
        changed = clipped != s
        if bool(changed.any()):
            basis.raw_widths.copy_(torch.where(changed, inverse_softplus(clipped), basis.raw_widths))
    if bounds.pinned is not None and bool(bounds.pinned.any()):
        mk = bounds.pinned.to(basis.centers.device)
        if basis.trainable_centers and bounds.pinned_centers is not None:
            basis.centers[mk] = bounds.pinned_centers.to(basis.centers)
        if basis.trainable_widths and bounds.pinned_widths is not None:
            basis.raw_widths[mk] = inverse_softplus(bounds.pinned_widths.to(basis.raw_widths))


@dataclass
class FitResult:
    """What :func:`fit_basis` returns.

    Attributes:
        basis: the trained basis (the same module, trained in place).
        train: ``[(step, score)]`` minibatch scores (before each step's update).
        validation: ``[(step, score)]`` scores on the held-out data (full batch), when given.
        initial_validation, final_validation: first and last held-out scores (None without held-out data).
        steps: optimisation steps taken.
    """

    basis: GaussianRBF
    train: list[tuple[int, float]] = field(default_factory=list)
    validation: list[tuple[int, float]] = field(default_factory=list)
    initial_validation: float | None = None
    final_validation: float | None = None
    steps: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {"train": self.train, "validation": self.validation, "initial_validation": self.initial_validation,
                "final_validation": self.final_validation, "steps": self.steps}


def _check_basis(basis: Any) -> GaussianRBF:
    if not isinstance(basis, GaussianRBF):
        raise ValidationError(f"basis must be a GaussianRBF, got {type(basis).__name__}")
    if not _trainable(basis):
        raise ValidationError("basis has no trainable parameters (build it with trainable_centers=True and/or "
                              "trainable_widths=True)")
    return basis


def _check_objective(objective: Any) -> Callable[[nn.Module, Tensor, Tensor], Tensor]:
    if not callable(objective):
        raise ValidationError(f"objective must be callable (basis, x, y) -> score, got {type(objective).__name__}")
    return objective


def _evaluate(objective: Callable[[nn.Module, Tensor, Tensor], Tensor], basis: nn.Module,
              data: OneStepData) -> float:
    with torch.no_grad():
        return float(objective(basis, data.x, data.y))


def minibatches(data: OneStepData, seed: int, batch_states: int | None,
                batch_realizations: int | None) -> Iterator[tuple[Tensor, Tensor]]:
    """Endless seeded minibatches of :meth:`OneStepData.batch` (the stream :func:`fit_basis` consumes)."""
    gen = torch.Generator().manual_seed(seed)
    while True:
        yield data.batch(gen, batch_states, batch_realizations)


def _fit_data(basis: GaussianRBF, data: Any, validation: Any) -> tuple[OneStepData, OneStepData | None]:
    """The training and (None when not given) validation pairs of :func:`fit_basis`, both with the basis' n."""
    train = as_one_step_data(data)
    if train.x.shape[1] != basis.n:
        raise ValidationError(f"data has n = {train.x.shape[1]} columns, the basis n = {basis.n}")
    held = None if validation is None else as_one_step_data(validation)
    if held is not None and held.x.shape[1] != basis.n:
        raise ValidationError(f"validation has n = {held.x.shape[1]} columns, the basis n = {basis.n}")
    return train, held


def _ascent_step(objective: Callable[[nn.Module, Tensor, Tensor], Tensor], basis: GaussianRBF,
                 opt: torch.optim.Optimizer, bounds: ParameterBounds, batch: tuple[Tensor, Tensor],
                 step: int) -> Tensor:
    """One Adam step up ``objective`` on ``batch = (x, y)``, then back into ``bounds``; returns the score before
    the step (SDEOCError when it is not finite)."""
    x, y = batch
    opt.zero_grad(set_to_none=True)
    score = objective(basis, x, y)
    if not bool(torch.isfinite(score)):
        raise SDEOCError(f"fit_basis: the objective is not finite at step {step} ({float(score)})")
    (-score).backward()
    opt.step()
    project_basis_(basis, bounds)
    return score


def fit_basis(
    basis: GaussianRBF,
    data: Any,
    objective: Callable[[nn.Module, Tensor, Tensor], Tensor] | None = None,
    steps: int = 200,
    lr: float = 0.02,
    seed: int = 0,
    callback: Callable[[dict[str, Any]], Any] | None = None,
    batch_states: int | None = 512,
    batch_realizations: int | None = 32,
    validation: Any = None,
    eval_every: int = 25,
    bounds: ParameterBounds | None = None,
) -> FitResult:
    """Maximise ``objective`` over the trainable centres/widths of ``basis`` by Adam on seeded minibatches.

    Args:
        basis: a :class:`GaussianRBF` with ``trainable_centers`` and/or ``trainable_widths`` (trained in place).
        data: one-step pairs (see :func:`as_one_step_data`), ``x (N, n)``, ``y (N, R, n)``.
        objective: a score to maximise ``(basis, x (B, n), y (B, R, n)) -> ()``; default :class:`VAMP2`.
        steps: optimisation steps (>= 1). lr: step size relative to the mean initial width (:func:`basis_optimizer`).
        seed: seeds the minibatch draws (the only randomness).
        callback: called after every step with ``{"step", "score", "validation" (or None), "basis"}``; returning
            True stops the loop.
        batch_states, batch_realizations: minibatch size (None: all).
        validation: held-out one-step pairs scored every ``eval_every`` steps and at the end (full batch, no grad).
        bounds: feasible set; default :meth:`ParameterBounds.default` on ``data`` (pass
            ``ParameterBounds.default(basis, data, center_box=..., width_bounds=...)`` for other limits).

    Returns:
        :class:`FitResult` with the score histories.
    """
    basis = _check_basis(basis)
    objective = _check_objective(VAMP2() if objective is None else objective)
    steps = check_int(steps, "steps", minimum=1)
    lr = check_positive(lr, "lr")
    seed = check_int(seed, "seed", minimum=0)
    eval_every = check_int(eval_every, "eval_every", minimum=1)
    if batch_states is not None:
        batch_states = check_int(batch_states, "batch_states", minimum=2)
    if batch_realizations is not None:
        batch_realizations = check_int(batch_realizations, "batch_realizations", minimum=1)
    if callback is not None and not callable(callback):
        raise ValidationError(f"callback must be callable, got {type(callback).__name__}")
    train, held = _fit_data(basis, data, validation)
    if bounds is None:
        bounds = ParameterBounds.default(basis, train)
    project_basis_(basis, bounds)
    opt = basis_optimizer(basis, lr)
    result = FitResult(basis=basis)
    if held is not None:
        result.initial_validation = _evaluate(objective, basis, held)
        result.validation.append((0, result.initial_validation))
    batches = minibatches(train, seed, batch_states, batch_realizations)
    for step in range(1, steps + 1):
        x, y = next(batches)
        score = _ascent_step(objective, basis, opt, bounds, (x, y), step)
        result.train.append((step, float(score.detach())))
        result.steps = step
        val = None
        if held is not None and (step % eval_every == 0 or step == steps):
            val = _evaluate(objective, basis, held)
            result.validation.append((step, val))
        if callback is not None and callback({"step": step, "score": float(score.detach()), "validation": val,
                                              "basis": basis}) is True:
            if held is not None and result.validation[-1][0] != step:
                result.validation.append((step, _evaluate(objective, basis, held)))
            break
    if held is not None:
        result.final_validation = result.validation[-1][1]
    return result


def frozen_copy(basis: GaussianRBF) -> GaussianRBF:
    """A non-trainable copy (buffers) of ``basis``: what the estimators and the convex program get."""
    return GaussianRBF(basis.centers.detach().clone(), basis.widths.detach().clone(),
                       dtype=basis.centers.dtype, device=basis.centers.device)


# ---------------------------------------------------------------------------------------------------- factory
@dataclass(frozen=True)
class BasisLearningOptions:
    """How :class:`LearnedRBF` learns (:func:`fit_basis` settings).

    Attributes:
        learn_states: how many initial states of the pipeline's design the learning uses (all their successors;
            minibatches subsample them with ``batch_realizations``).
        steps, lr, batch_states, batch_realizations, seed: :func:`fit_basis` settings.
        learn_centers, learn_widths: which parameters are learned.
        width_bounds: ``(low, high)`` for the widths (default :meth:`ParameterBounds.default`).
        pin_radius: bumps of the initial grid centred within this distance of the origin are not learned (set it to
            the program's ``delta`` so that ``B_delta`` removes the same bumps as on the grid; 0: pin none).
    """

    learn_states: int = 2000
    steps: int = 200
    lr: float = 0.02
    batch_states: int | None = 512
    batch_realizations: int | None = 32
    seed: int = 0
    learn_centers: bool = True
    learn_widths: bool = True
    width_bounds: tuple[float, float] | None = None
    pin_radius: float = 0.5

    def __post_init__(self) -> None:
        if not (self.learn_centers or self.learn_widths):
            raise ValidationError("learning.learn_centers and learning.learn_widths are both False: nothing to learn")
        object.__setattr__(self, "learn_states", check_int(self.learn_states, "learning.learn_states", minimum=2))
        object.__setattr__(self, "steps", check_int(self.steps, "learning.steps"))
        object.__setattr__(self, "lr", check_positive(self.lr, "learning.lr"))
        object.__setattr__(self, "seed", check_int(self.seed, "learning.seed", minimum=0))
        object.__setattr__(self, "pin_radius", check_positive(self.pin_radius, "learning.pin_radius", allow_zero=True))
        if self.width_bounds is not None:
            object.__setattr__(self, "width_bounds", (float(self.width_bounds[0]), float(self.width_bounds[1])))


#: the flat keys of version 0.1 and where they live now
LEARNED_RBF_MOVED_KEYS = {
    "dt": "the pipeline's design.dt", "n_states": "the pipeline's design.n_states",
    "n_realizations": "the pipeline's design.n_realizations", "seed": "the pipeline's design.seed",
    "max_chunk_elements": "the pipeline's design.max_chunk_elements", "learn_states": "learning.learn_states",
    "steps": "learning.steps", "lr": "learning.lr", "batch_states": "learning.batch_states",
    "batch_realizations": "learning.batch_realizations", "learn_seed": "learning.seed",
    "learn_centers": "learning.learn_centers", "learn_widths": "learning.learn_widths",
    "width_bounds": "learning.width_bounds", "pin_radius": "learning.pin_radius",
}


class LearnedRBF(RBFGrid):
    """An :class:`~sdeoc_torch.basis_factories.RBFGrid` whose centres and widths are learned before use.

    ``build(system, design)`` makes the grid (same ``num_per_dim``, ``scale``, ``width``/``width_factor``: the
    initial basis, equal K), draws the learning data from the pipeline's own :class:`~sdeoc_torch.options.DataDesign`
    (``design``; the default design outside a pipeline) with :func:`~sdeoc_torch.sources.design_sampler` -- the same
    box (the grid's box plus the design's margin), state design, step, realisations and seed as the pipeline's
    data, with ``min(learn_states, design.n_states)`` states and u = 0 --, runs :func:`fit_basis` and returns a
    frozen copy. Being an ``RBFGrid`` it keeps the pipeline's sampling box (``basis_box``).

    Args:
        num_per_dim, box, scale, width, width_factor: as :class:`RBFGrid`.
        objective: "vamp2" or "prediction" (observables ``x``, ``x^2`` per dimension and ``q``).
        eps: the VAMP-2 regularisation / prediction ``reg``. mean_free: VAMP-2 on mean-free features.
        learning: :class:`BasisLearningOptions`.
    """

    def __init__(
        self,
        num_per_dim: int | list[int] = 25,
        box: list[list[float]] | None = None,
        scale: float = 1.0,
        width: float | None = None,
        width_factor: float | None = None,
        objective: str = "vamp2",
        eps: float = 1e-8,
        mean_free: bool = False,
        learning: BasisLearningOptions = BasisLearningOptions(),
    ) -> None:
        super().__init__(num_per_dim=num_per_dim, box=box, scale=scale, width=width, width_factor=width_factor,
                         trainable=False)
        if objective not in ("vamp2", "prediction"):
            raise ValidationError(f"objective must be 'vamp2' or 'prediction', got {objective!r}")
        self.objective_name = objective
        self.eps = _check_eps(eps)
        self.mean_free = bool(mean_free)
        self.learning = learning
        self.result: FitResult | None = None
        self.initial: GaussianRBF | None = None

    def make_objective(self, system: Any) -> Objective:
        if self.objective_name == "vamp2":
            return VAMP2(eps=self.eps, mean_free=self.mean_free)

        def observables(x: Tensor) -> Tensor:
            return torch.cat([x, x * x, system.q(x).reshape(-1, 1)], dim=1)

        return PredictionError(observables, reg=self.eps)

    def learning_sampler(self, system: Any, design: DataDesign | None = None) -> OneStepSampler:
        """The sampler of the learning data: the pipeline's design on the grid's box (and margin), with
        ``min(learn_states, design.n_states)`` states."""
        design = (DataDesign() if design is None else design).filled()
        return design_sampler(system, design, self.grid(system), self.basis_box(system),
                              n_states=min(self.learning.learn_states, int(design.n_states or 0)))

    def learning_data(self, system: Any, design: DataDesign | None = None) -> OneStepData:
        """The u = 0 one-step data of :meth:`learning_sampler` with all their successors."""
        return as_one_step_data(self.learning_sampler(system, design))

    def build(self, system: Any, design: DataDesign | None = None) -> nn.Module:
        grid = self.grid(system)
        self.initial = frozen_copy(grid)
        opts = self.learning
        basis = GaussianRBF(grid.centers.detach().clone(), grid.widths.detach().clone(),
                            trainable_centers=opts.learn_centers, trainable_widths=opts.learn_widths)
        data = self.learning_data(system, design)
        bounds = ParameterBounds.default(basis, data, center_box=self.basis_box(system), width_bounds=opts.width_bounds)
        if opts.pin_radius > 0:
            mask = basis.centers_within(opts.pin_radius)
            if bool(mask.any()):
                bounds.pin(basis, mask)
        self.result = fit_basis(basis, data, self.make_objective(system), steps=opts.steps, lr=opts.lr,
                                seed=opts.seed, batch_states=opts.batch_states,
                                batch_realizations=opts.batch_realizations, bounds=bounds)
        return frozen_copy(basis)
