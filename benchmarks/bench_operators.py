"""Operator benchmarks: NSDMD vs cvxpy/Clarabel (objective, time) and Gram throughput vs a bare torch.exp.

    python benchmarks/bench_operators.py [--K 25 75 225 512] [--cvxpy-max-K 225] [--threads 1]

Writes benchmarks/out/bench_operators.json and prints a summary. Problems: scalar_pf-like one-step data
(Gaussian RBF grid on [-10, 10], width = spacing, N = 20 K states, R = 100), the "paper" weighting.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import warnings

import torch

from sdeoc_torch.bases import GaussianRBF
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.operators import GramAccumulator, nsdmd
from sdeoc_torch.systems import get_system


def problem(K: int, seed: int = 0):
    system = get_system("scalar_pf")
    basis = GaussianRBF.grid([[-10, 10]], K)
    acc = GramAccumulator(basis)
    for ch in OneStepSampler(system, 0.01, 20 * K, 100, seed=seed).chunks("zero"):
        acc.update(ch)
    return acc.G, acc.A, basis.gram()


def cvx_solve(G, A, Lam):
    import cvxpy as cp

    Gh = torch.linalg.solve(Lam, G.T).T.numpy()
    C = torch.linalg.solve(Lam, A.T).T.numpy()
    K = G.shape[0]
    X = cp.Variable((K, K))
    prob = cp.Problem(cp.Minimize(cp.sum_squares(Gh @ X - C)), [X >= 0, cp.sum(X, axis=1) == 1])
    t0 = time.perf_counter()
    prob.solve(solver="CLARABEL")
    return prob.value, time.perf_counter() - t0


def gram_throughput(K: int = 75, N: int = 2000, R: int = 500, reps: int = 3):
    basis = GaussianRBF.grid([[-10, 10]], K)
    g = torch.Generator().manual_seed(0)
    x = 20 * torch.rand(N, 1, generator=g, dtype=torch.float64) - 10
    y = x[:, None] + 0.1 * torch.randn(N, R, 1, generator=g, dtype=torch.float64)
    n_eval = N * (R + 1) * K
    best = float("inf")
    for _ in range(reps):
        acc = GramAccumulator(basis)
        t0 = time.perf_counter()
        acc.update_xy(x, y)
        best = min(best, time.perf_counter() - t0)
    # bare exp over the same number of elements, in blocks of the accumulator's size
    block = acc.max_elements
    z = torch.randn(block, dtype=torch.float64)
    out = torch.empty_like(z)
    n_blocks = -(-n_eval // block)
    best_exp = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(n_blocks):
            torch.exp(z, out=out)
        best_exp = min(best_exp, (time.perf_counter() - t0) * n_eval / (n_blocks * block))
    return {"K": K, "N": N, "R": R, "evaluations": n_eval, "gram_s": best, "exp_s": best_exp,
            "gram_evals_per_s": n_eval / best, "exp_evals_per_s": n_eval / best_exp, "ratio": best_exp / best}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--K", type=int, nargs="+", default=[25, 75, 225, 512])
    ap.add_argument("--cvxpy-max-K", type=int, default=225)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--skip-gram", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    res = {"machine": platform.platform(), "cpu_count": os.cpu_count(), "threads": args.threads,
           "torch": torch.__version__, "nsdmd": []}
    for K in args.K:
        G, A, Lam = problem(K)
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            t0 = time.perf_counter()
            r = nsdmd(G, A, Lam, weighting="paper")
            t_ours = time.perf_counter() - t0
        row = {"K": K, "ours_s": t_ours, "ours_objective": float(r.objective), "gap": float(r.residual),
               "iterations": r.iterations, "converged": bool(r.converged), "warnings": [str(x.message) for x in w]}
        if K <= args.cvxpy_max_K:
            val, t_cvx = cvx_solve(G, A, Lam)
            row.update(cvxpy_s=t_cvx, cvxpy_objective=val, rel_diff=(float(r.objective) - val) / val,
                       speedup=t_cvx / t_ours)
        print(json.dumps(row))
        res["nsdmd"].append(row)
    if not args.skip_gram:
        res["gram"] = gram_throughput()
        print(json.dumps(res["gram"]))
    os.makedirs("benchmarks/out", exist_ok=True)
    with open("benchmarks/out/bench_operators.json", "w") as f:
        json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
