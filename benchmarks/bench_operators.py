"""Operator benchmarks: NSDMD vs cvxpy/Clarabel (objective, time) and Gram throughput vs a bare torch.exp.

    python benchmarks/bench_operators.py [--cases paper100 edmd40 edmd96cfg paper512] [--fista-cases paper100 edmd40]
        [--K 25 75 225 512] [--cvxpy-max-K 225] [--threads 1] [--cvxpy-cap-s 600] [--skip-gram] [--skip-nsdmd]
        [--vdp3-chunks 3]

Writes benchmarks/out/bench_operators.json and prints one JSON line per row. Gram rows (:func:`gram_throughput`):
n = 1..4, 2e5 pairs each, against two exp floors. NSDMD problems (``--cases``, the
issue's, scalar_pf one-step data dx = 0.01 x^3 dt + 0.5 x dW, dt = 0.01, u = 0): ``paperK`` / ``edmdK`` -- Gaussian
RBF grid on [-12, 12], widths = spacing, N = 2000 uniform states on [-10, 10], R = 100 (the outer bumps see no data:
G is numerically singular); ``edmd96cfg`` -- the basis and data design configs/scalar_pf.yaml had in session 3 (96
RBF on +-18, widths 0.75 x spacing, N = 3000 grid states over the basis box + 3 widths, R = 200). Each is solved by
the default solver, by cvxpy/Clarabel (default tolerances, in a child process capped at ``--cvxpy-cap-s``; only cases
in ``--cvxpy-cases``) and by the previous solver ``solver="fista"`` (``--fista-cases``), one after the other in the
same run. ``--K``: the older family (RBF grid on [-10, 10], N = 20 K, R = 100, "paper").
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import time
import warnings

import cvxpy as cp
import torch

from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.basis_factories import RBFGrid
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.operators import GramAccumulator, nsdmd
from sdeoc_torch.options import DataDesign, NSDMDOptions
from sdeoc_torch.sources import design_sampler
from sdeoc_torch.systems import get_system


def problem(K: int, seed: int = 0):
    system = get_system("scalar_pf")
    basis = GaussianRBF.grid([[-10, 10]], K)
    acc = GramAccumulator(basis)
    for ch in OneStepSampler(system, 0.01, 20 * K, 100, seed=seed).chunks("zero"):
        acc.update(ch)
    return acc.G, acc.A, basis.gram()


def issue_problem(K: int, N: int = 2000, R: int = 100, seed: int = 0):
    """The issue's problem: RBF grid on [-12, 12] (widths = spacing), N uniform states on [-10, 10], R successors."""
    basis = GaussianRBF.grid([[-12, 12]], K)
    acc = GramAccumulator(basis)
    for ch in OneStepSampler(get_system("scalar_pf"), 0.01, N, R, seed=seed).chunks("zero"):
        acc.update(ch)
    return acc.G, acc.A, basis.gram()


def config_problem():
    """The Grams of session 3's configs/scalar_pf.yaml basis and data design, u = 0 mode (NSDMD fits each mode
    alone); the config now names only system and method."""
    system = get_system("scalar_pf")
    basis = RBFGrid(num_per_dim=96, scale=1.8, width_factor=0.75).build(system)
    design = DataDesign(dt=0.01, n_states=3000, n_realizations=200, margin=3.0, common_noise=False,
                        excitation="step", amplitude=1.0)
    acc = GramAccumulator(basis)
    for ch in design_sampler(system, design, basis).chunks("zero"):
        acc.update(ch)
    return acc.G, acc.A, basis.gram()


#: name -> (weighting, builder)
CASES = {
    "paper100": ("paper", lambda: issue_problem(100)),
    "edmd40": ("edmd", lambda: issue_problem(40)),
    "edmd96cfg": ("edmd", config_problem),
    "paper512": ("paper", lambda: issue_problem(512)),
    "edmd100": ("edmd", lambda: issue_problem(100)),
}


def cvx_solve(G, A, Lam, weighting: str = "paper"):
    Gh = torch.linalg.solve(Lam, G.T).T.numpy()
    K = G.shape[0]
    X = cp.Variable((K, K))
    if weighting == "paper":
        expr = Gh @ X - torch.linalg.solve(Lam, A.T).T.numpy()
    else:
        expr = Gh @ X @ Lam.numpy() - A.numpy()
    prob = cp.Problem(cp.Minimize(cp.sum_squares(expr)), [X >= 0, cp.sum(X, axis=1) == 1])
    t0, c0 = time.perf_counter(), time.process_time()
    prob.solve(solver="CLARABEL")
    return prob.value, time.perf_counter() - t0, time.process_time() - c0


def gram_data(n: int, K: int, N: int, R: int, seed: int = 0):
    """Basis and one-step data for the Gram rows: n = 1 the issue's case (RBF grid on [-12, 12], widths = spacing,
    scalar_pf pairs from N uniform states on [-10, 10]); n >= 2 a tensor grid of round(K^(1/n)) per dimension on
    [-1, 1]^n, widths = spacing, states uniform with y = x + 0.05 N(0, I) (no n-dimensional benchmark system for
    every n)."""
    if n == 1:
        basis = GaussianRBF.grid([[-12, 12]], K)
        chunks = list(OneStepSampler(get_system("scalar_pf"), 0.01, N, R, seed=seed).chunks("zero"))
        return basis, torch.cat([c.x for c in chunks]), torch.cat([c.y for c in chunks])
    basis = GaussianRBF.grid([[-1, 1]] * n, round(K ** (1 / n)))
    g = torch.Generator().manual_seed(seed)
    x = 2 * torch.rand(N, n, generator=g, dtype=torch.float64) - 1
    return basis, x, x[:, None] + 0.05 * torch.randn(N, R, n, generator=g, dtype=torch.float64)


def gram_throughput(K: int = 100, N: int = 2000, R: int = 100, n: int = 1, reps: int = 3) -> dict:
    """Gram accumulation vs a bare ``torch.exp`` over the same number ``N (R + 1) K`` of float64 basis values, same
    thread count, all warm, interleaved repeat by repeat, best of ``reps``.

    Two floors: ``exp_single`` -- one ``torch.exp(z, out=o)`` over all the values (preallocated output; at this size
    it runs from main memory); ``exp_blocked`` -- the same count in cache-sized blocks (2^13 .. 2^21 elements,
    arguments uniform in [-50, 0]), the fastest block size: the stricter floor. ``ratio_*`` = floor time / Gram
    time (above 1: faster than the floor); ``computed_fraction``: share of the values the pass evaluated with exp
    (the rest are provably flushed zeros it skips; the tensor-grid path evaluates all).
    """
    basis, x, y = gram_data(n, K, N, R)
    K = basis.K
    n_eval = N * (R + 1) * K
    g = torch.Generator().manual_seed(1)
    blocks = [2**13, 2**15, 2**17, 2**19, 2**21]
    zs = {bl: -50.0 * torch.rand(bl, generator=g, dtype=torch.float64) for bl in blocks}
    outs = {bl: torch.empty(bl, dtype=torch.float64) for bl in blocks}
    z_all = -50.0 * torch.rand(n_eval, generator=g, dtype=torch.float64)
    o_all = torch.empty_like(z_all)

    def run_blocked(bl: int) -> float:
        nb = max(1, n_eval // bl)
        t0 = time.perf_counter()
        for _ in range(nb):
            torch.exp(zs[bl], out=outs[bl])
        return (time.perf_counter() - t0) * n_eval / (nb * bl)

    def run_single() -> float:
        t0 = time.perf_counter()
        torch.exp(z_all, out=o_all)
        return time.perf_counter() - t0

    def run_gram() -> tuple[float, GramAccumulator]:
        acc = GramAccumulator(basis)
        t0 = time.perf_counter()
        acc.update_xy(x, y)
        return time.perf_counter() - t0, acc

    run_gram()
    run_single()
    for bl in blocks:
        run_blocked(bl)
    tg, ts, tb = [], [], {bl: [] for bl in blocks}
    for _ in range(reps):
        t, acc = run_gram()
        tg.append(t)
        ts.append(run_single())
        for bl in blocks:
            tb[bl].append(run_blocked(bl))
    best_bl = min(blocks, key=lambda bl: min(tb[bl]))
    t_gram, t_single, t_blocked = min(tg), min(ts), min(tb[best_bl])
    frac = acc.evaluated / max(1, acc.evaluated + acc.skipped)
    return {"K": K, "n": n, "N": N, "R": R, "values": n_eval, "gram_s": t_gram, "exp_single_s": t_single,
            "exp_blocked_s": t_blocked, "exp_best_block": best_bl, "ratio_single": t_single / t_gram,
            "ratio_blocked": t_blocked / t_gram, "gram_values_per_s": n_eval / t_gram,
            "computed_fraction": frac, "reps": reps}


def vdp3_prefix(n_chunks: int, N: int = 500_000, R: int = 1000) -> dict:
    """Paper-size vdp3_pf accumulation (512 RBF, sigma_bar 0.14) on the first ``n_chunks`` sampler chunks:
    wall time per chunk (sampling + accumulation), extrapolated to all chunks, and the peak RSS."""
    system = get_system("vdp3_pf")
    basis = GaussianRBF.grid(system.box, 8, width=0.14)
    sampler = OneStepSampler(system, 0.01, N, R, seed=0)
    acc = GramAccumulator(basis)
    t0 = time.perf_counter()
    done = pairs = 0
    for ch in sampler.chunks("zero"):
        acc.update(ch)
        done += 1
        pairs += ch.y.shape[0] * ch.y.shape[1]
        if done >= n_chunks:
            break
    wall = time.perf_counter() - t0
    total_pairs = N * R
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"N": N, "R": R, "K": basis.K, "chunks_run": done, "pairs_run": pairs, "wall_s": wall,
            "extrapolated_wall_s": wall * total_pairs / pairs, "peak_rss_mb": rss_kb / 1024,
            "evals_per_s": pairs * basis.K / wall}


def cvx_with_cap(G, A, Lam, cap_s: float, weighting: str = "paper"):
    """cvxpy/Clarabel in a child process (so a slow solve can be stopped at ``cap_s``); (value, wall s, CPU s) or
    None."""
    ctx = mp.get_context("fork")
    q = ctx.Queue()

    def work():
        torch.set_num_threads(1)
        q.put(cvx_solve(G, A, Lam, weighting))

    p = ctx.Process(target=work)
    p.start()
    p.join(cap_s)
    if p.is_alive():
        p.terminate()
        p.join()
        return None
    return q.get()


def timed_nsdmd(G, A, Lam, weighting: str, options: NSDMDOptions) -> dict:
    """One :func:`nsdmd` call, wall and CPU time, with the warnings it raised."""
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        t0, c0 = time.perf_counter(), time.process_time()
        r = nsdmd(G, A, Lam, weighting, options)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    f, gap = float(r.objective), float(r.residual)
    return {"s": wall, "cpu_s": cpu, "objective": f, "gap": gap, "rel_gap": gap / f if f > 0 else float("nan"),
            "iterations": r.iterations, "converged": bool(r.converged), "warnings": [str(x.message) for x in w]}


def nsdmd_case(name: str, weighting: str, G, A, Lam, cvxpy_cap: float, fista: bool) -> dict:
    """NSDMD with its defaults vs cvxpy/Clarabel (when ``cvxpy_cap`` > 0) and the previous solver (``fista``)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the warm-up (first-call costs, not timed) stops at its budget
        nsdmd(G, A, Lam, weighting, NSDMDOptions(max_iter=5, polish=False))
    row = {"case": name, "K": G.shape[0], "weighting": weighting, "cond_G": float(torch.linalg.cond(G)),
           "cond_Lam": float(torch.linalg.cond(Lam)), "ours": timed_nsdmd(G, A, Lam, weighting, NSDMDOptions())}
    if fista:
        row["fista"] = timed_nsdmd(G, A, Lam, weighting, NSDMDOptions(solver="fista"))
    if cvxpy_cap > 0:
        out = cvx_with_cap(G, A, Lam, cvxpy_cap, weighting)
        if out is None:
            row.update(cvxpy_s=f"> {cvxpy_cap}", speedup=f"> {cvxpy_cap / row['ours']['s']:.1f}")
        else:
            val, t_cvx, c_cvx = out
            row.update(cvxpy_s=t_cvx, cvxpy_cpu_s=c_cvx, cvxpy_objective=val,
                       rel_diff=(row["ours"]["objective"] - val) / val, speedup=t_cvx / row["ours"]["s"],
                       speedup_cpu=c_cvx / row["ours"]["cpu_s"])
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", nargs="*", default=["paper100", "edmd40", "edmd96cfg", "paper512"], choices=CASES)
    ap.add_argument("--cvxpy-cases", nargs="*", default=["paper100", "edmd40"], choices=CASES)
    ap.add_argument("--fista-cases", nargs="*", default=["paper100", "edmd40"], choices=CASES)
    ap.add_argument("--K", type=int, nargs="*", default=[])
    ap.add_argument("--cvxpy-max-K", type=int, default=225)
    ap.add_argument("--cvxpy-cap-s", type=float, default=600.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--skip-gram", action="store_true")
    ap.add_argument("--skip-nsdmd", action="store_true")
    ap.add_argument("--vdp3-chunks", type=int, default=0, help="run this many paper-size vdp3_pf chunks")
    ap.add_argument("--out", default="benchmarks/out/bench_operators.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    res = {"machine": platform.platform(), "cpu_count": os.cpu_count(), "threads": args.threads,
           "torch": torch.__version__, "nsdmd": []}
    for name in [] if args.skip_nsdmd else args.cases:
        weighting, build = CASES[name]
        row = nsdmd_case(name, weighting, *build(), cvxpy_cap=args.cvxpy_cap_s if name in args.cvxpy_cases else 0.0,
                         fista=name in args.fista_cases)
        print(json.dumps(row), flush=True)
        res["nsdmd"].append(row)
    for K in [] if args.skip_nsdmd else args.K:
        G, A, Lam = problem(K)
        row = nsdmd_case(f"grid{K}", "paper", G, A, Lam,
                         cvxpy_cap=args.cvxpy_cap_s if K <= args.cvxpy_max_K else 0.0, fista=False)
        print(json.dumps(row), flush=True)
        res["nsdmd"].append(row)
    if not args.skip_gram:
        res["gram"] = [gram_throughput(K=K, n=n) for n, K in ((1, 100), (2, 100), (3, 125), (4, 256))]
        for r in res["gram"]:
            print(json.dumps(r), flush=True)
    if args.vdp3_chunks:
        res["vdp3"] = vdp3_prefix(args.vdp3_chunks)
        print(json.dumps(res["vdp3"]), flush=True)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
