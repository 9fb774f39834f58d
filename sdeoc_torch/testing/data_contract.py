"""The data-source contract: checks for one-step data with the chunk API of :class:`~sdeoc_torch.data.OneStepSampler`.

Subclass :class:`DataSourceContract` as ``class TestMySource(DataSourceContract)`` and implement
:meth:`~DataSourceContract.make_source`; see :mod:`sdeoc_torch.testing` for the list of checks. Needs pytest.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import pytest
import torch
from torch import Tensor

__all__ = ["DataSourceContract", "Assembled", "assemble"]


@dataclass
class Assembled:
    """All chunks of a source placed by their absolute slices.

    Attributes:
        x: ``(N, n)`` states; y: ``(N, R, n)`` successors; u: ``(N, R, m)`` inputs (NaN where no chunk wrote).
        count: ``(N, R)`` long: how many chunks wrote each (state, realisation) pair.
        n_chunks: chunks the iteration yielded.
    """

    x: Tensor
    y: Tensor
    u: Tensor
    count: Tensor
    n_chunks: int


def assemble(source: Any, inputs: Any = "zero", common_noise: bool = True) -> Assembled:
    """Iterate ``source.chunks(inputs=..., common_noise=...)`` and place every chunk by its slices (float64, CPU).

    Chunk states are checked against ``source.initial_states()`` and shapes against the slices on the way.
    """
    states = source.initial_states().detach().cpu().to(torch.float64)
    N, n = states.shape
    R = int(source.n_realizations)
    x = torch.full((N, n), float("nan"), dtype=torch.float64)
    y = torch.full((N, R, n), float("nan"), dtype=torch.float64)
    u: Tensor | None = None
    count = torch.zeros(N, R, dtype=torch.long)
    k = 0
    for c in source.chunks(inputs=inputs, common_noise=common_noise):
        k += 1
        (s0, s1), (r0, r1) = c.state_slice, c.realization_slice
        B, Rc = s1 - s0, r1 - r0
        assert tuple(c.x.shape) == (B, n), f"chunk {c.index}: x {tuple(c.x.shape)}, slices say ({B}, {n})"
        assert tuple(c.y.shape) == (B, Rc, n), f"chunk {c.index}: y {tuple(c.y.shape)}, slices say ({B}, {Rc}, {n})"
        assert c.u.shape[:2] == (B, Rc), f"chunk {c.index}: u {tuple(c.u.shape)}, slices say ({B}, {Rc}, m)"
        if u is None:
            u = torch.full((N, R, c.u.shape[-1]), float("nan"), dtype=torch.float64)
        assert torch.equal(c.x.cpu().to(torch.float64), states[s0:s1]), f"chunk {c.index}: x != initial_states()"
        x[s0:s1] = c.x.cpu().to(torch.float64)
        y[s0:s1, r0:r1] = c.y.cpu().to(torch.float64)
        u[s0:s1, r0:r1] = c.u.cpu().to(torch.float64)
        count[s0:s1, r0:r1] += 1
    assert u is not None, "the source yielded no chunks"
    return Assembled(x=x, y=y, u=u, count=count, n_chunks=k)


def _same(a: Assembled, b: Assembled, what: str) -> None:
    for name in ("x", "y", "u"):
        ta, tb = getattr(a, name), getattr(b, name)
        assert ta.shape == tb.shape and torch.equal(ta, tb), f"{what}: {name} differs"


class DataSourceContract:
    """Checks for a one-step data source: ``n_chunks()``, ``chunk(i, inputs=..., common_noise=...)``,
    ``chunks(inputs=..., common_noise=...)``, ``initial_states()``, and the attributes ``system``, ``dt``,
    ``n_realizations``; chunks carry ``x``, ``y``, ``u``, ``index``, ``state_slice``, ``realization_slice``.

    Hook: :meth:`make_source` (required). Class attributes: ``chunk_sizes`` (the ``max_chunk_elements`` values
    compared with the default; small ones split a state's realisations over chunks), ``input_modes``.
    """

    #: max_chunk_elements values whose data must equal the default chunking's, bit for bit
    chunk_sizes: ClassVar[tuple[int, ...]] = (7, 300)
    #: input modes the coverage, seed and chunk-size checks run with
    input_modes: ClassVar[tuple[Any, ...]] = ("zero", "random")
    #: y vs x + dt f(x) for sigma = 0 and u = 0
    euler_rtol: ClassVar[float] = 1e-14
    euler_atol: ClassVar[float] = 1e-14

    # ------------------------------------------------------------------ hooks
    def make_source(self, *, max_chunk_elements: int | None = None, sigma: float | None = None) -> Any:
        """A fresh source with a fixed seed. ``max_chunk_elements``: None = the source's default chunking.
        ``sigma``: None = the system's own noise; a number = the same source on the system with that sigma (the
        contract asks for ``sigma = 0``)."""
        raise NotImplementedError(f"{type(self).__name__} must implement make_source()")

    # ------------------------------------------------------------------ checks
    def test_chunks_cover_each_state_once(self) -> None:
        for inputs, mce in [(i, m) for i in self.input_modes for m in (None, *self.chunk_sizes)]:
            src = self.make_source(max_chunk_elements=mce)
            data = assemble(src, inputs=inputs)
            label = f"max_chunk_elements={mce}, inputs={inputs!r}"
            assert data.n_chunks == src.n_chunks(), f"{label}: chunks() yielded {data.n_chunks} != n_chunks()"
            assert bool((data.count == 1).all()), (
                f"{label}: (state, realisation) pairs covered {int(data.count.min())}..{int(data.count.max())} "
                "times, want exactly once"
            )
            if mce is not None:
                big = max(c.y.numel() for c in src.chunks(inputs=inputs))
                assert big <= mce, f"{label}: a chunk holds {big} successor entries"

    def test_chunk_random_access_equals_iteration(self) -> None:
        src = self.make_source(max_chunk_elements=self.chunk_sizes[-1] if self.chunk_sizes else None)
        chunks = list(src.chunks(inputs="zero"))
        for i in reversed(range(src.n_chunks())):  # reversed: a chunk must not depend on the ones before it
            c = src.chunk(i, inputs="zero", common_noise=True)
            assert c.state_slice == chunks[i].state_slice and c.realization_slice == chunks[i].realization_slice
            assert torch.equal(c.y, chunks[i].y), f"chunk({i}) differs from the i-th chunk of chunks()"

    def test_same_seed_same_data(self) -> None:
        a, b = self.make_source(), self.make_source()
        assert torch.equal(a.initial_states(), b.initial_states()), "initial states differ between two builds"
        for inputs in self.input_modes:
            _same(assemble(a, inputs=inputs), assemble(b, inputs=inputs), f"two builds, inputs={inputs!r}")

    def test_chunk_size_does_not_change_data(self) -> None:
        if not self.chunk_sizes:
            pytest.skip("chunk_sizes is empty")
        for inputs in self.input_modes:
            ref = assemble(self.make_source(), inputs=inputs)
            for mce in self.chunk_sizes:
                got = assemble(self.make_source(max_chunk_elements=mce), inputs=inputs)
                _same(got, ref, f"max_chunk_elements={mce} vs default, inputs={inputs!r}")

    def test_successors_finite(self) -> None:
        data = assemble(self.make_source(), inputs=self.input_modes[-1] if self.input_modes else "zero")
        assert bool(torch.isfinite(data.y).all()), "successors contain NaN or inf"
        assert bool(torch.isfinite(data.x).all()), "states contain NaN or inf"

    def test_noiseless_zero_input_is_euler_step(self) -> None:
        src = self.make_source(sigma=0.0)
        assert float(src.system.sigma) == 0.0, "make_source(sigma=0.0) must build on a system with sigma = 0"
        data = assemble(src, inputs="zero")
        x = src.initial_states()
        ref = (x + src.dt * src.system.f(x)).detach().cpu().to(torch.float64)
        assert bool((data.u == 0).all()), "inputs='zero' must apply u = 0"
        R = data.y.shape[1]
        torch.testing.assert_close(
            data.y, ref[:, None, :].expand(-1, R, -1), rtol=self.euler_rtol, atol=self.euler_atol,
            msg=lambda m: f"y vs x + dt f(x) with sigma = 0, u = 0: {m}",
        )
