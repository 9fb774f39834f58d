"""gEDMD: the Koopman *generator* straight from one-step data (Klus et al. 2020, "Data-driven approximation of the
Koopman generator: model reduction, system identification, and control").

For an SDE ``dx = b(x) dt + D(x) dW`` the Koopman generator is ``L phi = b . grad phi + 1/2 a : hess phi`` with
``a = D D'``. Per initial state ``x_i`` the R one-step successors ``y_il`` give the Kramers-Moyal estimates

    b_i = mean_l (y_il - x_i) / dt,        a_i = sum_l (d_il - dbar_i)(d_il - dbar_i)' / ((R - 1) dt),  d = y - x,

(``a_i`` is the centred sample covariance, so it has no ``b b' dt`` bias) and, with the basis's analytic
jacobian ``J`` ``(K, n)`` and hessian ``H`` ``(K, n, n)``, ``(L Psi)(x_i) = J(x_i) b_i + 1/2 H(x_i) : a_i``. Then

    G = (1/N) sum_i Psi(x_i) Psi(x_i)',     E = (1/N) sum_i Psi(x_i) (L Psi)(x_i)',     L = G^-1 E,

the Galerkin matrix of the generator (``L phi`` for ``phi = Psi'c`` is ``Psi'(L c)``). Unlike ``(K - I)/dt`` from
EDMD there is no ``O(dt)`` bias from the basis' curvature over one step, and the drift part is linear in the data,
so for a control-affine system with common random numbers the difference of two input modes is exact:
``b_i(u = e_j) - b_i(u = 0) = g_j(x_i)`` to rounding.

:class:`GeneratorAccumulator` keeps ``sum Psi Psi'``, the drift part ``sum Psi (J b)'`` and the diffusion part
``sum Psi (1/2 H : a)'`` separately (the diffusion of a control-affine system does not depend on u, so its
estimates from several input modes can be pooled).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from .._validation import check_device, check_finite, check_int, check_positive
from ..bases import GaussianRBF
from ..errors import ValidationError
from .edmd import edmd

__all__ = ["GeneratorAccumulator", "gedmd"]


def gedmd(G: torch.Tensor, E: torch.Tensor, reg: float = 0.0) -> torch.Tensor:
    """Koopman generator matrix ``L = (G + reg I)^-1 E`` (``(..., K, K)`` each -> ``(..., K, K)`` float64).

    ``Psi(x)' L c`` approximates ``L(Psi'c)(x)`` (least squares over the data). Same solver and conditioning
    checks as :func:`~sdeoc_torch.operators.edmd` (Cholesky; IllConditionedWarning and a ridge above the limits).
    The P-F generator on density coefficients is ``Lam^-1 L' Lam`` (:func:`pf_from_koopman` applies unchanged).
    """
    return edmd(G, E, reg=reg)


def _closed_form(basis: Any) -> bool:
    """Whether :func:`_rbf_terms` applies: a fixed float64 :class:`GaussianRBF` (its own class, not a subclass
    that may redefine the bumps)."""
    return type(basis) is GaussianRBF and basis.centers.dtype == torch.float64


def _rbf_terms(basis: GaussianRBF, x: torch.Tensor, b: torch.Tensor,
               a: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """``(Psi (B, K), J b (B, K), 1/2 H : a (B, K))`` of Gaussian bumps in closed form, without the Hessian.

    With ``z_k = W_k (x - c_k)`` (``W_k = diag(1/s_k^2)``): ``grad psi_k = -psi_k z_k`` and
    ``hess psi_k = psi_k (z_k z_k' - W_k)``, so ``J b = -psi (z . b)`` and
    ``1/2 H : a = 1/2 psi (z' a z - sum_d W_kd a_dd)``: ``O(B K n)`` memory instead of ``O(B K n^2)``."""
    with torch.no_grad():
        c = basis.centers.detach().to(dtype=torch.float64, device=x.device)
        w = basis.widths.detach().to(dtype=torch.float64, device=x.device).reciprocal().square()  # (K, n)
        xf = x.to(torch.float64)
        z = (xf[:, None, :] - c[None]) * w  # (B, K, n)
        psi = basis(xf).to(torch.float64)
        Lb = -psi * torch.einsum("bkn,bn->bk", z, b)
        if a is None:
            return psi, Lb, None
        za = torch.bmm(z, a)  # (B, K, n): z' a row-wise (a symmetric)
        quad = (za * z).sum(-1) - torch.diagonal(a, dim1=1, dim2=2) @ w.t()
        return psi, Lb, 0.5 * psi * quad


class GeneratorAccumulator:
    """Streaming gEDMD sums over initial states, float64, exactly mergeable.

    Args:
        basis: module with ``forward`` ``(B, n) -> (B, K)``, ``jacobian`` ``(B, n) -> (B, K, n)`` and ``hessian``
            ``(B, n) -> (B, K, n, n)`` (e.g. :class:`~sdeoc_torch.bases.GaussianRBF`, ``Monomials``).
        dt: the sampling step of the one-step data (> 0).
        diffusion: "sample" (centred sample covariance per state; needs R >= 2) or "none" (drop the second-order
            term: deterministic systems, where R = 1 suffices).
        max_elements: bound on the entries of the per-block hessian ``(b, K, n, n)`` (working memory).

    Each state's R realisations are needed together (the covariance is centred per state). :meth:`update` takes
    :class:`~sdeoc_torch.data.OneStepChunk` s: whole states (``realization_slice == (0, R)``) are reduced at once;
    chunks holding only part of their states' realisations (the sampler splits R when one state's realisations
    exceed its chunk bound) are held as per-state running sums ``(sum d, sum d d')`` keyed by ``state_slice``
    until all R have arrived, then reduced with ``a = (S2 - S1 S1'/R) / ((R - 1) dt)``. :meth:`update_xy` takes
    whole states only.

    Attributes: ``G`` ``(K, K)`` ``(1/N) sum Psi Psi'``; ``E`` ``(K, K)`` ``(1/N) sum Psi (L Psi)'``;
    ``E_drift``, ``E_diffusion`` its two parts; ``n_states`` (N, complete states), ``n_pairs`` (pairs in them),
    ``pending_states`` (states still waiting for realisations).
    """

    def __init__(self, basis: nn.Module | Any, dt: float, diffusion: str = "sample", max_elements: int = 2**22) -> None:
        for attr in ("jacobian", "hessian"):
            if not callable(getattr(basis, attr, None)):
                raise ValidationError(f"basis must provide {attr}(x) for gEDMD, got {type(basis).__name__}")
        if not callable(basis):
            raise ValidationError(f"basis must be callable (B, n) -> (B, K), got {type(basis).__name__}")
        if diffusion not in ("sample", "none"):
            raise ValidationError(f"diffusion must be 'sample' or 'none', got {diffusion!r}")
        self.basis = basis
        self.dt = check_positive(dt, "dt")
        self.diffusion = diffusion
        self.max_elements = check_int(max_elements, "max_elements")
        self.K: int | None = int(basis.K) if hasattr(basis, "K") else None
        self.n: int | None = int(basis.n) if hasattr(basis, "n") else None
        self.S_xx: torch.Tensor | None = None
        self.S_b: torch.Tensor | None = None
        self.S_a: torch.Tensor | None = None
        self.n_states = 0
        self.n_pairs = 0
        # state_slice -> [x (B, n), S1 (B, n), S2 (B, n, n), count, R]
        self._pending: dict[tuple[int, ...], list[Any]] = {}

    # -- accumulation
    def _check_xy(self, x: torch.Tensor, y: torch.Tensor) -> None:
        for t, nm in ((x, "x"), (y, "y")):
            if not isinstance(t, torch.Tensor) or not t.is_floating_point():
                raise ValidationError(f"{nm} must be a floating torch.Tensor, got {type(t).__name__}")
        if x.dim() != 2 or y.dim() != 3 or y.shape[0] != x.shape[0] or y.shape[2] != x.shape[1]:
            raise ValidationError(f"x must be (B, n) and y (B, Rc, n); got x {tuple(x.shape)}, y {tuple(y.shape)}")
        if self.n is not None and x.shape[1] != self.n:
            raise ValidationError(f"x must have n = {self.n} columns, got {tuple(x.shape)}")
        if x.shape[0] == 0 or y.shape[1] == 0:
            raise ValidationError(f"empty chunk: x {tuple(x.shape)}, y {tuple(y.shape)}")
        check_device(y, x.device, "y", "x")
        if self.S_xx is not None:
            check_device(x, self.S_xx.device, "x", "this accumulator's sums (kept on the device of its first chunk)")
        check_finite(x, "x")
        check_finite(y.reshape(-1, y.shape[-1]), "y")

    def update(self, chunk: Any) -> None:
        """Add a :class:`~sdeoc_torch.data.OneStepChunk` (``x`` ``(B, n)``, ``y`` ``(B, Rc, n)``); see the class."""
        if not (hasattr(chunk, "x") and hasattr(chunk, "y")):
            raise ValidationError(f"chunk must have x (B, n) and y (B, Rc, n), got {type(chunk).__name__}")
        R = int(getattr(chunk, "n_realizations", 0) or 0)
        r0, r1 = getattr(chunk, "realization_slice", (0, 0))
        if R == 0 or (r0, r1) == (0, R):
            self.update_xy(chunk.x, chunk.y)
            return
        x, y = chunk.x, chunk.y
        self._check_xy(x, y)
        if r1 - r0 != y.shape[1] or not 0 <= r0 < r1 <= R:
            raise ValidationError(f"chunk realization_slice {(r0, r1)} does not match y {tuple(y.shape)}, R = {R}")
        key = tuple(int(v) for v in chunk.state_slice)
        d = (y - x.unsqueeze(1)).to(torch.float64)
        s1, s2 = d.sum(dim=1), torch.einsum("bri,brj->bij", d, d)
        ent = self._pending.get(key)
        if ent is None:
            self._pending[key] = ent = [x.to(torch.float64).clone(), s1, s2, 0, R]
        else:
            if ent[0].shape != x.shape or not torch.equal(ent[0], x.to(torch.float64)) or ent[4] != R:
                raise ValidationError(f"chunk for states {key} has different states or R than earlier pieces")
            ent[1] += s1
            ent[2] += s2
        ent[3] += r1 - r0
        if ent[3] > R:
            raise ValidationError(f"states {key} received {ent[3]} > R = {R} realisations (a chunk was added twice)")
        if ent[3] == R:
            del self._pending[key]
            xs, S1, S2 = ent[0], ent[1], ent[2]
            b = S1 / (R * self.dt)
            a = None
            if self.diffusion == "sample":
                if R < 2:
                    raise ValidationError("diffusion='sample' needs at least 2 realisations per state")
                a = (S2 - torch.einsum("bi,bj->bij", S1, S1) / R) / ((R - 1) * self.dt)
            self._reduce(xs, b, a, R)

    @torch.no_grad()
    def update_xy(self, x: torch.Tensor, y: torch.Tensor) -> None:
        """Add whole states: ``x`` ``(B, n)`` with all their successors ``y`` ``(B, R, n)``."""
        self._check_xy(x, y)
        R = y.shape[1]
        d = (y - x.unsqueeze(1)).to(torch.float64)
        dbar = d.mean(dim=1)
        b = dbar / self.dt
        a = None
        if self.diffusion == "sample":
            if R < 2:
                raise ValidationError(
                    "diffusion='sample' needs at least 2 realisations per state (use diffusion='none' for "
                    "deterministic data)")
            dc = d - dbar.unsqueeze(1)
            a = torch.einsum("bri,brj->bij", dc, dc) / ((R - 1) * self.dt)
        self._reduce(x.to(torch.float64), b, a, R)

    @torch.no_grad()
    def _reduce(self, x: torch.Tensor, b: torch.Tensor, a: torch.Tensor | None, R: int) -> None:
        """Accumulate states ``x`` ``(B, n)`` with drift ``b`` ``(B, n)`` and diffusion ``a`` ``(B, n, n)``."""
        B, n = x.shape
        K_guess = self.K or 1
        closed = _closed_form(self.basis)
        # the closed form holds (b, K, n) pieces, the generic path the (b, K, n, n) Hessian
        rows = max(1, self.max_elements // max(1, K_guess * n * (2 if closed else n)))
        for r0 in range(0, B, rows):
            xb = x[r0 : r0 + rows]
            ab = None if a is None else a[r0 : r0 + rows]
            if closed:
                P, Lb, La = _rbf_terms(self.basis, xb, b[r0 : r0 + rows], ab)
            else:
                P, Lb, La = self._generic_terms(xb, b[r0 : r0 + rows], ab)
            K = P.shape[1]
            if self.K is not None and K != self.K:
                raise ValidationError(f"basis returned K = {K} features, expected {self.K}")
            self.K = K
            if self.S_xx is None:
                z = torch.zeros(K, K, dtype=torch.float64, device=P.device)
                self.S_xx, self.S_b, self.S_a = z, z.clone(), z.clone()
            assert self.S_b is not None and self.S_a is not None  # the three sums are set together
            self.S_xx.addmm_(P.t(), P)
            self.S_b.addmm_(P.t(), Lb)
            if La is not None:
                self.S_a.addmm_(P.t(), La)
        self.n_states += B
        self.n_pairs += B * R

    def _generic_terms(self, xb: torch.Tensor, b: torch.Tensor,
                       a: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """``(Psi, J b, 1/2 H : a)`` from the basis's own jacobian and hessian (any basis)."""
        P = self.basis(xb).to(torch.float64)
        if P.dim() != 2 or P.shape[0] != xb.shape[0]:
            raise ValidationError(f"basis must map (B, n) -> (B, K); got {tuple(P.shape)}")
        J = self.basis.jacobian(xb).to(torch.float64)  # (b, K, n)
        Lb = torch.einsum("bkn,bn->bk", J, b)
        if a is None:
            return P, Lb, None
        H = self.basis.hessian(xb).to(torch.float64)  # (b, K, n, n)
        return P, Lb, 0.5 * torch.einsum("bkij,bij->bk", H, a)

    # -- results
    def _check_ready(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(S_xx, S_b, S_a)``; ValidationError before the first complete state."""
        if self.S_xx is None or self.n_states == 0:
            raise ValidationError("GeneratorAccumulator has no complete states yet (call update first)")
        assert self.S_b is not None and self.S_a is not None  # the three sums are set together
        return self.S_xx, self.S_b, self.S_a

    @property
    def pending_states(self) -> int:
        """Number of states still waiting for some of their realisations."""
        return sum(int(v[0].shape[0]) for v in self._pending.values())

    @property
    def G(self) -> torch.Tensor:
        """``(K, K)`` ``(1/N) sum_i Psi(x_i) Psi(x_i)'`` over complete states (symmetric)."""
        S_xx, _, _ = self._check_ready()
        G = S_xx / self.n_states
        return 0.5 * (G + G.t())

    @property
    def E_drift(self) -> torch.Tensor:
        """``(K, K)`` ``(1/N) sum_i Psi(x_i) (J(x_i) b_i)'``."""
        _, S_b, _ = self._check_ready()
        return S_b / self.n_states

    @property
    def E_diffusion(self) -> torch.Tensor:
        """``(K, K)`` ``(1/N) sum_i Psi(x_i) (1/2 H(x_i) : a_i)'`` (zero for ``diffusion='none'``)."""
        _, _, S_a = self._check_ready()
        return S_a / self.n_states

    @property
    def E(self) -> torch.Tensor:
        """``(K, K)`` ``E_drift + E_diffusion`` = ``(1/N) sum_i Psi(x_i) (L Psi)(x_i)'``."""
        return self.E_drift + self.E_diffusion

    def generator(self, reg: float = 0.0) -> torch.Tensor:
        """``(K, K)`` Koopman generator matrix :func:`gedmd` ``(G, E, reg)``."""
        return gedmd(self.G, self.E, reg)

    # -- distribution
    def merge(self, other: GeneratorAccumulator) -> GeneratorAccumulator:
        """Add another accumulator's complete states into this one (in place; returns self). Both must have no
        pending (partial) states and the same dt."""
        if not isinstance(other, GeneratorAccumulator):
            raise ValidationError(f"other must be a GeneratorAccumulator, got {type(other).__name__}")
        if self._pending or other._pending:
            raise ValidationError("cannot merge accumulators holding partial states (pending realisations)")
        if other.dt != self.dt:
            raise ValidationError(f"cannot merge accumulators with dt = {self.dt} and dt = {other.dt}")
        if other.S_xx is None:
            return self
        if self.K is not None and other.K != self.K:
            raise ValidationError(f"cannot merge accumulators with K = {self.K} and K = {other.K}")
        assert other.S_b is not None and other.S_a is not None  # the three sums are set together
        if self.S_xx is None:
            self.K = other.K
            self.S_xx, self.S_b, self.S_a = other.S_xx.clone(), other.S_b.clone(), other.S_a.clone()
        else:
            assert self.S_b is not None and self.S_a is not None
            self.S_xx += other.S_xx.to(self.S_xx)
            self.S_b += other.S_b.to(self.S_b)
            self.S_a += other.S_a.to(self.S_a)
        self.n_states += other.n_states
        self.n_pairs += other.n_pairs
        return self

    def state_dict(self) -> dict[str, Any]:
        """Tensors and numbers only (``torch.load(weights_only=True)``-safe; the sums can be all-reduced).
        Raises while partial states are pending (their running sums are not part of the state)."""
        if self._pending:
            raise ValidationError(f"{self.pending_states} states still wait for realisations; finish them first")
        return {"S_xx": self.S_xx, "S_b": self.S_b, "S_a": self.S_a, "n_states": int(self.n_states),
                "n_pairs": int(self.n_pairs), "K": self.K, "dt": float(self.dt)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict` (replaces the current sums)."""
        try:
            S_xx, S_b, S_a = state["S_xx"], state["S_b"], state["S_a"]
            n_states, n_pairs, dt = int(state["n_states"]), int(state["n_pairs"]), float(state["dt"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValidationError(f"state must come from GeneratorAccumulator.state_dict(): {e}") from None
        if dt != self.dt:
            raise ValidationError(f"state has dt = {dt}, this accumulator dt = {self.dt}")
        self._pending = {}
        if S_xx is None:
            self.S_xx = self.S_b = self.S_a = None
            self.n_states = self.n_pairs = 0
            return
        if self.K is not None and tuple(S_xx.shape) != (self.K, self.K):
            raise ValidationError(f"state has sums of shape {tuple(S_xx.shape)}, expected K = {self.K}")
        if S_b.shape != S_xx.shape or S_a.shape != S_xx.shape or n_states < 0 or n_pairs < 0:
            raise ValidationError("state is inconsistent (shapes or counts)")
        self.K = int(S_xx.shape[0])
        self.S_xx, self.S_b, self.S_a = (t.to(torch.float64).clone() for t in (S_xx, S_b, S_a))
        self.n_states, self.n_pairs = n_states, n_pairs
