#!/usr/bin/env python
"""Fixed RBF grid vs learned centres/widths at equal K: downstream J/J* of the P-F convex method.

For each K the same pipeline (PFControl, data-driven EDMD generators with the mass correction, same N, R, dt and
seed, same evaluation noise) runs on

* ``grid``: the fixed grid (RBFGrid, width = spacing, basis box 1.4 x D);
* ``vamp2`` / ``vamp2_w``: centres and widths (``_w``: widths only) learned by maximising the VAMP-2 score;
* ``pred`` / ``pred_w``: the same with the held-out EDMD prediction error of x, x^2, q as the objective.

The learning starts from the grid, draws its u = 0 data from the pipeline's own DataDesign (same box, state design,
dt, R and seed; ``min(learn_states, N)`` states: :class:`sdeoc_torch.learning.LearnedRBF`), and pins the bump at the
origin (removed by the program's ``B_delta``). Every basis is also scored on held-out one-step data (another seed)
with both objectives, so one sees whether the objective went up and whether that carried over to J/J*.

    python benchmarks/bench_learned_basis.py                       # scalar_pf, K = 25 and 41
    python benchmarks/bench_learned_basis.py --system duffing_pf --K 25 49

Prints a table and writes ``benchmarks/out/learned_basis_<system>_seed<seed>.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
import traceback
from pathlib import Path

import torch

from sdeoc_torch.data import OneStepSampler
from sdeoc_torch.learning import VAMP2, BasisLearningOptions, LearnedRBF, PredictionError, as_one_step_data
from sdeoc_torch.options import DataDesign, SolverOptions
from sdeoc_torch.pipelines import EvaluationConfig, PFControl, RBFGrid, jsonable, run_pipeline
from sdeoc_torch.reference import solve_hjb_grid
from sdeoc_torch.systems import get_system

SETTINGS = {
    # pipeline data and evaluation per system (the quick configs' sizes)
    "scalar_pf": {"n_states": 3000, "n_realizations": 200, "residual_tol": 1e-4, "hjb_num": 201, "n_paths": 1000,
                  "T": 10.0},
    "duffing_pf": {"n_states": 6000, "n_realizations": 50, "residual_tol": 1e-3, "hjb_num": [61, 61], "n_paths": 300,
                   "T": 10.0},
}
VARIANTS = {
    "grid": None,
    "vamp2": ("vamp2", {"learn_centers": True, "learn_widths": True}),
    "vamp2_w": ("vamp2", {"learn_centers": False, "learn_widths": True}),
    "pred": ("prediction", {"learn_centers": True, "learn_widths": True}),
    "pred_w": ("prediction", {"learn_centers": False, "learn_widths": True}),
}


def num_per_dim(K: int, n: int) -> int:
    k = round(K ** (1.0 / n))
    if k**n != K:
        raise SystemExit(f"K = {K} is not a perfect {n}-th power (grid of equal size per dimension)")
    return k


def held_out_scores(system, basis, box, cfg, eps: float) -> dict[str, float]:
    sampler = OneStepSampler(system, 0.01, 1000, min(cfg["n_realizations"], 64), seed=991, box=box)
    d = as_one_step_data(sampler)

    def obs(x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x, x * x, system.q(x).reshape(-1, 1)], dim=1)

    with torch.no_grad():
        out = {"vamp2_heldout": float(VAMP2(eps=eps)(basis, d.x, d.y))}
        out["pred_heldout"] = float(PredictionError(obs, reg=1e-8)(basis, d.x, d.y))
        px = basis(d.x)
        G = px.t() @ px / px.shape[0]
        out["cond_G"] = float(torch.linalg.cond(G))
    return out


def run(system_name: str, Ks: list[int], variants: list[str], steps: int, lr: float, learn_states: int,
        eps: float, seed: int) -> dict:
    system = get_system(system_name)
    cfg = SETTINGS[system_name]
    ev = EvaluationConfig(n_paths=cfg["n_paths"], T=cfg["T"], dt=0.01, seed=12345, hjb_num=cfg["hjb_num"],
                          plot_paths=0, baselines=[])
    design = DataDesign(n_states=cfg["n_states"], n_realizations=cfg["n_realizations"], seed=seed)
    t0 = time.perf_counter()
    ref = solve_hjb_grid(system, num=cfg["hjb_num"])
    t_ref = time.perf_counter() - t0
    rows = []
    for K in Ks:
        k = num_per_dim(K, system.n)
        for name in variants:
            spec = VARIANTS[name]
            if spec is None:
                fac: RBFGrid = RBFGrid(k, scale=1.4)
            else:  # the learning data come from the pipeline's own design (below)
                objective, learn = spec
                fac = LearnedRBF(k, scale=1.4, objective=objective, eps=eps,
                                 learning=BasisLearningOptions(learn_states=learn_states, steps=steps, lr=lr, **learn))
            pipe = PFControl(basis=fac, design=design, solver=SolverOptions(residual_tol=cfg["residual_tol"]))
            pipe.reference = ref
            row: dict = {"K": K, "variant": name}
            t0 = time.perf_counter()
            try:
                run_pipeline(pipe, system, ev)
                sc = pipe.evaluation_result.scores["method"]
                row.update(J=sc.J, J_se=sc.J_stderr, ratio=sc.ratio, ratio_se=sc.ratio_stderr, stabilised=sc.stabilised,
                           diverged=sc.n_diverged, K_kept=pipe.metrics["program"]["K_kept"])
                j_star = pipe.evaluation_result.scores.get("hjb_grid")
                row["J_star"] = j_star.J if j_star is not None else None
            except Exception as e:  # noqa: BLE001 -- a failed program is a result, reported as such
                row.update(error=f"{type(e).__name__}: {str(e)[:300]}")
                traceback.print_exc(limit=1)
            row["wall_s"] = time.perf_counter() - t0
            basis = getattr(pipe, "basis", None)
            if basis is not None:
                row.update(held_out_scores(system, basis, fac.basis_box(system), cfg, eps))
                row["centers"] = basis.centers.reshape(-1).tolist() if system.n == 1 else None
                row["widths"] = basis.widths.reshape(-1).tolist() if system.n == 1 else None
                row["width_range"] = [float(basis.widths.min()), float(basis.widths.max())]
            if isinstance(fac, LearnedRBF) and fac.result is not None:
                tr = fac.result.train
                row["learn_train_first_last"] = [tr[0][1], tr[-1][1]]
                row["learn_steps"] = fac.result.steps
            rows.append(row)
            print(_line(row), flush=True)
    return {"system": system_name, "settings": cfg, "steps": steps, "lr": lr, "learn_states": learn_states,
            "eps": eps, "seed": seed, "reference_s": t_ref, "rows": rows}


def _line(r: dict) -> str:
    if "error" in r:
        res = f"FAILED ({r['error'][:80]})"
    else:
        res = f"J/J* {r['ratio']:.4f} +- {r['ratio_se']:.4f}  stab {100 * r['stabilised']:6.2f}%  kept {r['K_kept']}"
    extra = ""
    if "vamp2_heldout" in r:
        extra = (f"  vamp2 {r['vamp2_heldout']:.3f}  pred {r['pred_heldout']:.4f}  cond(G) {r['cond_G']:.2e}"
                 f"  s in [{r['width_range'][0]:.2f}, {r['width_range'][1]:.2f}]")
    return f"K={r['K']:4d} {r['variant']:8s} {res}{extra}  ({r['wall_s']:.1f} s)"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--system", default="scalar_pf", choices=sorted(SETTINGS))
    p.add_argument("--K", type=int, nargs="+", default=[25, 41])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--lr", type=float, default=0.02)
    p.add_argument("--learn-states", type=int, default=3000)
    p.add_argument("--eps", type=float, default=1e-6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    out = run(a.system, a.K, a.variants, a.steps, a.lr, a.learn_states, a.eps, a.seed)
    out["total_s"] = time.perf_counter() - t0
    out["command"] = "python benchmarks/bench_learned_basis.py " + " ".join(sys.argv[1:] if argv is None else argv)
    out["machine"] = f"{platform.machine()} {platform.system()}, torch {torch.__version__}, {a.threads} thread(s)"
    path = Path(__file__).parent / "out" / f"learned_basis_{a.system}_seed{a.seed}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(jsonable(out), indent=1))
    print(f"total {out['total_s']:.0f} s; wrote {path}")
    if not math.isfinite(out["total_s"]):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
