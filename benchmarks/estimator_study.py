"""Estimator study: which P-F estimator reproduces the exact generators on test densities.

    python benchmarks/estimator_study.py [--quick] [--only scalar_pf duffing_pf scalar_widths] [--threads 1]
        [--x0 uniform grid sobol] [--estimators nsdmd nsdmd_edmd pinv edmd edmd+mass gedmd] [--dts 0.01 0.05]

For each data set (system, basis, dt, common random numbers or not, initial-state design x0 = uniform / grid /
sobol, see OneStepSampler) the EDMD Gram matrices and the gEDMD sums (GeneratorAccumulator) are accumulated in
one pass over the data and every estimator is applied to them. For test densities ``rho = Psi'v`` the estimated
generators are compared on a grid inside D with the exact operators, computed by autograd from the basis and the
system (outside truth):

* control part:  ``Psi(x)' Mg v``  vs  ``-div(g rho)(x)``
* drift part:    ``Psi(x)' M0 v``  vs  ``-div(f rho) + 1/2 sum_ij d_i d_j (a_ij rho)``,  ``a = D D'``,
  ``D = sigma * noise(x)``

Scores per (estimator, data set, operator): the smallest Pearson correlation over the test densities and the mean
gain (least-squares slope of estimate on truth; 1 is right). Writes benchmarks/out/estimator_study.json.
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
from sdeoc_torch.operators import GeneratorAccumulator, GramAccumulator, generators_from_grams
from sdeoc_torch.options import NSDMDOptions
from sdeoc_torch.systems import get_system

ESTIMATORS = ["nsdmd", "nsdmd_edmd", "pinv", "edmd", "edmd+mass", "gedmd"]


def grams(system, basis, dt, N, R, crn, seed=0, x0="uniform", need_gram=True):
    """EDMD (G, A (1+m, K, K)) and gEDMD (G, E (1+m, K, K), E_diffusion (1+m, K, K)) from one pass; N used."""
    sampler = OneStepSampler(system, dt, N, R, seed=seed, states=x0)
    Gs, As, Es, Eds, Gg = [], [], [], [], None
    for mode in ["zero"] + [("step", j) for j in range(system.m)]:
        acc, gacc = GramAccumulator(basis), GeneratorAccumulator(basis, dt)
        for ch in sampler.chunks(inputs=mode, common_noise=crn):
            if need_gram:
                acc.update(ch)
            gacc.update(ch)
        if need_gram:
            Gs.append(acc.G)
            As.append(acc.A)
        Gg = gacc.G
        Es.append(gacc.E)
        Eds.append(gacc.E_diffusion)
    edmd_data = (Gs[0], torch.stack(As)) if need_gram else None
    return edmd_data, (Gg, torch.stack(Es), torch.stack(Eds)), sampler.n_states


def exact_operators(system, basis, V, xs):
    """(control (m, T, P), drift (T, P)) exact values at grid xs (P, n) for densities Psi'V[:, t]."""
    x = xs.clone().requires_grad_(True)
    rho = basis(x) @ V  # (P, T)
    n = x.shape[1]
    T = V.shape[1]
    out_g, out_0 = [], []

    def d(y, i, create=True):
        return torch.autograd.grad(y.sum(), x, create_graph=create)[0][:, i]

    g = system.g(x)  # (P, n, m)
    f = system.f(x)
    D = system.diffusion(x)
    a = D @ D.transpose(-1, -2)  # (P, n, n)
    for t in range(T):
        r = rho[:, t]
        out_g.append(torch.stack([-sum(d(g[:, i, j] * r, i) for i in range(n)) for j in range(system.m)]))
        drift = -sum(d(f[:, i] * r, i) for i in range(n))
        diff = 0.0
        for i in range(n):
            for j in range(n):
                h = a[:, i, j] * r
                diff = diff + d(d(h, j), i)
        out_0.append(drift + 0.5 * diff)
    return torch.stack(out_g, 1).detach(), torch.stack(out_0).detach()


def scores(pred, truth):
    pc, tc = pred - pred.mean(-1, keepdim=True), truth - truth.mean(-1, keepdim=True)
    corr = (pc * tc).sum(-1) / (pc.norm(dim=-1) * tc.norm(dim=-1)).clamp_min(1e-300)
    gain = (pred * truth).sum(-1) / (truth * truth).sum(-1).clamp_min(1e-300)
    return float(corr.min()), float(gain.mean())


def study(name, system, basis, dt, N, R, crn, V, xs, max_iter, x0="uniform", estimators=ESTIMATORS):
    t0 = time.perf_counter()
    need_gram = any(e != "gedmd" for e in estimators)
    ed, gd, N_used = grams(system, basis, dt, N, R, crn, x0=x0, need_gram=need_gram)
    t_gram = time.perf_counter() - t0
    Lam = basis.gram()
    mass = basis.integral()
    ex_g, ex_0 = exact_operators(system, basis, V, xs)
    Px = basis(xs)
    rows = []
    for name_est in estimators:
        est, mc = name_est.split("+")[0], name_est.endswith("+mass")
        t1 = time.perf_counter()
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            opts = NSDMDOptions(max_iter=max_iter) if est.startswith("nsdmd") else None
            if est == "gedmd":
                G, E, Ed = gd
                M0, Mg, diag = generators_from_grams(G, E, Lam, dt, "pf", est, mass=mass if mc else None,
                                                     diffusion_part=Ed)
            else:
                G, A = ed
                M0, Mg, diag = generators_from_grams(G, A, Lam, dt, "pf", est, mass=mass if mc else None,
                                                     nsdmd=opts)
        cg, gg = scores(torch.stack([Px @ Mg[j] @ V for j in range(Mg.shape[0])]).transpose(-1, -2), ex_g)
        c0, g0 = scores((Px @ M0 @ V).t(), ex_0)
        row = {"set": name, "dt": dt, "crn": crn, "x0": x0, "N": N_used, "R": R, "K": basis.K,
               "estimator": name_est, "Mg_corr": cg, "Mg_gain": gg, "M0_corr": c0,
               "M0_gain": g0, "est_s": time.perf_counter() - t1, "gram_s": t_gram,
               "converged": diag.get("converged"), "warnings": sorted({type(x.message).__name__ for x in w})}
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small data everywhere (smoke test)")
    ap.add_argument("--only", nargs="+", default=["scalar_pf", "duffing_pf", "scalar_widths"])
    ap.add_argument("--dts", nargs="+", type=float, default=[0.01, 0.05])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--x0", nargs="+", default=["uniform", "grid", "sobol"], choices=["uniform", "grid", "sobol"])
    ap.add_argument("--estimators", nargs="+", default=ESTIMATORS, choices=ESTIMATORS)
    ap.add_argument("--out", default="benchmarks/out/estimator_study.json")
    args = ap.parse_args()
    est = args.estimators
    torch.set_num_threads(args.threads)
    q = args.quick
    rows = []
    t_start = time.perf_counter()
    if "scalar_pf" in args.only or "scalar_widths" in args.only:
        sysm = get_system("scalar_pf")
        xs = torch.linspace(-8, 8, 161, dtype=torch.float64)[:, None]
    if "scalar_pf" in args.only:  # paper size: 75 RBF (sigma_bar 0.34), N = 5e3, R = 2e3
        basis = GaussianRBF.grid([[-10, 10]], 75, width=0.34)
        V = torch.stack([torch.exp(-0.5 * ((basis.centers[:, 0] - m) / 1.5) ** 2) for m in (-4.0, 0.0, 3.0)], 1)
        N, R = (500, 200) if q else (5000, 2000)
        for dt in args.dts:
            for crn in (True, False):
                for x0 in args.x0:
                    rows += study("scalar_pf", sysm, basis, dt, N, R, crn, V, xs, 2000, x0, est)
    if "scalar_widths" in args.only:  # where does NSDMD work? narrower bumps on the same 75 centres
        for width in (0.15, 0.08):
            basis = GaussianRBF.grid([[-10, 10]], 75, width=width)
            V = torch.stack([torch.exp(-0.5 * ((basis.centers[:, 0] - m) / 1.5) ** 2) for m in (-4.0, 0.0, 3.0)], 1)
            N, R = (500, 200) if q else (5000, 1000)
            for x0 in args.x0:
                rows += [dict(r, width=width) for r in study(f"scalar_pf_w{width}", sysm, basis, 0.01, N, R, False,
                                                              V, xs, 2000, x0, est)]
    if "duffing_pf" in args.only:  # reduced size: 225 RBF (sigma_bar 0.14) but N = 2e4, R = 100
        sysm = get_system("duffing_pf")
        basis = GaussianRBF.grid([[-2, 2], [-2, 2]], 15, width=0.14)
        c = basis.centers
        V = torch.stack([torch.exp(-0.5 * ((c - torch.tensor(m, dtype=torch.float64)) ** 2).sum(1) / 0.5**2)
                         for m in ((0.0, 0.0), (0.8, -0.5), (-0.7, 0.7))], 1)
        g1 = torch.linspace(-1.5, 1.5, 31, dtype=torch.float64)
        xs = torch.cartesian_prod(g1, g1)
        N, R = (1000, 20) if q else (20000, 100)
        for dt in args.dts:
            for crn in (True, False):
                for x0 in args.x0:
                    rows += study("duffing_pf", sysm, basis, dt, N, R, crn, V, xs, 1000, x0, est)
    res = {"machine": platform.platform(), "cpu_count": os.cpu_count(), "threads": args.threads,
           "torch": torch.__version__, "wall_s": time.perf_counter() - t_start, "rows": rows}
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
