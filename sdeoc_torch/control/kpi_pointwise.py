"""KPI's pointwise closed loop: generator-EDMD moments with the policy inside (``closed_loop="pointwise"``).

From one-step data of every input mode at the same sample states ``x_i`` (``R`` successors each), per state:

* the drift of each mode, ``b(x_i, u) ~ mean (y - x_i) / dt``, regressed on the mode's input: ``b(x, u) = b0(x) +
  sum_j u_j bg_j(x)`` (exact for a control-affine system; the least squares over the modes, e.g. the mean and the
  half difference of u = +-a e_j);
* the noise covariance ``Sigma(x_i) ~ cov(y - x_i) / dt`` (within-state, averaged over the modes).

Applied to the basis (its Jacobian ``J`` and Hessian ``H``), ``A0(x) = J b0 + 0.5 H : Sigma`` and ``Ag_j(x) = J
bg_j`` are the generator of u = 0 and the control vector fields at each sample state. The closed loop of
``u = k(x)`` is then ``Lc = G^{-1} E[Phi (A0 + sum_j k_j Ag_j)']`` -- the generator-EDMD estimate of the closed
loop from the same data, with ``k_j(x)`` multiplied in at each state. The projection ``L0 + sum_j Pi(k_j) Lg_j``
instead multiplies ``k_j`` by the projection of ``g_j . grad phi`` on the basis, which loses what the product holds
outside the span (a dictionary of RBFs next to low-degree monomials loses much). ``L0``, ``Lg_j`` are the same
moments with ``k = 0`` and ``k = e_j``. Nothing is biased by the input amplitude (the drift is affine in u).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ..errors import DivergenceError, ValidationError

__all__ = ["PointwiseGenerators"]


class PointwiseGenerators:
    """Per-state generator rows of one design's one-step data (module docstring).

    Args:
        basis: the value basis (``jacobian`` and ``hessian`` needed).
        sampler: a :class:`~sdeoc_torch.data.OneStepSampler` over fixed initial states.
        modes: the design's input modes (``DataDesign.modes(m)``: "zero" or ``("step", j, a)``).
        m: input dimension. common_noise: as for the sampler's chunks.

    Attributes: ``X`` ``(N, n)`` states, ``Phi`` ``(N, K)``, ``A0`` ``(N, K)``, ``Ag`` ``(m, N, K)``.
    """

    def __init__(self, basis: Any, sampler: Any, modes: dict[str, Any], m: int, common_noise: bool,
                 dtype: torch.dtype = torch.float64) -> None:
        means, covs, inputs, X = [], [], [], None
        for key, mode in modes.items():
            x, mean, cov = _per_state_moments(sampler, mode, key, common_noise, dtype)
            X = x if X is None else X
            means.append(mean)
            covs.append(cov)
            inputs.append(_mode_input(mode, m, dtype))
        assert X is not None
        U = torch.cat([torch.ones(len(inputs), 1, dtype=dtype), torch.stack(inputs)], dim=1)  # (modes, 1 + m)
        if int(torch.linalg.matrix_rank(U)) < m + 1:
            raise ValidationError("closed_loop='pointwise' needs input modes that tell the drift at u = 0 from each "
                                  f"input's vector field (u = 0 and e_j, or u = +-a e_j); got {list(modes)}")
        dt = float(sampler.dt)
        coef = torch.linalg.pinv(U) @ torch.stack(means).reshape(len(inputs), -1)  # (1 + m, N n)
        drifts = coef.reshape(m + 1, *X.shape) / dt  # b0, bg_0, ..., bg_{m-1}
        sigma = torch.stack(covs).mean(0) / dt  # (N, n, n)
        self._set_rows(basis, X, drifts, sigma, dtype)

    @classmethod
    def from_model(cls, basis: Any, system: Any, X: Tensor, dtype: torch.dtype = torch.float64
                   ) -> PointwiseGenerators:
        """The rows of a model whose fields are known (``system.f``, ``system.g``, ``system.diffusion``) at the
        states ``X`` ``(N, n)``: ``b0 = f``, ``bg_j = g_j``, ``Sigma = s s'`` exactly, no sampling (e.g. an SDE
        fitted to a log, :class:`~sdeoc_torch.fitted_sde.FittedSDE`)."""
        self = cls.__new__(cls)
        X = X.to(dtype)
        with torch.no_grad():
            f, g, s = system.f(X).to(dtype), system.g(X).to(dtype), system.diffusion(X).to(dtype)
        drifts = torch.cat([f.unsqueeze(0), g.permute(2, 0, 1)])  # (1 + m, N, n)
        self._set_rows(basis, X, drifts, s @ s.transpose(1, 2), dtype)
        return self

    def _set_rows(self, basis: Any, X: Tensor, drifts: Tensor, sigma: Tensor, dtype: torch.dtype) -> None:
        """``X``, ``Phi`` and the rows ``A0``, ``Ag`` from the drifts ``(1 + m, N, n)`` and ``Sigma`` ``(N, n, n)``."""
        self.X = X
        self.Phi = torch.cat([basis(X[s:s + _BATCH]).to(dtype) for s in range(0, X.shape[0], _BATCH)])
        self.A0, self.Ag = _generator_rows(basis, X, drifts, sigma, dtype)
        if not (bool(torch.isfinite(self.A0).all()) and bool(torch.isfinite(self.Ag).all())):
            raise DivergenceError("KPI data: the pointwise generator rows are not finite (the basis overflows on the "
                                  "one-step data?)", diagnosis={"stage": "data", "non_finite": ["A0", "Ag"]})

    def moment(self, k: Tensor | None) -> Tensor:
        """``E[Phi (A0 + sum_j k_j Ag_j)']`` ``(K, K)`` for policy values ``k`` ``(N, m)`` at the states (None:
        ``k = 0``)."""
        rows = self.A0 if k is None else self.A0 + torch.einsum("bj,jbk->bk", k, self.Ag)
        return self.Phi.T @ rows / self.X.shape[0]

    def control_moments(self) -> Tensor:
        """``E[Phi Ag_j']`` ``(m, K, K)``."""
        return torch.einsum("bk,jbl->jkl", self.Phi, self.Ag) / self.X.shape[0]


_BATCH = 65536


def _mode_input(mode: Any, m: int, dtype: torch.dtype) -> Tensor:
    u = torch.zeros(m, dtype=dtype)
    if mode == "zero":
        return u
    if isinstance(mode, tuple) and mode and mode[0] == "step":
        u[int(mode[1])] = float(mode[2]) if len(mode) > 2 else 1.0
        return u
    raise ValidationError(f"closed_loop='pointwise' needs constant input modes ('zero' or ('step', j, a)), "
                          f"got {mode!r}")


def _per_state_moments(sampler: Any, mode: Any, key: str, common_noise: bool,
                       dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """``(x (N, n), mean increment (N, n), within-state covariance of the increments (N, n, n))`` of one mode."""
    xs: dict[int, Tensor] = {}
    s1: dict[int, Tensor] = {}
    s2: dict[int, Tensor] = {}
    cnt: dict[int, int] = {}
    for ch in sampler.chunks(inputs=mode, common_noise=common_noise, noise_stream=None if common_noise else key):
        start = int(ch.state_slice[0])
        inc = (ch.y - ch.x.unsqueeze(1)).to(dtype)
        if start not in xs:
            xs[start], s1[start], cnt[start] = ch.x.to(dtype), inc.sum(1), 0
            s2[start] = torch.einsum("bri,brj->bij", inc, inc)
        else:
            s1[start] = s1[start] + inc.sum(1)
            s2[start] = s2[start] + torch.einsum("bri,brj->bij", inc, inc)
        cnt[start] += inc.shape[1]
    order = sorted(xs)
    x = torch.cat([xs[i] for i in order])
    R = torch.tensor([cnt[i] for i in order for _ in range(xs[i].shape[0])], dtype=dtype)
    if int(R.min()) < 2:
        raise ValidationError("closed_loop='pointwise' needs n_realizations >= 2 (the noise from the spread)")
    mean = torch.cat([s1[i] for i in order]) / R[:, None]
    second = torch.cat([s2[i] for i in order]) / R[:, None, None]
    cov = (second - torch.einsum("bi,bj->bij", mean, mean)) * (R / (R - 1))[:, None, None]
    return x, mean, cov


def _generator_rows(basis: Any, X: Tensor, drifts: Tensor, sigma: Tensor,
                    dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """``A0 = J b0 + 0.5 H : Sigma`` ``(N, K)`` and ``Ag_j = J bg_j`` ``(m, N, K)``, in batches of states."""
    a0, ag = [], []
    step = max(1, _BATCH // max(1, 4 * int(basis.K)))
    for s in range(0, X.shape[0], step):
        x = X[s:s + step]
        J, H = basis.jacobian(x).to(dtype), basis.hessian(x).to(dtype)
        a0.append(torch.einsum("bkn,bn->bk", J, drifts[0, s:s + step])
                  + 0.5 * torch.einsum("bkij,bij->bk", H, sigma[s:s + step]))
        ag.append(torch.einsum("bkn,jbn->jbk", J, drifts[1:, s:s + step]))
    return torch.cat(a0), torch.cat(ag, dim=1)
