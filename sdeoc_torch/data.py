"""Data: chunked one-step Euler-Maruyama pairs and batched closed-loop simulation.

:class:`OneStepSampler` generates ``(x_i, y_i^l, u_i^l)``, i < N initial states, l < R realisations, with

    y_i^l = x_i + (f(x_i) + g(x_i) u_i^l) dt + sigma * noise(x_i) dW_i^l,      dw ~ N(0, dt I_p),

in chunks of at most ``max_chunk_elements`` entries of ``y`` (never N * R in memory).

Reproducibility: the random numbers are drawn per fixed *block* of ``STATE_BLOCK`` states x ``REALIZATION_BLOCK``
realisations, each block from its own ``torch.Generator`` seeded with a hash of ``(seed, stream name, block ids)``.
Every datum is therefore a function of (seed, absolute state index, absolute realisation index, stream) only:
different chunk sizes, iteration orders and ``state_range`` shards give identical values. (The same seed on a CPU
and on a CUDA device gives different draws: the generators differ.)

:func:`simulate` runs a batched closed loop with cost accumulation, optional recording and divergence detection.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ._validation import as_box, as_states, check_int, check_positive
from .errors import ValidationError
from .systems import ControlAffineSDE, discount_of

__all__ = [
    "OneStepChunk", "OneStepSampler", "SimulationResult", "simulate", "InputSpec", "stream_generator", "grid_counts",
]

#: "zero" | ("step", j) | ("step", j, amplitude) | "random" | ("random", bound) | callable (B, n) -> (B, m)
InputSpec = str | tuple | Callable[[Tensor], Tensor]


def _stream_seed(seed: int, stream: str, *ids: int) -> int:
    """63-bit seed from a hash of (seed, stream, ids): independent streams per block, stable across runs."""
    key = "/".join([str(int(seed)), stream, *(str(int(i)) for i in ids)]).encode()
    return int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "little") & ((1 << 63) - 1)


def stream_generator(seed: int, stream: str, *ids: int, device: torch.device | str | None = None) -> torch.Generator:
    """A fresh ``torch.Generator`` on ``device`` seeded from a hash of ``(seed, stream, *ids)``."""
    gen = torch.Generator(device=torch.device("cpu") if device is None else torch.device(device))
    gen.manual_seed(_stream_seed(seed, stream, *ids))
    return gen


@dataclass
class OneStepChunk:
    """One chunk of one-step data.

    Attributes:
        x: ``(B, n)`` initial states (absolute indices ``state_slice``).
        y: ``(B, Rc, n)`` Euler-Maruyama successors, Rc realisations per state (indices ``realization_slice``).
        u: ``(B, Rc, m)`` inputs applied (an expanded view, no memory, when constant over realisations).
        index: chunk index within the iteration that produced it.
        state_slice, realization_slice: ``(start, stop)`` absolute index ranges covered.

    When R is split over several chunks (only if one state's R realisations exceed ``max_chunk_elements``), the
    same states appear in several chunks: count ``x`` statistics only where :attr:`new_states` is True.
    """

    x: Tensor
    y: Tensor
    u: Tensor
    index: int = 0
    state_slice: tuple[int, int] = (0, 0)
    realization_slice: tuple[int, int] = (0, 0)
    #: total realisations per state R over all chunks (0 = unknown); lets a consumer tell whole states
    #: (``realization_slice == (0, R)``) from pieces of states
    n_realizations: int = 0

    @property
    def new_states(self) -> bool:
        """True for the chunk holding the first realisations of its states (count x-statistics only here)."""
        return self.realization_slice[0] == 0


@dataclass
class _InputMode:
    kind: str  # "zero" | "step" | "random" | "policy"
    key: str  # stream key for common_noise=False
    j: int = 0
    amplitude: float = 1.0
    bound: Tensor | None = None  # (m,) for "random"
    policy: Callable[[Tensor], Tensor] | None = None


def _parse_inputs(inputs: Any, m: int) -> _InputMode:
    msg = (
        "inputs must be 'zero', ('step', j), ('step', j, amplitude), 'random', ('random', bound) or a callable "
        f"policy (B, n) -> (B, m); got {inputs!r}"
    )
    if isinstance(inputs, str):
        if inputs == "zero":
            return _InputMode("zero", "zero")
        if inputs == "random":
            inputs = ("random", 1.0)
        elif inputs == "step":
            raise ValidationError(f"inputs 'step' needs the input index: ('step', j) with 0 <= j < {m}")
        else:
            raise ValidationError(msg)
    if isinstance(inputs, tuple):
        if len(inputs) in (2, 3) and inputs[0] == "step":
            j = inputs[1]
            if isinstance(j, bool) or not isinstance(j, int) or not 0 <= j < m:
                raise ValidationError(f"inputs ('step', j): j must be an integer in [0, {m}), got {j!r}")
            amp = 1.0 if len(inputs) == 2 else inputs[2]
            try:
                amp = float(amp)
            except (TypeError, ValueError):
                raise ValidationError(
                    f"inputs ('step', j, amplitude): amplitude must be a number, got {amp!r}"
                ) from None
            if not math.isfinite(amp):
                raise ValidationError(f"inputs ('step', j, amplitude): amplitude must be finite, got {amp!r}")
            return _InputMode("step", f"step:{j}:{amp!r}", j=j, amplitude=amp)
        if len(inputs) == 2 and inputs[0] == "random":
            try:
                b = torch.as_tensor(inputs[1], dtype=torch.float64).reshape(-1)
            except (TypeError, ValueError):
                raise ValidationError(f"inputs ('random', bound): bound must be a number or {m} numbers") from None
            if b.numel() == 1:
                b = b.expand(m).clone()
            if b.numel() != m or not bool(torch.isfinite(b).all()) or not bool((b > 0).all()):
                raise ValidationError(
                    f"inputs ('random', bound): bound must be finite and > 0, one number or {m}; got {inputs[1]!r}"
                )
            return _InputMode("random", "random", bound=b)
        raise ValidationError(msg)
    if callable(inputs):
        return _InputMode("policy", "policy", policy=inputs)
    raise ValidationError(msg)


def grid_counts(n_states: int, n: int) -> list[int]:
    """Per-dimension counts ``q_d = max(1, round(n_states^(1/n)))`` of the ``states="grid"`` midpoint grid."""
    q = max(1, round(n_states ** (1.0 / n)))
    # guard against floating error in the root (e.g. 125 ** (1/3) = 4.999...)
    for cand in (q - 1, q + 1):
        if cand >= 1 and abs(cand**n - n_states) < abs(q**n - n_states):
            q = cand
    return [q] * n


def _grid_states(box: Tensor, n_states: int) -> Tensor:
    """``(prod q_d, n)`` midpoints of the product grid of ``box`` ``(n, 2)``, last coordinate fastest."""
    n = box.shape[0]
    axes = []
    for d, q in enumerate(grid_counts(n_states, n)):
        lo, hi = float(box[d, 0]), float(box[d, 1])
        axes.append(lo + (hi - lo) * (torch.arange(q, dtype=torch.float64) + 0.5) / q)
    return torch.cartesian_prod(*axes).reshape(-1, n)


def _sobol_states(box: Tensor, n_states: int, scramble_seed: int) -> Tensor:
    """``(n_states, n)`` first points of a scrambled Sobol sequence mapped affinely onto ``box``."""
    n = box.shape[0]
    eng = torch.quasirandom.SobolEngine(n, scramble=True, seed=scramble_seed)
    u01 = eng.draw(n_states, dtype=torch.float64)
    b = box.to(torch.float64)
    return b[:, 0] + (b[:, 1] - b[:, 0]) * u01


def _call_controller(controller: Callable[[Tensor], Tensor], x: Tensor, m: int, name: str) -> Tensor:
    """Evaluate a policy under no_grad; cast x to an nn.Module's dtype/device; return ``(B, m)`` in x's dtype."""
    xin = x
    if isinstance(controller, nn.Module):
        ref = next((t for t in list(controller.parameters()) + list(controller.buffers()) if t.is_floating_point()),
                   None)
        if ref is not None:
            xin = x.to(device=ref.device, dtype=ref.dtype)
    with torch.no_grad():
        u = controller(xin)
    if not isinstance(u, Tensor):
        raise ValidationError(f"{name} must return a tensor of shape (B, {m}), got {type(u).__name__}")
    if u.dim() == 1 and m == 1 and u.shape[0] == x.shape[0]:
        u = u.unsqueeze(-1)
    if tuple(u.shape) != (x.shape[0], m):
        raise ValidationError(f"{name} must return shape ({x.shape[0]}, {m}), got {tuple(u.shape)}")
    return u.to(device=x.device, dtype=x.dtype)


class OneStepSampler:
    """Chunked one-step Euler-Maruyama data for N initial states x R realisations.

    Args:
        system: the SDE.
        dt: time step (> 0).
        n_states: N (>= 1); may be None when ``states`` is a tensor.
        n_realizations: R (>= 1).
        states: the initial states: ``"uniform"`` (default; None means the same): N states i.i.d. uniform in ``box``,
            drawn per block of states; ``"grid"``: the product midpoint grid of ``box`` with ``q_d`` points per
            dimension, ``q_d = round(N^(1/n))`` for every d, so **N is rounded to** ``prod q_d`` (exact for n = 1;
            :attr:`n_states` holds the value used), spacing ``(hi_d - lo_d) / q_d``, row-major order (last
            coordinate fastest); ``"sobol"``: the first N points of a scrambled Sobol sequence
            (``torch.quasirandom.SobolEngine``, scrambled with a seed derived from ``seed``) mapped to ``box``;
            or an explicit ``(N, n)`` tensor. Grid and Sobol states are deterministic functions of the state
            index, so chunks and ``state_range`` shards are reproducible exactly as for uniform states. The grid
            is a midpoint quadrature rule for the ``x``-integrals behind the Gram matrices: on scalar_pf it
            removes the Monte Carlo error of the initial states that dominates the generator error
            (benchmarks/ESTIMATORS.md).
        seed: integer seed; all randomness derives from it.
        max_chunk_elements: bound on ``B * Rc * n`` (entries of a chunk's ``y``); working memory is a small multiple.
        dtype, device: of the generated tensors (float64 default).
        box: ``(n, 2)`` sampling box of the initial states (default ``system.box``); e.g. a basis box larger than D.
    """

    STATE_BLOCK = 64
    REALIZATION_BLOCK = 256
    _CACHE_BLOCKS = 8

    def __init__(
        self,
        system: ControlAffineSDE,
        dt: float,
        n_states: int | None,
        n_realizations: int,
        states: Tensor | str | None = None,
        seed: int = 0,
        max_chunk_elements: int = 2**22,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        box: Sequence | Tensor | None = None,
    ) -> None:
        if not isinstance(system, ControlAffineSDE):
            raise ValidationError(f"system must be a ControlAffineSDE, got {type(system).__name__}")
        self.system = system
        self.dt = check_positive(dt, "dt")
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValidationError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        self.dtype = dtype
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self.n_realizations = check_int(n_realizations, "n_realizations")
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ValidationError(f"seed must be an integer, got {seed!r}")
        self.seed = seed
        self.max_chunk_elements = check_int(max_chunk_elements, "max_chunk_elements")
        self.box = system.box.clone() if box is None else as_box(box, system.n, "box")
        x0: Tensor | None
        if states is None or (isinstance(states, str) and states == "uniform"):
            self.state_design = "uniform"
            x0 = None
        elif isinstance(states, str):
            if states not in ("grid", "sobol"):
                raise ValidationError(f"states must be 'uniform', 'grid', 'sobol' or an (N, n) tensor, got {states!r}")
            if n_states is None:
                raise ValidationError(f"n_states must be given for states = {states!r}")
            n_states = check_int(n_states, "n_states")
            self.state_design = states
            x0 = (_grid_states(self.box, n_states) if states == "grid"
                  else _sobol_states(self.box, n_states, _stream_seed(seed, "x0:sobol")))
            n_states = x0.shape[0]
        else:
            self.state_design = "tensor"
            x0 = states
        if x0 is not None:
            x0 = as_states(x0, system.n, "states")
            if n_states is not None and check_int(n_states, "n_states") != x0.shape[0]:
                raise ValidationError(f"n_states = {n_states} does not match states with {x0.shape[0]} rows")
            self.x0: Tensor | None = x0.to(device=self.device, dtype=dtype)
            self.n_states = x0.shape[0]
        else:
            if n_states is None:
                raise ValidationError("n_states must be given for uniform states")
            self.n_states = check_int(n_states, "n_states")
            self.x0 = None
        n = system.n
        R = self.n_realizations
        # chunk geometry: all R realisations per chunk when they fit, in whole blocks where possible
        if R * n <= self.max_chunk_elements:
            self.realizations_per_chunk = R
        else:
            rc = max(1, self.max_chunk_elements // n)
            self.realizations_per_chunk = (rc // self.REALIZATION_BLOCK) * self.REALIZATION_BLOCK or rc
        b = max(1, self.max_chunk_elements // (self.realizations_per_chunk * n))
        self.states_per_chunk = (b // self.STATE_BLOCK) * self.STATE_BLOCK or b
        self._cache: dict[tuple, Tensor] = {}

    # -- geometry ------------------------------------------------------------------------------------------------
    def _range(self, state_range: tuple[int, int] | None) -> tuple[int, int]:
        if state_range is None:
            return 0, self.n_states
        try:
            s0, s1 = (int(v) for v in state_range)
        except (TypeError, ValueError):
            raise ValidationError(f"state_range must be (start, stop), got {state_range!r}") from None
        if not 0 <= s0 < s1 <= self.n_states:
            raise ValidationError(f"state_range must satisfy 0 <= start < stop <= {self.n_states}, got {state_range!r}")
        return s0, s1

    def n_chunks(self, state_range: tuple[int, int] | None = None) -> int:
        """Number of chunks for the states in ``state_range`` (default all)."""
        s0, s1 = self._range(state_range)
        ns = -(-(s1 - s0) // self.states_per_chunk)
        nr = -(-self.n_realizations // self.realizations_per_chunk)
        return ns * nr

    def __len__(self) -> int:
        return self.n_chunks()

    @staticmethod
    def shard_range(n_states: int, rank: int, world_size: int) -> tuple[int, int]:
        """Contiguous ``(start, stop)`` of the states for ``rank`` of ``world_size`` (sizes differ by at most 1)."""
        n_states = check_int(n_states, "n_states")
        world_size = check_int(world_size, "world_size")
        rank = check_int(rank, "rank", minimum=0)
        if rank >= world_size:
            raise ValidationError(f"rank must be < world_size = {world_size}, got {rank}")
        if n_states < world_size:
            raise ValidationError(f"n_states = {n_states} is smaller than world_size = {world_size}")
        q, rem = divmod(n_states, world_size)
        start = rank * q + min(rank, rem)
        return start, start + q + (1 if rank < rem else 0)

    # -- random blocks -------------------------------------------------------------------------------------------
    def initial_states(self, start: int = 0, stop: int | None = None) -> Tensor:
        """The initial states ``x0[start:stop]`` ``(stop - start, n)`` (drawn per block of STATE_BLOCK states)."""
        stop = self.n_states if stop is None else stop
        if not 0 <= start < stop <= self.n_states:
            raise ValidationError(f"need 0 <= start < stop <= {self.n_states}, got ({start}, {stop})")
        if self.x0 is not None:
            return self.x0[start:stop]
        Sb = self.STATE_BLOCK
        b = self.box.to(device=self.device, dtype=self.dtype)
        parts = []
        for blk in range(start // Sb, (stop - 1) // Sb + 1):
            gen = stream_generator(self.seed, "x0", blk, device=self.device)
            # always a full block, so a state's value does not depend on N
            u01 = torch.rand(Sb, self.system.n, generator=gen, dtype=self.dtype, device=self.device)
            lo = max(start, blk * Sb) - blk * Sb
            hi = min(stop, (blk + 1) * Sb) - blk * Sb
            parts.append(u01[lo:hi])
        u01 = torch.cat(parts, dim=0)
        return b[:, 0] + (b[:, 1] - b[:, 0]) * u01

    def _blocked(self, stream: str, s0: int, s1: int, r0: int, r1: int, width: int, uniform: bool) -> Tensor:
        """``(s1 - s0, r1 - r0, width)`` standard normals (or U[0, 1)) assembled from the covering blocks."""
        Sb, Rb, R = self.STATE_BLOCK, self.REALIZATION_BLOCK, self.n_realizations
        out = torch.empty(s1 - s0, r1 - r0, width, dtype=self.dtype, device=self.device)
        # only blocks a chunk covers in part can be needed again by the next chunk
        partial = (s1 - s0) < Sb or (r1 - r0) < min(Rb, R)
        for sb in range(s0 // Sb, (s1 - 1) // Sb + 1):
            slo, shi = max(s0, sb * Sb), min(s1, (sb + 1) * Sb)
            for rb in range(r0 // Rb, (r1 - 1) // Rb + 1):
                rlo, rhi = max(r0, rb * Rb), min(r1, (rb + 1) * Rb)
                key = (stream, sb, rb, width, uniform)
                z = self._cache.get(key)
                if z is None:
                    gen = stream_generator(self.seed, stream, sb, rb, device=self.device)
                    shape = (Sb, min(Rb, R - rb * Rb), width)  # fixed per block: independent of the chunking
                    draw = torch.rand if uniform else torch.randn
                    z = draw(shape, generator=gen, dtype=self.dtype, device=self.device)
                    if partial:
                        # small chunks revisit the same block: keep the few most recent (bounded memory)
                        self._cache[key] = z
                        while len(self._cache) > self._CACHE_BLOCKS:
                            self._cache.pop(next(iter(self._cache)))
                out[slo - s0:shi - s0, rlo - r0:rhi - r0] = z[slo - sb * Sb:shi - sb * Sb, rlo - rb * Rb:rhi - rb * Rb]
        return out

    # -- chunks --------------------------------------------------------------------------------------------------
    def chunk(
        self,
        index: int,
        inputs: InputSpec = "zero",
        common_noise: bool = True,
        state_range: tuple[int, int] | None = None,
        noise_stream: str | None = None,
    ) -> OneStepChunk:
        """Chunk number ``index`` (0 <= index < n_chunks(state_range)), computed from (seed, index) alone.

        See :meth:`chunks` for the arguments.
        """
        mode = _parse_inputs(inputs, self.system.m)
        return self._chunk(index, mode, common_noise, state_range, noise_stream)

    def chunks(
        self,
        inputs: InputSpec = "zero",
        common_noise: bool = True,
        state_range: tuple[int, int] | None = None,
        noise_stream: str | None = None,
    ) -> Iterator[OneStepChunk]:
        """Iterate over the chunks (states outer, realisations inner).

        Args:
            inputs: "zero"; ("step", j) for u = e_j (("step", j, a) for u = a e_j); "random" / ("random", bound) for
                u ~ U[-bound, bound]^m independently per (state, realisation); or a callable policy ``(B, n) ->
                (B, m)`` (an nn.Module is fine; evaluated under no_grad).
            common_noise: True: the same dw for every input mode (common random numbers). False: a fresh noise
                stream per input mode (what a real plant gives). The initial states are the same either way.
            state_range: ``(start, stop)`` slice of the N states (sharding); chunk indices are relative to it.
            noise_stream: with ``common_noise=False``, the name of the noise stream (default from the mode, e.g.
                "step:0:1.0"; all callables share "policy", so pass distinct names to compare policies on fresh
                noise).
        """
        mode = _parse_inputs(inputs, self.system.m)
        for i in range(self.n_chunks(state_range)):
            yield self._chunk(i, mode, common_noise, state_range, noise_stream)

    def _chunk(
        self, index: int, mode: _InputMode, common_noise: bool, state_range: tuple[int, int] | None,
        noise_stream: str | None,
    ) -> OneStepChunk:
        if not isinstance(common_noise, bool):
            raise ValidationError(f"common_noise must be a bool, got {common_noise!r}")
        start, stop = self._range(state_range)
        total = self.n_chunks(state_range)
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < total:
            raise ValidationError(f"index must be an integer in [0, {total}), got {index!r}")
        nr_chunks = -(-self.n_realizations // self.realizations_per_chunk)
        si, ri = divmod(index, nr_chunks)
        s0 = start + si * self.states_per_chunk
        s1 = min(stop, s0 + self.states_per_chunk)
        r0 = ri * self.realizations_per_chunk
        r1 = min(self.n_realizations, r0 + self.realizations_per_chunk)
        sys, dt = self.system, self.dt
        B, Rc, m = s1 - s0, r1 - r0, sys.m

        x = self.initial_states(s0, s1)
        fx = sys.f(x)
        gx = sys.g(x)
        if mode.kind == "random":
            assert mode.bound is not None
            bound = mode.bound.to(device=self.device, dtype=self.dtype)
            u = (2.0 * self._blocked("inputs", s0, s1, r0, r1, m, uniform=True) - 1.0) * bound
            drift = fx.unsqueeze(1) + torch.einsum("bnm,brm->brn", gx, u)
            y = x.unsqueeze(1) + drift * dt
        else:
            if mode.kind == "zero":
                u_state = torch.zeros(B, m, dtype=self.dtype, device=self.device)
            elif mode.kind == "step":
                u_state = torch.zeros(B, m, dtype=self.dtype, device=self.device)
                u_state[:, mode.j] = mode.amplitude
            else:
                assert mode.policy is not None
                u_state = _call_controller(mode.policy, x, m, "inputs (policy)")
                if not bool(torch.isfinite(u_state).all()):
                    raise ValidationError("inputs (policy) returned NaN or inf")
            drift = fx + torch.bmm(gx, u_state.unsqueeze(-1)).squeeze(-1)
            u = u_state.unsqueeze(1).expand(B, Rc, m)
            y = (x + drift * dt).unsqueeze(1).repeat(1, Rc, 1)
        if sys.sigma > 0:
            stream = "noise" if common_noise else "noise:" + (noise_stream or mode.key)
            dw = self._blocked(stream, s0, s1, r0, r1, sys.p, uniform=False)
            dw.mul_(sys.sigma * math.sqrt(dt))
            nx = sys.noise(x)  # (B, n, p)
            if sys.p == 1:
                y.addcmul_(nx[:, :, 0].unsqueeze(1), dw)  # (B,1,n) * (B,Rc,1)
            else:
                y.add_(torch.einsum("bnp,brp->brn", nx, dw))
        return OneStepChunk(x=x, y=y, u=u, index=index, state_slice=(s0, s1), realization_slice=(r0, r1),
                            n_realizations=self.n_realizations)

    def __repr__(self) -> str:
        return (
            f"OneStepSampler(system={self.system.name!r}, dt={self.dt}, N={self.n_states}, R={self.n_realizations}, "
            f"chunk=({self.states_per_chunk} states x {self.realizations_per_chunk} realisations), "
            f"n_chunks={len(self)}, seed={self.seed})"
        )


# ----------------------------------------------------------------------------------------------------------------
# closed-loop simulation
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class SimulationResult:
    """Outcome of :func:`simulate` for P paths.

    Attributes:
        cost: ``(P,)`` accumulated ``int e^{-gamma t} (q(x) + r |u|^2) dt`` (left-point rule; ``gamma`` the system's
            ``discount``, 0 by default); for a diverged path, the cost up to
            its divergence (a lower bound; check :attr:`diverged`).
        x_final: ``(P, n)`` state at T (the last in-bound state for a diverged path).
        diverged: ``(P,)`` bool: the path left ``|x|_inf <= divergence_bound`` or became non-finite (state or input).
        diverged_step: ``(P,)`` long: step at which divergence was detected, -1 if never.
        paths: ``(S, P, n)`` states every ``record_every`` steps (t = 0 first), or None.
        controls: ``(S, P, m)`` inputs at the recorded times (when ``record_controls``), or None.
        times: ``(S,)`` the recorded times, or None.
        dt, n_steps: the step and number of steps (T = n_steps * dt).
    """

    cost: Tensor
    x_final: Tensor
    diverged: Tensor
    diverged_step: Tensor
    paths: Tensor | None
    controls: Tensor | None
    times: Tensor | None
    dt: float
    n_steps: int

    @property
    def T(self) -> float:
        return self.n_steps * self.dt


def simulate(
    system: ControlAffineSDE,
    controller: Callable[[Tensor], Tensor] | None,
    x0: Tensor,
    T: float,
    dt: float,
    seed: int | None = 0,
    generator: torch.Generator | None = None,
    record_every: int | None = None,
    record_controls: bool = False,
    noise: Tensor | None = None,
    divergence_bound: float | None = None,
) -> SimulationResult:
    """Batched closed-loop Euler-Maruyama: ``x <- x + (f + g u) dt + sigma noise(x) dw``, ``u = controller(x)``.

    Args:
        system: the SDE.
        controller: callable / nn.Module ``(P, n) -> (P, m)`` (``(P,)`` accepted for m = 1), evaluated under
            no_grad (an nn.Module gets x cast to its parameters' dtype/device); None = zero input.
        x0: ``(P, n)`` initial states; the simulation runs in x0's dtype and device.
        T, dt: horizon and step; ``n_steps = round(T / dt)`` (>= 1).
        seed / generator: the noise source (a generator wins). The draws are one ``randn(P, p)`` per step,
            independent of the controller, so equal seeds give common random numbers across controllers.
        record_every: record the state every k steps (memory ``(n_steps // k + 1) * P * n``); None = no paths.
        record_controls: also record u at those times.
        noise: explicit standard-normal increments ``(n_steps, P, p)`` (dw = sqrt(dt) * noise), overriding seed.
        divergence_bound: a path is frozen and flagged when ``max_i |x_i| > bound`` or x/u turn non-finite
            (default 100 x the largest |box| coordinate; ``float('inf')`` = only non-finite). Frozen paths stop
            accumulating cost; they never poison the batch with NaN.

    Returns: :class:`SimulationResult`.
    """
    if not isinstance(system, ControlAffineSDE):
        raise ValidationError(f"system must be a ControlAffineSDE, got {type(system).__name__}")
    x = as_states(x0, system.n, "x0").clone()
    if controller is not None and not callable(controller):
        raise ValidationError(f"controller must be callable (B, n) -> (B, m) or None, got {type(controller).__name__}")
    T = check_positive(T, "T")
    dt = check_positive(dt, "dt")
    n_steps = round(T / dt)
    if n_steps < 1:
        raise ValidationError(f"T / dt must give at least one step, got T = {T}, dt = {dt}")
    if record_every is not None:
        record_every = check_int(record_every, "record_every")
    bound = _divergence_bound(system, divergence_bound)
    noise, generator = _noise_source(system, x, n_steps, seed, generator, noise)
    rec = _Recording.allocate(record_every, record_controls, n_steps, x, system.m)
    cost, diverged, diverged_step, x = _euler_maruyama(system, controller, x, dt, n_steps, (noise, generator), bound,
                                                       rec)
    return SimulationResult(
        cost=cost, x_final=x, diverged=diverged, diverged_step=diverged_step, paths=rec.paths, controls=rec.controls,
        times=rec.times(dt, x), dt=dt, n_steps=n_steps,
    )


def _divergence_bound(system: ControlAffineSDE, divergence_bound: float | None) -> float:
    """The checked bound on ``max_i |x_i|`` (default 100 x the largest |box| coordinate; inf allowed)."""
    if divergence_bound is None:
        return 100.0 * float(system.box.abs().max())
    try:
        divergence_bound = float(divergence_bound)
    except (TypeError, ValueError):
        raise ValidationError(f"divergence_bound must be a positive number, got {divergence_bound!r}") from None
    if not divergence_bound > 0:  # inf allowed
        raise ValidationError(f"divergence_bound must be > 0, got {divergence_bound!r}")
    return divergence_bound


def _noise_source(system: ControlAffineSDE, x: Tensor, n_steps: int, seed: int | None,
                  generator: torch.Generator | None, noise: Tensor | None
                  ) -> tuple[Tensor | None, torch.Generator | None]:
    """The checked explicit increments (on x's device and dtype), or the generator that draws them (a fresh one
    seeded with ``seed`` unless given; None when nothing is random)."""
    P, p = x.shape[0], system.p
    if noise is not None:
        if not isinstance(noise, Tensor) or not noise.is_floating_point():
            raise ValidationError("noise must be a floating tensor of shape (n_steps, P, p)")
        if tuple(noise.shape) != (n_steps, P, p):
            raise ValidationError(
                f"noise must have shape (n_steps, P, p) = {(n_steps, P, p)}, got {tuple(noise.shape)}"
            )
        if not bool(torch.isfinite(noise).all()):
            raise ValidationError("noise contains NaN or inf")
        return noise.to(device=x.device, dtype=x.dtype), generator
    if generator is None and system.sigma > 0:
        if seed is None or isinstance(seed, bool) or not isinstance(seed, int):
            raise ValidationError(f"seed must be an integer (or pass generator / noise), got {seed!r}")
        generator = torch.Generator(device=x.device)
        generator.manual_seed(seed)
    elif generator is not None and not isinstance(generator, torch.Generator):
        raise ValidationError(f"generator must be a torch.Generator, got {type(generator).__name__}")
    return None, generator


@dataclass
class _Recording:
    """States (and inputs) every ``every`` steps, t = 0 first; ``every`` None records nothing."""

    every: int | None
    paths: Tensor | None
    controls: Tensor | None

    @staticmethod
    def allocate(every: int | None, with_controls: bool, n_steps: int, x: Tensor, m: int) -> _Recording:
        n_rec = 0 if every is None else n_steps // every + 1
        P, n = x.shape
        paths = torch.empty(n_rec, P, n, dtype=x.dtype, device=x.device) if every is not None else None
        controls = torch.empty(n_rec, P, m, dtype=x.dtype, device=x.device) if (every and with_controls) else None
        return _Recording(every, paths, controls)

    def record(self, k: int, x: Tensor, u: Tensor) -> None:
        if self.every is not None and k % self.every == 0:
            assert self.paths is not None
            self.paths[k // self.every] = x
            if self.controls is not None:
                self.controls[k // self.every] = u

    def times(self, dt: float, x: Tensor) -> Tensor | None:
        if self.every is None:
            return None
        assert self.paths is not None
        return torch.arange(self.paths.shape[0], dtype=x.dtype, device=x.device) * (self.every * dt)


def _euler_maruyama(system: ControlAffineSDE, controller: Callable[[Tensor], Tensor] | None, x: Tensor, dt: float,
                    n_steps: int, source: tuple[Tensor | None, torch.Generator | None], bound: float,
                    rec: _Recording) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The closed loop from ``x`` ``(P, n)``; returns ``(cost, diverged, diverged_step, x_final)``. Diverged paths
    are frozen (input 0, no more cost), so they never poison the batch with NaN."""
    noise, generator = source
    P, m, p = x.shape[0], system.m, system.p
    dev, dtype = x.device, x.dtype
    sq = math.sqrt(dt)
    cost = torch.zeros(P, dtype=dtype, device=dev)
    diverged = torch.zeros(P, dtype=torch.bool, device=dev)
    diverged_step = torch.full((P,), -1, dtype=torch.long, device=dev)
    zero_u = torch.zeros(P, m, dtype=dtype, device=dev)
    gamma = discount_of(system)
    for k in range(n_steps + 1):
        u = zero_u if controller is None else _call_controller(controller, x, m, "controller")
        bad_u = ~torch.isfinite(u).all(dim=1)
        u = torch.where(bad_u.unsqueeze(1) | diverged.unsqueeze(1), zero_u, u)
        rec.record(k, x, u)
        if k == n_steps:
            break
        _flag(diverged, diverged_step, bad_u, k)
        c = system.q(x) + system.r * (u * u).sum(dim=1)
        _flag(diverged, diverged_step, ~torch.isfinite(c), k)
        # the discounted cost e^{-gamma t} (q + r|u|^2) dt (left-point rule); gamma = 0 is the plain sum
        weight = dt if gamma == 0 else dt * math.exp(-gamma * k * dt)
        cost += torch.where(diverged, torch.zeros_like(c), c) * weight
        x_new = x + (system.f(x) + torch.bmm(system.g(x), u.unsqueeze(-1)).squeeze(-1)) * dt
        if system.sigma > 0:
            z = noise[k] if noise is not None else torch.randn(P, p, generator=generator, dtype=dtype, device=dev)
            x_new = x_new + system.sigma * torch.bmm(system.noise(x), (sq * z).unsqueeze(-1)).squeeze(-1)
        bad = ~torch.isfinite(x_new).all(dim=1) | (x_new.abs().amax(dim=1) > bound)
        _flag(diverged, diverged_step, bad, k + 1)
        x = torch.where(diverged.unsqueeze(1), x, x_new)
    return cost, diverged, diverged_step, x


def _flag(diverged: Tensor, step: Tensor, bad: Tensor, k: int) -> None:
    """Mark newly bad paths (in place): diverged |= bad, and record the first step."""
    new = bad & ~diverged
    step.masked_fill_(new, k)
    diverged |= new
