"""Operator benchmarks: NSDMD vs cvxpy/Clarabel (objective, time) and Gram throughput vs a bare torch.exp.

    python benchmarks/bench_operators.py [--K 25 75 225 512] [--cvxpy-max-K 225] [--threads 1]
        [--cvxpy-cap-s 600] [--skip-gram] [--skip-nsdmd] [--vdp3-chunks 3]

Writes benchmarks/out/bench_operators.json and prints a summary. Problems: scalar_pf-like one-step data
(Gaussian RBF grid on [-10, 10], width = spacing, N = 20 K states, R = 100), the "paper" weighting.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import statistics
import time
import warnings

import cvxpy as cp
import torch

from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.operators import GramAccumulator, nsdmd
from sdeoc_torch.options import NSDMDOptions
from sdeoc_torch.systems import get_system


def problem(K: int, seed: int = 0):
    system = get_system("scalar_pf")
    basis = GaussianRBF.grid([[-10, 10]], K)
    acc = GramAccumulator(basis)
    for ch in OneStepSampler(system, 0.01, 20 * K, 100, seed=seed).chunks("zero"):
        acc.update(ch)
    return acc.G, acc.A, basis.gram()


def cvx_solve(G, A, Lam):
    Gh = torch.linalg.solve(Lam, G.T).T.numpy()
    C = torch.linalg.solve(Lam, A.T).T.numpy()
    K = G.shape[0]
    X = cp.Variable((K, K))
    prob = cp.Problem(cp.Minimize(cp.sum_squares(Gh @ X - C)), [X >= 0, cp.sum(X, axis=1) == 1])
    t0 = time.perf_counter()
    prob.solve(solver="CLARABEL")
    return prob.value, time.perf_counter() - t0


def gram_throughput(K: int = 75, N: int = 2000, R: int = 500, n: int = 1, reps: int = 5) -> dict:
    """Gram accumulation vs a bare ``torch.exp`` over the same number of float64 elements, same thread count.

    Both warm (one untimed run first), interleaved repeat by repeat (so machine load hits both alike), median of
    ``reps``. The bare exp runs over blocks of 2^13 .. 2^21 elements (arguments uniform in [-50, 0], no
    underflow) and the FASTEST block size is the reference, so the ratio is not flattered by a slow baseline.
    ``ratio`` counts all ``N (R + 1) K`` basis values the accumulator delivers; ``ratio_computed`` counts only the
    exponentials it actually evaluated (the rest are provably flushed zeros it skips).
    """
    if n == 1:
        basis = GaussianRBF.grid([[-10, 10]], K)
        lo, hi, step = -10.0, 10.0, 0.1
    else:
        basis = GaussianRBF.grid([[-1, 1]] * n, round(K ** (1 / n)), width=0.14)
        lo, hi, step = -1.0, 1.0, 0.05
    K = basis.K
    g = torch.Generator().manual_seed(0)
    x = (hi - lo) * torch.rand(N, n, generator=g, dtype=torch.float64) + lo
    y = x[:, None] + step * torch.randn(N, R, n, generator=g, dtype=torch.float64)
    n_eval = N * (R + 1) * K
    blocks = [2**13, 2**15, 2**17, 2**19, 2**21]
    zs = {bl: -50.0 * torch.rand(bl, generator=g, dtype=torch.float64) for bl in blocks}
    outs = {bl: torch.empty(bl, dtype=torch.float64) for bl in blocks}

    def run_exp(bl: int) -> float:
        nb = max(1, n_eval // bl)
        t0 = time.perf_counter()
        for _ in range(nb):
            torch.exp(zs[bl], out=outs[bl])
        return (time.perf_counter() - t0) * n_eval / (nb * bl)

    def run_gram() -> tuple[float, GramAccumulator]:
        acc = GramAccumulator(basis)
        t0 = time.perf_counter()
        acc.update_xy(x, y)
        return time.perf_counter() - t0, acc

    run_gram()
    for bl in blocks:
        run_exp(bl)
    tg, te = [], {bl: [] for bl in blocks}
    for _ in range(reps):
        t, acc = run_gram()
        tg.append(t)
        for bl in blocks:
            te[bl].append(run_exp(bl))
    exp_med = {bl: statistics.median(v) for bl, v in te.items()}
    best_bl = min(exp_med, key=exp_med.get)
    t_gram, t_exp = statistics.median(tg), exp_med[best_bl]
    frac = acc.evaluated / max(1, acc.evaluated + acc.skipped)
    return {"K": K, "n": n, "N": N, "R": R, "evaluations": n_eval, "gram_s": t_gram, "exp_s": t_exp,
            "exp_best_block": best_bl, "exp_s_by_block": {str(k): v for k, v in exp_med.items()},
            "gram_evals_per_s": n_eval / t_gram, "exp_evals_per_s": n_eval / t_exp, "ratio": t_exp / t_gram,
            "computed_fraction": frac, "ratio_computed": t_exp * frac / t_gram, "reps": reps}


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


def cvx_with_cap(G, A, Lam, cap_s: float):
    """cvxpy/Clarabel in a child process (so a slow solve can be stopped at ``cap_s``); (value, seconds) or None."""
    ctx = mp.get_context("fork")
    q = ctx.Queue()

    def work():
        torch.set_num_threads(1)
        q.put(cvx_solve(G, A, Lam))

    p = ctx.Process(target=work)
    p.start()
    p.join(cap_s)
    if p.is_alive():
        p.terminate()
        p.join()
        return None
    return q.get()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--K", type=int, nargs="+", default=[25, 75, 225, 512])
    ap.add_argument("--cvxpy-max-K", type=int, default=225)
    ap.add_argument("--cvxpy-cap-s", type=float, default=600.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--skip-gram", action="store_true")
    ap.add_argument("--skip-nsdmd", action="store_true")
    ap.add_argument("--vdp3-chunks", type=int, default=0, help="run this many paper-size vdp3_pf chunks")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    res = {"machine": platform.platform(), "cpu_count": os.cpu_count(), "threads": args.threads,
           "torch": torch.__version__, "nsdmd": []}
    for K in [] if args.skip_nsdmd else args.K:
        G, A, Lam = problem(K)
        nsdmd(G, A, Lam, "paper", NSDMDOptions(max_iter=5))  # warm-up (first-call costs), not timed
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            t0 = time.perf_counter()
            r = nsdmd(G, A, Lam, weighting="paper")
            t_ours = time.perf_counter() - t0
        row = {"K": K, "ours_s": t_ours, "ours_objective": float(r.objective), "gap": float(r.residual),
               "iterations": r.iterations, "converged": bool(r.converged), "warnings": [str(x.message) for x in w]}
        if K <= args.cvxpy_max_K:
            out = cvx_with_cap(G, A, Lam, args.cvxpy_cap_s)
            if out is None:
                row.update(cvxpy_s=f"> {args.cvxpy_cap_s}", speedup=f"> {args.cvxpy_cap_s / t_ours:.1f}")
            else:
                val, t_cvx = out
                row.update(cvxpy_s=t_cvx, cvxpy_objective=val, rel_diff=(float(r.objective) - val) / val,
                           speedup=t_cvx / t_ours)
        print(json.dumps(row), flush=True)
        res["nsdmd"].append(row)
    if not args.skip_gram:
        res["gram"] = [gram_throughput(), gram_throughput(K=512, N=100, R=1000, n=3)]
        for r in res["gram"]:
            print(json.dumps(r), flush=True)
    if args.vdp3_chunks:
        res["vdp3"] = vdp3_prefix(args.vdp3_chunks)
        print(json.dumps(res["vdp3"]), flush=True)
    os.makedirs("benchmarks/out", exist_ok=True)
    with open("benchmarks/out/bench_operators.json", "w") as f:
        json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
