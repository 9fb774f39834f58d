"""Independent reference solver: the stationary HJB equation on a grid (Markov chain approximation).

Every controller in the project is judged against the optimum computed here (see
:mod:`sdeoc_torch.evaluation`). The solver shares no code with the data-driven methods: it evaluates the
true model ``f, g, sigma * noise, q, r`` at grid nodes and solves

    0 = min_u [ q(x) + r |u|^2 + (f(x) + g(x) u) . grad V + 1/2 tr(a(x) hess V) ] - lambda V,
    a(x) = sigma^2 noise(x) noise(x)',   V(0) = 0,

with ``lambda = discount`` (0 by default: undiscounted, infinite horizon).

Discretisation (Kushner-Dupuis Markov chain approximation). On a uniform grid with spacing ``h_d``
the generator ``L^u`` of a continuous-time Markov chain replaces the diffusion:

* drift ``b = f + g u`` upwinded by sign: rate ``b_d^+ / h_d`` to the ``+d`` neighbour, ``b_d^- / h_d`` to the
  ``-d`` neighbour;
* diffusion by central second differences: rate ``a_dd / (2 h_d^2)`` to both ``d`` neighbours;
* cross terms ``a_de`` (d != e) by Kushner's diagonally-dominant scheme: rate ``|a_de| / (2 h_d h_e)`` to the two
  diagonal neighbours along ``sign(a_de)``, the same amount taken off the four axis rates. The scheme is monotone
  only where ``a_dd / h_d^2 >= sum_e |a_de| / (h_d h_e)``; where that fails :class:`CrossDiffusionError` is raised
  (:mod:`sdeoc_torch.reference_wide` has a monotone scheme for any diffusion, e.g. double_well_discounted's).

All rates are non-negative, so ``lambda I - L^u`` is an M-matrix and the scheme is monotone, stable and
convergent (first order in ``h`` where the drift dominates, second order where diffusion dominates).

Boundary: *reflecting*. A jump that would leave the box is suppressed (the neighbour index is clamped to the node
itself). The continuous analogue is a state reflected at the box edge for free; this biases the value *downwards* near
the edge wherever the optimally controlled (or the noise-driven) motion points outwards: the wall does for nothing
what the control would have to pay for, and the upwinded outward gradient at the edge is zero, so the computed policy
there is too weak (it may even be 0: "let the wall push back"). The error decays into the interior over a boundary
layer (wider where the diffusion ``a`` is large against the drift); hence ``margin``: solve on a box larger than the
domain ``D`` of interest (default ``margin = 1``: half-widths doubled) and trust only ``D``. The policy tends to 0 at
the grid edge itself (Neumann condition V' = 0 of the reflecting wall); how the policy at the edge of D settles as the
margin grows is measured in benchmarks/REFERENCE.md.

Origin: the grid is built to contain ``x = 0`` as a node, which is made *absorbing* with ``V(0) = 0`` (Dirichlet),
unless the problem is discounted and the origin is not a fixed point (see below). Why: the problem is undiscounted
with ``q(0) = 0``. For the systems this project targets ``f(0) = 0`` and ``noise(0) = 0`` (multiplicative noise), so
the origin is an exact fixed point of the optimally controlled diffusion and ``V(0) = 0`` holds exactly; the absorbing
node makes the undiscounted linear systems non-singular under every policy that reaches the origin, with an ``O(h^2)``
error only near it (the cost near 0 is ``O(|x|^2)``). A vanishing-discount normalisation would be needed instead when
the noise does not vanish at the origin (then the undiscounted cost is infinite, the meaningful quantity is the
ergodic cost); the solver then warns, and the result is the cost until the chain first hits the origin node, not an
ergodic relative value. With a discount ``lambda > 0`` (the system's ``discount``) such a problem is well posed as it
stands: the origin is then an ordinary node and ``(lambda I - L^u)`` is a non-singular M-matrix for every policy.

Solution method: Howard policy iteration. Policy evaluation is one sparse linear solve
(:func:`scipy.sparse.linalg.spsolve`); improvement minimises, node by node and *exactly*, the discrete Hamiltonian
``r|u|^2 + sum_d [b_d^+ D_d^+ V - b_d^- D_d^- V]`` with the upwinded one-sided differences (piecewise quadratic in
each input: its minimum is a stationary point of one sign pattern, a kink or a bound; all candidates are evaluated),
optionally under box input bounds. For ``m > 1`` inputs a few exact coordinate sweeps are made (improvement is still
monotone). The unconstrained stationary point of a piece is the familiar ``u = -(1/2r) g' grad V`` with the upwinded
gradient. Because ``u = 0`` need not stabilise (e.g. ``x' = 0.01 x^3``), policy iteration starts from a discounted
problem and walks the discount down (``continuation``) to ``discount``; each stage starts from the previous stage's
policy.
"""

from __future__ import annotations

import itertools
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from torch import Tensor, nn

from ._validation import as_box, as_states, check_int, check_positive
from .errors import ConvergenceWarning, DivergenceError, ValidationError
from .progress import note as progress_note
from .systems import discount_of

__all__ = ["HJBSolution", "HJBDiagnostics", "GridInterpolant", "CrossDiffusionError", "solve_hjb_grid",
           "grid_generator"]


class CrossDiffusionError(ValidationError):
    """Cross-diffusion too strong for Kushner's monotone scheme on the grid (``solve_hjb_wide`` takes any)."""


class GridInterpolant(nn.Module):
    """Multilinear interpolation of node values on a uniform tensor grid, as an ``nn.Module``.

    ``forward(x)``: ``(B, n) -> (B, C)``. Points outside the grid box are clamped to it (constant extension of
    the edge values). Buffers follow ``.to(device)``; the output takes the dtype and device of ``x``.

    Args:
        lo: ``(n,)`` coordinates of the first node per dimension.
        h: ``(n,)`` grid spacing per dimension.
        shape: nodes per dimension ``(n_1, ..., n_n)``.
        values: ``(n_1 * ... * n_n, C)`` node values in C (row-major) order.
    """

    # buffers registered in __init__ (declared so that attribute access is typed Tensor, not Tensor | Module)
    lo: Tensor
    h: Tensor
    values: Tensor
    strides: Tensor
    sizes: Tensor

    def __init__(self, lo: Tensor, h: Tensor, shape: Sequence[int], values: Tensor) -> None:
        super().__init__()
        self.shape = tuple(int(s) for s in shape)
        self.n = len(self.shape)
        if values.dim() != 2 or values.shape[0] != math.prod(self.shape):
            raise ValidationError(f"values must have shape ({math.prod(self.shape)}, C), got {tuple(values.shape)}")
        strides = [1] * self.n
        for d in range(self.n - 2, -1, -1):
            strides[d] = strides[d + 1] * self.shape[d + 1]
        self.register_buffer("lo", torch.as_tensor(lo, dtype=torch.float64).reshape(self.n).clone())
        self.register_buffer("h", torch.as_tensor(h, dtype=torch.float64).reshape(self.n).clone())
        self.register_buffer("values", values.detach().to(torch.float64).clone())
        self.register_buffer("strides", torch.tensor(strides, dtype=torch.long))
        self.register_buffer("sizes", torch.tensor(self.shape, dtype=torch.long))

    def forward(self, x: Tensor) -> Tensor:
        """Interpolate at ``x``: ``(B, n) -> (B, C)``."""
        x = as_states(x, self.n, "x", allow_empty=True)
        dev = x.device
        lo, h, vals = self.lo.to(dev), self.h.to(dev), self.values.to(dev)
        strides, sizes = self.strides.to(dev), self.sizes.to(dev)
        s = (x.to(torch.float64) - lo) / h
        s = torch.minimum(torch.clamp(s, min=0.0), (sizes - 1).to(torch.float64))
        i0 = torch.minimum(torch.floor(s).long(), torch.clamp(sizes - 2, min=0))
        w = s - i0.to(torch.float64)  # (B, n) in [0, 1]
        out = torch.zeros(x.shape[0], vals.shape[1], dtype=torch.float64, device=dev)
        for corner in itertools.product((0, 1), repeat=self.n):
            c = torch.tensor(corner, dtype=torch.long, device=dev)
            idx = torch.minimum(i0 + c, sizes - 1)
            weight = torch.prod(torch.where(c.bool(), w, 1.0 - w), dim=1)
            out = out + weight[:, None] * vals[(idx * strides).sum(dim=1)]
        return out.to(x.dtype)


@dataclass(frozen=True)
class HJBDiagnostics:
    """How the policy iteration of :func:`solve_hjb_grid` went.

    Attributes:
        iterations: total policy-iteration steps over all continuation stages.
        policy_change: ``max |u_new - u_old|`` at the last step.
        residual: max over nodes of ``|HJB residual|`` of the discrete equation at the final (V, U).
        converged: whether the last stage met its tolerance.
        stages: ``(discount, iterations)`` per continuation stage.
        runtime_s: wall time of the solve.
    """

    iterations: int
    policy_change: float
    residual: float
    converged: bool
    stages: list[tuple[float, int]]
    runtime_s: float


@dataclass
class HJBSolution:
    """Result of :func:`solve_hjb_grid`.

    Attributes:
        grid: tuple of ``n`` float64 tensors, the node coordinates per dimension ``(n_d,)``; ``0`` is a node.
        V: ``(n_1, ..., n_n)`` value at the nodes.
        U: ``(n_1, ..., n_n, m)`` policy at the nodes (``U = 0`` at the origin).
        box: ``(n, 2)`` the grid box actually used (the domain widened by ``margin``, aligned to the origin).
        diagnostics: the solver's record (:class:`HJBDiagnostics`); its fields ``iterations``,
            ``policy_change``, ``residual``, ``converged``, ``stages`` and ``runtime_s`` are also readable
            (read-only) as attributes of the solution itself.
        discount: the final discount (0 = undiscounted).
        system_name: ``system.name`` when present.
    """

    grid: tuple[Tensor, ...]
    V: Tensor
    U: Tensor
    box: Tensor
    diagnostics: HJBDiagnostics
    discount: float
    system_name: str = ""
    scheme: ClassVar[str] = "kushner"  # the discretisation, in summary() (another solver's subclass names its own)
    _value_interp: GridInterpolant | None = field(default=None, repr=False)
    _policy_interp: GridInterpolant | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        lo = torch.stack([g[0] for g in self.grid])
        h = torch.stack([g[1] - g[0] for g in self.grid])
        shape = tuple(int(g.numel()) for g in self.grid)
        self._value_interp = GridInterpolant(lo, h, shape, self.V.reshape(-1, 1))
        self._policy_interp = GridInterpolant(lo, h, shape, self.U.reshape(-1, self.U.shape[-1]))

    # The diagnostics' fields stay readable under their names from before the grouping (callers, tests, summary()).
    @property
    def iterations(self) -> int:
        return self.diagnostics.iterations

    @property
    def policy_change(self) -> float:
        return self.diagnostics.policy_change

    @property
    def residual(self) -> float:
        return self.diagnostics.residual

    @property
    def converged(self) -> bool:
        return self.diagnostics.converged

    @property
    def stages(self) -> list[tuple[float, int]]:
        return self.diagnostics.stages

    @property
    def runtime_s(self) -> float:
        return self.diagnostics.runtime_s

    @property
    def n(self) -> int:
        return len(self.grid)

    @property
    def m(self) -> int:
        return int(self.U.shape[-1])

    def value(self, x: Tensor) -> Tensor:
        """Interpolated value ``V(x)``: ``(B, n) -> (B,)`` (clamped to the grid box outside it)."""
        assert self._value_interp is not None
        return self._value_interp(x)[:, 0]

    def policy(self, x: Tensor) -> Tensor:
        """Interpolated optimal policy ``u(x)``: ``(B, n) -> (B, m)`` (clamped to the grid box outside it)."""
        assert self._policy_interp is not None
        return self._policy_interp(x)

    def controller(self) -> GridInterpolant:
        """The policy as an ``nn.Module`` ``(B, n) -> (B, m)``, usable wherever a controller is expected."""
        assert self._policy_interp is not None
        return self._policy_interp

    def summary(self) -> dict[str, Any]:
        """JSON-friendly description of the solve (no arrays)."""
        return {
            "system": self.system_name,
            "shape": [int(g.numel()) for g in self.grid],
            "spacing": [float(g[1] - g[0]) for g in self.grid],
            "box": self.box.tolist(),
            "iterations": self.iterations,
            "policy_change": self.policy_change,
            "residual": self.residual,
            "converged": self.converged,
            "stages": [list(s) for s in self.stages],
            "discount": self.discount,
            "scheme": self.scheme,
            "runtime_s": self.runtime_s,
        }


def _check_system(system: Any) -> tuple[int, int, float]:
    for attr in ("n", "m", "r", "sigma", "box", "f", "g", "noise", "q"):
        if not hasattr(system, attr):
            raise ValidationError(f"system must provide '{attr}' (ControlAffineSDE contract); {type(system).__name__}")
    n = check_int(system.n, "system.n")
    m = check_int(system.m, "system.m")
    r = check_positive(system.r, "system.r")
    check_positive(system.sigma, "system.sigma", allow_zero=True)
    return n, m, r


def _build_grid(box: Tensor, num: Sequence[int]) -> list[np.ndarray]:
    """Uniform nodes ``k h_d`` (integers k) inside ``box``, so that the origin is always a node."""
    axes = []
    for d in range(box.shape[0]):
        lo, hi = float(box[d, 0]), float(box[d, 1])
        h = (hi - lo) / (num[d] - 1)
        k_lo = math.ceil(lo / h - 1e-9)
        k_hi = math.floor(hi / h + 1e-9)
        axes.append(h * np.arange(k_lo, k_hi + 1, dtype=np.float64))
    return axes


def _bounds(u_bounds: Any, m: int) -> tuple[np.ndarray, np.ndarray]:
    if u_bounds is None:
        return np.full(m, -np.inf), np.full(m, np.inf)
    try:
        lo_t, hi_t = u_bounds
        lo = np.broadcast_to(np.asarray(lo_t, dtype=np.float64), (m,)).copy()
        hi = np.broadcast_to(np.asarray(hi_t, dtype=np.float64), (m,)).copy()
    except (TypeError, ValueError) as e:
        raise ValidationError(f"u_bounds must be (low, high), scalars or (m,) = ({m},) arrays: {e}") from None
    if np.isnan(lo).any() or np.isnan(hi).any() or not (lo < hi).all():
        raise ValidationError(f"u_bounds must have low < high (no NaN) per input, got {lo.tolist()}, {hi.tolist()}")
    if (lo > 0).any() or (hi < 0).any():
        raise ValidationError("u_bounds must contain u = 0 (the origin is an equilibrium only with u = 0)")
    return lo, hi


class _Chain:
    """The Markov chain approximation on a grid: model at the nodes, reflecting neighbour indices, rates."""

    def __init__(self, system: Any, nums: Sequence[int], box: Tensor, max_nodes: int) -> None:
        n, m, r = _check_system(system)
        self.n, self.m, self.r = n, m, r
        axes = _build_grid(box, nums)
        self.axes = axes
        self.shape = tuple(len(a) for a in axes)
        N = math.prod(self.shape)
        if N > max_nodes:
            raise ValidationError(f"num gives {N} nodes > max_nodes = {max_nodes}")
        self.N = N
        self.hs = np.array([a[1] - a[0] for a in axes])
        mesh = np.meshgrid(*axes, indexing="ij")
        self.X = np.stack([mm.reshape(-1) for mm in mesh], axis=1)  # (N, n)
        self.Xt = torch.as_tensor(self.X, dtype=torch.float64)
        self.origin = int(np.ravel_multi_index(tuple(int(np.argmin(np.abs(a))) for a in axes), self.shape))
        # model at the nodes (float64, the system's own torch code)
        with torch.no_grad():
            self.F = system.f(self.Xt).detach().cpu().numpy().reshape(N, n)
            self.G = system.g(self.Xt).detach().cpu().numpy().reshape(N, n, m)
            S = (float(system.sigma) * system.noise(self.Xt)).detach().cpu().numpy().reshape(N, n, -1)
            self.Qc = system.q(self.Xt).detach().cpu().numpy().reshape(N)
        for name, arr in (("f", self.F), ("g", self.G), ("noise", S), ("q", self.Qc)):
            if not np.isfinite(arr).all():
                raise ValidationError(f"system.{name} is not finite on the grid box {box.tolist()}")
        self.a = np.einsum("nip,njp->nij", S, S)

        # neighbour indices; reflecting boundary = clamp the index (a jump out of the box stays put)
        idx = np.stack(np.unravel_index(np.arange(N), self.shape), axis=1)  # (N, n)
        hi_idx = np.asarray(self.shape) - 1

        def flat(offset: Sequence[int]) -> np.ndarray:
            j = np.clip(idx + np.asarray(offset)[None, :], 0, hi_idx)
            return np.ravel_multi_index(tuple(j.T), self.shape)

        self.plus, self.minus = [], []
        for d in range(n):
            unit = [0] * n
            unit[d] = 1
            self.plus.append(flat(unit))
            unit[d] = -1
            self.minus.append(flat(unit))
        # policy-independent diffusion rates: (target index array, rate array) pairs
        self.diff_targets, self.diff_rates = self._diffusion_rates(S, flat)
        self.rows_all = np.arange(N)
        self.not_origin = self.rows_all != self.origin
        # the origin node is absorbing (V(0) = 0) unless solve_hjb_grid finds a discounted problem whose origin is
        # not a fixed point (additive noise): then V(0) > 0 and every node is a plain node
        self.absorbing = True

    def _diffusion_rates(self, S: np.ndarray, flat: Callable[[Sequence[int]], np.ndarray]
                         ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Kushner's rates of the diffusion ``a = S S'`` (``S`` ``(N, n, p)``): ``(targets, rates)`` pairs."""
        targets: list[np.ndarray] = []
        rates: list[np.ndarray] = []
        n, a, hs = self.n, self.a, self.hs
        axis_rate = [a[:, d, d] / (2 * hs[d] ** 2) for d in range(n)]
        for d, e in itertools.combinations(range(n), 2):
            ade = a[:, d, e]
            if not np.any(ade != 0):
                continue
            c = np.abs(ade) / (2 * hs[d] * hs[e])
            pos, neg = np.where(ade > 0, c, 0.0), np.where(ade < 0, c, 0.0)
            for sd, se, rate in ((1, 1, pos), (-1, -1, pos), (1, -1, neg), (-1, 1, neg)):
                off = [0] * n
                off[d], off[e] = sd, se
                targets.append(flat(off))
                rates.append(rate)
            axis_rate[d] = axis_rate[d] - c
            axis_rate[e] = axis_rate[e] - c
        for d in range(n):
            worst = float(axis_rate[d].min())
            scale = float(np.abs(a[:, d, d]).max()) / (2 * hs[d] ** 2) + 1e-300
            if worst < -1e-12 * scale:
                raise CrossDiffusionError(
                    f"system: the diffusion's cross terms are too strong for the monotone scheme on this grid "
                    f"(a_dd/h_d^2 < sum |a_de|/(h_d h_e) in dimension {d}, worst axis rate {worst:.3g}); "
                    "change the grid spacings (num) or use sdeoc_torch.reference_wide.solve_hjb_wide (any diffusion)"
                )
            targets += [self.plus[d], self.minus[d]]
            rates += [np.maximum(axis_rate[d], 0.0), np.maximum(axis_rate[d], 0.0)]
        return targets, rates

    def drift(self, U: np.ndarray) -> np.ndarray:
        return self.F + np.einsum("nij,nj->ni", self.G, U)

    def rates_for(self, U: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        B = self.drift(U)
        targets, rates = list(self.diff_targets), list(self.diff_rates)
        for d in range(self.n):
            targets += [self.plus[d], self.minus[d]]
            rates += [np.maximum(B[:, d], 0.0) / self.hs[d], np.maximum(-B[:, d], 0.0) / self.hs[d]]
        return targets, rates

    def generator(self, U: np.ndarray, absorbing: bool) -> tuple[sp.csr_matrix, np.ndarray]:
        """``(L, exit rates)``: off-diagonal part of the generator as a sparse matrix, and the total rates."""
        targets, rates = self.rates_for(U)
        T = np.concatenate(targets)
        R = np.concatenate(rates)
        rows = np.tile(self.rows_all, len(targets))
        keep = (T != rows) & (R > 0)  # self-jumps (clamped at the edge) cancel
        if absorbing:
            keep &= np.tile(self.not_origin, len(targets))
        off = sp.csr_matrix((R[keep], (rows[keep], T[keep])), shape=(self.N, self.N))
        out = np.bincount(rows[keep], weights=R[keep], minlength=self.N)
        return off, out

    def evaluate(self, U: np.ndarray, lam: float) -> np.ndarray:
        """Solve ``(lam I - L^u) V = q + r|u|^2``, with ``V(0) = 0`` when the origin is absorbing."""
        off, out = self.generator(U, absorbing=self.absorbing)
        diag = lam + out
        rhs = self.Qc + self.r * np.sum(U**2, axis=1)
        if self.absorbing:
            diag[self.origin] = 1.0
            rhs[self.origin] = 0.0
        M = (sp.diags(diag) - off).tocsc()
        with warnings.catch_warnings():
            warnings.simplefilter("error", spla.MatrixRankWarning)
            try:
                V = spla.spsolve(M, rhs)
            except (spla.MatrixRankWarning, RuntimeError) as err:
                raise DivergenceError(
                    f"policy evaluation is singular at discount {lam:g}: the policy does not reach the origin from "
                    f"every node ({err}); raise the final discount or refine the continuation"
                ) from None
        V = np.asarray(V, dtype=np.float64)
        if not np.isfinite(V).all() or V.min() < -1e-8 * max(1.0, float(np.abs(V).max())):
            raise DivergenceError(
                f"policy evaluation at discount {lam:g} gave a non-finite or negative value (min {np.nanmin(V):.3g}): "
                "the policy does not reach the origin from every node"
            )
        return V

    def one_sided(self, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Upwind differences ``(D+ V, D- V)``, each ``(N, n)`` (0 across the reflecting edge)."""
        Dp = np.stack([(V[self.plus[d]] - V) / self.hs[d] for d in range(self.n)], axis=1)
        Dm = np.stack([(V - V[self.minus[d]]) / self.hs[d] for d in range(self.n)], axis=1)
        return Dp, Dm

    def hamiltonian(self, V: np.ndarray, U: np.ndarray) -> np.ndarray:
        """``q + r|u|^2 + L^u V`` at the nodes, ``(N,)`` (the discrete HJB residual for lam = 0)."""
        Dp, Dm = self.one_sided(V)
        B = self.drift(U)
        out = self.Qc + self.r * np.sum(U**2, axis=1)
        out = out + np.sum(np.maximum(B, 0.0) * Dp - np.maximum(-B, 0.0) * Dm, axis=1)
        for tgt, rate in zip(self.diff_targets, self.diff_rates, strict=True):
            out = out + rate * (V[tgt] - V)
        return out

    def improve(self, V: np.ndarray, U: np.ndarray, ulo: np.ndarray, uhi: np.ndarray) -> np.ndarray:
        """Exact pointwise minimiser of the discrete Hamiltonian (coordinate sweeps for m > 1), ``(N, m)``."""
        n, N, r, G = self.n, self.N, self.r, self.G
        U = U.copy()
        Dp, Dm = self.one_sided(V)
        for _ in range(1 if self.m == 1 else 4):
            for j in range(self.m):
                Gj = G[:, :, j]  # (N, n)
                c = self.drift(U) - Gj * U[:, j : j + 1]  # drift without input j

                def phi(t: np.ndarray, Gj: np.ndarray = Gj, c: np.ndarray = c) -> np.ndarray:
                    bb = c + Gj * t[:, None]
                    return r * t**2 + np.sum(np.maximum(bb, 0.0) * Dp - np.maximum(-bb, 0.0) * Dm, axis=1)

                # piecewise quadratic in t: the minimum is a piece's stationary point, a kink or a bound
                cands = []
                for signs in itertools.product((True, False), repeat=n):
                    Dsel = np.where(np.asarray(signs)[None, :], Dp, Dm)
                    cands.append(-np.sum(Gj * Dsel, axis=1) / (2 * r))
                with np.errstate(divide="ignore", invalid="ignore"):
                    for d in range(n):
                        cands.append(np.where(Gj[:, d] != 0, -c[:, d] / Gj[:, d], 0.0))
                for bound in (ulo[j], uhi[j]):
                    if np.isfinite(bound):
                        cands.append(np.full(N, bound))
                cand = np.clip(np.stack(cands, axis=1), ulo[j], uhi[j])  # (N, C)
                vals = np.stack([phi(cand[:, k]) for k in range(cand.shape[1])], axis=1)
                U[:, j] = cand[np.arange(N), np.argmin(vals, axis=1)]
        if self.absorbing:
            U[self.origin] = 0.0
        return U


def _grid_box(system: Any, box: Any, margin: float) -> Tensor:
    n = check_int(system.n, "system.n")
    margin = check_positive(margin, "margin", allow_zero=True)
    b = as_box(system.box if box is None else box, n, "box").clone()
    half = 0.5 * (b[:, 1] - b[:, 0])
    b[:, 0] -= margin * half
    b[:, 1] += margin * half
    if not bool(((b[:, 0] < 0) & (b[:, 1] > 0)).all()):
        raise ValidationError(f"box must contain the origin strictly inside (it is the target), got {b.tolist()}")
    return b


def _nums(num: Any, n: int) -> list[int]:
    nums = [num] * n if isinstance(num, (int, float)) and not isinstance(num, bool) else list(num)
    if len(nums) != n:
        raise ValidationError(f"num must be an int or have n = {n} entries, got {num!r}")
    return [check_int(k, "num", minimum=5) for k in nums]


def _policy_on_grid(chain: _Chain, policy: Callable[[Tensor], Tensor], name: str) -> np.ndarray:
    """``policy`` at the grid nodes, ``(N, m)`` float64 (ValidationError when not finite)."""
    with torch.no_grad():
        U = np.asarray(policy(chain.Xt).detach().cpu().numpy(), dtype=np.float64).reshape(chain.N, chain.m)
    if not np.isfinite(U).all():
        raise ValidationError(f"{name} returned NaN or inf on the grid")
    return U


def grid_generator(
    system: Any,
    num: int | Sequence[int] = 201,
    box: Tensor | Sequence | None = None,
    margin: float = 0.0,
    policy: Callable[[Tensor], Tensor] | None = None,
    max_nodes: int = 2_000_000,
) -> tuple[Tensor, sp.csr_matrix]:
    """The Markov-chain generator used by :func:`solve_hjb_grid`, for a fixed policy (no absorbing origin).

    ``(L V)_i ~ b(x_i) . grad V + 1/2 tr(a(x_i) hess V)`` with ``b = f + g u``; rows sum to 0 (reflecting box).
    For a quadratic ``V`` at nodes not on the box edge the diffusion part is exact and the upwind drift part errs
    by exactly ``sum_d |b_d| h_d V_dd / 2`` (numerical diffusion), which makes a sharp test of the assembly.

    Args: as :func:`solve_hjb_grid`; ``policy`` ``(N, n) -> (N, m)`` (default u = 0).
    Returns: ``(X (N, n) float64 nodes in row-major order, L (N, N) scipy.sparse.csr_matrix)``.
    """
    b = _grid_box(system, box, margin)
    chain = _Chain(system, _nums(num, int(system.n)), b, check_int(max_nodes, "max_nodes"))
    U = np.zeros((chain.N, chain.m)) if policy is None else _policy_on_grid(chain, policy, "policy")
    off, out = chain.generator(U, absorbing=False)
    return chain.Xt.clone(), (off - sp.diags(out)).tocsr()


def solve_hjb_grid(
    system: Any,
    num: int | Sequence[int] = 201,
    box: Tensor | Sequence | None = None,
    margin: float = 1.0,
    u_bounds: tuple[Any, Any] | None = None,
    discount: float | None = None,
    continuation: Sequence[float] = (1.0, 0.1, 0.01, 0.001),
    max_iter: int = 200,
    tol: float = 1e-9,
    initial_policy: Callable[[Tensor], Tensor] | None = None,
    max_nodes: int = 2_000_000,
) -> HJBSolution:
    """Solve the stationary HJB equation of ``system`` by policy iteration on a monotone upwind grid.

    See the module docstring for the scheme, the reflecting boundary (and its downward bias of V near the box
    edge) and the absorbing origin.

    Args:
        system: a control-affine SDE (``n, m, f, g, noise, sigma, q, r, box``); ``f, g, noise, q`` are called on
            ``(N, n)`` float64 node batches.
        num: nodes per dimension spanning the grid box (int or one per dimension, >= 5). The nodes are the
            multiples ``k h_d`` of ``h_d = width_d / (num_d - 1)`` inside the box, so the origin is a node;
            for a symmetric box and odd ``num`` exactly ``num`` nodes span it.
        box: ``(n, 2)`` domain; default ``system.box``.
        margin: each half-width of the box is enlarged by this fraction on both sides (0 = the box itself;
            default 1, i.e. the grid box is D scaled by 2 about its centre).
        u_bounds: optional ``(low, high)`` input bounds (scalars or ``(m,)``); must contain 0.
        discount: final discount rate ``lambda >= 0`` (default the system's ``discount``). With ``lambda > 0`` and
            an origin that is not a fixed point (additive noise), the origin is an ordinary node (V(0) > 0).
        continuation: discounts walked down (stages kept only while larger than ``discount``) before the final
            stage, to start policy iteration from u = 0 even when u = 0 does not stabilise.
        max_iter: policy-iteration steps per stage.
        tol: the final stage stops when ``max |u_new - u_old| <= tol * (1 + max |u|)`` (intermediate stages use
            ``max(tol, 1e-4)``).
        initial_policy: optional ``(N, n) -> (N, m)`` starting policy (default u = 0).
        max_nodes: refuse grids with more nodes than this (memory guard).

    Returns:
        :class:`HJBSolution` with ``value(x)`` ``(B, n) -> (B,)``, ``policy(x)`` ``(B, n) -> (B, m)``, the grid
        arrays, ``V``, ``U`` and diagnostics.

    Raises:
        ValidationError: bad arguments or origin outside the box; :class:`CrossDiffusionError` (a subclass) for
            a cross-diffusion too strong for the monotone scheme on this grid.
        DivergenceError: the final (undiscounted) policy evaluation is singular or not finite, i.e. the policy
            found does not drive the chain to the origin from every node.
    """
    t_start = time.perf_counter()
    nums, b, stages, bounds = _checked_setup(system, num, box, margin, u_bounds, discount, continuation)
    chain = _Chain(system, nums, b, check_int(max_nodes, "max_nodes"))
    return _solve_chain(system, chain, stages, (check_int(max_iter, "max_iter"), check_positive(tol, "tol")),
                        bounds, initial_policy, t_start)


def _checked_setup(system: Any, num: Any, box: Any, margin: float, u_bounds: Any, discount: float | None,
                   continuation: Sequence[float]) -> tuple[list[int], Tensor, list[float], Any]:
    """The checked arguments of a grid solve: ``(nodes per dimension, grid box, discount stages ending with the
    problem's, (low, high) input bounds)``."""
    n, m, _r = _check_system(system)
    lam_final = check_positive(discount_of(system) if discount is None else discount, "discount", allow_zero=True)
    levels = [check_positive(c, "continuation") for c in continuation]
    stages = [*sorted({c for c in levels if c > lam_final}, reverse=True), lam_final]
    return _nums(num, n), _grid_box(system, box, margin), stages, _bounds(u_bounds, m)


def _solve_chain(system: Any, chain: _Chain, stages: list[float], limits: tuple[int, float],
                 bounds: tuple[np.ndarray, np.ndarray], initial_policy: Callable[[Tensor], Tensor] | None,
                 t_start: float) -> HJBSolution:
    """Policy iteration on ``chain`` through the discount ``stages`` (the last is the problem's), ``limits =
    (max_iter, tol)``; the origin is absorbing unless the problem is discounted and the origin is not fixed."""
    lam_final, (max_iter, tol), (ulo, uhi) = stages[-1], limits, bounds
    not_fixed = np.abs(chain.F[chain.origin]).max() > 1e-12 or np.abs(chain.a[chain.origin]).max() > 1e-12
    chain.absorbing = not (not_fixed and lam_final > 0)
    if not_fixed and chain.absorbing:
        warnings.warn("f(0) != 0 or noise(0) != 0: the origin is not a fixed point; the absorbing origin node gives "
                      "the cost until the chain first reaches it, not an ergodic relative value", ConvergenceWarning,
                      stacklevel=3)
    U = _initial_grid_policy(chain, initial_policy, ulo, uhi)
    run = _policy_iteration(chain, U, stages, max_iter, tol, (ulo, uhi))
    if not run.converged:
        warnings.warn(f"policy iteration stopped after {max_iter} steps at discount {lam_final:g} with policy change "
                      f"{run.change:.3g}", ConvergenceWarning, stacklevel=3)
    return _solution(system, chain, run, lam_final, (ulo, uhi), t_start)


def _initial_grid_policy(chain: _Chain, initial_policy: Callable[[Tensor], Tensor] | None, ulo: np.ndarray,
                         uhi: np.ndarray) -> np.ndarray:
    """The starting policy at the nodes, ``(N, m)``: u = 0, or ``initial_policy`` clipped to the bounds and 0 at
    the origin node."""
    if initial_policy is None:
        return np.zeros((chain.N, chain.m))
    U = np.clip(_policy_on_grid(chain, initial_policy, "initial_policy"), ulo, uhi)
    if chain.absorbing:
        U[chain.origin] = 0.0
    return U


def _solution(system: Any, chain: _Chain, run: _PolicyIteration, lam_final: float,
              u_bounds: tuple[np.ndarray, np.ndarray], t_start: float) -> HJBSolution:
    """The :class:`HJBSolution` of the policy found, with a final evaluation so that V belongs to the returned U
    and the residual of the discrete HJB at (V, improved U)."""
    ulo, uhi = u_bounds
    U = run.U
    V = chain.evaluate(U, lam_final)
    res = chain.hamiltonian(V, chain.improve(V, U, ulo, uhi)) - lam_final * V
    shape = chain.shape
    return HJBSolution(
        grid=tuple(torch.as_tensor(ax) for ax in chain.axes),
        V=torch.as_tensor(V.reshape(shape)),
        U=torch.as_tensor(U.reshape(*shape, chain.m)),
        box=torch.tensor([[ax[0], ax[-1]] for ax in chain.axes], dtype=torch.float64),
        diagnostics=HJBDiagnostics(
            iterations=run.iterations,
            policy_change=run.change,
            residual=float(np.abs(res[chain.not_origin]).max()),
            converged=run.converged,
            stages=run.stages,
            runtime_s=time.perf_counter() - t_start,
        ),
        discount=lam_final,
        system_name=str(getattr(system, "name", type(system).__name__)),
    )


@dataclass
class _PolicyIteration:
    """Outcome of :func:`_policy_iteration`: the last policy ``U`` ``(N, m)``, the steps taken in all, ``(discount,
    steps)`` per stage, the last policy change and whether the final stage met its tolerance."""

    U: np.ndarray
    iterations: int
    stages: list[tuple[float, int]]
    change: float
    converged: bool


def _policy_iteration(chain: _Chain, U: np.ndarray, stages: Sequence[float], max_iter: int, tol: float,
                      u_bounds: tuple[np.ndarray, np.ndarray]) -> _PolicyIteration:
    """Howard policy iteration from ``U`` through the discounts ``stages`` (the last one is the problem's)."""
    ulo, uhi = u_bounds
    total_iter = 0
    stage_log: list[tuple[float, int]] = []
    change = float("inf")
    converged = False
    for k, lam in enumerate(stages):
        converged = False
        # intermediate stages only have to hand a good policy to the next one: a loose tolerance suffices
        stage_tol = tol if k == len(stages) - 1 else max(tol, 1e-4)
        it = 0
        while it < max_iter:
            it += 1
            V = chain.evaluate(U, lam)
            U_new = chain.improve(V, U, ulo, uhi)
            change = float(np.abs(U_new - U).max())
            U = U_new
            total_iter += 1
            progress_note(iteration=total_iter, discount=float(lam), policy_change=change)
            if change <= stage_tol * (1.0 + float(np.abs(U).max())):
                converged = True
                break
        stage_log.append((float(lam), it))
    return _PolicyIteration(U, total_iter, stage_log, change, converged)
