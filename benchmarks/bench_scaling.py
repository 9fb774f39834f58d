"""Cost curves: wall time, CPU time and peak memory against K (NSDMD, EDMD, the P-F density program with Clarabel and
SCS) and against N * R (the Gram pass, n = 1..4), with the fitted power-law exponents.

    python benchmarks/bench_scaling.py [--parts nsdmd edmd program program2d gram] [--quick] [--threads 1]
        [--out benchmarks/out/bench_scaling.json]

One thread (``--threads``); every row runs in a fresh (spawned) process that builds its data and then makes the
measured call (after tiny warm-up calls, so one-time library initialisation is not counted). Peak memory: the
largest resident-set increase over the RSS at the start of that first call, sampled every 2 ms by a thread (torch
releases the GIL in its kernels), with glibc's mmap threshold fixed at 128 KiB and the heap trimmed before the
call, so freed memory the call reuses does not hide its peak. Time: the first call's, or when it took under 2 s
a second (warm) call's. The exponent of a curve is the least-squares slope of log(time) against log(size) over
its rows. Problems:

* nsdmd "paper": the issue's family (RBF grid on [-12, 12], widths = spacing, N = 2000 uniform states on
  [-10, 10], R = 100, scalar_pf, u = 0; numerically singular G); "edmd": the basis and data design that
  configs/scalar_pf.yaml had in session 3, with K bumps (basis box +-18, widths 0.75 x spacing, N = 3000 grid
  states over the basis box + 3 widths, R = 200);
* edmd: the EDMD solve ``(G + reg I)^-1 A`` alone on an SPD ``G`` (its cost does not depend on the data);
* program: the scalar_pf recipe of session 3's configs/scalar_pf.yaml (gEDMD generators with the mass correction, inputs
  +-10, delta 0.5, the default collocation) with an odd number K of bumps (one at the origin for B_delta to
  remove), solved by Clarabel (defaults) and by SCS (eps 1e-6, at most 2e4 iterations), no fallback: time of the
  solve (cvxpy compilation included), its status, and the time of building the problem; program2d: the same for
  duffing_pf (an odd RBF grid of sqrt(K) per dimension on 1.5 x its box, N = 20 K grid states, R = 100, delta
  0.3, residual check 1e-3 as in session 3's configs/duffing_pf.yaml);
* gram: :class:`~sdeoc_torch.operators.GramAccumulator` over N * R pairs fed in chunks of 2e5 pairs: n = 1 the
  issue's 1-D case (K = 100), n = 2..4 a tensor grid on [-1, 1]^n (10^2, 5^3, 4^4 bumps) with y = x + 0.05 N(0, I).

Results and the machine: benchmarks/SCALING.md.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import multiprocessing as mp
import os
import platform
import threading
import time
import warnings
from collections.abc import Callable
from typing import Any

import torch

from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.basis_factories import RBFGrid
from sdeoc_torch.control import DensityOCP
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.operators import GramAccumulator, edmd, estimate_generators, nsdmd
from sdeoc_torch.options import DataDesign, EstimationOptions, ProgramOptions, SolverOptions
from sdeoc_torch.sources import design_sampler
from sdeoc_torch.systems import get_system

_PAGE = os.sysconf("SC_PAGE_SIZE")


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE


class PeakRSS:
    """Largest RSS increase (bytes) over the value at entry, sampled every ``dt`` seconds by a thread."""

    def __init__(self, dt: float = 0.002) -> None:
        self.dt, self.peak, self._stop = dt, 0, threading.Event()

    def __enter__(self) -> PeakRSS:
        self.base = _rss()
        self.peak = 0
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()
        return self

    def _watch(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss() - self.base)
            time.sleep(self.dt)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss() - self.base)


def _libc() -> Any:
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc: the memory column is then a lower bound (freed memory may be reused unseen)
        return None


_LIBC = _libc()


def _fixed_mmap_threshold() -> None:
    """Blocks of 128 KiB and more are mmapped and go back to the system when freed (glibc otherwise raises the
    threshold after such a free, and later allocations reuse freed heap memory without raising the RSS)."""
    if _LIBC is not None:
        _LIBC.mallopt(-3, 128 * 1024)  # M_MMAP_THRESHOLD


def measure(fn: Callable[[], Any]) -> tuple[dict, Any]:
    """Wall time, CPU time and peak RSS increase (MiB) of one call, and its result."""
    if _LIBC is not None:
        _LIBC.malloc_trim(0)  # freed heap memory back to the system: the start RSS is what is live
    with PeakRSS() as mem:
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"s": wall, "cpu_s": cpu, "peak_mib": mem.peak / 2**20}, out


def fit_exponent(sizes: list[float], times: list[float]) -> float:
    """Least-squares slope of log(time) against log(size)."""
    xs, ys = [math.log(s) for s in sizes], [math.log(max(t, 1e-9)) for t in times]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sum((x - mx) ** 2 for x in xs)


def issue_grams(K: int, N: int = 2000, R: int = 100) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    basis = GaussianRBF.grid([[-12, 12]], K)
    acc = GramAccumulator(basis)
    for ch in OneStepSampler(get_system("scalar_pf"), 0.01, N, R, seed=0).chunks("zero"):
        acc.update(ch)
    return acc.G, acc.A, basis.gram()


def config_basis(K: int) -> GaussianRBF:
    return RBFGrid(num_per_dim=K, scale=1.8, width_factor=0.75).build(get_system("scalar_pf"))


def config_grams(K: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    system, basis = get_system("scalar_pf"), config_basis(K)
    design = DataDesign(dt=0.01, n_states=3000, n_realizations=200, margin=3.0, common_noise=False,
                        excitation="step", amplitude=1.0)
    acc = GramAccumulator(basis)
    for ch in design_sampler(system, design, basis).chunks("zero"):
        acc.update(ch)
    return acc.G, acc.A, basis.gram()


def timed(fn: Callable[[], Any]) -> tuple[dict, Any]:
    """:func:`measure` of a first call (memory, and time when slow), then of a warm call for the time."""
    m, out = measure(fn)
    if m["s"] < 2.0:
        m2, out = measure(fn)
        m = {**m, "s": m2["s"], "cpu_s": m2["cpu_s"], "warm": True}
    return m, out


def nsdmd_row(weighting: str, K: int) -> dict:
    G, A, Lam = (issue_grams if weighting == "paper" else config_grams)(K)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        m, r = timed(lambda: nsdmd(G, A, Lam, weighting))
    return {"part": "nsdmd", "weighting": weighting, "K": K, **m, "iterations": r.iterations,
            "rel_gap": float(r.residual / r.objective), "converged": bool(r.converged), "warnings": len(w)}


def edmd_row(K: int) -> dict:
    g = torch.Generator().manual_seed(0)
    Z = torch.randn(2 * K, K, generator=g, dtype=torch.float64)
    G = Z.T @ Z / (2 * K) + 1e-3 * torch.eye(K, dtype=torch.float64)
    A = G @ (torch.eye(K, dtype=torch.float64) + 0.01 * torch.randn(K, K, generator=g, dtype=torch.float64))
    m, _ = timed(lambda: edmd(G, A))
    return {"part": "edmd", "K": K, **m}


def program_row(solver: str, K: int, n: int = 1) -> dict:
    """The P-F program with ``K`` bumps: n = 1 the scalar_pf recipe, n = 2 the duffing_pf one (RBF grid of
    ``sqrt(K)`` per dimension on 1.5 x the system's box, N = 20 K grid states, R = 100, delta 0.3, residual 1e-3)."""
    if n == 1:
        system, basis = get_system("scalar_pf"), config_basis(K)
        design = DataDesign(dt=0.01, n_states=3000, n_realizations=200, margin=3.0, common_noise=False,
                            excitation="symmetric", amplitude=10.0, seed=0)
        program, tol = ProgramOptions(delta=0.5), 1e-4
    else:
        system = get_system("duffing_pf")
        basis = RBFGrid(num_per_dim=round(K ** 0.5), scale=1.5).build(system)
        design = DataDesign(dt=0.01, n_states=20 * basis.K, n_realizations=100, margin=3.0, common_noise=False,
                            excitation="symmetric", amplitude=10.0, seed=0)
        program, tol = ProgramOptions(delta=0.3), 1e-3
    gens = estimate_generators(system, basis, design, EstimationOptions(estimator="gedmd", mass_correction=True))
    # SCS misses the program's residual check (1e-4) already at K = 48, at its defaults and at eps 1e-8 with 2e5
    # iterations (7 s): the curve records its time and status at eps 1e-6 and an iteration cap
    scs = {"SCS": {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iters": 20_000}}
    opts = SolverOptions(name=solver, fallbacks=(), options=scs if solver == "SCS" else {}, residual_tol=tol)
    mb, ocp = measure(lambda: DensityOCP(gens, basis, system, program, opts))
    row = {"part": "program" if n == 1 else "program2d", "solver": solver, "K": int(basis.K), "K_kept": ocp.K_kept,
           "collocation": int(ocp.collocation_all.shape[0]), "build_s": mb["s"]}

    def solve() -> tuple[str, float]:
        try:
            sol = ocp.solve()  # one call: cvxpy compiles the problem once, a second solve would be cheaper
            return sol.status, float(sol.objective)
        except Exception as e:  # noqa: BLE001 -- a failed solve is a point of the curve, recorded as such
            return f"{type(e).__name__}: {str(e)[:160]}", float("nan")

    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        m, (status, objective) = measure(solve)
    row.update(m, status=status, objective=objective)
    return {**row, "warnings": len(w)}


def gram_case(n: int, pairs: int, R: int = 100) -> tuple[GaussianRBF, list[tuple[torch.Tensor, torch.Tensor]]]:
    """Basis and the data in chunks of at most 2e5 pairs."""
    N, step = pairs // R, max(1, 200_000 // R)
    if n == 1:
        basis = GaussianRBF.grid([[-12, 12]], 100)
        sampler = OneStepSampler(get_system("scalar_pf"), 0.01, N, R, seed=0, max_chunk_elements=200_000)
        return basis, [(c.x, c.y) for c in sampler.chunks("zero")]
    basis = GaussianRBF.grid([[-1, 1]] * n, {2: 10, 3: 5, 4: 4}[n])
    g = torch.Generator().manual_seed(n)
    chunks = []
    for s0 in range(0, N, step):
        x = 2 * torch.rand(min(step, N - s0), n, generator=g, dtype=torch.float64) - 1
        chunks.append((x, x[:, None] + 0.05 * torch.randn(x.shape[0], R, n, generator=g, dtype=torch.float64)))
    return basis, chunks


def gram_row(n: int, pairs: int) -> dict:
    basis, chunks = gram_case(n, pairs)

    def run() -> GramAccumulator:
        acc = GramAccumulator(basis)
        for x, y in chunks:
            acc.update_xy(x, y)
        return acc

    m, acc = timed(run)
    return {"part": "gram", "n": n, "K": basis.K, "pairs": pairs, **m, "values_per_s": acc.n_pairs * basis.K / m["s"]}


def plan(parts: list[str], quick: bool) -> list[tuple[Callable[..., dict], tuple]]:
    """The rows to run: (function, arguments)."""
    todo: list[tuple[Callable[..., dict], tuple]] = []
    if "nsdmd" in parts:
        todo += [(nsdmd_row, ("paper", K)) for K in ((50, 100, 200) if quick else (50, 100, 200, 300, 400, 512))]
        todo += [(nsdmd_row, ("edmd", K)) for K in ((24, 48) if quick else (24, 48, 72, 96, 120))]
    if "edmd" in parts:
        todo += [(edmd_row, (K,)) for K in ((128, 256, 512) if quick else (128, 256, 512, 1024, 2048))]
    if "program" in parts:
        todo += [(program_row, (s, K)) for K in ((25, 49, 97) if quick else (25, 49, 97, 193, 385))
                 for s in ("CLARABEL", "SCS")]
    if "program2d" in parts:
        todo += [(program_row, (s, q * q, 2)) for q in ((7, 9) if quick else (7, 9, 11, 13, 15, 17, 21))
                 for s in ("CLARABEL", "SCS")]
    if "gram" in parts:
        todo += [(gram_row, (n, p)) for n in (1, 2, 3, 4)
                 for p in ((20_000, 200_000) if quick else (20_000, 200_000, 2_000_000))]
    return todo


def _warm_up() -> None:
    """Tiny calls of every measured kind first, so a row's memory excludes one-time library initialisation."""
    G, A, Lam = issue_grams(12, N=200, R=10)
    for weighting in ("paper", "edmd"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            nsdmd(G, A, Lam, weighting)
    edmd(G + torch.eye(12, dtype=torch.float64), A)
    gram_row(2, 2000)


def _child(fn: Callable[..., dict], args: tuple, threads: int, q: Any) -> None:
    torch.set_num_threads(threads)
    _fixed_mmap_threshold()
    _warm_up()
    q.put(fn(*args))


def run_rows(todo: list[tuple[Callable[..., dict], tuple]], threads: int) -> list[dict]:
    """Each row in a fresh spawned process (clean memory accounting), one after the other."""
    ctx = mp.get_context("spawn")
    rows = []
    for fn, args in todo:
        q = ctx.Queue()
        p = ctx.Process(target=_child, args=(fn, args, threads, q))
        p.start()
        rows.append(q.get())
        p.join()
        print(json.dumps(rows[-1]), flush=True)
    return rows


def exponents(rows: list[dict]) -> list[dict]:
    """Fitted exponents per curve: (part, weighting/solver/n) -> slope of log time vs log K (or N * R)."""
    out = []
    keys: dict[tuple, list[dict]] = {}
    for r in rows:
        tag = r.get("weighting") or r.get("solver") or (f"n={r['n']}" if "n" in r else "")
        keys.setdefault((r["part"], tag), []).append(r)
    for (part, tag), rs in keys.items():
        rs = [r for r in rs if math.isfinite(r["s"])]
        if len(rs) >= 2:
            size = "pairs" if part == "gram" else "K"
            xs = [r[size] for r in rs]
            out.append({"part": part, "curve": tag, "over": size, "range": [min(xs), max(xs)],
                        "exponent_wall": fit_exponent(xs, [r["s"] for r in rs]),
                        "exponent_cpu": fit_exponent(xs, [r["cpu_s"] for r in rs])})
            print(json.dumps(out[-1]), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--parts", nargs="*", default=["nsdmd", "edmd", "program", "program2d", "gram"],
                    choices=["nsdmd", "edmd", "program", "program2d", "gram"])
    ap.add_argument("--quick", action="store_true", help="the smaller sizes only")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/out/bench_scaling.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = run_rows(plan(args.parts, args.quick), args.threads)
    res = {"machine": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
           "threads": args.threads, "torch": torch.__version__, "cuda": "no GPU lent", "rows": rows,
           "exponents": exponents(rows)}
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
