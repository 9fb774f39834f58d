"""The wide-stencil grid reference (sdeoc_torch.reference_wide): checks against closed forms and Kushner's scheme, and
the judging of double_well_discounted against it (benchmarks/DISCOUNT.md).

    .venv/bin/python benchmarks/bench_reference_wide.py --part validation
    .venv/bin/python benchmarks/bench_reference_wide.py --part double_well

``validation``: the relative errors of V and u against the discounted LQ closed form per grid (1-D, and 2-D with a
diffusion that is not diagonally dominant), and the wide stencil against Kushner's scheme on a diagonally dominant
nonlinear problem (the tests' problems, tests/test_reference_wide.py, on finer grids). ``double_well``: trains the
controllers of configs/double_well_discounted_{kpi,pf}.yaml and of the library defaults (system and method only)
with train.py (no evaluation stage), then judges them on the same 500 paths against J* of the reference at several
grids (and stencils, and margins). Writes ``benchmarks/out/reference_wide_<part>.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # train.py and tests/ (the tests' problems)

import train  # noqa: E402
from sdeoc_torch.evaluation import baseline_controllers, evaluate_controllers  # noqa: E402
from sdeoc_torch.reference import solve_hjb_grid  # noqa: E402
from sdeoc_torch.reference_wide import solve_hjb_wide  # noqa: E402
from sdeoc_torch.systems import LinearSDE, get_system  # noqa: E402
from tests.test_reference_wide import _linear_2d, _MildCrossDoubleWell  # noqa: E402

F64 = torch.float64


def _timed(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.linalg.norm(a - b) / torch.linalg.norm(b))


def validation() -> dict[str, Any]:
    rows: dict[str, list[dict[str, Any]]] = {"lq_1d": [], "lq_2d_cross": [], "kushner_vs_wide": []}
    s1 = LinearSDE(A=0.5, B=1.0, Q=1.0, r=1.0, sigma=0.4, noise="additive", box=[[-2.0, 2.0]], discount=0.8)
    x = torch.linspace(-1.5, 1.5, 61, dtype=F64)[:, None]
    for num in (201, 401, 801, 1601):
        sol, wall, cpu = _timed(lambda num=num: solve_hjb_wide(s1, num=num))
        v, u = s1.analytic_value(x), s1.analytic_policy(x)
        rows["lq_1d"].append({"num": num, "h": float(sol.grid[0][1] - sol.grid[0][0]), "stencil": sol.stencil,
                              "V_rel_max": float(((sol.value(x) - v).abs() / v).max()),
                              "V_rel_l2": _rel(sol.value(x), v), "u_rel_l2": _rel(sol.policy(x), u),
                              "wall_s": wall, "cpu_s": cpu})
        print("lq_1d", rows["lq_1d"][-1], flush=True)
    s2 = _linear_2d()
    g = torch.linspace(-1.0, 1.0, 41, dtype=F64)
    X = torch.cartesian_prod(g, g)
    for num in (41, 81, 161, 321):
        sol, wall, cpu = _timed(lambda num=num: solve_hjb_wide(s2, num=num))
        v, u = s2.analytic_value(X), s2.analytic_policy(X)
        rows["lq_2d_cross"].append({"num": num, "h": float(sol.grid[0][1] - sol.grid[0][0]), "stencil": sol.stencil,
                                    "V_rel_max": float(((sol.value(X) - v).abs() / v).max()),
                                    "V_rel_l2": _rel(sol.value(X), v), "u_rel_l2": _rel(sol.policy(X), u),
                                    "iterations": sol.iterations, "wall_s": wall, "cpu_s": cpu})
        print("lq_2d_cross", rows["lq_2d_cross"][-1], flush=True)
    s3 = _MildCrossDoubleWell()
    g = torch.linspace(-1.5, 1.5, 31, dtype=F64)
    X = torch.cartesian_prod(g, g)
    for num in (41, 81, 161, 321):
        k, wall_k, cpu_k = _timed(lambda num=num: solve_hjb_grid(s3, num=num))
        w, wall_w, cpu_w = _timed(lambda num=num: solve_hjb_wide(s3, num=num))
        rows["kushner_vs_wide"].append({"num": num, "V_rel_l2": _rel(w.value(X), k.value(X)),
                                        "u_rel_l2": _rel(w.policy(X), k.policy(X)),
                                        "V0_kushner": float(k.value(X[:1] * 0)[0]),
                                        "V0_wide": float(w.value(X[:1] * 0)[0]),
                                        "wall_s": [wall_k, wall_w], "cpu_s": [cpu_k, cpu_w]})
        print("kushner_vs_wide", rows["kushner_vs_wide"][-1], flush=True)
    return rows


def _train(config: Path, out: Path) -> torch.nn.Module:
    res = train.main(["--config", str(config), "--out", str(out), "--evaluate", "false", "--runner", "plain",
                      "--threads", "1", "--overwrite"])
    ctrl = res["pipeline"].controller
    assert ctrl is not None
    return ctrl


def double_well(args: argparse.Namespace) -> dict[str, Any]:
    system = get_system("double_well_discounted")
    tmp = Path(tempfile.mkdtemp(prefix="dw_"))
    configs = {"kpi_config": ROOT / "configs" / "double_well_discounted_kpi.yaml",
               "pf_config": ROOT / "configs" / "double_well_discounted_pf.yaml"}
    for label, cls in (("kpi_defaults", "KPIControl"), ("pf_defaults", "PFControl")):
        path = tmp / f"{label}.yaml"
        path.write_text("system: {class_path: sdeoc_torch.systems.DoubleWellDiscounted}\n"
                        f"method: {{class_path: sdeoc_torch.pipelines.{cls}}}\n")
        configs[label] = path
    ctrls: dict[str, Any] = {}
    train_times: dict[str, list[float]] = {}
    for label, path in configs.items():
        if label in args.skip:
            continue
        c, wall, cpu = _timed(lambda path=path, label=label: _train(path, tmp / label))
        ctrls[label], train_times[label] = c, [wall, cpu]
        print(f"trained {label}: wall {wall:.1f} s, cpu {cpu:.1f} s", flush=True)
    ctrls.update(baseline_controllers(system, ["lqr_linearization", "lqr_stochastic"]))
    refs: dict[str, Any] = {}
    for num, stencil, margin in ((201, None, 1.0), (401, None, 1.0), (401, math.sqrt(8 / 200), 1.0),
                                 (301, None, 2.0)):
        key = f"num={num} rho={'default' if stencil is None else f'{stencil:.3f}'} margin={margin:g}"
        def solve(num: int = num, stencil: float | None = stencil, margin: float = margin) -> Any:
            return solve_hjb_wide(system, num=num, stencil=stencil, margin=margin)

        ref, wall, cpu = _timed(solve)
        refs[key] = {"ref": ref, "wall_s": wall, "cpu_s": cpu}
        print(f"reference {key}: stencil {ref.stencil:.4f}, {ref.iterations} iterations, residual "
              f"{ref.residual:.2e}, wall {wall:.1f} s, cpu {cpu:.1f} s", flush=True)
    first = next(iter(refs.values()))["ref"]
    out: dict[str, Any] = {"train_s": train_times, "references": {}}
    for key, r in refs.items():
        runs = dict(ctrls)
        if r["ref"] is not first:
            runs["grid_201_policy"] = first.controller()
        res = evaluate_controllers(system, runs, n_paths=args.n_paths, T=args.T, dt=args.dt, seed=args.seed,
                                   reference=r["ref"])
        print(key)
        print(res.table(), flush=True)
        assert res.reference is not None
        out["references"][key] = {
            "solver": res.reference.solver, "J_star": res.reference.J_star,
            "J_star_stderr": res.reference.J_star_stderr, "value_mean": res.reference.value_mean,
            "wall_s": r["wall_s"], "cpu_s": r["cpu_s"],
            "scores": {k: {"J": sc.J, "J_stderr": sc.J_stderr, "ratio": sc.ratio, "ratio_stderr": sc.ratio_stderr,
                           "n_diverged": sc.n_diverged} for k, sc in res.scores.items()}}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=["validation", "double_well"], required=True)
    ap.add_argument("--n-paths", type=int, default=500)
    ap.add_argument("--T", type=float, default=10.0)
    ap.add_argument("--dt", type=float, default=0.005)
    ap.add_argument("--seed", type=int, default=12345)  # the evaluation stage's default (configs name none)
    ap.add_argument("--skip", nargs="*", default=[], help="controllers not to train (kpi_config, pf_defaults, ...)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    np.random.seed(0)
    t0 = time.perf_counter()
    result = validation() if args.part == "validation" else double_well(args)
    meta = {"machine": platform.machine(), "python": platform.python_version(), "torch": torch.__version__,
            "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time(), "args": vars(args)}
    path = ROOT / "benchmarks" / "out" / f"reference_wide_{args.part}.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps({"meta": meta, "result": result}, indent=1, default=float))
    print(f"wrote {path} (wall {meta['wall_s']:.0f} s, cpu {meta['cpu_s']:.0f} s)")


if __name__ == "__main__":
    main()
