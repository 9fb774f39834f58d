"""Does the closed-loop score of the basis selection rank P-F bases as J/J* does? (benchmarks/RECIPES.md, "Basis
selection by the closed loop")

For each candidate grid (box scale about D, centres per dimension) and the library's defaults otherwise: the whole
P-F method on designed data, the selection's score of its law (:func:`sdeoc_torch.control.closed_loop.
closed_loop_score`: 256 paths from x0 ~ U(D), T = 20, the data's dt, the check seed of the design) and the judge's
J/J* (1000 other paths, T = 20, dt = 0.005, the grid HJB reference). Prints and saves each row and the Spearman
rank correlation of the score's mean cost and J/J* per system.

With ``--log FILE`` the method runs on the log (its default: an SDE fitted to the log) and the score simulates
the fitted model instead of the system: the model-free selection of a log, which never sees the true system
(the judge does).

    PYTHONPATH=benchmarks python benchmarks/closed_loop_selection_study.py --system VanDerPol2D \\
        --grids 1.0:21 1.2:21 1.4:21 1.8:21 --out F.json [--log FILE]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from sdeoc_torch.basis_factories import RBFGrid
from sdeoc_torch.control.closed_loop import check_seed, closed_loop_score
from sdeoc_torch.options import BasisSelection
from sdeoc_torch.pipelines import EvaluationConfig, LoggedData, LogSource, PFControl, run_pipeline
from sdeoc_torch.reference_wide import solve_reference
from sdeoc_torch.systems import get_system


def _system(name: str):
    try:
        return get_system(name)
    except Exception:  # noqa: BLE001 -- not a benchmark name: a class of recipe_systems (PYTHONPATH=benchmarks)
        import recipe_systems

        return getattr(recipe_systems, name)()


def _ranks(v: list[float]) -> np.ndarray:
    return np.argsort(np.argsort(np.asarray(v))).astype(float)


def run(system_name: str, grids: list[tuple[float, int]], paths: int, log: str | None = None) -> dict:
    system = _system(system_name)
    ev = EvaluationConfig(n_paths=1000, T=20.0, dt=0.005, seed=12345, plot_paths=0, baselines=[])
    ref = solve_reference(system)
    rows = []
    for scale, per_dim in grids:
        pipe = PFControl(basis=RBFGrid(per_dim, scale=scale), selection=BasisSelection(scales=()))
        pipe.reference = ref
        if log is not None:
            pipe.use_log(LogSource(LoggedData(path=log, nonfinite="drop")))
        t0 = time.perf_counter()
        run_pipeline(pipe, system, ev)
        scored = system if log is None else pipe.source.model  # the selection's simulator: the fitted model
        score = closed_loop_score(scored, pipe.controller, paths, 20.0, float(pipe.design.dt),
                                  check_seed(pipe.design.seed))
        judged = pipe.evaluation_result.scores["method"]
        rows.append({"scale": scale, "per_dim": per_dim, "K_kept": pipe.metrics["program"]["K_kept"], **score,
                     "ratio": judged.ratio, "ratio_se": judged.ratio_stderr, "stabilised": judged.stabilised,
                     "wall_s": time.perf_counter() - t0})
        print(json.dumps(rows[-1]), flush=True)
    # a diverged path makes the score's cost infinite for the ranking (the selection's rule: fewer diverged first)
    key = [(r["diverged_share"], r["mean_cost"]) for r in rows]
    score_rank = _ranks([k[0] * 1e12 + k[1] for k in key])
    ratio_rank = _ranks([r["ratio"] if r["stabilised"] >= 0.99 else 1e12 + r["ratio"] for r in rows])
    rho = float(np.corrcoef(score_rank, ratio_rank)[0, 1]) if len(rows) > 2 else float("nan")
    return {"system": system_name, "log": log, "paths": paths, "rows": rows, "spearman": rho}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--system", required=True)
    p.add_argument("--grids", nargs="+", required=True, help="scale:centres_per_dim, e.g. 1.8:21")
    p.add_argument("--paths", type=int, default=256)
    p.add_argument("--out", required=True)
    p.add_argument("--log", default=None, help="a log (.npz): score the laws on the SDE fitted to it")
    a = p.parse_args()
    grids = [(float(g.split(":")[0]), int(g.split(":")[1])) for g in a.grids]
    out = run(a.system, grids, a.paths, a.log)
    print(f"Spearman rank correlation (score vs J/J*): {out['spearman']:.3f}")
    with open(a.out, "w") as f:
        json.dump(out, f, indent=2)


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
