#!/usr/bin/env python
"""GPU benchmark: paper-size Gram accumulation (vdp3_pf) and NSDMD (K = 225, 512), one JSON line on stdout.

    python benchmarks/gpu_bench.py                      # device cuda if available, budget 300 s
    python benchmarks/gpu_bench.py --small --device cpu # tiny sizes: checks the script end to end (CI test)

Gram part: vdp3_pf at the paper's size (docs/BENCHMARKS.md): its 512 Gaussian RBFs (8^3 grid on [-1, 1]^3,
s = 0.099, the paper's sigma_bar = 0.14 in the library's width convention) and data N = 5e5 initial states x
R = 1e3 realisations, dt = 0.01, u = 0. configs/vdp3_pf_paper.yaml shares these data sizes but not the basis: it uses
the recipe's 637 RBF (7 x 7 x 13 on [-1.5, 1.5]^2 x [-4, 2]). The data are drawn on the device in chunks
(:class:`~sdeoc_torch.data.OneStepSampler`) and reduced into a float64
:class:`~sdeoc_torch.operators.GramAccumulator` on the device. Chunks are processed until the Gram time budget
is spent; the JSON reports the fraction of the N states done and the extrapolated full-size time. The first
chunk is also reduced by the generic path (the basis' own forward, ``fast=False``) and the two sums compared:
``gram.check_rel_diff`` (a wrong fast kernel on this device shows up here).

NSDMD part: Gram matrices from smaller data on the same device (duffing_pf, 15 x 15 RBF, s = 0.099: K = 225;
vdp3_pf, the 512 RBF above), then :func:`~sdeoc_torch.operators.nsdmd` for M0 and M1 (u = 0 and u = 1, batched),
"paper" weighting, capped at ``--nsdmd-iters`` iterations; time, iterations, convergence and the certified gap.

Timings synchronise the device. Output: one JSON line on stdout, also written to ``--out``
(default ``benchmarks/out/gpu_bench[_small].json``).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from sdeoc_torch.bases import GaussianRBF  # noqa: E402
from sdeoc_torch.data import OneStepSampler  # noqa: E402
from sdeoc_torch.operators import GramAccumulator, nsdmd  # noqa: E402
from sdeoc_torch.options import NSDMDOptions  # noqa: E402
from sdeoc_torch.systems import DuffingPF, VanDerPol3PF  # noqa: E402

__all__ = ["bench_gram", "bench_nsdmd", "main"]

PAPER = {"N": 500_000, "R": 1000, "per_dim": 8, "width": 0.099}
SMALL = {"N": 600, "R": 16, "per_dim": 3, "width": 0.5}


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _device_info(dev: torch.device) -> dict[str, Any]:
    info: dict[str, Any] = {"device": str(dev), "torch": torch.__version__, "host": platform.node(),
                            "cpu_threads": torch.get_num_threads()}
    if dev.type == "cuda":
        p = torch.cuda.get_device_properties(dev)
        info.update({"gpu": p.name, "gpu_memory_gib": round(p.total_memory / 2**30, 1),
                     "cuda": torch.version.cuda})
    return info


def _block(dev: torch.device) -> int:
    """Accumulator feature-block cap: large on a GPU (as the Lightning module uses), the cache-sized default on CPU."""
    return 2**24 if dev.type == "cuda" else 2**17


def bench_gram(dev: torch.device, sizes: dict[str, Any], budget_s: float, max_chunk_elements: int = 2**22,
               seed: int = 0, acc_max_elements: int | None = None
               ) -> tuple[dict[str, Any], GramAccumulator, OneStepSampler]:
    """Reduce vdp3_pf chunks on ``dev`` until ``budget_s`` is spent. Returns (figures, accumulator, sampler)."""
    block = acc_max_elements or _block(dev)
    system = VanDerPol3PF()
    basis = GaussianRBF.grid(system.box, sizes["per_dim"], width=sizes["width"]).to(dev)
    sampler = OneStepSampler(system, 0.01, sizes["N"], sizes["R"], seed=seed, max_chunk_elements=max_chunk_elements,
                             device=dev)
    acc = GramAccumulator(basis, max_elements=block)
    n_chunks = sampler.n_chunks()
    t_gen = t_acc = 0.0
    states = 0
    check = None
    t_start = time.perf_counter()
    done = 0
    for i in range(n_chunks):
        t0 = time.perf_counter()
        chunk = sampler.chunk(i, inputs="zero")
        _sync(dev)
        t1 = time.perf_counter()
        acc.update(chunk)
        _sync(dev)
        t2 = time.perf_counter()
        t_gen += t1 - t0
        t_acc += t2 - t1
        done += 1
        if chunk.new_states:
            states += int(chunk.x.shape[0])
        if i == 0:  # the fast kernel against the basis' own forward, same chunk (not timed)
            ref = GramAccumulator(basis, fast=False, max_elements=block)
            ref.update(chunk)
            one = GramAccumulator(basis, max_elements=block)
            one.update(chunk)
            d_xx = float((one.S_xx - ref.S_xx).norm() / ref.S_xx.norm())
            d_xy = float((one.S_xy - ref.S_xy).norm() / ref.S_xy.norm())
            check = max(d_xx, d_xy)
            t_start += time.perf_counter() - t2  # the check does not count against the budget
        if time.perf_counter() - t_start >= budget_s:
            break
    elapsed = t_gen + t_acc
    frac = states / sampler.n_states
    pairs = acc.n_pairs
    out = {
        "system": system.name, "K": int(basis.K), "N": sampler.n_states, "R": sampler.n_realizations,
        "chunks_done": done, "chunks_total": n_chunks, "states_done": states, "fraction": frac,
        "pairs_done": pairs, "time_generate_s": t_gen, "time_accumulate_s": t_acc, "time_s": elapsed,
        "pairs_per_s": pairs / elapsed if elapsed > 0 else math.nan,
        "full_size_time_s_extrapolated": elapsed / frac if frac > 0 else math.nan,
        "check_rel_diff": check, "acc_max_elements": block, "max_chunk_elements": max_chunk_elements,
        "skipped_share": acc.skipped / max(1, acc.skipped + acc.evaluated),
        "trace_G": float(torch.trace(acc.G)),
    }
    return out, acc, sampler


def _grams(system: Any, basis: GaussianRBF, N: int, R: int, dev: torch.device, seed: int
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """G (K, K) and A (2, K, K) for u = 0 and u = 1 (common noise) on ``dev``."""
    sampler = OneStepSampler(system, 0.01, N, R, seed=seed, device=dev)
    accs = [GramAccumulator(basis, max_elements=_block(dev)), GramAccumulator(basis, max_elements=_block(dev))]
    for i in range(sampler.n_chunks()):
        accs[0].update(sampler.chunk(i, inputs="zero"))
        accs[1].update(sampler.chunk(i, inputs=("step", 0)))
    return accs[0].G, torch.stack([accs[0].A, accs[1].A])


def bench_nsdmd(dev: torch.device, small: bool, max_iter: int, seed: int = 1,
                vdp3_acc: GramAccumulator | None = None) -> list[dict[str, Any]]:
    """NSDMD for M0 and M1 (batched) at K = 225 (duffing_pf) and K = 512 (vdp3_pf); small: K = 16 and 27."""
    rows = []
    cases = [("duffing_pf", DuffingPF(), 4 if small else 15, 0.6 if small else 0.099),
             ("vdp3_pf", VanDerPol3PF(), 3 if small else 8, 0.5 if small else 0.099)]
    for name, system, per_dim, width in cases:
        basis = GaussianRBF.grid(system.box, per_dim, width=width).to(dev)
        N, R = (400, 16) if small else (20_000, 100)
        t0 = time.perf_counter()
        G, A = _grams(system, basis, N, R, dev, seed)
        Lam = basis.gram()
        _sync(dev)
        t1 = time.perf_counter()
        res = nsdmd(G, A, Lam, "paper", NSDMDOptions(max_iter=max_iter))
        _sync(dev)
        t2 = time.perf_counter()
        P = res.P
        rows.append({
            "system": name, "K": int(basis.K), "N": N, "R": R, "data_time_s": t1 - t0, "time_s": t2 - t1,
            "iterations": int(res.iterations), "max_iter": max_iter,
            "converged": [bool(c) for c in res.converged.reshape(-1).tolist()],
            "objective": [float(v) for v in res.objective.reshape(-1).tolist()],
            "gap": [float(v) for v in res.residual.reshape(-1).tolist()],
            "min_entry": float(P.min()), "max_column_sum_error": float((P.sum(dim=-2) - 1).abs().max()),
        })
    return rows


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--small", action="store_true", help="tiny sizes (CPU check of the script)")
    p.add_argument("--budget", type=float, default=300.0, help="total seconds (Gram gets --gram-share of it)")
    p.add_argument("--gram-share", type=float, default=0.6)
    p.add_argument("--nsdmd-iters", type=int, default=5000)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--out", default=None)
    a = p.parse_args(list(argv) if argv is not None else None)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda but no CUDA device is available (use --device cpu --small)")
    t0 = time.perf_counter()
    sizes = SMALL if a.small else PAPER
    gram, _, _ = bench_gram(dev, sizes, a.budget * a.gram_share)
    rows = bench_nsdmd(dev, a.small, a.nsdmd_iters)
    res = {"bench": "gpu_bench", "small": bool(a.small), **_device_info(dev), "budget_s": a.budget,
           "gram": gram, "nsdmd": rows, "total_s": time.perf_counter() - t0}
    if dev.type == "cuda":
        res["peak_gpu_memory_gib"] = round(torch.cuda.max_memory_allocated(dev) / 2**30, 3)
    out = Path(a.out) if a.out else ROOT / "benchmarks" / "out" / ("gpu_bench_small.json" if a.small else
                                                                   "gpu_bench.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(res)
    out.write_text(line + "\n")
    print(line, flush=True)
    return res


if __name__ == "__main__":
    main()
