"""Reference optimum and baselines for the benchmark problems (docs/BENCHMARKS.md), by the judging protocol
(docs/JUDGING.md).

For each system: solve the grid HJB (two grids, for a convergence/Richardson check of V at a few points), then
evaluate the baselines (LQR of the linearisation, the analytic law where one exists), the coarse-grid policy and the
fine-grid HJB policy (the reference J*) with
:func:`sdeoc_torch.evaluation.evaluate_controllers` (x0 ~ U(D), common random numbers). Prints the tables and
writes ``benchmarks/out/reference.json``.

    .venv/bin/python benchmarks/bench_reference.py                       # defaults used for REFERENCE.md
    .venv/bin/python benchmarks/bench_reference.py --systems scalar_kpi --n-paths 2000 --T 5 --dt 5e-3  # quick
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

from sdeoc_torch.evaluation import baseline_controllers, evaluate_controllers
from sdeoc_torch.reference import solve_hjb_grid
from sdeoc_torch.systems import get_system

PROBE = {  # points (inside D) where V and u are reported
    "scalar_pf": [[1.0], [2.0], [3.0], [5.0], [8.0], [10.0]],
    "scalar_kpi": [[1.0], [2.0], [3.0], [5.0]],
    "luo2d_kpi": [[1.0, 0.5], [0.5, -1.0], [-1.0, 1.0], [2.0, 2.0]],
    "duffing_pf": [[1.0, 0.0], [0.0, 1.0], [-1.0, 1.0], [2.0, 2.0]],
}
GRIDS = {1: (2001, 4001), 2: (101, 201)}  # coarse, fine (nodes per dimension, margin 1: grid box = 2 x D)


def run_system(name: str, args: argparse.Namespace) -> dict:
    system = get_system(name)
    n = system.n
    coarse_num, fine_num = GRIDS[n]
    t0 = time.perf_counter()
    coarse = solve_hjb_grid(system, num=coarse_num)
    fine = solve_hjb_grid(system, num=fine_num)
    t_grid = time.perf_counter() - t0
    x = torch.tensor(PROBE[name], dtype=torch.float64)
    v_c, v_f = coarse.value(x), fine.value(x)
    probe = {
        "x": x.tolist(),
        "V_coarse": v_c.tolist(),
        "V_fine": v_f.tolist(),
        "V_richardson": (2 * v_f - v_c).tolist(),  # first-order scheme, h halved
        "u_coarse": coarse.policy(x)[:, 0].tolist(),
        "u_fine": fine.policy(x)[:, 0].tolist(),
    }
    try:
        probe["V_analytic_deterministic"] = system.analytic_value(x).tolist()
        probe["u_analytic_deterministic"] = system.analytic_policy(x)[:, 0].tolist()
    except NotImplementedError:
        pass
    print(f"\n=== {name}: grid HJB {coarse.summary()['shape']} and {fine.summary()['shape']} in {t_grid:.1f} s "
          f"(fine: {fine.iterations} PI steps, residual {fine.residual:.1e}, box {fine.box.tolist()})")
    for i, row in enumerate(x.tolist()):
        line = (f"  x={row}: V {probe['V_coarse'][i]:.4f} / {probe['V_fine'][i]:.4f} -> {probe['V_richardson'][i]:.4f}"
                f"   u {probe['u_coarse'][i]:.4f} / {probe['u_fine'][i]:.4f}")
        if "V_analytic_deterministic" in probe:
            line += (f"   (deterministic law: V {probe['V_analytic_deterministic'][i]:.4f},"
                     f" u {probe['u_analytic_deterministic'][i]:.4f})")
        print(line)
    ctrls = baseline_controllers(system, ("lqr_linearization", "analytic"))
    # the coarse grid's policy on the same noise: how far from optimal a grid policy is at half the resolution
    # (the fine policy's own sub-optimality is expected to be about half of that, first-order scheme)
    ctrls["hjb_grid_coarse"] = coarse.controller()
    t1 = time.perf_counter()
    res = evaluate_controllers(system, ctrls, n_paths=args.n_paths, T=args.T, dt=args.dt, seed=args.seed,
                               reference=fine, batch_size=args.batch_size)
    t_eval = time.perf_counter() - t1
    print(res.table())
    print(f"  evaluation {t_eval:.1f} s")
    return {"grid": {"coarse": coarse.summary(), "fine": fine.summary(), "runtime_s": t_grid, "probe": probe},
            "evaluation": res.to_dict(), "evaluation_runtime_s": t_eval}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--systems", nargs="+", default=["scalar_pf", "scalar_kpi", "luo2d_kpi", "duffing_pf"])
    ap.add_argument("--n-paths", type=int, default=20_000)
    ap.add_argument("--T", type=float, default=10.0)
    ap.add_argument("--dt", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch-size", type=int, default=20_000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "out" / "reference.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    out = {
        "command": " ".join([os.path.basename(sys.executable), *sys.argv]),
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count(),
                    "torch": torch.__version__, "threads": args.threads},
        "settings": vars(args),
        "systems": {},
    }
    for name in args.systems:
        out["systems"][name] = run_system(name, args)
    out["runtime_s"] = time.perf_counter() - t0
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=1)
    print(f"\nwrote {args.out}; total {out['runtime_s']:.0f} s")


if __name__ == "__main__":
    main()
