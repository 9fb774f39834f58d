"""Does a model-free validation score rank P-F bases as J/J* does? (benchmarks/RECIPES.md, "Model-free selection")

For each candidate grid (centres per dimension, width factor) on the library's defaults otherwise: the generators
from the design's data (gEDMD, Koopman form), a held-out score from fresh one-step data (another seed: other states,
other noise), and the P-F controller's J/J* under the library's judge. The score needs no model: the generator's
prediction of the drift of the coordinate functions x_i (fitted on the basis by least squares) at held-out states,
against the mean of their R successors' increments (the noise of those means, from their spread, subtracted),
relative RMS, averaged over the input modes u = 0, +-a e_j.

    python benchmarks/basis_selection_study.py --system duffing_pf --grids 13:1 17:1 21:1 25:1 --out F.json
"""

from __future__ import annotations

import argparse
import json
import time

import torch

import sdeoc_torch as sc
from sdeoc_torch.basis_factories import RBFGrid
from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.methods import pf_control
from sdeoc_torch.options import DataDesign, EstimationOptions
from sdeoc_torch.sources import resolve_design
from sdeoc_torch.systems import get_system


def held_out_score(system, basis, design: DataDesign, L: torch.Tensor, Lg: torch.Tensor, ridge: float,
                   n_states: int = 2000, n_realizations: int = 200) -> float:
    """Relative RMS error of the predicted drift of x_i at fresh states (see the module docstring)."""
    box = torch.as_tensor(system.box, dtype=torch.float64)
    sampler = OneStepSampler(system, design.dt, n_states, n_realizations, states="uniform", seed=design.seed + 11,
                             box=box, max_chunk_elements=n_states * n_realizations * system.n)
    # the coordinates on the basis: least squares on the held-out states' own features (a fixed projection)
    errs = []
    modes = {"zero": "zero", **{k: v for k, v in design.modes(system.m).items()}}
    for mode in modes.values():
        xs, emp, var = [], [], []
        for ch in sampler.chunks(inputs=mode, common_noise=False):
            steps = (ch.y - ch.x.unsqueeze(1)) / design.dt
            xs.append(ch.x)
            emp.append(steps.mean(dim=1))
            var.append(steps.var(dim=1).sum(dim=1) / steps.shape[1])  # variance of each state's mean increment
        x, d, noise = torch.cat(xs), torch.cat(emp), float(torch.cat(var).sum())
        psi = basis(x).detach()
        if ridge > 0:  # x_i ~ psi' c_i with a ridge: overlapping bumps represent x with huge oscillating c otherwise
            G = psi.T @ psi
            c = torch.linalg.solve(G + ridge * float(G.diagonal().mean()) * torch.eye(G.shape[0], dtype=G.dtype),
                                   psi.T @ x)
        else:
            c = torch.linalg.lstsq(psi, x, rcond=1e-10, driver="gelsd").solution  # SVD: zero columns
        u = 0.0 if mode == "zero" else float(mode[2])
        j = None if mode == "zero" else int(mode[1])
        Lu = L + (u * Lg[j] if j is not None else 0.0)
        pred = psi @ (Lu @ c)  # (L_u x_i)(x) = psi(x)' L_u c_i
        # the noise of the empirical means is subtracted from both norms: an estimate of |pred - drift| / |drift|
        num = max(float((pred - d).pow(2).sum()) - noise, 0.0)
        den = max(float(d.pow(2).sum()) - noise, 1e-300)
        errs.append((num / den) ** 0.5)
    return sum(errs) / len(errs)


def run(name: str, grids: list[str], n_paths: int, ridge: float) -> list[dict]:
    system = get_system(name)
    rows = []
    for g in grids:
        k, wf = g.split(":")
        t0 = time.time()
        spec = RBFGrid(int(k), width_factor=float(wf))
        basis = spec.grid(system)
        design = resolve_design(DataDesign(), system, basis)
        est = EstimationOptions()
        kw = {"box": spec.basis_box(system)}
        koop = sc.estimate_generators(system, basis, design, est, kind="koopman", **kw)
        score = held_out_score(system, basis, design, koop.M0, koop.Mg, ridge)
        ctrl = pf_control(system, basis, design, est, box=kw["box"]).controller  # the library's P-F recipe
        ev = sc.evaluate_controllers(system, {"pf": ctrl}, n_paths=n_paths, T=15.0, dt=0.005, seed=0)
        rows.append({"system": name, "num_per_dim": int(k), "width_factor": float(wf), "K": int(basis.K),
                     "score": score, "ratio": ev["pf"].ratio, "ratio_stderr": ev["pf"].ratio_stderr,
                     "stabilised": ev["pf"].stabilised, "seconds": time.time() - t0})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def spearman(a: list[float], b: list[float]) -> float:
    ra = torch.tensor(a).argsort().argsort().double()
    rb = torch.tensor(b).argsort().argsort().double()
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra * rb).sum() / (ra.norm() * rb.norm()))


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--system", required=True)
    p.add_argument("--grids", nargs="+", required=True, help="centres per dimension:width factor")
    p.add_argument("--n-paths", type=int, default=500)
    p.add_argument("--ridge", type=float, default=0.0, help="relative ridge of the coordinates' projection")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    rows = run(a.system, a.grids, a.n_paths, a.ridge)
    rho = spearman([r["score"] for r in rows], [r["ratio"] for r in rows])
    json.dump({"rows": rows, "spearman_score_vs_ratio": rho}, open(a.out, "w"), indent=1)
    print(f"Spearman rank correlation (score, J/J*): {rho:.3f}")
